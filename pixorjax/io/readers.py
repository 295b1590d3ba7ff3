"""Volume readers: Open SciVis ``.raw``, NRRD, NIfTI, ``.npy`` files and procedural scenes.

Every reader returns a :class:`~pixorjax.core.volume.Volume` built by
:func:`~pixorjax.core.volume.volume_from_array` (which normalizes the values and refuses
constant, non-3-D, empty or non-finite volumes), so ``data`` is always indexed [Z, Y, X]
and spacing is always (sx, sy, sz). Errors about a file raise :class:`VolumeError` with
the path in the message; a missing file raises :class:`FileNotFoundError`. A path that
is not a regular file (a directory, FIFO, socket or device) is refused before anything
opens it (:func:`pixorjax.io.volume_formats.check_volume_file`).

Sources:
  ``scene:NAME`` or ``scene:NAME?resolution=64&seed=3``: :func:`pixorjax.io.scenes.make_scene`.
  ``name_XxYxZ_dtype.raw``: headerless little-endian samples, x fastest (Open SciVis).
  ``.nrrd`` / ``.nhdr``: NRRD (pynrrd), spacing from ``space directions`` or ``spacings``
    (:mod:`pixorjax.io.volume_formats`; a non-finite or non-positive one is refused).
  ``.nii`` / ``.nii.gz``: NIfTI (nibabel), spacing from the header zooms (a zero or
    non-finite one is refused). Voxel index order is kept; the affine's orientation
    (flips, rotations) is not applied. A gzipped file's CRC and length are checked.
  ``.npy``: a numpy array already indexed [Z, Y, X]; spacing (1, 1, 1) unless given.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from pixorjax.core import limits
from pixorjax.core.volume import Volume, VolumeError, volume_from_array
from pixorjax.io.volume_formats import check_volume_file, read_nifti, read_nrrd

SCENE_PREFIX = "scene:"
SCENE_OPTIONS = ("resolution", "seed")
SUPPORTED_SUFFIXES = (".raw", ".nrrd", ".nhdr", ".nii", ".nii.gz", ".npy")

# Open SciVis dtype token -> little-endian numpy dtype.
RAW_DTYPES: dict[str, np.dtype] = {
    "uint8": np.dtype("u1"),
    "int8": np.dtype("i1"),
    "uint16": np.dtype("<u2"),
    "int16": np.dtype("<i2"),
    "uint32": np.dtype("<u4"),
    "int32": np.dtype("<i4"),
    "float32": np.dtype("<f4"),
    "float64": np.dtype("<f8"),
}

_RAW_NAME = re.compile(r"^(?P<stem>.+)_(?P<x>\d+)x(?P<y>\d+)x(?P<z>\d+)_(?P<dtype>[A-Za-z0-9]+)$")
_RAW_FORM = "NAME_XxYxZ_DTYPE.raw (e.g. head_256x256x225_uint8.raw)"


# --------------------------------------------------------------------------- entry point


def load_volume(
    source: str | os.PathLike,
    *,
    resolution: int | None = None,
    seed: int = 0,
    spacing: tuple[float, float, float] | None = None,
    value_range: tuple[float, float] | None = None,
    clip_percentile: float | None = None,
) -> Volume:
    """Load a volume from a file or build a procedural scene.

    Args:
      source: str or os.PathLike. ``"scene:NAME"`` (optionally ``"scene:NAME?resolution=64
        &seed=3"``, query values override the keyword arguments) builds a procedural scene;
        anything else is a file path dispatched on its suffix (see the module docstring).
      resolution: int or None, grid size passed to ``make_scene``; ignored for files.
      seed: int, random seed passed to ``make_scene``; ignored for files.
      spacing: optional (sx, sy, sz) floats > 0 overriding the spacing stored in the file
        (or the default (1, 1, 1)), which is then neither read nor checked; not accepted
        for scenes.
      value_range: optional (lo, hi) of the file's values mapped to [0, 1] (values
        outside are clipped), instead of their min and max; for volumes with fill values
        or outliers. Not accepted for scenes.
      clip_percentile: optional p in [0, 50): the range is the p-th and (100 - p)-th
        percentiles of the values instead. Not accepted for scenes.

    Returns:
      A :class:`Volume` with ``data`` float32 in [0, 1], [Z, Y, X], named ``str(source)``.

    Raises:
      TypeError: ``source`` is not a str or os.PathLike (e.g. None).
      FileNotFoundError: the file does not exist (message names the path).
      VolumeError: not a regular file (a directory, FIFO, socket or device: refused
        before it is opened), or an unreadable, malformed or unusable file or array
        (message names it).
      ValueError: malformed ``scene:`` source (bad option or value), or a volume or
        scene too large for the memory available (the message gives the estimate).
    """
    if isinstance(source, str) and source.startswith(SCENE_PREFIX):
        given = [k for k, v in (("spacing", spacing), ("value_range", value_range),
                                ("clip_percentile", clip_percentile)) if v is not None]
        if given:
            raise ValueError(f"{source}: {given[0]}= is not supported for procedural scenes")
        name, options = parse_scene_source(source)
        kwargs = {"resolution": resolution, "seed": seed, **options}
        from pixorjax.io.scenes import make_scene  # lazy: scenes pull in more of the package

        return make_scene(name, resolution=kwargs["resolution"], seed=kwargs["seed"])

    if not isinstance(source, str | os.PathLike):
        raise TypeError(f"load_volume: source must be a file path (str or os.PathLike) or "
                        f"'scene:NAME', got {source!r}")
    path = check_volume_file(source)  # before anything opens it: a FIFO would block
    suffix = _suffix(path)
    reader = _READERS.get(suffix)
    if reader is None:
        raise VolumeError(
            f"{path}: unknown volume file type {suffix or '(no suffix)'!r}; supported: "
            f"{', '.join(SUPPORTED_SUFFIXES)} or 'scene:NAME'"
        )
    array, spacing = reader(path, spacing)
    return _finish(array, spacing, path, value_range=value_range,
                   clip_percentile=clip_percentile)


def parse_scene_source(source: str) -> tuple[str, dict[str, int]]:
    """Split ``"scene:NAME?key=value&..."`` into the scene name and its integer options.

    Args:
      source: str starting with ``"scene:"``. Options (all optional): ``resolution`` and
        ``seed``, each an integer, each at most once.

    Returns:
      (name, options): the scene name (str) and a dict of the options present.

    Raises:
      ValueError: not a scene source, empty name, unknown/duplicate option, missing ``=``
        or a non-integer value; the message names ``source``.
    """
    if not source.startswith(SCENE_PREFIX):
        raise ValueError(f"{source!r}: not a scene source (expected 'scene:NAME')")
    body = source[len(SCENE_PREFIX):]
    name, _, query = body.partition("?")
    name = name.strip()
    if not name:
        raise ValueError(f"{source!r}: missing scene name (expected 'scene:NAME')")
    options: dict[str, int] = {}
    for item in filter(None, query.split("&")):
        key, eq, value = item.partition("=")
        key = key.strip()
        if not eq:
            raise ValueError(f"{source!r}: option {item!r} must be written as key=value")
        if key not in SCENE_OPTIONS:
            raise ValueError(
                f"{source!r}: unknown scene option {key!r}; supported: {', '.join(SCENE_OPTIONS)}"
            )
        if key in options:
            raise ValueError(f"{source!r}: option {key!r} given more than once")
        try:
            options[key] = int(value)
        except ValueError:
            raise ValueError(
                f"{source!r}: option {key!r} needs an integer value, got {value!r}"
            ) from None
    return name, options


# --------------------------------------------------------------------------- raw files


def parse_raw_name(path: str | os.PathLike) -> tuple[str, tuple[int, int, int], np.dtype]:
    """Parse an Open SciVis file name ``NAME_XxYxZ_DTYPE.raw``.

    Args:
      path: str or os.PathLike; only the file name is used.

    Returns:
      (stem, (X, Y, Z), dtype): the name part, the grid size with x fastest, and the
      little-endian numpy dtype of the samples.

    Raises:
      VolumeError: the name does not follow the convention or the dtype is unsupported.
    """
    path = Path(os.fspath(path))
    base = path.name[:-4] if path.name.lower().endswith(".raw") else path.name
    m = _RAW_NAME.match(base)
    if m is None:
        raise VolumeError(
            f"{path}: raw file name does not follow the Open SciVis convention; "
            f"expected {_RAW_FORM}"
        )
    token = m["dtype"].lower()
    if token not in RAW_DTYPES:
        raise VolumeError(
            f"{path}: unsupported raw dtype {m['dtype']!r}; supported: {', '.join(RAW_DTYPES)}"
        )
    dims = (int(m["x"]), int(m["y"]), int(m["z"]))
    if min(dims) < 1:
        raise VolumeError(f"{path}: grid size {dims} in the file name must be positive")
    return m["stem"], dims, RAW_DTYPES[token]


def read_raw(path, spacing=None) -> tuple[np.ndarray, tuple[float, float, float]]:
    """Read an Open SciVis ``.raw`` file: array [Z, Y, X] of the named dtype (memory-mapped)
    and ``spacing`` (the caller's (sx, sy, sz)), default (1, 1, 1)."""
    path = check_volume_file(path)
    _, (nx, ny, nz), dtype = parse_raw_name(path)
    actual = path.stat().st_size
    if actual == 0:
        raise VolumeError(f"{path}: the file is empty (0 bytes)")
    expected = nx * ny * nz * dtype.itemsize
    if actual != expected:
        kind = "truncated: file is smaller" if actual < expected else "file is larger"
        raise VolumeError(
            f"{path}: size mismatch ({kind} than the name implies): expected {expected} bytes "
            f"({nx}x{ny}x{nz} x {dtype.itemsize} bytes), got {actual} bytes"
        )
    _check_size(path, (nz, ny, nx), dtype)
    # memory-mapped: the loader reads it a slab at a time (and keeps 8-/16-bit data
    # with the range starting at 0 as they are), so no whole float copy is made
    data = np.memmap(path, dtype=dtype, mode="r", shape=(nz, ny, nx))
    return data, spacing if spacing is not None else (1.0, 1.0, 1.0)


def save_raw(
    volume_or_array: Volume | np.ndarray,
    directory: str | os.PathLike,
    name: str,
    *,
    dtype: str | None = None,
) -> Path:
    """Write a volume as an Open SciVis ``NAME_XxYxZ_DTYPE.raw`` file (little-endian).

    Args:
      volume_or_array: a :class:`Volume` (its original values, cast back to its original
        dtype, integers rounded) or a numeric array [Z, Y, X].
      directory: str or os.PathLike, created if missing.
      name: str, the file name part before ``_XxYxZ``; no path separators.
      dtype: optional dtype name from :data:`RAW_DTYPES`; default the array's own dtype.

    Returns:
      The path written.
    """
    if not name or "/" in name or os.sep in name:
        raise ValueError(f"save_raw: name must be a plain file name part, got {name!r}")
    if isinstance(volume_or_array, Volume):
        arr = np.asarray(volume_or_array.original_values(), dtype=np.float64)
        dtype = dtype or volume_or_array.dtype
    else:
        arr = np.asarray(volume_or_array)
        dtype = dtype or arr.dtype.name
    if dtype not in RAW_DTYPES:
        supported = ", ".join(RAW_DTYPES)
        raise ValueError(f"save_raw: unsupported dtype {dtype!r}; supported: {supported}")
    if arr.ndim != 3:
        raise ValueError(f"save_raw: expected a [Z, Y, X] array, got shape {arr.shape}")
    out_dtype = RAW_DTYPES[dtype]
    if out_dtype.kind in "iu" and arr.dtype.kind == "f":
        info = np.iinfo(out_dtype)
        arr = np.clip(np.rint(arr), info.min, info.max)
    nz, ny, nx = arr.shape
    directory = Path(os.fspath(directory))
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{name}_{nx}x{ny}x{nz}_{dtype}.raw"
    np.ascontiguousarray(arr, dtype=out_dtype).tofile(path)
    return path


# --------------------------------------------------------------------------- npy files


def read_npy(path, spacing=None) -> tuple[np.ndarray, tuple[float, float, float]]:
    """Read a ``.npy`` file holding an array already indexed [Z, Y, X] (memory-mapped),
    and ``spacing`` (the caller's (sx, sy, sz)), default (1, 1, 1)."""
    path = check_volume_file(path)
    header = _npy_header(path)
    if header is not None:
        _check_size(path, *header)
    try:
        data = np.load(path, allow_pickle=False, mmap_mode="r")  # read a slab at a time
    except Exception as exc:  # ValueError (bad header / pickled), EOFError, OSError...
        raise VolumeError(f"{path}: cannot read .npy file: {exc}") from exc
    if not isinstance(data, np.ndarray):  # e.g. an .npz archive renamed to .npy
        if hasattr(data, "close"):
            data.close()
        raise VolumeError(f"{path}: not a single .npy array (got {type(data).__name__})")
    return data, spacing if spacing is not None else (1.0, 1.0, 1.0)


_READERS = {
    ".raw": read_raw,
    ".nrrd": read_nrrd,
    ".nhdr": read_nrrd,
    ".nii": read_nifti,
    ".nii.gz": read_nifti,
    ".npy": read_npy,
}


# --------------------------------------------------------------------------- helpers


def _suffix(path: Path) -> str:
    """Lower-case suffix, with ``.nii.gz`` kept whole."""
    if path.name.lower().endswith(".nii.gz"):
        return ".nii.gz"
    return path.suffix.lower()


def _npy_header(path: Path):
    """(shape, dtype) from a ``.npy`` header, None when it cannot be read (np.load then
    says what is wrong)."""
    fmt = np.lib.format
    try:
        with open(path, "rb") as f:
            version = fmt.read_magic(f)
            read = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
            shape, _, dtype = read(f)
    except Exception:  # bad magic or header, pickled dtypes, ...
        return None
    return shape, dtype


def _finish(array: np.ndarray, spacing, path: Path, **normalize) -> Volume:
    """Native byte order, then normalize/check via :func:`volume_from_array`."""
    array = array if isinstance(array, np.ndarray) else np.asarray(array)  # memmaps stay
    if array.dtype.byteorder not in ("=", "|"):
        array = array.astype(array.dtype.newbyteorder("="))
    return volume_from_array(array, spacing=tuple(spacing), name=str(path), **normalize)


def _check_size(path: Path, shape, dtype) -> None:
    """Refuse, before reading, a volume too large to load (:mod:`pixorjax.core.limits`)."""
    limits.check_volume_shape(shape, np.dtype(dtype).itemsize, str(path))
