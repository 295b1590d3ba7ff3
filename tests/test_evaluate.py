"""The network renderer and the Table 2 / Table 3 scores (tiny scene, tiny model)."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

import pixorjax as pj
from pixorjax.core.tf import classify
from pixorjax.eval import networks
from pixorjax.nets.pixornet import ModelConfig, create_model
from pixorjax.renderer import network
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.exact import cached_fn
from pixorjax.renderer.samples import foreground, make_sample_fn
from pixorjax.train import patterns as data


@pytest.fixture(scope="module")
def setup():
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    pal = pj.default_palette(vol)
    pool = data.collect_patterns(vol, pal, data.PatternConfig(views=2, size=10))
    model = create_model(ModelConfig(groups=pal.num_groups, samples=vol.max_samples(1.0),
                                     widths=(6, 6, 8), opnet_widths=(12,)), jax.random.key(3))
    return vol, pal, pool, model


@pytest.mark.parametrize("shift", [True, False])
def test_network_render_equals_the_model_applied_per_ray(setup, shift):
    vol, pal, _, model = setup
    cam = pj.Camera.orbit(20.0, 10.0, 3.5, size=(12, 9))
    samples = cached_fn(make_sample_fn, RenderConfig())(vol, cam, pal.edges)
    fg = foreground(samples, pal.edges, shift=shift)
    tf = pj.random_tf(jax.random.key(1), pal)
    got = np.asarray(network.make_network_render_fn(model, chunk=7)(fg, tf))
    assert got.shape == (12 * 9, 4)
    # Independent path: pattern and alphas of each ray, zero-padded to n, one at a time.
    m, n = pal.num_groups, model.cfg.samples
    ids, alpha = (np.asarray(x) for x in classify(fg.values, tf))
    want = np.zeros_like(got)
    for r in range(ids.shape[0]):
        p = np.zeros(n, np.int32)
        a = np.zeros(n, np.float32)
        p[: ids.shape[1]], a[: ids.shape[1]] = ids[r], alpha[r]
        out = np.asarray(model(p[None], a[None]))[0].astype(np.float64)
        want[fg.index[r], :3] = out[:m] @ np.asarray(tf.colors, np.float64)
        want[fg.index[r], 3] = 1.0 - out[m]
    np.testing.assert_allclose(got, want, atol=2e-6)
    background = np.setdiff1d(np.arange(12 * 9), np.asarray(fg.index))
    assert background.size > 0 and np.all(got[background] == 0)


def test_network_render_of_a_value_aware_model_sums_the_refined_groups(setup):
    vol, pal, _, _ = setup
    s, m = 3, pal.num_groups
    model = create_model(ModelConfig(groups=s * m, samples=vol.max_samples(1.0),
                                     widths=(6, 6, 8), opnet_widths=(12,)), jax.random.key(4))
    cam = pj.Camera.orbit(40.0, 5.0, 3.5, size=(8, 7))
    fg = foreground(cached_fn(make_sample_fn, RenderConfig())(vol, cam, pal.edges), pal.edges)
    tf = pj.random_tf(jax.random.key(2), pal)
    got = np.asarray(network.make_network_render_fn(model)(fg, tf))
    # numpy: refined ids by hand, the TF's own alphas, refined outputs summed per group
    e = np.asarray(pal.edges, np.float64)
    fine = np.concatenate([np.linspace(e[g], e[g + 1], s + 1)[:-1] for g in range(m)] + [e[-1:]])
    v = np.asarray(fg.values, np.float64)
    ids = np.where(v >= e[0], np.clip(np.searchsorted(fine, v, side="right"), 1, s * m), 0)
    _, alpha = (np.asarray(x) for x in classify(fg.values, tf))
    n = model.cfg.samples
    p = np.zeros((ids.shape[0], n), np.int32)
    a = np.zeros((ids.shape[0], n), np.float32)
    p[:, : ids.shape[1]], a[:, : ids.shape[1]] = ids, alpha
    out = np.asarray(model(p, a), np.float64)
    want = np.zeros_like(got)
    want[fg.index, :3] = out[:, : s * m].reshape(-1, m, s).sum(-1) @ np.asarray(tf.colors)
    want[fg.index, 3] = 1.0 - out[:, s * m]
    np.testing.assert_allclose(got, want, atol=2e-6)
    assert network.refine_factor(model, m) == s
    with pytest.raises(ValueError, match="multiple"):
        network.refine_factor(model, m + 1)


def test_network_render_refuses_other_groups(setup):
    vol, pal, _, model = setup
    cam = pj.Camera.orbit(20.0, 10.0, 3.5, size=(6, 6))
    fg = foreground(cached_fn(make_sample_fn, RenderConfig())(vol, cam, pal.edges), pal.edges)
    other = pj.random_tf(jax.random.key(0), pj.default_palette(vol, 4))
    with pytest.raises(ValueError, match="groups"):
        network.make_network_render_fn(model)(fg, other)


def test_contribution_errors_match_a_direct_computation(setup):
    _, pal, pool, model = setup
    key, num = jax.random.key(7), 120
    got = networks.contribution_errors(model, pool, key, num, batch=7)
    p, a, t, _ = data.make_batch_fn(pal.num_groups)(key, data.split_ids(num, "test"), pool)
    err = np.abs(np.asarray(model(p, a), np.float64) - np.asarray(t, np.float64))
    e = err[:, : pal.num_groups].ravel()
    assert got["cases"] == 20
    np.testing.assert_allclose(got["mean"], e.mean(), rtol=1e-6)
    np.testing.assert_allclose(got["variance"], e.var(), rtol=1e-5)
    lo, hi = got["sd_ranges"]["2sd"]
    np.testing.assert_allclose([lo, hi], [e.mean() - 2 * e.std(), e.mean() + 2 * e.std()],
                               rtol=1e-5)
    np.testing.assert_allclose(got["transmittance_mean"], err[:, -1].mean(), rtol=1e-6)
    f = got["fraction_within_sd_range"]
    assert 0 < f["1sd"] <= f["2sd"] <= f["3sd"] <= 1


def test_network_quality_scores_against_exact_dvr(setup):
    vol, pal, _, model = setup
    cfg = dataclasses.replace(networks.QualityConfig(), views=((30.0, 10.0),), size=10, tfs=2)
    got = networks.network_quality(model, vol, pal, cfg)
    assert len(got["images"]) == 2
    # Recompute one score independently.
    cam = pj.Camera.orbit(30.0, 10.0, cfg.distance, size=(10, 10))
    tf = pj.random_tf(jax.random.split(jax.random.key(cfg.seed), 2)[1], pal)
    ref = np.asarray(pj.render(vol, cam, tf))
    samples = cached_fn(make_sample_fn, RenderConfig())(vol, cam, pal.edges)
    img = np.asarray(network.make_network_render_fn(model)(foreground(samples, pal.edges), tf))
    img = img.reshape(10, 10, 4)
    np.testing.assert_allclose(got["images"][1]["psnr"], pj.psnr(ref, img), rtol=1e-6)
    assert got["psnr_min"] <= got["psnr_median"] and np.isfinite(got["psnr_min"])
    assert -1 <= got["ssim_min"] <= got["ssim_median"] <= 1


def test_plateau_is_the_smallest_value_within_the_tolerance_of_the_best():
    got = networks.plateau([1000, 3000, 10000, 30000], [30.0, 33.0, 34.8, 35.0], 0.5)
    assert got == {"value": 10000, "score": 34.8, "best_value": 30000, "best_score": 35.0,
                   "tol_db": 0.5}
    assert isinstance(got["value"], int)
    # Order of the points does not matter; the smallest value wins among ties.
    got = networks.plateau([40, 10, 20, 30], [36.0, 30.0, 36.0, 35.9], 0.0)
    assert (got["value"], got["best_value"]) == (20, 20)
    assert networks.plateau([40, 10, 20, 30], [36.0, 30.0, 36.0, 35.9], 0.1)["value"] == 20
    assert networks.plateau([40, 10, 20, 30], [36.0, 30.0, 36.0, 35.9], 6.0)["value"] == 10
    # NaN scores are left out; a lone point is its own plateau.
    assert networks.plateau([1, 2, 3], [np.nan, 20.0, 19.8], 0.5)["value"] == 2
    assert networks.plateau(np.array([5.0]), [12.0])["value"] == 5.0
    with pytest.raises(ValueError, match="length"):
        networks.plateau([1, 2], [1.0])
    with pytest.raises(ValueError, match="no score"):
        networks.plateau([1, 2], [np.nan, np.nan])
    with pytest.raises(ValueError, match="tol_db"):
        networks.plateau([1, 2], [1.0, 2.0], -0.1)
