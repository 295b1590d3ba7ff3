"""Empty-space skipping is exact: the occupancy grid, the probed ray ranges and the
render with and without skipping, on a volume whose axes all differ (so that a mistake
that swaps or shifts an axis shows), against brute force in numpy."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pixorjax as pj
from pixorjax import dvr
from pixorjax.renderer import RenderConfig, make_render_fn

THRESHOLD = 0.5
SHAPE = (21, 14, 9)  # Z, Y, X: every axis a different length, none a multiple of 2 or 4


def _blobs():
    """Two small bright blobs off every symmetry plane of a [21, 14, 9] grid, each near
    the low end of one axis and the high end of another (so that reading one axis for
    another lands far from them); the rest empty."""
    z, y, x = np.meshgrid(*(np.arange(n) for n in SHAPE), indexing="ij")
    a = np.exp(-((z - 17.0) ** 2 + (y - 12.0) ** 2 + (x - 1.0) ** 2) / 1.5)
    b = np.exp(-((z - 2.5) ** 2 + (y - 2.0) ** 2 + (x - 7.5) ** 2) / 1.5)
    return np.maximum(a, b).astype(np.float32)


@pytest.fixture(scope="module")
def volume():
    data = _blobs()
    return pj.volume_from_array(data, spacing=(1.0, 1.3, 0.8), name="blobs", background=0.0,
                                palette_edges=[THRESHOLD, 0.75, 1.0])


def _brute_occupancy(data, threshold, brick, dilation):
    """A brick is occupied if any voxel of [b B, (b + 2) B) (clipped: the brick and the
    next, which holds the shared face (b + 1) B) reaches the threshold; then dilated by
    ``dilation`` bricks (a cube)."""
    g = [-(-n // brick) for n in data.shape]
    occ = np.zeros(g, bool)
    for bz in range(g[0]):
        for by in range(g[1]):
            for bx in range(g[2]):
                cell = data[bz * brick:(bz + 2) * brick, by * brick:(by + 2) * brick,
                            bx * brick:(bx + 2) * brick]
                occ[bz, by, bx] = cell.max() >= threshold
    out = np.zeros_like(occ)
    for i in zip(*np.nonzero(occ), strict=True):
        lo = [max(0, c - dilation) for c in i]
        out[lo[0]:i[0] + dilation + 1, lo[1]:i[1] + dilation + 1, lo[2]:i[2] + dilation + 1] = 1
    return out


@pytest.mark.parametrize("brick,dilation", [(1, 1), (2, 1), (2, 2), (4, 1), (3, 0)])
def test_occupancy_is_the_brute_force_grid(brick, dilation):
    data = _blobs()
    got = np.asarray(dvr.occupancy(jnp.asarray(data), THRESHOLD, brick, dilation))
    want = _brute_occupancy(data, THRESHOLD, brick, dilation)
    assert got.shape == want.shape
    np.testing.assert_array_equal(got, want)
    assert 0 < want.sum() < want.size  # the test has something to find and to skip


def _geometry(volume, cam, step):
    rays = pj.generate_rays(cam, volume.box_min, volume.box_max)
    n_max = volume.max_samples(step)
    geom = dvr.ray_geometry(rays, volume.data.shape, volume.box_min, volume.box_max,
                            step * volume.voxel_size, n_max)
    return geom, n_max


CAMERAS = [(35.0, 25.0), (-120.0, -40.0), (80.0, 10.0), (200.0, 60.0)]


@pytest.mark.parametrize("az,el", CAMERAS)
@pytest.mark.parametrize("brick,probe,step", [(2, 2, 1.0), (1, 1, 0.5), (4, 1, 1.0),
                                              (2, 3, 0.7)])
def test_every_sample_above_the_threshold_lies_in_its_range(volume, az, el, brick, probe,
                                                            step):
    cam = pj.Camera.orbit(az, el, 2.6, size=(20, 20))
    geom, n_max = _geometry(volume, cam, step)
    first, last = dvr.ray_ranges(volume.data, THRESHOLD, geom, brick, step, n_max,
                                 probe=probe)
    every = dvr.collect_samples(functools.partial(dvr.trilinear, volume.data), geom, n_max,
                                first=jnp.zeros_like(geom.n_valid), last=geom.n_valid)
    values, first, last = np.asarray(every), np.asarray(first), np.asarray(last)
    above = values >= THRESHOLD
    k = np.arange(values.shape[1])[None, :]
    outside = above & ((k < first[:, None]) | (k >= last[:, None]))
    assert not outside.any(), f"{outside.sum()} samples above the threshold skipped"
    assert above.any()
    assert (last - first).sum() < np.asarray(geom.n_valid).sum()  # and it skips some


@pytest.mark.parametrize("az,el", CAMERAS)
def test_render_with_and_without_skipping_agree(volume, az, el):
    cam = pj.Camera.orbit(az, el, 2.6, size=(20, 20))
    tf = pj.random_tf(jax.random.key(3), pj.default_palette(volume), alpha_max=0.9)
    skip = np.asarray(make_render_fn(RenderConfig(brick=2, probe=2))(volume, cam, tf))
    full = np.asarray(make_render_fn(RenderConfig(skip_empty=False))(volume, cam, tf))
    assert full[..., 3].max() > 0.1  # the view shows a blob
    np.testing.assert_allclose(skip, full, atol=1e-6)


def test_collect_samples_defaults_are_the_whole_chord(volume):
    cam = pj.Camera.orbit(35.0, 25.0, 2.6, size=(8, 8))
    geom, n_max = _geometry(volume, cam, 1.0)
    sampler = functools.partial(dvr.trilinear, volume.data)
    got = np.asarray(dvr.collect_samples(sampler, geom, n_max, block=5))
    k = np.arange(n_max)
    idx = (np.asarray(geom.start)[:, None, :] + k[None, :, None] *
           np.asarray(geom.delta)[:, None, :])
    want = np.asarray(sampler(jnp.asarray(idx, jnp.float32)))
    inside = k[None, :] < np.asarray(geom.n_valid)[:, None]
    np.testing.assert_allclose(got[inside], want[inside], atol=1e-6)
    assert (got[~inside] == dvr.PAD).all()
