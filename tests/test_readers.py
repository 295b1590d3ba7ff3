"""Tests for pixorjax.io.readers: round trips, spacing, error messages and scene sources.

All inputs are small procedural arrays written under ``tmp_path``; shape (Z, Y, X) =
(5, 6, 7) is asymmetric so that axis-order mistakes are caught.
"""

from __future__ import annotations

import gzip
import re
import sys
import types

import nibabel as nib
import nrrd
import numpy as np
import pytest

from pixorjax.core.volume import Volume, VolumeError
from pixorjax.io import readers
from pixorjax.io.readers import load_volume, parse_raw_name, parse_scene_source, save_raw

SHAPE_ZYX = (5, 6, 7)
SHAPE_XYZ = (7, 6, 5)


def _random(dtype, shape=SHAPE_ZYX, seed=0) -> np.ndarray:
    """A random array [Z, Y, X] spanning a good part of the dtype's range."""
    rng = np.random.default_rng(seed)
    dt = np.dtype(dtype)
    if dt.kind == "f":
        return (rng.standard_normal(shape) * 100.0).astype(dt)
    info = np.iinfo(dt)
    lo, hi = max(info.min, -30000), min(info.max, 60000)
    return rng.integers(lo, hi, size=shape, endpoint=True).astype(dt)


def _normalized(a: np.ndarray) -> np.ndarray:
    a = a.astype(np.float64)
    return (a - a.min()) / (a.max() - a.min())


def _check(vol: Volume, expected_zyx: np.ndarray, path) -> None:
    assert isinstance(vol, Volume)
    assert vol.shape_xyz == SHAPE_XYZ
    assert vol.data.shape == SHAPE_ZYX
    assert vol.dtype == np.dtype(expected_zyx.dtype).name
    assert vol.name == str(path)
    lo, hi = vol.value_range
    assert lo == pytest.approx(float(expected_zyx.min()))
    assert hi == pytest.approx(float(expected_zyx.max()))
    np.testing.assert_allclose(np.asarray(vol.values), _normalized(expected_zyx), atol=1e-6)


def _msg(path) -> str:
    return re.escape(str(path))


def _write_raw_bytes(tmp_path, filename: str, data: bytes):
    path = tmp_path / filename
    path.write_bytes(data)
    return path


def _box_max(shape_xyz, spacing):
    ext = [(n - 1) * s for n, s in zip(shape_xyz, spacing, strict=True)]
    return tuple(e / max(ext) for e in ext)


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize(
    "dtype", ["uint8", "int8", "uint16", "int16", "uint32", "int32", "float32", "float64"]
)
def test_raw_round_trip_each_dtype(tmp_path, dtype):
    a = _random(dtype)
    # Write by hand (little-endian, x fastest), independent of save_raw.
    path = tmp_path / f"test_vol_7x6x5_{dtype}.raw"
    a.astype(np.dtype(dtype).newbyteorder("<")).tofile(path)
    vol = load_volume(path)
    _check(vol, a, path)
    assert vol.spacing == (1.0, 1.0, 1.0)
    # str paths work too, and the x-fastest layout means data[z, y, x] == a[z, y, x].
    vol2 = load_volume(str(path))
    assert float(vol2.values[4, 5, 6]) == pytest.approx(_normalized(a)[4, 5, 6], abs=1e-6)


def test_raw_big_endian_bytes_are_not_native(tmp_path):
    # The convention is little-endian: a file of big-endian uint16 must read differently.
    a = np.arange(np.prod(SHAPE_ZYX), dtype=np.uint16).reshape(SHAPE_ZYX) + 1
    path = tmp_path / "be_7x6x5_uint16.raw"
    a.astype(">u2").tofile(path)
    vol = load_volume(path)
    assert vol.value_range != (1.0, float(a.max()))


def test_save_raw_round_trip_array_and_volume(tmp_path):
    a = _random("int16")
    path = save_raw(a, tmp_path / "out", "ct")
    assert path.name == "ct_7x6x5_int16.raw"
    assert parse_raw_name(path) == ("ct", (7, 6, 5), np.dtype("<i2"))
    vol = load_volume(path)
    _check(vol, a, path)
    # Saving the Volume writes its original values back in its original dtype.
    path2 = save_raw(vol, tmp_path, "again")
    np.testing.assert_array_equal(np.fromfile(path2, dtype="<i2").reshape(SHAPE_ZYX), a)
    with pytest.raises(ValueError, match="unsupported dtype"):
        save_raw(a.astype(np.float16), tmp_path, "half")
    with pytest.raises(ValueError, match="Z, Y, X"):
        save_raw(a[0], tmp_path, "flat")


def test_raw_spacing_keyword(tmp_path):
    a = _random("uint8")
    path = save_raw(a, tmp_path, "s")
    vol = load_volume(path, spacing=(0.5, 1.0, 2.0))
    assert vol.spacing == (0.5, 1.0, 2.0)
    assert vol.box_max == pytest.approx(_box_max(SHAPE_XYZ, (0.5, 1.0, 2.0)))


@pytest.mark.parametrize("suffix", [".nrrd", ".nhdr"])
@pytest.mark.parametrize("dtype", ["uint8", "int16", "float32"])
def test_nrrd_round_trip(tmp_path, suffix, dtype):
    a = _random(dtype)
    path = tmp_path / f"vol{suffix}"
    # pynrrd's default (Fortran) index order: pass the array as [X, Y, Z].
    nrrd.write(str(path), np.transpose(a), {"spacings": [0.5, 1.0, 2.0]})
    vol = load_volume(path)
    _check(vol, a, path)
    assert vol.spacing == pytest.approx((0.5, 1.0, 2.0))
    assert vol.box_max == pytest.approx(_box_max(SHAPE_XYZ, (0.5, 1.0, 2.0)))


def test_nrrd_spacing_from_space_directions(tmp_path):
    a = _random("uint16")
    path = tmp_path / "dirs.nrrd"
    # Rotated axes: only the norms of the direction vectors matter.
    c, s = np.cos(0.3), np.sin(0.3)
    dirs = np.array([[0.5 * c, 0.5 * s, 0.0], [-1.0 * s, 1.0 * c, 0.0], [0.0, 0.0, 2.0]])
    header = {"space": "left-posterior-superior", "space directions": dirs}
    nrrd.write(str(path), np.transpose(a), header)
    vol = load_volume(path)
    _check(vol, a, path)
    assert vol.spacing == pytest.approx((0.5, 1.0, 2.0))
    assert vol.box_max == pytest.approx(_box_max(SHAPE_XYZ, (0.5, 1.0, 2.0)))


def test_nrrd_spacing_keyword_overrides_file(tmp_path):
    a = _random("uint8")
    path = tmp_path / "v.nrrd"
    nrrd.write(str(path), np.transpose(a), {"spacings": [0.5, 1.0, 2.0]})
    assert load_volume(path, spacing=(1.0, 1.0, 1.0)).spacing == (1.0, 1.0, 1.0)


def test_nrrd_singleton_fourth_axis_dropped(tmp_path):
    a = _random("uint8")
    path = tmp_path / "t1.nrrd"
    nrrd.write(str(path), np.transpose(a)[..., None], {"spacings": [0.5, 1.0, 2.0, np.nan]})
    vol = load_volume(path)
    _check(vol, a, path)
    assert vol.spacing == pytest.approx((0.5, 1.0, 2.0))


@pytest.mark.parametrize("suffix", [".nii", ".nii.gz"])
@pytest.mark.parametrize("dtype", ["uint8", "int16", "float32"])
def test_nifti_round_trip_and_spacing(tmp_path, suffix, dtype):
    a = _random(dtype)
    path = tmp_path / f"vol{suffix}"
    img = nib.Nifti1Image(np.transpose(a), affine=np.diag([0.5, 1.0, 2.0, 1.0]))
    img.header.set_zooms((0.5, 1.0, 2.0))
    nib.save(img, str(path))
    vol = load_volume(path)
    _check(vol, a, path)
    assert vol.spacing == pytest.approx((0.5, 1.0, 2.0))
    assert vol.box_max == pytest.approx(_box_max(SHAPE_XYZ, (0.5, 1.0, 2.0)))


def test_nifti_singleton_fourth_axis_squeezed(tmp_path):
    a = _random("int16")
    path = tmp_path / "t1.nii"
    nib.save(nib.Nifti1Image(np.transpose(a)[..., None], affine=np.eye(4)), str(path))
    _check(load_volume(path), a, path)


@pytest.mark.parametrize("dtype", ["uint8", "uint16", "float64"])
def test_npy_round_trip(tmp_path, dtype):
    a = _random(dtype)
    path = tmp_path / "vol.npy"
    np.save(path, a)  # already [Z, Y, X]
    vol = load_volume(path)
    _check(vol, a, path)
    assert vol.spacing == (1.0, 1.0, 1.0)


def test_suffix_is_case_insensitive(tmp_path):
    a = _random("uint8")
    path = tmp_path / "VOL.NPY"
    with open(path, "wb") as f:  # np.save(path) would append ".npy"
        np.save(f, a)
    _check(load_volume(path), a, path)


# --------------------------------------------------------------------------- raw errors


def test_raw_bad_name(tmp_path):
    for filename in ["head.raw", "head_7x6_uint8.raw", "head_7x6x5.raw", "7x6x5_uint8.raw"]:
        path = _write_raw_bytes(tmp_path, filename, bytes(210))
        with pytest.raises(VolumeError, match=_msg(path)) as info:
            load_volume(path)
        assert "NAME_XxYxZ_DTYPE.raw" in str(info.value)


def test_raw_unknown_dtype(tmp_path):
    path = _write_raw_bytes(tmp_path, "head_7x6x5_float16.raw", bytes(420))
    with pytest.raises(VolumeError, match=_msg(path)) as info:
        load_volume(path)
    msg = str(info.value)
    assert "float16" in msg
    for name in ["uint8", "uint16", "int16", "float32", "float64"]:
        assert name in msg


def test_raw_size_mismatch_truncated(tmp_path):
    path = _write_raw_bytes(tmp_path, "head_7x6x5_uint16.raw", bytes(419))
    with pytest.raises(VolumeError, match=_msg(path)) as info:
        load_volume(path)
    msg = str(info.value)
    assert "truncated" in msg and "expected 420 bytes" in msg and "got 419 bytes" in msg


def test_raw_size_mismatch_too_large(tmp_path):
    path = _write_raw_bytes(tmp_path, "head_7x6x5_uint8.raw", bytes(211))
    with pytest.raises(VolumeError, match=_msg(path)) as info:
        load_volume(path)
    msg = str(info.value)
    assert "larger" in msg and "truncated" not in msg
    assert "expected 210 bytes" in msg and "got 211 bytes" in msg


def test_raw_size_mismatch_wrong_dims(tmp_path):
    # Right dtype, wrong grid in the name: a plain size mismatch.
    a = _random("uint8")
    path = tmp_path / "head_7x6x4_uint8.raw"
    a.tofile(path)
    with pytest.raises(VolumeError, match=_msg(path)) as info:
        load_volume(path)
    assert "size mismatch" in str(info.value)


def test_raw_empty_file(tmp_path):
    path = _write_raw_bytes(tmp_path, "head_7x6x5_uint8.raw", b"")
    with pytest.raises(VolumeError, match=_msg(path)) as info:
        load_volume(path)
    assert "empty" in str(info.value)


# --------------------------------------------------------------------------- other errors


def test_corrupt_nrrd(tmp_path):
    for i, content in enumerate([b"this is not a nrrd file\n", b"NRRD0004\ntype: bogus\n\n"]):
        path = _write_raw_bytes(tmp_path, f"bad{i}.nrrd", content)
        with pytest.raises(VolumeError, match=_msg(path)):
            load_volume(path)


def test_truncated_nrrd_data(tmp_path):
    path = tmp_path / "short.nrrd"
    nrrd.write(str(path), np.transpose(_random("int16")), {"encoding": "raw"})
    path.write_bytes(path.read_bytes()[:-10])
    with pytest.raises(VolumeError, match=_msg(path)):
        load_volume(path)


def test_corrupt_nifti(tmp_path):
    rng = np.random.default_rng(1)
    garbage = rng.integers(0, 256, 600, dtype=np.uint8).tobytes()
    path = _write_raw_bytes(tmp_path, "bad.nii", garbage)
    with pytest.raises(VolumeError, match=_msg(path)):
        load_volume(path)
    path_gz = _write_raw_bytes(tmp_path, "bad.nii.gz", gzip.compress(garbage))
    with pytest.raises(VolumeError, match=_msg(path_gz)):
        load_volume(path_gz)
    not_gz = _write_raw_bytes(tmp_path, "notgz.nii.gz", garbage)
    with pytest.raises(VolumeError, match=_msg(not_gz)):
        load_volume(not_gz)


def test_truncated_nifti_data(tmp_path):
    path = tmp_path / "short.nii"
    nib.save(nib.Nifti1Image(np.transpose(_random("int16")), affine=np.eye(4)), str(path))
    path.write_bytes(path.read_bytes()[:-20])
    with pytest.raises(VolumeError, match=_msg(path)):
        load_volume(path)


def test_nifti_4d_refused(tmp_path):
    path = tmp_path / "series.nii"
    data = np.stack([np.transpose(_random("int16"))] * 2, axis=-1)
    nib.save(nib.Nifti1Image(data, affine=np.eye(4)), str(path))
    with pytest.raises(VolumeError, match=_msg(path)) as info:
        load_volume(path)
    assert "3-D" in str(info.value)


def test_corrupt_npy(tmp_path):
    path = _write_raw_bytes(tmp_path, "bad.npy", b"definitely not numpy")
    with pytest.raises(VolumeError, match=_msg(path)):
        load_volume(path)
    # A valid header with the data cut short.
    short = tmp_path / "short.npy"
    np.save(short, _random("float32"))
    short.write_bytes(short.read_bytes()[:-8])
    with pytest.raises(VolumeError, match=_msg(short)):
        load_volume(short)
    # Pickled object arrays are refused (allow_pickle=False).
    obj = tmp_path / "obj.npy"
    np.save(obj, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(VolumeError, match=_msg(obj)):
        load_volume(obj)


def test_npz_renamed_to_npy(tmp_path):
    path = tmp_path / "arch.npz"
    np.savez(path, a=_random("uint8"))
    renamed = path.rename(tmp_path / "arch.npy")
    with pytest.raises(VolumeError, match=_msg(renamed)):
        load_volume(renamed)


@pytest.mark.parametrize("shape", [(6, 7), (2, 5, 6, 7)])
def test_wrong_ndims_npy(tmp_path, shape):
    path = tmp_path / "flat.npy"
    np.save(path, np.arange(np.prod(shape), dtype=np.float32).reshape(shape))
    with pytest.raises(VolumeError, match=_msg(path)) as info:
        load_volume(path)
    assert "3-D" in str(info.value)


def test_empty_npy(tmp_path):
    path = tmp_path / "empty.npy"
    np.save(path, np.zeros((0, 6, 7), np.float32))
    with pytest.raises(VolumeError, match=_msg(path)):
        load_volume(path)


def test_nan_inf_warn_and_replaced(tmp_path):
    a = _random("float32")
    a[1, 2, 3] = np.nan
    a[4, 5, 6] = np.inf
    a[0, 0, 0] = -np.inf
    path = tmp_path / "nan_7x6x5_float32.raw"
    a.tofile(path)
    with pytest.warns(UserWarning, match=_msg(path)):
        vol = load_volume(path)
    data = np.asarray(vol.data)
    assert np.isfinite(data).all()
    finite = a[np.isfinite(a)]
    assert vol.value_range == pytest.approx((float(finite.min()), float(finite.max())))
    # Non-finite samples become the lowest value ("no sample").
    assert data[1, 2, 3] == 0.0 and data[4, 5, 6] == 0.0 and data[0, 0, 0] == 0.0


def test_all_nan_refused(tmp_path):
    path = tmp_path / "allnan.npy"
    np.save(path, np.full(SHAPE_ZYX, np.nan, np.float32))
    with pytest.raises(VolumeError, match=_msg(path)):
        load_volume(path)


@pytest.mark.parametrize("suffix", [".raw", ".npy", ".nrrd", ".nii"])
def test_constant_volume(tmp_path, suffix):
    a = np.full(SHAPE_ZYX, 7, np.uint8)
    if suffix == ".raw":
        path = save_raw(a, tmp_path, "const")
    elif suffix == ".npy":
        path = tmp_path / "const.npy"
        np.save(path, a)
    elif suffix == ".nrrd":
        path = tmp_path / "const.nrrd"
        nrrd.write(str(path), np.transpose(a))
    else:
        path = tmp_path / "const.nii"
        nib.save(nib.Nifti1Image(np.transpose(a), affine=np.eye(4)), str(path))
    with pytest.raises(VolumeError, match=_msg(path)) as info:
        load_volume(path)
    assert "constant" in str(info.value)


@pytest.mark.parametrize("filename", ["nope_7x6x5_uint8.raw", "nope.nrrd", "nope.nii.gz"])
def test_missing_file(tmp_path, filename):
    path = tmp_path / filename
    with pytest.raises(FileNotFoundError, match=_msg(path)):
        load_volume(path)


@pytest.mark.parametrize("filename", ["vol.tiff", "vol", "vol.gz"])
def test_unknown_suffix(tmp_path, filename):
    path = _write_raw_bytes(tmp_path, filename, bytes(16))
    with pytest.raises(VolumeError, match=_msg(path)) as info:
        load_volume(path)
    msg = str(info.value)
    for suffix in readers.SUPPORTED_SUFFIXES:
        assert suffix in msg


def test_directory_refused(tmp_path):
    path = tmp_path / "dir.nrrd"
    path.mkdir()
    with pytest.raises(VolumeError, match=_msg(path)):
        load_volume(path)


# --------------------------------------------------------------------------- scene sources


def test_parse_scene_source():
    assert parse_scene_source("scene:tooth") == ("tooth", {})
    assert parse_scene_source("scene:tooth?") == ("tooth", {})
    assert parse_scene_source("scene:tooth?resolution=64&seed=3") == (
        "tooth",
        {"resolution": 64, "seed": 3},
    )
    assert parse_scene_source("scene:tooth?seed=-2") == ("tooth", {"seed": -2})


@pytest.mark.parametrize(
    ("source", "problem"),
    [
        ("scene:", "missing scene name"),
        ("scene:?seed=1", "missing scene name"),
        ("scene:tooth?colour=red", "unknown scene option"),
        ("scene:tooth?resolution=6.4", "integer"),
        ("scene:tooth?seed=abc", "integer"),
        ("scene:tooth?seed", "key=value"),
        ("scene:tooth?seed=1&seed=2", "more than once"),
        ("tooth", "not a scene source"),
    ],
)
def test_parse_scene_source_errors(source, problem):
    with pytest.raises(ValueError, match=re.escape(source)) as info:
        parse_scene_source(source)
    assert problem in str(info.value)


@pytest.fixture
def fake_scenes(monkeypatch):
    """Replace pixorjax.io.scenes by a module whose make_scene records its arguments."""
    calls = []

    def make_scene(name, resolution=None, seed=0):
        calls.append((name, resolution, seed))
        rng = np.random.default_rng(seed)
        return readers.volume_from_array(rng.random(SHAPE_ZYX), name=f"scene:{name}")

    module = types.ModuleType("pixorjax.io.scenes")
    module.make_scene = make_scene
    module.SCENE_NAMES = ("tooth",)
    monkeypatch.setitem(sys.modules, "pixorjax.io.scenes", module)
    return calls


def test_load_scene_delegates(fake_scenes):
    vol = load_volume("scene:tooth")
    assert isinstance(vol, Volume) and vol.name == "scene:tooth"
    load_volume("scene:tooth", resolution=32, seed=5)
    # Query options override keyword arguments.
    load_volume("scene:tooth?resolution=64&seed=3", resolution=32, seed=5)
    load_volume("scene:tooth?seed=9", resolution=32)
    assert fake_scenes == [
        ("tooth", None, 0),
        ("tooth", 32, 5),
        ("tooth", 64, 3),
        ("tooth", 32, 9),
    ]


def test_load_scene_bad_option_names_source(fake_scenes):
    with pytest.raises(ValueError, match=re.escape("scene:tooth?res=64")):
        load_volume("scene:tooth?res=64")
    with pytest.raises(ValueError, match="spacing"):
        load_volume("scene:tooth", spacing=(1.0, 1.0, 1.0))
    assert fake_scenes == []


def test_load_real_scene_if_available():
    scenes = pytest.importorskip("pixorjax.io.scenes")
    name = scenes.SCENE_NAMES[0]
    vol = load_volume(f"scene:{name}?resolution=32&seed=1")
    assert isinstance(vol, Volume)
    assert vol.data.ndim == 3
