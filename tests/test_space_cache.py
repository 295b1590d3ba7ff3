"""The empty-space grid: built by its own jitted function, kept by the caller that owns the
volume (SpaceGrids) and passed to the plain jitted render functions; the grid of each
(volume, threshold), never another's, and the images of a render that builds it inside."""

from __future__ import annotations

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pixorjax as pj
from pixorjax.core import space as S
from pixorjax.renderer.config import SPACE_SKIPPING, RenderConfig
from pixorjax.renderer.exact import make_render_fn
from pixorjax.renderer.samples import make_sample_fn
from pixorjax.renderer.skipping import SpaceGrids, make_space_grid_fn
from tests.test_render import _brute_distance, _brute_occupancy

CONFIGS = [RenderConfig(space="probe", brick=2, probe=2), RenderConfig(space="leap", leap_cap=5)]


def _setup():
    vol = pj.make_scene("tooth", resolution=20, seed=1)
    flipped = vol.replace(data=jnp.asarray(np.asarray(vol.data)[::-1, ::-1].copy()))
    pal = pj.default_palette(vol)
    tf = pj.random_tf(jax.random.key(3), pal, alpha_max=0.9)
    return vol, flipped, pal, tf


def _brute(vol, threshold, cfg):
    """The grid of ``cfg.space`` by brute force: the dilated occupancy (probes) or its
    capped Chebyshev distance (leaps)."""
    if cfg.space == "probe":
        _, dilation = S.probe_spacing(cfg.brick, cfg.step, cfg.probe)
        return _brute_occupancy(np.asarray(vol.data), threshold, cfg.brick, dilation)
    occ = _brute_occupancy(np.asarray(vol.data), threshold, cfg.brick, 1)
    return _brute_distance(occ, cfg.leap_cap)


@pytest.mark.parametrize("cfg", CONFIGS, ids=lambda c: c.space)
def test_the_kept_grid_is_that_volumes_at_that_threshold(cfg):
    vol, flipped, pal, tf = _setup()
    grids = SpaceGrids(cfg)
    grid = grids(vol, tf.edges[0])
    np.testing.assert_array_equal(np.asarray(grid), _brute(vol, float(tf.edges[0]), cfg))
    other_tf = pj.random_tf(jax.random.key(4), pal)
    assert grids(vol, other_tf.edges[0]) is grid and len(grids) == 1  # kept
    q = float(np.quantile(np.asarray(vol.data), 0.99))  # (only the grid reads this TF)
    higher = tf.replace(edges=tf.edges.at[0].set(q))
    other = np.asarray(grids(vol, higher.edges[0]))
    np.testing.assert_array_equal(other, _brute(vol, float(higher.edges[0]), cfg))

    def occupied(g):  # the probes' bools, or the bricks at distance 0 of the leaps'
        g = np.asarray(g)
        return g if g.dtype == bool else g == 0

    assert occupied(other).sum() < occupied(grid).sum()  # a real change of threshold
    flip = np.asarray(grids(flipped, tf.edges[0]))
    np.testing.assert_array_equal(flip, _brute(flipped, float(tf.edges[0]), cfg))
    assert not np.array_equal(flip, np.asarray(grid))  # another volume, another grid
    as_numpy = vol.replace(data=np.asarray(vol.data))  # mutable: never kept
    assert grids(as_numpy, tf.edges[0]) is None and len(grids) == 3
    np.testing.assert_array_equal(np.asarray(make_space_grid_fn(cfg)(vol, tf.edges[0])),
                                  np.asarray(grid))  # the factory's grid is the same
    assert make_space_grid_fn(RenderConfig(skip_empty=False))(vol, tf.edges[0]) is None
    assert SpaceGrids(RenderConfig(skip_empty=False))(vol, tf.edges[0]) is None


def test_the_oldest_grid_is_dropped_past_the_size():
    vol, flipped, _, tf = _setup()
    grids = SpaceGrids(CONFIGS[1], size=2)
    g0 = grids(vol, 0.1)
    grids(vol, 0.2)
    assert grids(vol, 0.1) is g0  # used again: now the most recent
    grids(flipped, 0.1)  # a third pair drops the least recently used, (vol, 0.2)
    assert len(grids) == 2 and grids(vol, 0.1) is g0
    with pytest.raises(ValueError, match="size must be a positive integer, got 0"):
        SpaceGrids(CONFIGS[1], size=0)


@pytest.mark.parametrize("cfg", CONFIGS, ids=lambda c: c.space)
def test_renders_with_the_kept_grid_match_renders_without_skipping(cfg):
    vol, flipped, pal, tf = _setup()
    cam = pj.Camera.orbit(35.0, 25.0, 3.2, size=(20, 20))
    fn, grids = make_render_fn(cfg), SpaceGrids(cfg)
    full = make_render_fn(RenderConfig(skip_empty=False))
    want = {id(v): np.asarray(full(v, cam, tf)) for v in (vol, flipped)}
    for v in (vol, flipped, vol, flipped):  # each call after the other volume's
        np.testing.assert_allclose(np.asarray(fn(v, cam, tf, grids(v, tf.edges[0]))),
                                   want[id(v)], atol=1e-6)
        np.testing.assert_allclose(np.asarray(fn(v, cam, tf)), want[id(v)], atol=1e-6)
    traced = jax.jit(lambda v: fn(v, cam, tf))(vol)  # a tracer: the grid built inside
    np.testing.assert_allclose(np.asarray(traced), want[id(vol)], atol=1e-6)
    assert want[id(vol)][..., 3].max() > 0.1
    # a plain jax.jit function: lowered and compiled as JAX documents it
    exe = fn.lower(vol, cam, tf, grids(vol, tf.edges[0])).compile()
    np.testing.assert_allclose(np.asarray(exe(vol, cam, tf, grids(vol, tf.edges[0]))),
                               want[id(vol)], atol=1e-6)
    samples = make_sample_fn(cfg)
    exact = make_sample_fn(RenderConfig(skip_empty=False))
    for v in (vol, flipped):
        got = samples(v, cam, pal.edges, grids(v, pal.edges[0])).values
        ref = exact(v, cam, pal.edges).values
        keep = np.asarray(ref) >= float(pal.edges[0])  # every sample of a group is kept
        np.testing.assert_array_equal(np.asarray(got)[keep], np.asarray(ref)[keep])
        np.testing.assert_array_equal(np.asarray(samples(v, cam, pal.edges).values),
                                      np.asarray(got))


def test_a_reused_id_never_returns_another_volumes_grid(monkeypatch):
    """The grids are keyed by id(); an id can be reused once an array is freed, so a hit
    must also be the same array (here every id collides)."""
    from pixorjax.renderer import skipping

    vol, flipped, _, tf = _setup()
    monkeypatch.setattr(skipping, "id", lambda x: 0, raising=False)
    grids = SpaceGrids(CONFIGS[1])
    for v in (vol, flipped, vol):
        np.testing.assert_array_equal(np.asarray(grids(v, tf.edges[0])),
                                      _brute(v, float(tf.edges[0]), CONFIGS[1]))


def test_the_viewer_keeps_one_grid_for_all_its_views():
    vol, _, pal, tf = _setup()
    viewer = pj.Viewer(vol, palette=pal, method="probe")
    for az in (30.0, 60.0):
        viewer.view(pj.Camera.orbit(az, 20.0, 3.2, size=(16, 16)))
        viewer.exact(tf)
    assert len(viewer.grids) == 1 and viewer.current.grids is viewer.grids


def test_the_grids_of_codes_use_their_scale():
    """A compact volume's codes (value = code * scale): both grids equal those of the
    values themselves, at a threshold that the codes alone would pass everywhere."""
    codes = np.random.default_rng(4).integers(0, 256, (9, 10, 11)).astype(np.uint8)
    codes[codes > 120] = 0  # values up to 120 / 255 < 0.5, but one
    codes[4, 5, 6] = 200
    scale, t = 1.0 / 255.0, 0.5
    values = jnp.asarray(codes.astype(np.float32) * scale)
    for cfg in (RenderConfig(space="leap", brick=2, leap_cap=4),
                RenderConfig(space="probe", brick=2, probe=1)):
        sk = SPACE_SKIPPING[cfg.space]
        got = np.asarray(sk.grid(jnp.asarray(codes), t, cfg, scale))
        assert len(np.unique(got)) > 1, cfg.space
        np.testing.assert_array_equal(got, _brute(SimpleNamespace(data=values), t, cfg))
