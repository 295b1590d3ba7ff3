"""The exact renderer over many devices against the one-device renderer."""

import jax
import numpy as np
import pytest

import pixorjax as pj
from pixorjax.renderer.mesh import device_mesh
from pixorjax.renderer.sharded import (
    make_bricked_render_fn,
    make_sharded_render_fn,
    shard_volume,
)

TOL = 1e-5  # float rounding only (sums in another grouping)
CAMERAS = [(30.0, 20.0), (200.0, -60.0), (75.0, 89.0)]  # +z, -z and nearly along z


@pytest.fixture(scope="module")
def scene():
    vol = pj.make_scene("tooth", resolution=27, seed=0)  # 27 slices: no mesh divides it
    pal = pj.default_palette(vol)
    tf = pj.random_tf(jax.random.key(0), pal, alpha_max=0.5)
    return vol, tf


def _cam(az, el):
    return pj.Camera.orbit(az, el, 3.5, size=(20, 17))


def _ref(vol, cam, tf, **cfg):
    return np.asarray(pj.make_render_fn(pj.RenderConfig(**cfg))(vol, cam, tf))


@pytest.mark.parametrize("devices", [1, 3, 8])
def test_sharded_rays_equal_one_device(scene, devices):
    vol, tf = scene
    fn = make_sharded_render_fn(mesh=device_mesh(jax.devices()[:devices]))
    for az, el in CAMERAS:
        cam = _cam(az, el)
        ref = _ref(vol, cam, tf)
        out = fn(vol, cam, tf)
        assert out.sharding.is_fully_replicated  # the image on every device
        assert ref[..., 3].max() > 0.3
        np.testing.assert_allclose(np.asarray(out), ref, rtol=0, atol=TOL)


@pytest.mark.parametrize("devices", [2, 3, 8])
def test_bricked_equals_one_device(scene, devices):
    vol, tf = scene
    mesh = device_mesh(jax.devices()[:devices])
    bricked = shard_volume(vol, mesh)
    fn = make_bricked_render_fn(mesh=mesh)
    for az, el in CAMERAS:
        cam = _cam(az, el)
        out = fn(bricked, cam, tf)
        assert out.sharding.is_fully_replicated
        np.testing.assert_allclose(np.asarray(out), _ref(vol, cam, tf), rtol=0, atol=TOL)


def test_bricked_compact_volume_and_no_skipping(scene):
    """A compact (uint8 codes) volume, and the path without empty-space skipping."""
    _, tf = scene
    rng = np.random.default_rng(0)
    raw = rng.integers(0, 256, size=(19, 12, 14)).astype(np.uint8)
    raw[:4] = 0  # an empty slab: its device composites nothing
    vol = pj.volume_from_array(raw)
    assert vol.lut is not None and vol.data.dtype == np.uint8
    pal = pj.default_palette(vol)
    tf = pj.random_tf(jax.random.key(1), pal, alpha_max=0.4)
    mesh = device_mesh()
    bricked = shard_volume(vol, mesh)
    assert bricked.slabs.dtype == np.uint8
    for skip in (True, False):
        cfg = pj.RenderConfig(skip_empty=skip)
        fn = make_bricked_render_fn(cfg, mesh)
        for az, el in CAMERAS:
            cam = _cam(az, el)
            np.testing.assert_allclose(np.asarray(fn(bricked, cam, tf)),
                                       _ref(vol, cam, tf, skip_empty=skip), rtol=0, atol=TOL)


def test_shard_volume_slabs_from_memmap(tmp_path):
    """Each device holds its own slab (the last padded with the last slice), read from a
    memory map without loading the whole volume."""
    raw = np.arange(11 * 3 * 4, dtype=np.float32).reshape(11, 3, 4) / 131.0
    path = tmp_path / "v.raw"
    raw.tofile(path)
    mm = np.memmap(path, dtype=np.float32, mode="r", shape=raw.shape)
    vol = pj.Volume(data=mm)
    mesh = device_mesh(jax.devices()[:4])
    b = shard_volume(vol, mesh)
    assert b.slab == 3 and b.slabs.shape == (12, 3, 4) and b.meta.data.shape == (11, 3, 4)
    for shard in b.slabs.addressable_shards:
        z = shard.index[0]
        rows = np.minimum(np.arange(z.start, z.stop), 10)
        np.testing.assert_array_equal(np.asarray(shard.data), raw[rows])


def test_bricked_refuses_early_termination():
    with pytest.raises(ValueError, match="early_stop must be 0"):
        make_bricked_render_fn(pj.RenderConfig(early_stop=0.01))


def test_mesh_must_be_the_one_axis():
    mesh = jax.make_mesh((2, 4), ("a", "b"))
    with pytest.raises(ValueError, match="mesh must be 1-D"):
        make_sharded_render_fn(mesh=mesh)


@pytest.mark.parametrize("devices", [3, 8])
def test_sharded_sampling_pass_and_recomposite_equal_one_device(scene, devices):
    """The sampling pass with its rays split over the devices gives the one-device
    samples (kept split by rows), Eq. 2's terms from them the one-device terms, and the
    recomposite the one-device image."""
    from pixorjax.renderer.samples import foreground, make_recomposite_fn, make_sample_fn
    from pixorjax.renderer.sharded import make_sharded_recomposite_fn, make_sharded_sample_fn

    vol, tf = scene
    mesh = device_mesh(jax.devices()[:devices])
    cam = _cam(200.0, -60.0)
    ref = make_sample_fn()(vol, cam, tf.edges)
    got = make_sharded_sample_fn(mesh=mesh)(vol, cam, tf.edges)
    assert len(got.values.sharding.device_set) == devices
    np.testing.assert_allclose(np.asarray(got.values), np.asarray(ref.values), rtol=0, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(got.hit), np.asarray(ref.hit))
    from pixorjax.renderer.samples import make_contributions_fn
    from pixorjax.renderer.sharded import make_sharded_contributions_fn

    terms = make_sharded_contributions_fn(mesh=mesh)(got.values, tf)
    for a, b in zip(terms, make_contributions_fn()(ref.values, tf), strict=True):
        assert len(a.sharding.device_set) == devices
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-6)
    fg = foreground(ref, tf.edges)
    want = np.asarray(make_recomposite_fn()(fg, tf))
    out = make_sharded_recomposite_fn(mesh=mesh)(fg, tf)
    assert out.sharding.is_fully_replicated and want[:, 3].max() > 0.3
    np.testing.assert_allclose(np.asarray(out), want, rtol=0, atol=TOL)
