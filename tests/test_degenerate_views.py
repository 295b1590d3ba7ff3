"""Small and degenerate views: tiny images, a single ray, no foreground, cameras built by
hand, view counts beyond memory and arguments of the wrong type. Each works or is refused
in one line naming the argument, before any work."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pixorjax as pj
from pixorjax.core import limits
from pixorjax.core.camera import Camera, generate_rays, sphere_views
from pixorjax.methods.settings import ClusterSettings

SIZES = [(1, 1), (1, 16), (12, 12)]  # 1 to 48 foreground rays: fewer than 64 seeds a round


@pytest.fixture(scope="module")
def scene():
    vol = pj.load_volume("scene:tooth?resolution=16")
    pal = pj.default_palette(vol)
    # one opacity per group: Eq. 4 is then exact and a full-budget render is the DVR image
    flat = pj.group_tf(pal, opacities=np.linspace(0.05, 0.6, pal.num_groups))
    return vol, pal, flat


@pytest.fixture(scope="module")
def viewer(scene):
    vol, pal, _ = scene
    return pj.Viewer(vol, palette=pal, method="probe", cache=len(SIZES))


def _cam(size):
    return Camera.orbit(30.0, 20.0, 4.0, size=size)


# --------------------------------------------------------------------------- tiny views


@pytest.mark.parametrize("size", SIZES)
def test_the_viewer_clusters_views_of_a_few_rays(scene, viewer, size):
    """The interactive k-means seeds 64 centres a round: more than these views' rays."""
    _, pal, _ = scene
    tf = pj.random_tf(jax.random.key(2), pal)
    view = viewer.view(_cam(size))
    img = viewer.render(tf)
    assert img.shape == (size[1], size[0], 4) and viewer.log[-1]["rays"] >= 1
    assert np.all(np.isfinite(img)) and img.min() >= 0.0 and img.max() <= 1.0
    background = np.ones(size[0] * size[1], bool)
    background[view.index] = False
    np.testing.assert_array_equal(img.reshape(-1, 4)[background], 0.0)
    assert img[..., 3].max() > 0


@pytest.mark.parametrize("size", [(1, 1), (12, 12)])
def test_a_budget_of_every_ray_renders_the_exact_image(scene, size):
    """Every ray its own representative (a single one at 1x1): the members' interpolation
    weights are finite and the image is the DVR image."""
    vol, pal, flat = scene
    v = pj.Viewer(vol, palette=pal, method="probe",
                  settings=ClusterSettings.interactive(ratio=1.0))
    v.view(_cam(size))
    assert v.log[-1]["clusters"] == v.log[-1]["rays"]
    np.testing.assert_allclose(v.render(flat), v.exact(flat), atol=1e-5)


def test_a_view_without_foreground(scene, viewer):
    vol, pal, flat = scene
    away = _cam((12, 12))  # the sizes above: no new compilation
    away = away.replace(forward=-away.forward)  # looking away from the volume
    img = np.asarray(pj.render(vol, away, flat))
    np.testing.assert_array_equal(img, 0.0)  # the background, not NaN
    with pytest.raises(ValueError, match="shows no sample"):
        viewer.view(away)


# --------------------------------------------------------------------------- Camera


def _frame():
    c = _cam((4, 3))
    return {"eye": c.eye, "forward": c.forward, "right": c.right, "up": c.up}


@pytest.mark.parametrize("change, error, match", [
    ({"eye": jnp.array([np.nan, 0.0, 4.0])}, ValueError, "eye must be finite"),
    ({"forward": jnp.zeros(3)}, ValueError, "forward must be a non-zero"),
    ({"right": [0.0, 0.0, 0.0]}, ValueError, "right must be a non-zero"),
    ({"up": np.zeros(3)}, ValueError, "up must be a non-zero"),
    ({"up": None}, TypeError, "up must be a float 3-vector"),
    ({"eye": jnp.zeros(2)}, ValueError, "eye must be a 3-vector"),
    ({"width": 0}, ValueError, "width must be >= 1"),
    ({"height": -2}, ValueError, "height must be >= 1"),
    ({"width": 2.5}, TypeError, "width must be an integer"),
    ({"width": 70_000, "height": 70_000}, ValueError, "width x height 70000x70000"),
    ({"fov": 0.0}, ValueError, "fov must be in"),
    ({"fov": 180.0}, ValueError, "fov must be in"),
    ({"fov": float("nan")}, ValueError, "fov must be finite"),
    ({"ortho_height": 0.0}, ValueError, "ortho_height must be > 0"),
    ({"orthographic": "yes"}, TypeError, "orthographic must be a bool"),
])
def test_a_camera_built_by_hand_is_checked(change, error, match):
    with pytest.raises(error, match=match):
        Camera(**{**_frame(), "width": 4, "height": 3, **change})
    with pytest.raises(error, match=match):
        _cam((4, 3)).replace(**change)


def test_checked_cameras_still_go_through_jax():
    """JAX rebuilds a camera from tracers, gradients and placeholders: unchecked."""
    cam = Camera(**_frame(), width=1, height=4)  # 1 pixel wide: the gradient of right is 0
    ortho = Camera(**_frame(), width=4, height=3, fov=0.0, orthographic=True)
    assert ortho.orthographic  # fov only matters for perspective
    box = (-np.ones(3), np.ones(3))
    grad = jax.jit(jax.grad(lambda c: generate_rays(c, *box).t_far.sum()))(cam)
    assert isinstance(grad, Camera) and np.all(np.asarray(grad.right) == 0)
    assert np.any(np.asarray(grad.eye) != 0)
    far = jax.jit(lambda c: generate_rays(c, *box).t_far)(cam)
    assert far.shape == (4,)
    zeros = jax.tree.map(jnp.zeros_like, cam)
    assert isinstance(zeros, Camera) and zeros.width == 1
    assert jax.tree.map(lambda x: None, cam).eye is None
    stacked = jax.tree.map(lambda *x: jnp.stack(x), cam, cam)
    assert jax.vmap(lambda c: c.eye.sum())(stacked).shape == (2,)
    assert [str(p[0]) for p, _ in jax.tree_util.tree_flatten_with_path(cam)[0]] == [
        ".eye", ".forward", ".right", ".up"]
    # lists become arrays (four leaves), also lists of tracers inside jit
    listed = Camera(**{k: np.asarray(v).tolist() for k, v in _frame().items()}, width=2,
                    height=2)
    assert len(jax.tree.leaves(listed)) == 4
    moved = jax.jit(lambda z: listed.replace(eye=[0.0, 0.0, z]).eye)(5.0)
    np.testing.assert_array_equal(moved, [0.0, 0.0, 5.0])


def test_sphere_views_bounds_its_count(monkeypatch):
    for n in (10**10, 2.5, None):
        with pytest.raises(ValueError, match=r"^n must be an integer in \[1, 2147483647\]"):
            sphere_views(n)
    monkeypatch.setattr(limits, "available_bytes", lambda device=False: 10**6)
    with pytest.raises(ValueError, match=r"^n 10000000 \(.*views\) needs about 480 MB"):
        sphere_views(10**7)


# --------------------------------------------------------------------------- None


def test_arguments_of_the_wrong_type_are_named(scene, viewer):
    vol, pal, flat = scene
    cam = _cam((4, 4))
    for args, name, kind in [((None, cam, flat), "volume", "Volume"),
                             ((vol, None, flat), "camera", "Camera"),
                             ((vol, cam, None), "tf", "TransferFunction"),
                             ((vol, cam, pal), "tf", "TransferFunction")]:
        with pytest.raises(TypeError, match=f"^{name} must be a pixorjax {kind}, got"):
            pj.render(*args)
    with pytest.raises(TypeError, match="^volume must be a pixorjax Volume, got NoneType"):
        pj.Viewer(None)
    with pytest.raises(TypeError, match="^palette must be a pixorjax Palette, got str"):
        pj.Viewer(vol, palette="default")
    fresh = pj.Viewer(vol, palette=pal)
    for call in (fresh.render, viewer.render, viewer.exact):
        with pytest.raises(TypeError, match="^tf must be a pixorjax TransferFunction, got"):
            call(None)
