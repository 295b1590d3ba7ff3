"""The Volume type: normalization, placement in [-1, 1]^3, step sizes, pytree behaviour."""

from __future__ import annotations

import math
import warnings

import jax
import numpy as np
import pytest

import pixorjax as pj
from pixorjax.core import volume as volume_mod
from pixorjax.core.volume import VolumeError, volume_from_array


@pytest.mark.parametrize("shape,spacing", [((10, 20, 40), (1, 1, 1)), ((8, 8, 8), (0.5, 1, 2)),
                                           ((30, 5, 5), (1, 1, 1))])
def test_box_keeps_aspect_ratio(shape, spacing):
    a = np.random.default_rng(0).random(shape)
    vol = volume_from_array(a, spacing=spacing)
    z, y, x = shape
    ext = np.array([(x - 1) * spacing[0], (y - 1) * spacing[1], (z - 1) * spacing[2]])
    np.testing.assert_allclose(vol.box_max, ext / ext.max())
    np.testing.assert_allclose(vol.box_min, -ext / ext.max())
    assert max(vol.box_max) == pytest.approx(1.0)
    # One voxel unit is the finest world-space voxel edge.
    assert vol.voxel_size == pytest.approx(min(2 * ext / ext.max() / (np.array([x, y, z]) - 1)))
    assert vol.diagonal == pytest.approx(2 * math.sqrt(sum(b * b for b in vol.box_max)))


def test_normalization_keeps_original_range_and_dtype():
    a = np.array([[[-5, 0], [5, 15]], [[10, 15], [-5, 0]]], np.int16)
    vol = volume_from_array(a)
    assert vol.dtype == "int16" and vol.value_range == (-5.0, 15.0)
    np.testing.assert_allclose(np.asarray(vol.values), (a + 5) / 20.0, atol=1e-7)
    np.testing.assert_allclose(np.asarray(vol.original_values()), a, atol=1e-5)
    assert vol.values.dtype == np.float32
    assert volume_from_array(a, compact=False).data.dtype == np.float32


@pytest.mark.parametrize("lo, hi, dtype", [(-5, 15, np.uint8), (0, 255, np.uint8),
                                           (-300, 2000, np.uint16), (0, 65535, np.uint16)])
def test_integer_volumes_are_kept_as_codes(lo, hi, dtype):
    """An integer array spanning at most 65,536 values keeps 1 or 2 bytes a voxel; its
    values are the float32 products code * scale, within an ulp of the float32 volume's
    and at most 1."""
    rng = np.random.default_rng(2)
    a = rng.integers(lo, hi + 1, (6, 7, 8)).astype(np.int32)
    a.flat[:2] = lo, hi  # the full range
    vol, flt = volume_from_array(a), volume_from_array(a, compact=False)
    assert vol.data.dtype == dtype and vol.data.nbytes == a.size * np.dtype(dtype).itemsize
    values = np.asarray(vol.values)
    np.testing.assert_allclose(values, np.asarray(flt.data), rtol=2e-7, atol=1e-8)
    product = np.asarray(vol.data).astype(np.float32) * np.float32(vol.code_scale)
    np.testing.assert_array_equal(values, product)
    assert values.max() <= 1.0 and values.min() == 0.0
    assert vol.value_range == flt.value_range


def test_what_stays_float32():
    a = np.arange(2 * 3 * 11000).reshape(2, 3, -1)  # 66,000 values: more than uint16 holds
    assert volume_from_array(a, background=0.0).lut is None
    small = np.arange(24).reshape(2, 3, 4)
    kw = {"background": 0.0}
    assert volume_from_array(small, value_range=(2, 20), **kw).lut is None  # clipped
    assert volume_from_array(small.astype(np.float32), **kw).lut is None
    assert volume_from_array(small, value_range=(-1, 30), **kw).lut is not None  # wider
    assert volume_from_array(small, value_range=(-0.5, 30), **kw).lut is None  # not integer


def test_background_defaults_from_otsu_and_can_be_given():
    a = np.zeros((16, 16, 16))
    a[4:12, 4:12, 4:12] = 1.0
    vol = volume_from_array(a + 0.01 * np.random.default_rng(0).random(a.shape))
    assert 0.0 < vol.background < 0.5
    assert volume_from_array(a, background=0.2).background == 0.2


def test_volume_is_a_pytree_with_static_metadata():
    vol = volume_from_array(np.random.default_rng(1).random((4, 5, 6)), spacing=(1, 2, 3),
                            name="x")
    leaves, treedef = jax.tree.flatten(vol)
    assert len(leaves) == 1
    back = jax.tree.unflatten(treedef, leaves)
    assert back.spacing == (1.0, 2.0, 3.0) and back.name == "x"
    out = jax.jit(lambda v: v.data.sum() * v.box_max[0])(vol)
    assert np.isfinite(float(out))


@pytest.mark.parametrize("bad,match", [
    (np.zeros((4, 4)), "3-D"), (np.zeros((0, 3, 3)), "empty"), (np.ones((3, 3, 3)), "constant"),
    (np.zeros((1, 3, 3)) + np.arange(3), "at least 2"),
])
def test_bad_arrays(bad, match):
    with pytest.raises(VolumeError, match=match):
        volume_from_array(bad, name="thing.npy")


def test_bad_spacing():
    with pytest.raises(VolumeError, match="spacing"):
        volume_from_array(np.random.default_rng(0).random((3, 3, 3)), spacing=(1, 0, 1))


# --------------------------------------------------------------------------- bounded memory


def _loaded(arr, **kw):
    v = volume_from_array(arr, **kw)
    return (np.asarray(v.data), None if v.lut is None else np.asarray(v.lut), v.value_range,
            v.background, v.code_scale)


@pytest.mark.parametrize("case", ["float_fill", "uint16_clip", "int16_outlier", "uint8"])
def test_slab_by_slab_equals_whole(case, monkeypatch):
    """Every pass of the loader (missing values, range, percentiles, outliers, codes,
    normalization) read 2 rows at a time gives the whole array's volume, warnings too."""
    rng = np.random.default_rng(4)
    shape = (9, 7, 6)
    if case == "float_fill":
        arr = rng.normal(size=shape).astype(np.float32)
        arr[3, 2, 1], arr[7, 0, 0] = np.finfo(np.float32).max, np.nan
        kw = {}
    elif case == "uint16_clip":
        arr = rng.integers(0, 60000, size=shape).astype(np.uint16)
        kw = {"clip_percentile": 2.5}
    elif case == "int16_outlier":
        arr = rng.integers(-50, 50, size=shape).astype(np.int16)
        arr[4, 4, 4] = 30000
        kw = {}
    else:
        arr = rng.integers(0, 256, size=shape).astype(np.uint8)
        kw = {}
    with warnings.catch_warnings(record=True) as whole_w:
        warnings.simplefilter("always")
        whole = _loaded(arr, **kw)
    monkeypatch.setattr(volume_mod, "SLAB_VOXELS", 2 * 7 * 6)
    with warnings.catch_warnings(record=True) as slab_w:
        warnings.simplefilter("always")
        slabs = _loaded(arr, **kw)
    assert [str(w.message) for w in slab_w] == [str(w.message) for w in whole_w]
    assert (case in ("float_fill", "int16_outlier")) == bool(whole_w)
    for a, b in zip(slabs, whole, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int16, np.int8])
def test_percentiles_from_the_histogram_are_numpys(dtype):
    from pixorjax.core.volume import _percentiles

    info = np.iinfo(dtype)
    rng = np.random.default_rng(5)
    for n in (1, 2, 7, 1000):
        vals = rng.integers(info.min, int(info.max) + 1, size=n).astype(dtype)
        qs = (0.0, 0.5, 2.5, 37.0, 97.5, 100.0)
        np.testing.assert_allclose(_percentiles(vals, qs), np.percentile(
            vals.astype(np.float64), qs), rtol=0, atol=1e-9)


def test_a_memory_mapped_byte_volume_is_never_copied_whole_on_the_host(tmp_path, monkeypatch):
    """8-bit data whose range starts at 0 are the codes themselves: the loader reads the
    memory map a slab at a time and makes no whole copy (float64, float32 or codes)."""
    import tracemalloc

    rng = np.random.default_rng(6)
    arr = rng.integers(0, 256, size=(256, 128, 128)).astype(np.uint8)
    arr[0, 0, 0] = 0
    path = tmp_path / "v_128x128x256_uint8.raw"
    arr.tofile(path)
    monkeypatch.setattr(volume_mod, "SLAB_VOXELS", 4 * 128 * 128)
    pj.load_volume(path)  # compiles the slab writes first (compiling allocates in Python)
    tracemalloc.start()
    vol = pj.load_volume(path)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert vol.data.dtype == np.uint8
    np.testing.assert_array_equal(np.asarray(vol.data), arr)
    # the Otsu subsample (at most 127 a side) and one slab; a float64 copy: 8x arr.nbytes
    assert peak < arr.nbytes, peak


def test_release_drops_pages_of_any_rows_and_the_data_stay(tmp_path):
    """Releasing the pages of any rows of a memory map with a header offset (an .npy)
    never fails (page-aligned ranges) and the values read back the same."""
    from pixorjax.core.volume import _release

    arr = np.arange(37 * 5 * 7, dtype=np.uint16).reshape(37, 5, 7)
    np.save(tmp_path / "a.npy", arr)
    mm = np.load(tmp_path / "a.npy", mmap_mode="r")
    assert mm.offset > 0
    for rows in (slice(0, 1), slice(3, 17), slice(36, 37), slice(None)):
        _release(mm, rows)
        np.testing.assert_array_equal(mm[rows], arr[rows])
    _release(arr, slice(None))  # not a memory map: nothing to do
    big = np.arange(3 * 64 * 1024, dtype=np.uint8).reshape(3, 64, 1024)  # past one page
    big.tofile(tmp_path / "b.raw")
    far = np.memmap(tmp_path / "b.raw", np.uint8, "r", offset=70000, shape=(2, 32, 1024))
    for rows in (slice(0, 1), slice(1, 2)):
        _release(far, rows)
    np.testing.assert_array_equal(far, big.reshape(-1)[70000:70000 + far.size].reshape(far.shape))
