"""Tests for pixorjax.apps.fit: fitting a TF to a target image through the exact DVR.

A 16-voxel tooth seen at 12x12 pixels keeps every compiled program small. The target is
the exact image of a known TF; the fit starts from :func:`make_tf`'s ramp.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pixorjax as pj
from pixorjax.apps import fit
from pixorjax.core import tf as core_tf
from pixorjax.core.camera import generate_rays
from pixorjax.renderer.config import RenderConfig

SIZE = 12
STEPS = 30


@pytest.fixture(scope="module")
def problem():
    """(volume, camera, target image, known TF, initial TF)."""
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    pal = pj.default_palette(vol)
    cam = pj.Camera.orbit(30.0, 20.0, 3.5, size=(SIZE, SIZE))
    true = pj.random_tf(jax.random.key(1), pal, control_points=3, alpha_max=0.6)
    target = np.asarray(pj.render(vol, cam, true))
    init = pj.make_tf(pal, control_points=3)
    return vol, cam, target, true, init


@pytest.fixture(scope="module")
def fitted(problem):
    vol, cam, target, _, init = problem
    return fit.fit_tf(vol, cam, target, init, steps=STEPS, lr=0.2,
                      params=("colors", "alpha_range", "control"))


def test_loss_decreases(fitted):
    tf, history = fitted
    loss = np.asarray(history["loss"])
    assert loss.shape == (STEPS,) and np.all(np.isfinite(loss))
    assert history["final_loss"] < 0.05 * loss[0]
    # mostly monotone: Adam may overshoot a little, but the trend is down
    assert np.mean(np.diff(loss) < 0) > 0.8, loss
    assert history["steps"] == STEPS and history["seconds"] > 0


def test_recovers_the_image_of_a_known_tf(problem, fitted):
    vol, cam, target, _, init = problem
    tf, history = fitted
    before = pj.psnr(target, pj.render(vol, cam, init))
    after = pj.psnr(target, pj.render(vol, cam, tf))
    assert after > 32.0 and after > before + 10.0, (before, after)
    # the reported final loss is the MSE of the fitted TF's render
    mse = np.mean((np.asarray(pj.render(vol, cam, tf)) - target) ** 2)
    np.testing.assert_allclose(history["final_loss"], mse, rtol=1e-3)


@pytest.mark.parametrize("a", [0.0, 1.0])
def test_gradients_are_finite_and_non_zero(problem, a):
    vol, cam, target, _, init = problem
    base = init.replace(alpha_range=jnp.full_like(init.alpha_range, a))
    fields = ("colors", "alpha_range", "control")
    fns = fit.make_fit_fns(fields, RenderConfig(differentiable=True))
    rays = generate_rays(cam, vol.box_min, vol.box_max)
    loss, grads = fns.value_and_grad(fit.to_logits(base, fields), base, vol, rays,
                                     jnp.asarray(target.reshape(-1, 4)))
    assert np.isfinite(float(loss))
    for name in fields:
        g = np.asarray(grads[name])
        assert g.shape == getattr(base, name).shape
        assert np.all(np.isfinite(g)), name
    assert np.abs(np.asarray(grads["colors"])).max() > 0
    assert np.abs(np.asarray(grads["alpha_range"])).max() > 0


def test_logits_round_trip(problem):
    *_, init = problem
    tf = fit.from_logits(init, fit.to_logits(init, fit.FIT_FIELDS))
    for name in fit.FIT_FIELDS:
        np.testing.assert_allclose(np.asarray(getattr(tf, name)),
                                   np.clip(np.asarray(getattr(init, name)), fit.LOGIT_EPS,
                                           1 - fit.LOGIT_EPS), atol=1e-5)


def test_random_pixel_subsets_are_reproducible_and_keep_unfitted_fields(problem):
    """One compiled configuration: colours only, RGB target, 50 random pixels a step."""
    vol, cam, target, _, init = problem
    kw = dict(steps=4, lr=0.5, params=("colors",), rays_per_step=50)
    a, ha = fit.fit_tf(vol, cam, target[..., :3], init, key=jax.random.key(3), **kw)
    b, hb = fit.fit_tf(vol, cam, target[..., :3], init, key=jax.random.key(3), **kw)
    c, hc = fit.fit_tf(vol, cam, target[..., :3], init, key=jax.random.key(4), **kw)
    assert ha["loss"] == hb["loss"]
    np.testing.assert_array_equal(np.asarray(a.colors), np.asarray(b.colors))
    assert ha["loss"][1:] != hc["loss"][1:]
    assert hc["final_loss"] < hc["loss"][0]
    core_tf.check_tf(c)
    for name in ("edges", "alpha_range", "control"):
        np.testing.assert_array_equal(np.asarray(getattr(c, name)), np.asarray(getattr(init, name)))
    assert not np.allclose(np.asarray(c.colors), np.asarray(init.colors))
    assert hc["params"] == ["colors"]


@pytest.mark.parametrize("kwargs,match", [
    (dict(steps=0), "steps"),
    (dict(steps=2.5), "steps"),
    (dict(steps=True), "steps"),
    (dict(lr=0.0), "lr"),
    (dict(lr=float("nan")), "lr"),
    (dict(params=()), "params"),
    (dict(params=("edges",)), "params"),
    (dict(params=("colors", "colors")), "params"),
    (dict(rays_per_step=10), "key"),
    (dict(rays_per_step=0, key=jax.random.key(0)), "rays_per_step"),
    (dict(rays_per_step=SIZE * SIZE + 1, key=jax.random.key(0)), "rays_per_step"),
])
def test_bad_arguments_are_refused(problem, kwargs, match):
    vol, cam, target, _, init = problem
    with pytest.raises(ValueError, match=match):
        fit.fit_tf(vol, cam, target, init, **kwargs)


def test_bad_target_and_tf_are_refused(problem):
    vol, cam, target, _, init = problem
    with pytest.raises(ValueError, match="target"):
        fit.fit_tf(vol, cam, target[:-1], init, steps=1)
    with pytest.raises(ValueError, match="target"):
        fit.fit_tf(vol, cam, target[..., :2], init, steps=1)
    with pytest.raises(ValueError, match="target"):
        fit.fit_tf(vol, cam, np.full_like(target, np.nan), init, steps=1)
    with pytest.raises(ValueError, match="init_tf"):
        fit.fit_tf(vol, cam, target, init.replace(colors=init.colors * 2.0), steps=1)
    with pytest.raises(ValueError, match="init_tf"):
        fit.fit_tf(vol, cam, target, pj.default_palette(vol), steps=1)
    with pytest.raises(ValueError, match="camera"):
        fit.fit_tf(vol, "front", target, init, steps=1)
    with pytest.raises(ValueError, match="cfg"):
        fit.make_fit_fns(("colors",), RenderConfig())


def test_exported_from_the_package():
    assert pj.fit_tf is fit.fit_tf
    assert "fit_tf" in pj.__all__


def test_a_fit_config_is_the_same_fit_as_its_fields(problem):
    vol, cam, target, _, init = problem
    cfg = fit.FitConfig(steps=2, lr=0.3, params=("colors",))
    a, ha = fit.fit_tf(vol, cam, target, init, cfg)
    b, hb = fit.fit_tf(vol, cam, target, init, steps=2, lr=0.3, params=("colors",))
    assert ha["loss"] == hb["loss"] and ha["params"] == ["colors"]
    np.testing.assert_array_equal(np.asarray(a.colors), np.asarray(b.colors))
    assert cfg.render.differentiable  # the fit renders through the scan path
    with pytest.raises(ValueError, match=r"give cfg or its fields, not both \(got \['lr'\]\)"):
        fit.fit_tf(vol, cam, target, init, cfg, lr=0.1)
    with pytest.raises(ValueError, match="rays_per_step must be None or an integer >= 1"):
        fit.FitConfig(rays_per_step=0)
