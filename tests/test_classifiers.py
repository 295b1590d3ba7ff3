"""One interface for every ray classifier (issue 14, part 4): the registry, every
registered method through evaluate_view, the stronger non-learned bars, the oracle and
the narrow-peak TF family."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

import pixorjax as pj
from pixorjax import baselines, classifiers, pipeline
from pixorjax.models import ModelConfig, create_model


@pytest.fixture(scope="module")
def scene():
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    return vol, pj.default_palette(vol)


def _tiny_cfg(**kw):
    base = dict(ratio=0.2, tfs=2, size=16, repeats=1, probe_tfs=2, hist_bins=2, distance=3.0,
                fit_views=3, fit_size=12)
    return pipeline.EvalConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def every_method(scene):
    vol, pal = scene
    model = create_model(ModelConfig(groups=pal.num_groups, samples=vol.max_samples(1.0),
                                     widths=(4, 4, 6), opnet_widths=(8,)), jax.random.key(0))
    cfg = _tiny_cfg(methods=tuple(m for m in classifiers.names() if m != "metric"))
    rep = pipeline.evaluate_view(model, vol, pal, cfg, families=("gaussian",),
                                 keep_worst=True)
    return rep, cfg


def test_every_registered_method_writes_the_table5_schema(every_method):
    rep, cfg = every_method
    worst = rep.pop("worst_images")
    fam = rep["families"][0]
    fam_worst = fam.pop("worst_images")
    json.dumps(rep)  # JSON-ready once the images are popped
    assert set(rep["methods"]) == set(cfg.methods)
    for name, m in rep["methods"].items():
        assert len(m["psnr"]) == len(m["ssim"]) == cfg.tfs, name
        assert np.all(np.isfinite(m["psnr"])) and m["rays_cast"] >= 1, name
        method = classifiers.get(name)
        timed = not method.reference
        assert (name in rep["timing_s"]) == timed, name
        # the worst TF's images are the ones scored
        w = worst[name]
        assert w["tf"] == int(np.argmin(m["psnr"]))
        assert pj.psnr(w["exact"], w["image"]) == pytest.approx(m["psnr"][w["tf"]], abs=1e-6)
    assert fam["family"] == "gaussian" and set(fam["methods"]) == set(cfg.methods)
    assert set(fam_worst) == set(cfg.methods)
    s = pipeline.summary(rep)
    assert s["oracle"]["time_s"] is None and s["probe"]["time_s"] > 0
    assert "not timed" in pipeline.markdown_tables(rep)


def test_unknown_method_names_are_refused_with_the_known_ones():
    with pytest.raises(ValueError, match="unknown method 'magic'; known: pixornet"):
        classifiers.get("magic")
    with pytest.raises(ValueError, match=r"unknown methods \['magic'\]; known: .*probe64"):
        pipeline.EvalConfig(methods=("probe", "magic"))
    with pytest.raises(ValueError, match="at least one"):
        pipeline.EvalConfig(methods=())
    with pytest.raises(ValueError, match="unknown TF family"):
        pipeline.EvalConfig(family="flat")
    with pytest.raises(ValueError, match="taken"):
        classifiers.register(classifiers.get("probe"))


def test_oracle_with_every_ray_its_own_cluster_has_the_exact_rgb(scene):
    """At a budget of every ray, clusters of equal exact RGBA share exactly that RGB."""
    vol, pal = scene
    cfg = _tiny_cfg(ratio=1.0, methods=("oracle",))
    view, k_tfs = pipeline._sample_view(vol, pal, cfg, {}, None)
    prepared = classifiers.get("oracle").prepare(view, view.num_fg)
    tf = pj.random_tf(jax.random.key(3), pal)
    exact = np.asarray(pj.render(vol, view.camera, tf))
    np.testing.assert_allclose(prepared.image(tf)[..., :3], exact[..., :3], atol=2e-5)


def test_pca_reduce_keeps_distances_within_the_rank():
    rng = np.random.default_rng(0)
    x = (rng.normal(size=(200, 3)) @ rng.normal(size=(3, 10))).astype(np.float32)  # rank 3
    y = baselines.pca_reduce(x, 3)
    assert y.shape == (200, 3)
    d = lambda a: np.sum((a[:, None] - a[None]) ** 2, -1)  # noqa: E731
    np.testing.assert_allclose(d(y), d(x), rtol=1e-3, atol=1e-3)
    assert baselines.pca_reduce(x, 20).shape == (200, 10)  # fewer columns: unchanged
    with pytest.raises(ValueError, match="dims"):
        baselines.pca_reduce(x, 0)


def test_probe_histogram_gives_both_blocks_the_same_weight(scene):
    vol, pal = scene
    cfg = _tiny_cfg(methods=("probe_histogram",))
    view, _ = pipeline._sample_view(vol, pal, cfg, {}, None)
    f = classifiers.get("probe_histogram").view_features(view)
    d_probe = classifiers.get("probe").view_features(view).shape[1]
    left, right = f[:, :d_probe], f[:, d_probe:]
    assert left.var(0).sum() == pytest.approx(1.0, rel=1e-4)
    assert right.var(0).sum() == pytest.approx(1.0, rel=1e-4)
    assert right.shape[1] == pal.num_groups * cfg.hist_bins


def test_probe_variants_use_their_own_number_of_tfs(scene):
    vol, pal = scene
    cfg = _tiny_cfg(methods=("probe16",))
    view, _ = pipeline._sample_view(vol, pal, cfg, {}, None)
    f16 = classifiers.get("probe16").view_features(view)
    assert f16.shape == (view.num_fg, min(64, 16 * (pal.num_groups + 1), view.num_fg))
    # the same distances as the unreduced 16-TF features, up to what PCA dropped
    full = baselines.probe_features(view.fg, baselines.probe_tfs(
        view.keys["probe"], pal, 16, alpha_max=cfg.alpha_max), view.render_config)
    kept = np.sum(f16.var(0)) / np.sum(full.var(0))
    assert 0.95 < kept <= 1.0 + 1e-4


def test_random_gaussian_tf_has_narrow_peaks(scene):
    _, pal = scene
    a = pj.tf.random_gaussian_tf(jax.random.key(1), pal)
    b = pj.tf.random_gaussian_tf(jax.random.key(1), pal)
    np.testing.assert_array_equal(np.asarray(a.alpha_range), np.asarray(b.alpha_range))
    # opacity over the value range: mostly zero, peaks at most 1
    v = np.linspace(float(pal.edges[0]), 1.0, 4001).astype(np.float32)
    _, alpha = pj.classify(v, a)
    alpha = np.asarray(alpha)
    assert 0.2 * 0.99 <= alpha.max() <= 1.0
    assert np.mean(alpha > 0.05 * alpha.max()) < 0.5  # narrow: most of the range is clear
    with pytest.raises(ValueError, match="peaks"):
        pj.tf.random_gaussian_tf(jax.random.key(1), pal, peaks=(0, 2))
    with pytest.raises(ValueError, match="unknown TF family"):
        pj.tf.family_tf("flat", jax.random.key(0), pal)


def test_cluster_view_for_takes_any_registered_classifier(scene):
    vol, pal = scene
    settings = pj.ClusterSettings(ratio=0.3, size=16, distance=3.0)
    cv = pj.cluster_view_for(None, vol, pal, settings, method="histogram")
    tf = pj.random_tf(jax.random.key(2), pal)
    approx, exact, db = cv.compare(vol, tf)
    assert approx.shape == exact.shape == (16, 16, 4) and np.isfinite(db)
    assert "histogram_features" in cv.setup_s and "sample" in cv.setup_s
    with pytest.raises(ValueError, match="pixornet model is needed"):
        pj.cluster_view_for(None, vol, pal, settings, method="pixornet")
    with pytest.raises(ValueError, match="not a ray classifier"):
        pj.cluster_view_for(None, vol, pal, settings, method="lowres")
