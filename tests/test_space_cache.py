"""The empty-space grid cached between calls of a render function (issue 19): the grid
of each (volume, threshold), never another's, and the images of an uncached render."""

from __future__ import annotations

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pixorjax as pj
from pixorjax.core import space as S
from pixorjax.renderer.exact import (
    SPACE_SKIPPING,
    RenderConfig,
    make_render_fn,
    make_sample_fn,
)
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
def test_the_cached_grid_is_that_volumes_at_that_threshold(cfg):
    vol, flipped, pal, tf = _setup()
    fn = make_render_fn(cfg)
    grid = fn.occupancy(vol, tf)
    np.testing.assert_array_equal(np.asarray(grid), _brute(vol, float(tf.edges[0]), cfg))
    assert fn.occupancy(vol, pj.random_tf(jax.random.key(4), pal)) is grid  # cached
    q = float(np.quantile(np.asarray(vol.data), 0.99))  # (only the grid reads this TF)
    higher = tf.replace(edges=tf.edges.at[0].set(q))
    other = np.asarray(fn.occupancy(vol, higher))
    np.testing.assert_array_equal(other, _brute(vol, float(higher.edges[0]), cfg))
    def occupied(g):  # the probes' bools, or the bricks at distance 0 of the leaps'
        g = np.asarray(g)
        return g if g.dtype == bool else g == 0

    assert occupied(other).sum() < occupied(grid).sum()  # a real change of threshold
    flip = np.asarray(fn.occupancy(flipped, tf))
    np.testing.assert_array_equal(flip, _brute(flipped, float(tf.edges[0]), cfg))
    assert not np.array_equal(flip, np.asarray(grid))  # another volume, another grid
    as_numpy = vol.replace(data=np.asarray(vol.data))  # mutable: never cached
    assert fn.occupancy(as_numpy, tf) is None


@pytest.mark.parametrize("cfg", CONFIGS, ids=lambda c: c.space)
def test_cached_renders_match_uncached_ones_in_any_order(cfg):
    vol, flipped, pal, tf = _setup()
    cam = pj.Camera.orbit(35.0, 25.0, 3.2, size=(20, 20))
    fn = make_render_fn(cfg)
    full = make_render_fn(RenderConfig(skip_empty=False))
    want = {id(v): np.asarray(full(v, cam, tf)) for v in (vol, flipped)}
    for v in (vol, flipped, vol, flipped):  # each call after the other volume's
        np.testing.assert_allclose(np.asarray(fn(v, cam, tf)), want[id(v)], atol=1e-6)
    traced = jax.jit(lambda v: fn(v, cam, tf))(vol)  # a tracer: the grid built inside
    np.testing.assert_allclose(np.asarray(traced), want[id(vol)], atol=1e-6)
    assert want[id(vol)][..., 3].max() > 0.1
    samples = make_sample_fn(cfg)
    exact = make_sample_fn(RenderConfig(skip_empty=False))
    for v in (vol, flipped):
        got, ref = samples(v, cam, pal.edges).values, exact(v, cam, pal.edges).values
        keep = np.asarray(ref) >= float(pal.edges[0])  # every sample of a group is kept
        np.testing.assert_array_equal(np.asarray(got)[keep], np.asarray(ref)[keep])


def test_a_reused_id_never_returns_another_volumes_grid(monkeypatch):
    """The cache is keyed by id(); an id can be reused once an array is freed, so a hit
    must also be the same array (here every id collides)."""
    from pixorjax.renderer import exact as renderer

    vol, flipped, _, tf = _setup()
    monkeypatch.setattr(renderer, "id", lambda x: 0, raising=False)
    fn = make_render_fn(CONFIGS[1])
    for v in (vol, flipped, vol):
        np.testing.assert_array_equal(np.asarray(fn.occupancy(v, tf)),
                                      _brute(v, float(tf.edges[0]), CONFIGS[1]))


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
