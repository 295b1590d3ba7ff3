"""Bad inputs to the readers and writers: files that are not regular files, outliers at
both ends of the values, corrupt gzip data, invalid spacings, PNGs of non-finite pixels
or with another suffix, and None arguments. Each is refused with one line naming the
argument or file and what is wrong, or handled correctly.

Every input is a tiny array (8^3 voxels) written under ``tmp_path``; nothing here opens
a FIFO for reading, and each call that could is run under a time limit
(:func:`_within`), so a regression fails instead of hanging.
"""

from __future__ import annotations

import gzip
import os
import re
import socket
import struct
import tempfile
import threading
import warnings

import nibabel as nib
import nrrd
import numpy as np
import pytest

from pixorjax.core.volume import VolumeError, core_range
from pixorjax.io.png import check_png_path, save_png
from pixorjax.io.readers import load_volume, read_npy, read_raw
from pixorjax.io.volume_formats import check_volume_file, read_nifti, read_nrrd

LIMIT_S = 20.0  # a refusal takes milliseconds; a blocked open would never return


def _within(fn, *fifos, seconds: float = LIMIT_S):
    """``fn()`` run in a thread; fails the test when it has not returned in ``seconds``
    (then each FIFO in ``fifos`` is opened for writing and closed, so that a reader
    blocked on it gets an end of file and the thread ends). Its exception is raised."""
    out = {}

    def run():
        try:
            out["value"] = fn()
        except BaseException as exc:  # handed to the test's thread
            out["error"] = exc

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(seconds)
    if thread.is_alive():
        for fifo in fifos:
            try:
                os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
            except OSError:
                pass
        thread.join(5.0)
        pytest.fail(f"still running after {seconds} s: it opened a FIFO and blocked")
    if "error" in out:
        raise out["error"]
    return out.get("value")


def _volume(seed=0) -> np.ndarray:
    """float32, normal values, [8, 8, 8]."""
    return np.random.default_rng(seed).standard_normal((8, 8, 8)).astype(np.float32)


def _msg(path) -> str:
    return re.escape(str(path))


# --------------------------------------------------------------------------- not regular files

VOLUME_NAMES = ["v.npy", "v_8x8x8_uint8.raw", "v.nrrd", "v.nhdr", "v.nii", "v.nii.gz"]


@pytest.mark.parametrize("name", VOLUME_NAMES)
def test_a_fifo_is_refused_before_it_is_opened(tmp_path, name):
    fifo = tmp_path / name
    os.mkfifo(fifo)
    with pytest.raises(VolumeError, match=f"^{_msg(fifo)}: is a FIFO, not a regular file$"):
        _within(lambda: load_volume(fifo), fifo)


@pytest.mark.parametrize("reader", [read_npy, read_raw, read_nrrd, read_nifti])
def test_each_reader_refuses_a_fifo_itself(tmp_path, reader):
    fifo = tmp_path / "v_8x8x8_uint8.raw"
    os.mkfifo(fifo)
    with pytest.raises(VolumeError, match="is a FIFO, not a regular file"):
        _within(lambda: reader(fifo), fifo)


def test_a_detached_headers_fifo_data_file_is_refused(tmp_path):
    fifo = tmp_path / "v.raw"
    os.mkfifo(fifo)
    header = tmp_path / "v.nhdr"
    header.write_text("NRRD0004\ntype: uint8\ndimension: 3\nsizes: 8 8 8\nencoding: raw\n"
                      "data file: v.raw\n\n")
    with pytest.raises(VolumeError, match=f"{_msg(header)}: data file {_msg(fifo)}: is a FIFO"):
        _within(lambda: load_volume(header), fifo)


def test_a_device_a_socket_and_a_directory_say_what_they_are(tmp_path):
    device = tmp_path / "null.npy"
    device.symlink_to("/dev/null")  # a symlink counts as what it points to
    with pytest.raises(VolumeError, match=f"{_msg(device)}: is a character device, not a"):
        _within(lambda: load_volume(device))
    folder = tmp_path / "dir.nii"
    folder.mkdir()
    with pytest.raises(VolumeError, match=f"{_msg(folder)}: is a directory, not a regular"):
        load_volume(folder)
    with tempfile.TemporaryDirectory() as short:  # a socket's path has a length limit
        sock_path = os.path.join(short, "s.npy")
        with socket.socket(socket.AF_UNIX) as sock:
            sock.bind(sock_path)
            with pytest.raises(VolumeError, match="is a socket, not a regular file"):
                _within(lambda: load_volume(sock_path))


def test_a_missing_file_and_a_dangling_link_are_not_found(tmp_path):
    link = tmp_path / "v.npy"
    link.symlink_to(tmp_path / "gone.npy")
    with pytest.raises(FileNotFoundError, match=f"{_msg(link)}: no such volume file"):
        load_volume(link)
    with pytest.raises(FileNotFoundError, match="data file"):
        check_volume_file(tmp_path / "x.raw", "v.nhdr: data file")


def test_the_cli_info_of_a_fifo_is_an_error_not_a_hang(tmp_path, capsys):
    from pixorjax.cli import main

    fifo = tmp_path / "v.npy"
    os.mkfifo(fifo)
    assert _within(lambda: main(["info", str(fifo)]), fifo) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "is a FIFO, not a regular file" in err


# --------------------------------------------------------------------------- outliers


def _load_warnings(tmp_path, name, values) -> list[str]:
    path = tmp_path / f"{name}.npy"
    np.save(path, values)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        load_volume(path)
    return [str(w.message) for w in caught]


@pytest.mark.parametrize("planted", [{(0, 0, 0): 1e20}, {(0, 0, 0): -1e20},
                                     {(0, 0, 0): -1e20, (0, 0, 1): 1e20},
                                     {(0, 0, 0): -1e20, (0, 0, 1): 3e18},
                                     {(0, 0, 0): -5e4, (3, 3, 3): 5e4, (4, 4, 4): 5e4}],
                         ids=["high", "low", "both", "both-uneven", "both-few"])
def test_outliers_at_one_end_or_both_are_named(tmp_path, planted):
    a = _volume()
    rest = np.ones(a.shape, bool)
    for index, value in planted.items():
        a[index], rest[index] = value, False
    lo, hi = float(a[rest].min()), float(a[rest].max())
    (msg,) = _load_warnings(tmp_path, "spiky", a)
    path = str(tmp_path / "spiky.npy")
    assert msg.startswith(f"{path}: {len(planted)} voxels (")
    for value in sorted(set(planted.values())):
        assert f"{value:.7g}" in msg
    assert f"({lo:.7g} .. {hi:.7g})" in msg
    assert f"--value-range {lo:.7g},{hi:.7g}" in msg and "--clip-percentile" in msg
    assert core_range(a.astype(np.float64)) == pytest.approx((lo, hi))


@pytest.mark.parametrize("case", ["normal", "two-modes", "uniform", "wide-tails"])
def test_a_clean_volume_does_not_warn(tmp_path, case):
    a = _volume()
    if case == "two-modes":  # a phantom: material far from air, both many voxels
        a[:4] += 1000.0
    elif case == "uniform":
        a = np.random.default_rng(1).uniform(-1e20, 1e20, a.shape).astype(np.float32)
    elif case == "wide-tails":  # heavy tails, but no gap
        a = np.random.default_rng(2).standard_cauchy(a.shape).astype(np.float32)
    assert _load_warnings(tmp_path, case, a) == []


# --------------------------------------------------------------------------- gzip


def _nifti_gz(tmp_path):
    """(path, raw bytes, the [Z, Y, X] array) of a gzipped NIfTI file of an 8^3 int16."""
    a = np.random.default_rng(3).integers(-1000, 1000, (8, 8, 8)).astype(np.int16)
    path = tmp_path / "v.nii.gz"
    nib.save(nib.Nifti1Image(np.transpose(a), affine=np.eye(4)), str(path))
    raw = path.read_bytes()
    assert raw[:4] == b"\x1f\x8b\x08\x00"  # no optional gzip header fields: 10 bytes
    return path, raw, a


def test_every_byte_flip_in_the_deflate_data_is_refused_or_harmless(tmp_path):
    path, raw, a = _nifti_gz(tmp_path)
    np.testing.assert_array_equal(read_nifti(path)[0], a)
    refused = []
    for i in range(10, len(raw) - 8, 7):  # the deflate payload, every 7th byte
        bad = tmp_path / f"flip{i}.nii.gz"
        bad.write_bytes(raw[:i] + bytes([raw[i] ^ 0x10]) + raw[i + 1:])
        try:
            data = read_nifti(bad)[0]
        except ValueError as exc:
            assert str(bad) in str(exc) and "\n" not in str(exc)
            refused.append(i)
        else:  # loaded: must then be the same data
            np.testing.assert_array_equal(data, a, err_msg=f"byte {i} flipped")
    assert len(refused) >= 0.9 * len(range(10, len(raw) - 8, 7))


@pytest.mark.parametrize("where, words", [((-8, -4), "CRC check failed"),
                                          ((-4, None), "Incorrect length")])
def test_a_wrong_crc_or_length_is_refused(tmp_path, where, words):
    path, raw, _ = _nifti_gz(tmp_path)
    lo, hi = where
    field = raw[lo:hi]
    path.write_bytes(raw[:lo] + bytes(b ^ 0xFF for b in field) + (raw[hi:] if hi else b""))
    with pytest.raises(VolumeError, match=f"^{_msg(path)}: corrupt gzip data: {words}"):
        load_volume(path)


@pytest.mark.parametrize("cut", [4, 8, 100])
def test_a_truncated_gzip_file_is_refused(tmp_path, cut):
    path, raw, _ = _nifti_gz(tmp_path)
    path.write_bytes(raw[:-cut])
    with pytest.raises(VolumeError, match=f"^{_msg(path)}: truncated gzip data"):
        load_volume(path)


# --------------------------------------------------------------------------- spacings


def _nrrd_text(field_line: str) -> bytes:
    return (f"NRRD0004\ntype: float\ndimension: 3\nsizes: 8 8 8\nendian: little\n"
            f"encoding: raw\n{field_line}\n\n").encode() + _volume().tobytes()


@pytest.mark.parametrize("line, field", [
    ("spacings: nan nan nan", "spacings"), ("spacings: 1 0 1", "spacings"),
    ("spacings: 1 1 -2", "spacings"), ("spacings: inf 1 1", "spacings"),
    ("space: RAS\nspace directions: (1,0,0) (0,nan,0) (0,0,1)", "space directions"),
    ("space: RAS\nspace directions: (1,0,0) (0,1,0) none", "space directions"),
    ("space: RAS\nspace directions: (0,0,0) (0,1,0) (0,0,1)", "space directions")])
def test_an_invalid_nrrd_spacing_is_refused_unless_given(tmp_path, line, field):
    path = tmp_path / "v.nrrd"
    path.write_bytes(_nrrd_text(line))
    with pytest.raises(VolumeError, match=f"^{_msg(path)}: NRRD field '{field}': .* of axis "
                       r"\d is not a finite positive number; give load_volume a spacing="):
        load_volume(path)
    assert load_volume(path, spacing=(1.0, 2.0, 3.0)).spacing == (1.0, 2.0, 3.0)


def test_a_valid_nrrd_spacing_is_kept(tmp_path):
    path = tmp_path / "v.nrrd"
    path.write_bytes(_nrrd_text("spacings: 0.5 1 2"))
    assert load_volume(path).spacing == (0.5, 1.0, 2.0)
    path.write_bytes(_nrrd_text("space: RAS\nspace directions: (-0.5,0,0) (0,1,0) (0,0,2)"))
    assert load_volume(path).spacing == (0.5, 1.0, 2.0)
    four = tmp_path / "t.nrrd"  # a singleton 4th axis may have no spacing
    nrrd.write(str(four), np.transpose(_volume())[..., None], {"spacings": [1, 1, 1, np.nan]})
    assert load_volume(four).spacing == (1.0, 1.0, 1.0)


@pytest.mark.parametrize("pixdim", [(np.nan, 1, 1), (1, 0, 1), (1, 1, np.inf)])
@pytest.mark.parametrize("suffix", [".nii", ".nii.gz"])
def test_an_invalid_nifti_voxel_size_is_refused_unless_given(tmp_path, pixdim, suffix):
    plain = tmp_path / "v.nii"
    nib.save(nib.Nifti1Image(_volume(), affine=np.eye(4)), str(plain))
    raw = bytearray(plain.read_bytes())
    raw[80:92] = struct.pack("<3f", *pixdim)  # pixdim[1:4] of the NIfTI-1 header
    path = tmp_path / f"bad{suffix}"
    path.write_bytes(gzip.compress(bytes(raw)) if suffix == ".nii.gz" else bytes(raw))
    with pytest.raises(VolumeError, match=f"^{_msg(path)}: NIfTI field 'pixdim': voxel size "
                       r"\S+ of axis \d is not a finite non-zero number"):
        load_volume(path)
    assert load_volume(path, spacing=(1.0, 2.0, 3.0)).spacing == (1.0, 2.0, 3.0)


def test_a_negative_nifti_voxel_size_counts_by_its_magnitude(tmp_path):
    path = tmp_path / "flip.nii"
    nib.save(nib.Nifti1Image(_volume(), affine=np.eye(4)), str(path))
    raw = bytearray(path.read_bytes())
    raw[80:92] = struct.pack("<3f", -0.5, 1.0, 2.0)
    path.write_bytes(bytes(raw))
    assert load_volume(path).spacing == (0.5, 1.0, 2.0)


# --------------------------------------------------------------------------- PNG


def _rgba(h=4, w=5) -> np.ndarray:
    return np.random.default_rng(4).uniform(0, 1, (h, w, 4)).astype(np.float32)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_save_png_refuses_non_finite_pixels(tmp_path, bad):
    img = _rgba()
    img[1, 2, 0] = bad
    img[3, 4, 3] = bad
    img[3, 4, 1] = bad  # the same pixel twice: counted once
    out = tmp_path / "x.png"
    with pytest.raises(ValueError, match=r"^save_png: rgba has 2 of 20 pixels \(5x4\) with "
                       "NaN or infinite values"):
        save_png(out, img)
    assert not out.exists()
    assert save_png(out, np.nan_to_num(img, posinf=1.0, neginf=0.0)) == out and out.exists()


@pytest.mark.parametrize("name", ["x.jpg", "x", "x.png.txt", "x.pngx"])
def test_save_png_refuses_another_suffix(tmp_path, name):
    out = tmp_path / name
    with pytest.raises(ValueError, match=f"^save_png: path {_msg(out)}: .* must end in .png"):
        save_png(out, _rgba())
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match=f"^--out {_msg(out)}: .* must end in .png"):
        check_png_path(str(out), "--out")


def test_check_png_path_accepts_any_case(tmp_path):
    for name in ("a.png", "b.PNG", "c.Png"):
        assert check_png_path(str(tmp_path / name)) == tmp_path / name
        assert save_png(tmp_path / name, _rgba()).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_save_png_refuses_a_wrong_shape_or_background(tmp_path):
    with pytest.raises(ValueError, match=r"^save_png: rgba must be a real RGBA image \[H, W, "
                       r"4\], got shape \(4, 5, 3\)"):
        save_png(tmp_path / "x.png", _rgba()[..., :3])
    with pytest.raises(ValueError, match="^save_png: background must be three finite"):
        save_png(tmp_path / "x.png", _rgba(), background=(0.0, np.nan, 0.0))
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- None


def test_none_arguments_are_named(tmp_path):
    with pytest.raises(TypeError, match="^load_volume: source must be a file path"):
        load_volume(None)
    with pytest.raises(TypeError, match="^save_png: path: expected a file path .* got None"):
        save_png(None, _rgba())
    with pytest.raises(TypeError, match=r"^save_png: rgba must be an image array \[H, W, 4\]"
                       ", got None"):
        save_png(tmp_path / "x.png", None)
    with pytest.raises(TypeError, match="^path: expected a file path"):
        check_png_path(None)
    for reader in (read_npy, read_raw, read_nrrd, read_nifti):
        with pytest.raises(TypeError, match="^path: expected a file path"):
            reader(None)
