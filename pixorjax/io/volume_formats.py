"""NRRD and NIfTI volume files, and the check every volume reader runs first.

:func:`check_volume_file` refuses, before anything opens it, a path that is missing or
not a regular file (a FIFO or a device would block the reader or never end). The
readers return ``(array [Z, Y, X], spacing (sx, sy, sz))`` for
:func:`pixorjax.io.readers.load_volume`, which normalizes the array; their errors are
:class:`~pixorjax.core.volume.VolumeError` naming the file.

A spacing stored in a file must be finite and positive on the volume's three axes
(``spacings`` or ``space directions`` in NRRD, ``pixdim`` in NIfTI, where a negative
size is a flip and counts by its magnitude); otherwise the file is refused unless the
caller gives the spacing. A gzipped NIfTI file is decompressed to the end of its gzip
stream, so that its CRC and length are checked.
"""

from __future__ import annotations

import gzip
import math
import zlib
from pathlib import Path

import numpy as np

from pixorjax.core import limits
from pixorjax.core.volume import VolumeError
from pixorjax.io.safe_io import check_input

_OVERRIDE = "give load_volume a spacing=(sx, sy, sz) to override it"


def check_volume_file(path, what: str = "") -> Path:
    """Path ``path`` (str or os.PathLike), checked without opening it: it exists (a
    symlink counts as what it points to) and is a regular file. ``what`` prefixes the
    name in the errors (default: the path alone).

    Raises:
      TypeError: ``path`` is not a str or os.PathLike (e.g. None).
      FileNotFoundError: nothing is there.
      VolumeError: it is a directory, FIFO, socket or device ("is a FIFO, not a regular
        file").
    """
    return check_input(path, what, noun="volume file", error=VolumeError)


# --------------------------------------------------------------------------- NRRD


def read_nrrd(path, spacing=None) -> tuple[np.ndarray, tuple[float, ...]]:
    """Read a ``.nrrd`` / ``.nhdr`` file: array [Z, Y, X] (C index order) and spacing.

    Spacing (per file axis, x first) comes from the norms of ``space directions`` when
    present, else ``spacings`` (1 when neither is); a non-finite or non-positive one on
    the first three axes is refused, unless ``spacing`` (the caller's (sx, sy, sz)) is
    given: it is returned instead. A detached header's data file is checked like the
    header (:func:`check_volume_file`) before it is read.
    """
    import nrrd

    path = check_volume_file(path)
    try:
        header = nrrd.read_header(str(path))
        shape, itemsize = [int(n) for n in header["sizes"]], _nrrd_itemsize(header)
    except Exception:  # let the full read below report what is wrong
        header = shape = None
    if shape is not None:
        limits.check_volume_shape(shape[::-1], itemsize, str(path))
        data_file = header.get("datafile", header.get("data file"))
        if data_file is not None:
            check_volume_file(path.parent / data_file, f"{path}: data file")
        file_spacing = (spacing if spacing is not None
                        else _nrrd_spacing(header, len(shape), path))
    try:
        data, header = nrrd.read(str(path), index_order="C")
    except Exception as exc:  # pynrrd raises NRRDError, ValueError, OSError, zlib.error...
        raise VolumeError(f"{path}: cannot read NRRD file: {exc}") from exc
    if shape is None:
        file_spacing = (spacing if spacing is not None
                        else _nrrd_spacing(header, data.ndim, path))
    # C order reverses the file axes: data.shape == sizes[::-1]. Drop singleton file
    # axes beyond the first three (e.g. a one-frame time axis), the array's leading axes;
    # anything still not 3-D is left for volume_from_array to refuse with its shape.
    while data.ndim > 3 and data.shape[0] == 1:
        data = data[0]
    return data, tuple(file_spacing)


def nrrd_data_files(path) -> list[Path]:
    """The data file a detached NRRD header (``.nhdr``) names, as a list ([] for an
    attached ``.nrrd``, an unreadable header or a list of data files): what reading
    ``path`` reads besides the header, so that no output replaces it."""
    import nrrd

    try:
        header = nrrd.read_header(str(path))
    except Exception:  # the reader reports a bad header when the volume is loaded
        return []
    data_file = header.get("datafile", header.get("data file"))
    if not isinstance(data_file, str) or data_file.upper().startswith("LIST"):
        return []
    return [Path(path).parent / data_file]


def _nrrd_spacing(header, n: int, path: Path) -> list[float]:
    """Spacing per file axis (x first) of the first min(n, 3) axes, from ``space
    directions`` (row norms) or ``spacings``; refused when not finite and positive."""
    field = next((f for f in ("space directions", "spacings") if header.get(f) is not None),
                 None)
    if field is None:
        return [1.0] * min(n, 3)
    try:
        values = header[field]
        if field == "space directions":
            values = [np.linalg.norm(np.asarray(r, dtype=np.float64)) for r in values]
        values = [float(v) for v in values][: min(n, 3)]
    except (TypeError, ValueError) as exc:
        raise VolumeError(f"{path}: malformed NRRD field {field!r}: {exc}") from exc
    bad = [(i, v) for i, v in enumerate(values) if not (v > 0 and math.isfinite(v))]
    if bad:
        axis, value = bad[0]
        what = "the length of direction" if field == "space directions" else "spacing"
        raise VolumeError(f"{path}: NRRD field {field!r}: {what} {value:g} of axis {axis} "
                          f"is not a finite positive number; {_OVERRIDE}")
    return values + [1.0] * (min(n, 3) - len(values))


def _nrrd_itemsize(header) -> int:
    """Bytes per sample of an NRRD header's type (8 when pynrrd cannot say)."""
    import nrrd

    try:
        return int(nrrd.reader._determine_datatype(header).itemsize)
    except Exception:  # a private helper of pynrrd: any failure means "unknown"
        return 8


# --------------------------------------------------------------------------- NIfTI


def read_nifti(path, spacing=None) -> tuple[np.ndarray, tuple[float, ...]]:
    """Read a ``.nii`` / ``.nii.gz`` file: array [Z, Y, X] and the voxel sizes of the
    header (``pixdim``) as spacing, or ``spacing`` (the caller's (sx, sy, sz)) when given.

    nibabel's array is [X, Y, Z(, T...)]; trailing singleton axes are dropped and any
    other 4-D (or higher) image is refused. A voxel size that is zero or not finite is
    refused (unless ``spacing`` is given). A gzipped file is read in one pass to the end
    of its gzip stream: a failed CRC or length check is an error.
    """
    import nibabel as nib

    path = check_volume_file(path)
    try:
        img = nib.load(str(path))
        shape, dtype = img.shape, img.get_data_dtype()
    except Exception as exc:  # ImageFileError, EOFError, OSError, ValueError...
        raise VolumeError(f"{path}: cannot read NIfTI file: {exc}") from exc
    limits.check_volume_shape(shape[::-1], np.dtype(dtype).itemsize, str(path))
    kept = list(shape)  # the axes left once trailing singletons are dropped (below)
    while len(kept) > 3 and kept[-1] == 1:
        kept.pop()
    file_spacing = spacing if spacing is not None else _nifti_spacing(img, path,
                                                                      min(len(kept), 3))
    if path.name.lower().endswith(".gz"):
        data = _read_gzipped(path, type(img))
    else:
        try:
            data = np.asanyarray(img.dataobj)
        except Exception as exc:  # EOFError, OSError, ValueError (short data)...
            raise VolumeError(f"{path}: cannot read NIfTI file: {exc}") from exc
    # nibabel memory-maps an uncompressed, unscaled file: keep the map (read by slabs)
    data = data if isinstance(data, np.ndarray) else np.asarray(data)
    while data.ndim > 3 and data.shape[-1] == 1:
        data = data[..., 0]
    if data.ndim > 3:
        raise VolumeError(
            f"{path}: expected a 3-D volume, got a {data.ndim}-D image of shape {data.shape} "
            "(only trailing singleton axes are dropped)"
        )
    return np.transpose(data), tuple(file_spacing)  # [X, Y, Z] -> [Z, Y, X]


def _nifti_spacing(img, path: Path, n: int) -> list[float]:
    """The magnitudes of the first ``n`` voxel sizes; refused when one is zero or not
    finite as stored (nibabel itself turns a zero into 1, so the stored header is read)."""
    from nibabel.openers import ImageOpener

    zooms = [float(z) for z in img.header.get_zooms()][:n]
    try:
        with ImageOpener(str(path)) as f:
            stored = type(img.header).from_fileobj(f, check=False)["pixdim"][1:1 + n]
    except Exception as exc:  # the header was read once already: a broken stream
        raise VolumeError(f"{path}: cannot read NIfTI file: {exc}") from exc
    bad = [(i, float(v)) for i, v in enumerate(stored) if not (v != 0 and math.isfinite(v))]
    if bad:
        axis, value = bad[0]
        raise VolumeError(f"{path}: NIfTI field 'pixdim': voxel size {value:g} of axis "
                          f"{axis} is not a finite non-zero number; {_OVERRIDE}")
    return [abs(z) for z in zooms] + [1.0] * (n - len(zooms))


def _read_gzipped(path: Path, klass):
    """The data array of a gzipped NIfTI file of image class ``klass``, read from one
    gzip stream that is then read to its end, so that its CRC and length are checked."""
    try:
        with gzip.open(path, "rb") as fh:
            img = klass.from_file_map(klass.make_file_map({"image": fh}), mmap=False)
            data = np.asanyarray(img.dataobj)
            while fh.read(1 << 20):
                pass
    except EOFError as exc:
        raise VolumeError(f"{path}: truncated gzip data: {exc}") from None
    except (gzip.BadGzipFile, zlib.error) as exc:
        raise VolumeError(f"{path}: corrupt gzip data: {exc}") from None
    except Exception as exc:  # OSError, ValueError (short data)...
        raise VolumeError(f"{path}: cannot read NIfTI file: {exc}") from exc
    return data
