"""Tests for pixorjax.core.limits and the bounds the API entry points check before any work:
scene and file sizes, image sizes, steps, seeds, fill values and outliers, complex volumes,
non-finite cameras. Tiny inputs only; large requests are refused from their arguments, and
"little memory" is simulated."""

from __future__ import annotations

import warnings

import nibabel as nib
import nrrd
import numpy as np
import pytest
from PIL import Image

import pixorjax as pj
from pixorjax.core import limits
from pixorjax.core.volume import VolumeError, core_range, volume_from_array
from pixorjax.io.png import read_rgba8
from pixorjax.io.readers import load_volume, save_raw

FLT_MAX = float(np.finfo(np.float32).max)


@pytest.fixture
def little_memory(monkeypatch):
    """Only 1 MB of memory is available (and every estimate is checked)."""
    monkeypatch.setattr(limits, "UNCHECKED_BYTES", 0)
    monkeypatch.setattr(limits, "available_bytes", lambda device=False: 1 << 20)


def _ramp(shape=(6, 7, 8), dtype=np.float32):
    return np.linspace(0.0, 100.0, int(np.prod(shape))).reshape(shape).astype(dtype)


# --------------------------------------------------------------------------- limits


def test_fmt_bytes_and_check_memory():
    assert limits.fmt_bytes(22.8e9) == "22.8 GB"
    assert limits.fmt_bytes(512) == "512 B"
    limits.check_memory(10, "x", available=10)
    with pytest.raises(ValueError, match=r"thing needs about 2 kB of memory, more than the "
                                         r"1 kB available"):
        limits.check_memory(2000, "thing", available=1000)


def test_available_bytes_reads_something():
    free = limits.available_bytes()
    assert free is None or free > 0


@pytest.mark.parametrize("seed", [-1, 2**32, 2**64, 1.5, True, "3"])
def test_seed_outside_32_bits_refused(seed):
    with pytest.raises(ValueError, match=r"seed must be an integer in \[0, 4294967295\]"):
        limits.check_seed(seed)


def test_seed_range_is_where_jax_keys_differ():
    import jax

    assert limits.check_seed(np.int64(7)) == 7
    assert limits.check_seed(limits.MAX_SEED) == 2**32 - 1
    # Why: JAX takes seeds modulo 2**32, so 2**32 + 1 would silently repeat seed 1.
    same = jax.random.key_data(jax.random.key(2**32 + 1)) == jax.random.key_data(
        jax.random.key(1))
    assert bool(np.all(same))


@pytest.mark.parametrize("seed", [-1, 2**70, 1.5])
def test_train_config_seed_checked_up_front(seed):
    from pixorjax.train.pixornet import TrainConfig

    with pytest.raises(ValueError, match="seed must be an integer"):
        TrainConfig(seed=seed)


@pytest.mark.parametrize("groups", [0, -1, limits.MAX_GROUPS + 1, 100000, 2.5, "9"])
def test_default_palette_groups_bounded(groups):
    vol = pj.make_scene("tooth", resolution=8)
    with pytest.raises(ValueError, match=r"groups must be an integer in \[1, 1024\]"):
        pj.default_palette(vol, groups)


# --------------------------------------------------------------------------- volumes


def test_huge_scene_refused_before_allocating():
    with pytest.raises(ValueError, match=r"resolution 100000: a 100000 x 75000 x 75000 grid "
                                         r"has 562500000000000 voxels"):
        pj.make_scene("tooth", 100000)
    with pytest.raises(ValueError, match="voxels, more than the 2147483647"):
        load_volume("scene:tooth?resolution=100000")


def test_scene_too_large_for_memory(little_memory):
    with pytest.raises(ValueError, match=r"resolution 64: a 64 x 48 x 48 volume needs about "
                                         r"29.5 MB of memory, more than the 1.05 MB"):
        pj.make_scene("tooth", 64)


def test_negative_scene_seed_refused():
    with pytest.raises(ValueError, match="seed must be an integer"):
        pj.make_scene("tooth", 8, seed=-1)


def _write(tmp_path, kind, a):
    if kind == "raw":
        return save_raw(a, tmp_path, "v")
    path = tmp_path / f"v.{kind}"
    if kind == "npy":
        np.save(path, a)
    elif kind == "nrrd":
        nrrd.write(str(path), np.transpose(a))
    else:
        nib.save(nib.Nifti1Image(np.transpose(a), affine=np.eye(4)), str(path))
    return path


@pytest.mark.parametrize("kind", ["raw", "npy", "nrrd", "nii"])
def test_file_too_large_refused_before_reading(tmp_path, monkeypatch, kind):
    path = _write(tmp_path, kind, _ramp((40, 40, 40)))
    monkeypatch.setattr(limits, "UNCHECKED_BYTES", 0)
    monkeypatch.setattr(limits, "available_bytes", lambda device=False: 1000)
    monkeypatch.setattr(np, "fromfile", None)  # reading would now fail: it must not start
    monkeypatch.setattr(np, "memmap", None)
    # 40^3 x (8 + 4 bytes) + one loader slab of 40^3 x 32 bytes
    with pytest.raises(ValueError, match=rf"{path}: a 40 x 40 x 40 volume needs about "
                                         r"2.82 MB of memory, more than the 1 kB"):
        load_volume(path)


def test_tiny_spacing_refused_at_the_step(tmp_path):
    path = tmp_path / "thin.nrrd"
    nrrd.write(str(path), _ramp((8, 8, 8)), {"spacings": [1.0, 1.0, 1e-6]})
    vol = load_volume(path)
    with pytest.raises(ValueError, match=r"step 1 gives .* samples per ray on .*thin.nrrd .*"
                                         r"spacing 1, 1, 1e-06\), more than the 1048576"):
        vol.max_samples(1.0)
    assert vol.max_samples(1e4) >= 2  # a step that fits


def test_tiny_step_refused_by_the_renderer():
    vol = pj.make_scene("tooth", 8)
    with pytest.raises(ValueError, match="step 1e-09 gives .* samples per ray"):
        vol.max_samples(1e-9)
    cam = pj.Camera.orbit(size=(4, 4))
    with pytest.raises(ValueError, match="samples per ray"):
        pj.render(vol, cam, pj.make_tf(pj.default_palette(vol)), step=1e-9)


def test_complex_npy_refused(tmp_path):
    path = tmp_path / "c.npy"
    np.save(path, (_ramp() + 1j * _ramp()).astype(np.complex64))
    with pytest.raises(VolumeError, match=r"c.npy: complex values \(complex64\)"):
        load_volume(path)


# --------------------------------------------------------------------------- fill values


def test_flt_max_fill_value_does_not_blank_the_volume():
    a = _ramp()
    a[1, 2, 3] = FLT_MAX
    a[2, 2, 2] = -FLT_MAX
    with pytest.warns(UserWarning, match=r"2 fill values \(\|v\| >= FLT_MAX"):
        vol = volume_from_array(a, name="f")
    rest = np.delete(a.ravel(), [a.shape[1] * a.shape[2] + 2 * a.shape[2] + 3,
                                 2 * a.shape[1] * a.shape[2] + 2 * a.shape[2] + 2])
    assert vol.value_range == pytest.approx((rest.min(), rest.max()))
    data = np.asarray(vol.data)
    assert data[1, 2, 3] == 0.0 and data[2, 2, 2] == 0.0  # 'no sample'
    assert data.max() == 1.0 and np.median(data) > 0.3  # the rest spans [0, 1]


def test_render_with_a_fill_value_is_not_blank():
    a = _ramp((8, 8, 8))
    b = a.copy()
    b[4, 4, 4] = FLT_MAX
    clean = volume_from_array(a, background=0.1)
    with pytest.warns(UserWarning, match="1 fill value"):
        filled = volume_from_array(b, background=0.1)
    tf = pj.make_tf(pj.default_palette(clean), alpha_range=[[0.0, 0.5]] * 9)
    cam = pj.Camera.orbit(size=(8, 8))
    alpha = [float(np.asarray(pj.render(v, cam, tf))[..., 3].sum()) for v in (clean, filled)]
    assert alpha[0] > 1.0 and alpha[1] > 0.5 * alpha[0]  # was all black: alpha 0


def test_outlier_is_named_and_value_range_or_percentile_fix_it(tmp_path):
    a = _ramp()
    a[0, 0, 0] = 1e20
    with pytest.warns(UserWarning, match=r"1 voxels \(1e\+20\) lie far outside the other "
                                         r"values \(0\.\d+ \.\. 100\).*--value-range"):
        vol = volume_from_array(a)
    assert np.median(np.asarray(vol.data)) < 1e-15  # what the warning is about
    path = tmp_path / "o.npy"
    np.save(path, a)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning with an explicit range
        fixed = load_volume(path, value_range=(0, 100))
        clipped = load_volume(path, clip_percentile=1)
    assert fixed.value_range == (0.0, 100.0)
    assert np.asarray(fixed.data)[0, 0, 0] == 1.0  # clipped to the range
    assert np.median(np.asarray(fixed.data)) == pytest.approx(0.5, abs=0.01)
    assert clipped.value_range[1] < 100


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"value_range": (5, 1)}, "value_range must be two finite numbers lo < hi"),
    ({"value_range": (0, np.inf)}, "value_range must be"),
    ({"clip_percentile": 50}, r"clip_percentile must be in \[0, 50\)"),
    ({"value_range": (0, 1), "clip_percentile": 1}, "not both"),
])
def test_bad_value_range_refused(kwargs, match):
    with pytest.raises(VolumeError, match=match):
        volume_from_array(_ramp(), **kwargs)


def test_value_range_not_for_scenes():
    with pytest.raises(ValueError, match="value_range= is not supported for procedural"):
        load_volume("scene:tooth", value_range=(0, 1))


def test_core_range_keeps_phantoms_and_peels_fill_values():
    a = np.zeros((16, 16, 16))
    a[4:12, 4:12, 4:12] = 1.0  # a two-material phantom: 12.5% at 1, with noise
    a += 0.01 * np.random.default_rng(0).random(a.shape)
    assert core_range(a) == (a.min(), a.max())
    assert core_range(np.array([0.0, 0.0, 1.0])) == (0.0, 1.0)  # binary: nothing to peel
    b = a.copy()
    b[0, 0, :] = -9999.0  # one repeated fill value, 16 voxels
    assert core_range(b) == (a[b > -9999].min(), a.max())
    c = np.concatenate([np.linspace(0, 255, 1000), [1e5, 1e30]])
    assert core_range(c) == (0.0, 255.0)


# --------------------------------------------------------------------------- cameras


@pytest.mark.parametrize(("kwargs", "name"), [
    ({"azimuth": float("nan")}, "azimuth"),
    ({"azimuth": float("inf")}, "azimuth"),
    ({"distance": float("inf")}, "distance"),
    ({"target": (0.0, float("nan"), 0.0)}, "target"),
    ({"distance": 1e39}, "float32"),
])
def test_non_finite_camera_refused(kwargs, name):
    with pytest.raises(ValueError, match=name):
        pj.Camera.orbit(**kwargs)


def test_huge_image_refused():
    with pytest.raises(ValueError, match="size 100000x100000: 10000000000 rays, more than"):
        pj.Camera.orbit(size=(100000, 100000))


def test_image_too_large_for_memory(monkeypatch):
    monkeypatch.setattr(limits, "UNCHECKED_BYTES", 0)
    monkeypatch.setattr(limits, "available_bytes", lambda device=False: 16_000_000)
    pj.Camera.orbit(size=(64, 64))  # 5.8 MB
    with pytest.raises(ValueError, match=r"size 400x400 \(160000 rays\) needs about 31 MB"):
        pj.Camera.orbit(size=(400, 400))


# --------------------------------------------------------------------------- images


def _png16(path, rgb: bool):
    a = (np.arange(12 * 10).reshape(10, 12) * 333).astype(np.uint16)  # 0 .. 39627
    if not rgb:
        Image.fromarray(a).save(path)
        return
    import struct
    import zlib

    rows = b"".join(b"\0" + np.repeat(r, 3).astype(">u2").tobytes() for r in a)

    def chunk(t, d):
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))

    ihdr = struct.pack(">IIBBBBB", 12, 10, 16, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
                     + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


@pytest.mark.parametrize("rgb", [False, True])
def test_16_bit_png_refused(tmp_path, rgb):
    path = tmp_path / "deep.png"
    _png16(path, rgb)
    with pytest.raises(ValueError, match="more than 8 bits per sample"):
        read_rgba8(path)


def test_read_rgba8_bounds_size_itself(tmp_path, monkeypatch):
    path = tmp_path / "a.png"
    Image.fromarray(np.full((30, 40, 4), 7, np.uint8)).save(path)
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 100)  # PIL's bomb limit is replaced
    assert read_rgba8(path).shape == (30, 40, 4)
    assert Image.MAX_IMAGE_PIXELS == 100
    monkeypatch.setattr(limits, "UNCHECKED_BYTES", 0)
    monkeypatch.setattr(limits, "available_bytes", lambda device=False: 1000)
    with pytest.raises(ValueError, match=r"a.png \(40x30 pixels\) needs about 158 kB"):
        read_rgba8(path, per_pixel=limits.PIXEL_BYTES)
