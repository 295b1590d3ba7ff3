"""The volume type: normalized float32 samples placed in the [-1, 1]^3 box.

Conventions (used by every module):
- ``data`` is indexed ``[z, y, x]`` (numpy order of a file whose x varies fastest).
- World coordinates are ``(x, y, z)``. The volume's longest physical side spans [-1, 1]
  (paper Sec. 4.1); the other sides keep the aspect ratio and are centred.
- Voxel *centres* sit on the box corners and grid points: index 0 maps to ``box_min`` and
  index ``N - 1`` to ``box_max`` along each axis (node-centred sampling).
"""

from __future__ import annotations

import functools
import math
import mmap
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from pixorjax.core import limits


class VolumeError(ValueError):
    """A volume (file or array) that cannot be used, with a message naming it."""


@struct.dataclass
class Volume:
    """A scalar volume ready for rendering.

    Attributes:
      data: the voxels, [Z, Y, X]: float32 values normalized to [0, 1], or (a compact
        volume, ``lut`` set) uint8 / uint16 codes whose normalized value is
        ``lut[code]`` = ``code * code_scale`` (one float32 product), 1 or 2 bytes a
        voxel. Read normalized values through :attr:`values`.
      lut: float32, the normalized value of each code, [C]; None for float32 data.
      spacing: static, physical voxel spacing (sx, sy, sz).
      value_range: static, (min, max) of the original values, so that
        ``original = min + values * (max - min)``.
      dtype: static, name of the original dtype (``"uint8"``, ``"float32"``, ...).
      name: static, where it came from (a path or ``scene:NAME``).
      background: static, normalized value below which a sample is "no sample"
        (group id 0); the lower edge of the default palette partition.
      palette_edges: static, a suggested partition of [0, 1] into colour groups
        (m + 1 increasing edges, the first equal to ``background``), or None.
      code_scale: static, the normalized value of code 1 (1 for float32 data); the
        renderer interpolates codes and scales the sample, which is the same as
        interpolating values (the map is linear).
    """

    data: jnp.ndarray
    lut: jnp.ndarray | None = None
    spacing: tuple[float, float, float] = struct.field(pytree_node=False, default=(1.0, 1.0, 1.0))
    value_range: tuple[float, float] = struct.field(pytree_node=False, default=(0.0, 1.0))
    dtype: str = struct.field(pytree_node=False, default="float32")
    name: str = struct.field(pytree_node=False, default="array")
    background: float = struct.field(pytree_node=False, default=0.0)
    palette_edges: tuple[float, ...] | None = struct.field(pytree_node=False, default=None)
    code_scale: float = struct.field(pytree_node=False, default=1.0)

    @property
    def values(self) -> jnp.ndarray:
        """float32, the voxels normalized to [0, 1], [Z, Y, X] (a compact volume's codes
        looked up in ``lut``)."""
        return self.data if self.lut is None else jnp.take(self.lut, self.data)

    @property
    def shape_xyz(self) -> tuple[int, int, int]:
        """Grid size as (X, Y, Z)."""
        z, y, x = self.data.shape
        return (int(x), int(y), int(z))

    @property
    def box_max(self) -> tuple[float, float, float]:
        """World-space upper corner (x, y, z); ``box_min`` is its negative."""
        ext = [max(n - 1, 1) * s for n, s in zip(self.shape_xyz, self.spacing, strict=True)]
        longest = max(ext)
        return tuple(float(e / longest) for e in ext)

    @property
    def box_min(self) -> tuple[float, float, float]:
        return tuple(-b for b in self.box_max)

    @property
    def voxel_size(self) -> float:
        """World-space length of the finest voxel edge: one 'voxel unit' of step size."""
        sizes = [
            2.0 * b / max(n - 1, 1) for b, n in zip(self.box_max, self.shape_xyz, strict=True)
        ]
        return float(min(sizes))

    @property
    def diagonal(self) -> float:
        """Length of the box diagonal: the longest chord any ray can have inside the box."""
        return float(2.0 * math.sqrt(sum(b * b for b in self.box_max)))

    def max_samples(self, step: float) -> int:
        """Maximum samples per ray for a step of ``step`` voxel units (longest chord / step).

        Samples sit at ``t_near + i * dt`` for ``i = 0 .. n - 1`` inside the chord, so a
        chord of length L holds ``floor(L / dt) + 1`` samples. ValueError for a step that
        is not positive and finite or gives more than ``limits.MAX_SAMPLES``.
        """
        return limits.samples_per_ray(self, step)

    def original_values(self) -> jnp.ndarray:
        """float32, the data in the original value range, [Z, Y, X]."""
        lo, hi = self.value_range
        return lo + self.values * (hi - lo)


def volume_from_array(
    array,
    *,
    spacing=(1.0, 1.0, 1.0),
    name: str = "array",
    background: float | None = None,
    palette_edges=None,
    value_range=None,
    clip_percentile: float | None = None,
    compact: bool = True,
) -> Volume:
    """Build a :class:`Volume` from a numpy array indexed [Z, Y, X].

    Args:
      array: real numeric, raw values, [Z, Y, X].
      spacing: float, physical voxel spacing (sx, sy, sz), each > 0.
      name: str, used in error messages and metadata.
      background: float, normalized "no sample" threshold; None picks half of Otsu's
        threshold of the normalized data (air/tissue split, kept on the air side so that
        faint structures still count as samples).
      palette_edges: optional suggested partition (see :class:`Volume`).
      value_range: (lo, hi), lo < hi, mapped to [0, 1] (values outside are clipped);
        default the min and max of the valid values.
      clip_percentile: p in [0, 50): the range is the p-th and (100 - p)-th percentiles
        of the valid values instead (not with ``value_range``).
      compact: keep an integer array inside an integer range of at most 65,536 values
        (the default range of integer data) as uint8 / uint16 codes (:class:`Volume`'s
        ``lut``; normalized values within an ulp of the float32 ones): a quarter or half
        of float32's memory, and the renderer's gathers move 1 or 2 bytes a sample.
        False (or any other array or range): float32 values.

    Missing values are "no sample" (normalized 0), with a warning naming their count:
    NaN, +-Inf and fill values of magnitude >= float32's max (``FLT_MAX``). When the
    range comes from the data, values set far apart from all the others (outliers that
    squeeze them into a sliver of [0, 1]) are named in a warning that suggests a
    ``value_range``. A complex, constant, non-3-D or empty array is refused.
    """
    arr = array if isinstance(array, np.ndarray) else np.asarray(array)  # a memmap stays
    _check_array(arr, name)
    spacing = tuple(float(s) for s in spacing)
    if len(spacing) != 3 or not all(s > 0 and math.isfinite(s) for s in spacing):
        raise VolumeError(f"{name}: spacing must be three positive numbers, got {spacing}")
    valid = _valid_mask(arr, name)
    extrema = functools.cache(lambda: _extrema(arr))  # one pass, once, if asked for
    lo, hi = _normalization_range(arr, valid, name, value_range, clip_percentile, extrema)
    if background is None:
        step = tuple(max(1, n // 64) for n in arr.shape)  # Otsu on a subsample
        sub = tuple(slice(None, None, k) for k in step)
        background = default_background(_normalized(arr[sub], lo, hi,
                                                    None if valid is None else valid[sub]))
        _release(arr, slice(None))
    if palette_edges is not None:
        palette_edges = tuple(float(e) for e in palette_edges)
    codes = _compact_codes(arr, lo, hi, extrema) if compact else None
    if codes is None:  # float32 values, normalized a slab at a time on the device
        stored = {"data": device_rows(
            ((rows.start, _normalized(arr[rows], lo, hi, None if valid is None else valid[rows]))
             for rows in _slabs(arr)), arr.shape, np.float32)}
    else:
        stored = dict(zip(("data", "lut", "code_scale"), codes, strict=True))
    return Volume(**stored, spacing=spacing,
                  value_range=(lo, hi), dtype=str(arr.dtype), name=name,
                  background=float(background), palette_edges=palette_edges)


SLAB_VOXELS = 1 << 22  # voxels per slab of the passes over a volume (float64 work: 32 MiB)


def _slabs(arr: np.ndarray):
    """Slices of the first axis of about SLAB_VOXELS voxels each, covering ``arr``, in
    order; a memory-mapped file's pages of each slab are released once the loop moves on
    (:func:`_release`), so a pass over a large file does not keep it resident."""
    n = int(arr.shape[0])
    step = max(1, SLAB_VOXELS // max(1, math.prod(int(k) for k in arr.shape[1:])))
    for z in range(0, n, step):
        rows = slice(z, min(n, z + step))
        yield rows
        _release(arr, rows)


def _release(arr, rows: slice) -> None:
    """Drop the resident pages of rows ``rows`` of a C-ordered memory map (they are read
    again from the page cache when needed); nothing for other arrays."""
    mm = getattr(arr, "_mmap", None)
    if mm is None or not arr.flags["C_CONTIGUOUS"] or not hasattr(mmap, "MADV_DONTNEED"):
        return
    row = arr.strides[0]
    start, stop, _ = rows.indices(arr.shape[0])
    at = arr.ctypes.data - np.frombuffer(mm, np.uint8).ctypes.data  # in the mapping
    first = at + start * row
    lo = first - first % mmap.PAGESIZE
    length = at + stop * row - lo
    if length > 0:
        mm.madvise(mmap.MADV_DONTNEED, lo, min(length, len(mm) - lo))


@functools.partial(jax.jit, donate_argnums=0)
def _put_rows(buf, rows, z0):
    """``buf`` with ``rows`` written from row ``z0``, in place (the buffer is donated)."""
    return jax.lax.dynamic_update_slice(buf, rows, (z0, 0, 0))


def device_rows(slabs, shape, dtype) -> jax.Array:
    """A [Z, Y, X] ``dtype`` array on the device from (z0, host rows) slabs in order: one
    slab covering everything is moved as is; more are written one by one into a device
    buffer, so the array is never held twice (a host copy and a device copy)."""
    it = iter(slabs)
    z0, first = next(it)
    if first.shape[0] == shape[0]:
        return jnp.asarray(first)
    buf = _put_rows(jnp.zeros(shape, dtype), first, z0)
    for z0, rows in it:
        buf = _put_rows(buf, rows, z0)
    return buf


def _normalized(raw: np.ndarray, lo: float, hi: float, valid) -> np.ndarray:
    """float32 ``(raw - lo) / (hi - lo)`` clipped to [0, 1] (in float64), invalid values
    (``valid`` False) 0; same shape."""
    work = raw.astype(np.float64)
    work -= lo
    work /= hi - lo
    np.clip(work, 0.0, 1.0, out=work)
    if valid is not None:
        work[~valid] = 0.0
    return work.astype(np.float32)


def _compact_codes(arr: np.ndarray, lo: float, hi: float, extrema=None):
    """(codes uint8 / uint16 jax [Z, Y, X], lut float32 jax [C], scale) of an
    integer array inside an integer range [lo, hi] of at most 65,536 values, else None.
    A code is ``value - lo`` and its normalized value the float32 product ``code *
    scale``, scale = float32(1 / (hi - lo)) (the top code's value is at most 1 for every
    span up to 65,535, checked exhaustively): one rounding, the same in numpy and in
    XLA, so a sample on a plateau of code c is exactly ``lut[c]``. (This differs from the
    float32 volume's ``(value - lo) / (hi - lo)`` by at most an ulp.) The codes are made
    a slab at a time and written to the device slab by slab (:func:`device_rows`); data
    already in the codes' dtype with lo = 0 are the codes. ``extrema()`` gives the
    array's (min, max) when the caller has them."""
    if arr.dtype.kind not in "ui" or arr.size == 0 or not (
            float(lo).is_integer() and float(hi).is_integer()):
        return None
    lo, hi = int(lo), int(hi)
    vmin, vmax = (extrema or functools.partial(_extrema, arr))()
    if vmin < lo or vmax > hi or hi - lo > 65535:
        return None  # clipped by the range (not linear) or too many codes
    dtype = np.uint8 if hi - lo <= 255 else np.uint16
    same = lo == 0 and arr.dtype == dtype  # the data are the codes
    codes = device_rows(((rows.start, np.asarray(arr[rows]) if same else
                          (arr[rows].astype(np.int64) - lo).astype(dtype))
                         for rows in _slabs(arr)), arr.shape, dtype)
    scale = np.float32(1.0 / (hi - lo))  # (hi - lo) * scale <= 1 for every span here
    lut = np.arange(hi - lo + 1, dtype=np.float32) * scale
    return codes, jnp.asarray(lut), float(scale)


def _reduce(arr: np.ndarray, fn, where, initial) -> float:
    """``fn`` (np.min or np.max) of the values of ``arr`` (as float64) that
    ``where(slab) -> bool mask`` keeps, a slab at a time (``initial`` where none)."""
    parts = [fn(x, where=where(x), initial=initial)
             for x in (arr[rows].astype(np.float64) for rows in _slabs(arr))]
    return float(fn(np.asarray(parts)))


def _extrema(arr: np.ndarray) -> tuple[float, float]:
    """(min, max) of ``arr`` as float64, in one pass a slab at a time."""
    parts = [(float(x.min()), float(x.max()))
             for x in (arr[rows].astype(np.float64) for rows in _slabs(arr))]
    return min(a for a, _ in parts), max(b for _, b in parts)


def _count(arr: np.ndarray, where) -> int:
    """How many values of ``arr`` (as float64) ``where(slab)`` holds, a slab at a time."""
    return sum(int(np.count_nonzero(where(arr[rows].astype(np.float64))))
               for rows in _slabs(arr))


FILL_MAGNITUDE = float(np.finfo(np.float32).max)  # |v| >= FLT_MAX: a fill value
OUTLIER_GAP = 50.0  # a gap this many times the others' spread sets values apart
OUTLIER_SHARE = 1e-3  # ... if they are a single value or at most this share of the voxels


def _check_array(arr: np.ndarray, name: str) -> None:
    if arr.ndim != 3:
        raise VolumeError(f"{name}: expected a 3-D volume, got {arr.ndim} dimensions {arr.shape}")
    if arr.size == 0:
        raise VolumeError(f"{name}: the volume is empty (shape {arr.shape})")
    if min(arr.shape) < 2:
        raise VolumeError(f"{name}: every side needs at least 2 voxels, got shape {arr.shape}")
    if np.iscomplexobj(arr):
        raise VolumeError(f"{name}: complex values ({arr.dtype}) are not supported; give "
                          "a real volume (e.g. np.abs(a) or a.real)")
    if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
        raise VolumeError(f"{name}: unsupported data type {arr.dtype}")


def _valid_mask(arr: np.ndarray, name: str) -> np.ndarray | None:
    """bool, values that are neither NaN, +-Inf nor a fill value (None: all are), same
    shape; warns with the count of the others, refuses a volume without valid ones."""
    if arr.dtype.kind in "biu" and np.iinfo(arr.dtype if arr.dtype.kind != "b" else np.uint8
                                           ).max < FILL_MAGNITUDE:
        return None  # integers up to 64 bits are finite and below FLT_MAX
    if all(_finite_slab(arr[rows]) for rows in _slabs(arr)):
        return None  # nothing missing
    valid = np.empty(arr.shape, bool)
    nan = inf = 0
    for rows in _slabs(arr):
        work = arr[rows].astype(np.float64)
        valid[rows] = np.isfinite(work) & (np.abs(work) < FILL_MAGNITUDE)
        nan, inf = nan + int(np.isnan(work).sum()), inf + int(np.isinf(work).sum())
    if not valid.any():
        raise VolumeError(f"{name}: every value is NaN, infinite or a fill value "
                          f"(|v| >= {FILL_MAGNITUDE:.7g})")
    fill = int(arr.size - valid.sum()) - nan - inf
    parts = [f"{c} {k}" for c, k in ((nan, "NaN"), (inf, "infinite"), (
        fill, f"fill value{'s' if fill > 1 else ''} (|v| >= FLT_MAX, {FILL_MAGNITUDE:.7g})"))
        if c]
    warnings.warn(f"{name}: values treated as 'no sample' (normalized 0) and left out of "
                  f"the value range: {', '.join(parts)}", stacklevel=3)
    return valid


def _finite_slab(x: np.ndarray) -> bool:
    work = x.astype(np.float64)
    return bool(work.max() < FILL_MAGNITUDE and work.min() > -FILL_MAGNITUDE)  # NaN fails


def _normalization_range(arr, valid, name, value_range, clip_percentile, extrema=None):
    """(lo, hi) mapped to [0, 1]: given, percentiles, or the valid min and max (then
    warning about outliers); the data are read a slab at a time (a copy of the valid
    values only where some are not; ``extrema()``: the whole array's (min, max))."""
    if value_range is not None and clip_percentile is not None:
        raise VolumeError(f"{name}: give value_range or clip_percentile, not both")
    vals = arr if valid is None else arr[valid]
    if value_range is not None:
        lo, hi = _checked_range(value_range, name)
    elif clip_percentile is not None:
        p = float(clip_percentile)
        if not 0.0 <= p < 50.0:
            raise VolumeError(f"{name}: clip_percentile must be in [0, 50), got "
                              f"{clip_percentile!r}")
        lo, hi = _percentiles(vals, (p, 100.0 - p))
    else:
        lo, hi = extrema() if valid is None and extrema is not None else _extrema(vals)
        _warn_outliers(vals, lo, hi, name)
    if not hi > lo:
        how = "" if value_range is None and clip_percentile is None else " in the range"
        raise VolumeError(f"{name}: the volume is constant{how} (every value is {lo:g}); "
                          "nothing to render")
    return lo, hi


def _percentiles(vals: np.ndarray, qs) -> tuple[float, ...]:
    """``np.percentile(vals, qs)`` (linear), of integers of at most 16 bits from their
    histogram (counted a slab at a time), of other values from a float64 copy."""
    if vals.dtype.kind not in "ui" or vals.dtype.itemsize > 2:
        return tuple(float(v) for v in np.percentile(vals.astype(np.float64), qs))
    off = int(np.iinfo(vals.dtype).min)
    counts = np.zeros(1 << (8 * vals.dtype.itemsize), np.int64)
    for rows in _slabs(vals):
        counts += np.bincount((vals[rows].astype(np.int64) - off).ravel(),
                              minlength=counts.size)
    cum = np.cumsum(counts)
    out = []
    for q in qs:
        pos = q / 100.0 * (int(cum[-1]) - 1)
        k = int(math.floor(pos))
        # the k-th and (k+1)-th smallest (at q = 100 the weight of the latter is 0)
        a, b = (int(np.searchsorted(cum, i, side="right")) + off for i in (k, k + 1))
        out.append(float(a + (pos - k) * (b - a)))
    return tuple(out)


def _checked_range(value_range, name) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value_range)
    except (TypeError, ValueError):
        lo = hi = math.nan
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise VolumeError(f"{name}: value_range must be two finite numbers lo < hi, got "
                          f"{value_range!r}")
    return lo, hi


def core_range(values, gap: float = OUTLIER_GAP, rounds: int = 8, *,
               extrema: tuple[float, float] | None = None) -> tuple[float, float]:
    """(lo, hi) of the values left after peeling outliers: values set apart from all the
    others by a gap more than ``gap`` times the others' spread, that are one repeated
    value (a fill value) or at most ``OUTLIER_SHARE`` of the voxels (a well-separated mode
    of a phantom is kept); from either end, or from both at once when the others lie
    between them (e.g. fill values -1e20 and 1e20); the min and max when there are none.

    Args:
      values: float, finite, any shape.
      extrema: their (min, max), when the caller has them already.
    """
    v = values if isinstance(values, np.ndarray) else np.asarray(values)  # a memmap stays
    lo, hi = _extrema(v) if extrema is None else extrema
    for _ in range(rounds):
        span = hi - lo
        if not span > 0:
            break
        top = _reduce(v, np.max, lambda x, t=lo + span / gap: x <= t, lo)  # the rest's max?
        bottom = _reduce(v, np.min, lambda x, t=hi - span / gap: x >= t, hi)  # or its min?
        if top > lo and _apart(v, top, hi, above=True, spread=top - lo, gap=gap):
            hi = top
        elif bottom < hi and _apart(v, bottom, lo, above=False, spread=hi - bottom, gap=gap):
            lo = bottom
        elif (middle := _middle(v, lo, hi, gap)) is not None:
            lo, hi = middle
        else:
            break
    return lo, hi


def _middle(v, lo: float, hi: float, gap: float) -> tuple[float, float] | None:
    """(min, max) of the values more than ``band = (hi - lo) / gap`` inside both ends, if
    the values beyond, below and above, are both set apart (:func:`_apart`), else None;
    their spread must be below ``band`` (a subsample, 32 a side, wider ends the search)."""
    band = (hi - lo) / gap
    sub = v[tuple(slice(None, None, -(-int(n) // 32)) for n in v.shape)].astype(np.float64)
    sub = sub[(sub > lo + band) & (sub < hi - band)]
    if sub.size and not np.ptp(sub) < band:
        return None
    m_lo, m_hi = hi, lo
    for x in (v[rows].astype(np.float64) for rows in _slabs(v)):
        inside = (x > lo + band) & (x < hi - band)
        m_lo = min(m_lo, float(np.min(x, where=inside, initial=hi)))
        m_hi = max(m_hi, float(np.max(x, where=inside, initial=lo)))
    spread = m_hi - m_lo
    if not 0 < spread < band:  # none inside, one value, or too wide to be set apart
        return None
    if (_apart(v, m_lo, lo, above=False, spread=spread, gap=gap)
            and _apart(v, m_hi, hi, above=True, spread=spread, gap=gap)):
        return m_lo, m_hi
    return None


def _apart(v, edge: float, end: float, *, above: bool, spread: float, gap: float) -> bool:
    """Do the values beyond ``edge`` (above it, or below) start more than ``gap`` times
    ``spread`` away from it, and are they one value (reaching ``end``) or few?"""
    def far(x):
        return x > edge if above else x < edge

    nearest = _reduce(v, np.min if above else np.max, far, end)
    if not abs(nearest - edge) > gap * spread:
        return False
    return nearest == end or _count(v, far) <= OUTLIER_SHARE * v.size


def _warn_outliers(vals, lo, hi, name) -> None:
    """Warn when a few values squeeze the others into a sliver of [0, 1]."""
    if vals.dtype == np.bool_ or vals.size < 2:
        return
    clo, chi = core_range(vals, extrema=(lo, hi))
    if (clo, chi) == (lo, hi):
        return
    vals = np.asarray(vals, np.float64)  # (a warning: a copy is fine)
    far = (vals < clo) | (vals > chi)
    shown = np.unique(vals[far])
    text = ", ".join(f"{x:.7g}" for x in shown[:3]) + (", ..." if shown.size > 3 else "")
    warnings.warn(
        f"{name}: {int(far.sum())} voxels ({text}) lie far outside the other values "
        f"({clo:.7g} .. {chi:.7g}), which they squeeze into {(chi - clo) / (hi - lo):.2g} "
        f"of the normalized range; if they are fill values give value_range=({clo:.7g}, "
        f"{chi:.7g}) (CLI: --value-range {clo:.7g},{chi:.7g}) or clip_percentile= "
        "(CLI: --clip-percentile)",
        stacklevel=4)


def default_background(norm: np.ndarray) -> float:
    """Half of Otsu's threshold of the normalized values: the "no sample" level.

    Otsu splits air from material; half of it keeps faint material (skin, thin shells)
    as samples while the large air mode stays background.
    """
    from skimage.filters import threshold_otsu

    sub = norm[:: max(1, norm.shape[0] // 64), :: max(1, norm.shape[1] // 64),
               :: max(1, norm.shape[2] // 64)]
    try:
        t = float(threshold_otsu(sub))
    except ValueError:
        t = 0.0
    return 0.5 * t
