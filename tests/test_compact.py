"""A compact volume (integer codes) renders what its float32 volume renders:
the exact DVR, the sampling pass and the empty-space grid, inside and outside jit."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pixorjax as pj
from pixorjax.core import dvr as R
from pixorjax.core import space as S
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.exact import make_render_fn
from pixorjax.renderer.samples import make_sample_fn


@pytest.fixture(scope="module")
def pair():
    """(compact, float32) volumes of one int16 array mapped from a range wider than its
    values (codes = value + 400), the float32 one holding the compact one's values; and
    a TF of its default palette."""
    rng = np.random.default_rng(0)
    z, y, x = np.mgrid[:18, :20, :22]
    blob = np.exp(-((x - 11.0) ** 2 + (y - 9.0) ** 2 + (z - 8.0) ** 2) / 30.0)
    a = (-300 + 1700 * blob + rng.integers(0, 40, blob.shape)).astype(np.int16)
    kw = {"value_range": (-400.0, 1500.0)}
    small = pj.volume_from_array(a, **kw)
    flt = small.replace(data=small.values, lut=None, code_scale=1.0)
    assert small.data.dtype == np.uint16 and int(small.data.min()) > 0
    pal = pj.default_palette(flt)
    return small, flt, pal, pj.random_tf(jax.random.key(1), pal, alpha_max=0.8)


@pytest.mark.parametrize("az", [20.0, 200.0])
def test_compact_and_float_volumes_render_alike(pair, az):
    small, flt, pal, tf = pair
    cam = pj.Camera.orbit(az, 25.0, 3.0, size=(24, 24))
    fn = make_render_fn(RenderConfig())
    want = np.asarray(fn(flt, cam, tf))
    assert want[..., 3].max() > 0.2  # the blob shows
    np.testing.assert_allclose(np.asarray(fn(small, cam, tf)), want, atol=2e-5)
    traced = jax.jit(lambda v: fn(v, cam, tf))(small)  # the grid built inside jit
    np.testing.assert_allclose(np.asarray(traced), want, atol=2e-5)
    full = make_render_fn(RenderConfig(skip_empty=False))(small, cam, tf)
    np.testing.assert_allclose(np.asarray(full), want, atol=2e-5)
    got = make_sample_fn(RenderConfig())(small, cam, pal.edges).values
    ref = make_sample_fn(RenderConfig())(flt, cam, pal.edges).values
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), atol=1e-6)


def test_compact_grid_is_the_float_grid(pair):
    small, flt, _, tf = pair
    for t in (float(tf.edges[0]), 0.5, 0.9):
        a = S.occupancy(small.data, t, 2, 2, small.code_scale)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(S.occupancy(flt.data, t, 2, 2)))
    assert np.asarray(S.occupancy(flt.data, 0.9, 2, 2)).any()  # a threshold that bites
    assert not np.asarray(S.occupancy(flt.data, 0.9, 2, 2)).all()


def test_a_plateau_at_a_group_edge_stays_in_its_group():
    """8-bit data is full of plateaus, and quantile edges sit exactly on its values: a
    sample inside a plateau must be exactly the voxel value in both storages, or it
    falls on either side of the edge (the two images then differ by whole colours)."""
    a = np.zeros((16, 16, 16), np.uint8)
    a[3:13, 3:13, 3:13] = 129
    a[6:10, 6:10, 6:10] = 251
    small = pj.volume_from_array(a)
    flt = small.replace(data=small.values, lut=None, code_scale=1.0)
    edge = float(small.lut[129])  # the plateau's value, exactly
    pal = pj.Palette(edges=np.array([0.1, edge, 0.9], np.float32),
                     colors=np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], np.float32))
    cam = pj.Camera.orbit(30.0, 20.0, 3.0, size=(24, 24))
    sample = make_sample_fn(RenderConfig())
    got = np.asarray(sample(small, cam, pal.edges).values)
    ref = np.asarray(sample(flt, cam, pal.edges).values)
    near = np.abs(ref - edge) < 1e-6  # the samples inside the plateau ...
    assert near.sum() > 100
    assert (ref[near] == edge).all() and (got[near] == edge).all()  # ... are its value
    tf = pj.random_tf(jax.random.key(2), pal, alpha_max=0.5)
    fn = make_render_fn(RenderConfig())
    np.testing.assert_allclose(np.asarray(fn(small, cam, tf)), np.asarray(fn(flt, cam, tf)),
                               atol=2e-5)


def test_trilinear_keeps_a_plateau_exact():
    """a (1 - f) + a f is not always a in float32 (for 4% of random f at this a);
    a + (a - a) f is."""
    a = np.float32(0.51394422)
    f = np.random.default_rng(0).random(200).astype(np.float32)
    assert np.any(a * (1 - f) + a * f != a)  # the form this replaces
    data = jnp.full((2, 2, 2), a)
    idx = jnp.stack([f, f[::-1], 0.5 * f], -1)
    np.testing.assert_array_equal(np.asarray(R.trilinear(data, idx)), np.full(200, a))
