"""The volume type: normalized float32 samples placed in the [-1, 1]^3 box.

Conventions (used by every module):
- ``data`` is indexed ``[z, y, x]`` (numpy order of a file whose x varies fastest).
- World coordinates are ``(x, y, z)``. The volume's longest physical side spans [-1, 1]
  (paper Sec. 4.1); the other sides keep the aspect ratio and are centred.
- Voxel *centres* sit on the box corners and grid points: index 0 maps to ``box_min`` and
  index ``N - 1`` to ``box_max`` along each axis (node-centred sampling).
"""

from __future__ import annotations

import math
import warnings

import jax.numpy as jnp
import numpy as np
from flax import struct


class VolumeError(ValueError):
    """A volume (file or array) that cannot be used, with a message naming it."""


@struct.dataclass
class Volume:
    """A scalar volume ready for rendering.

    Attributes:
      data: float32, values normalized to [0, 1], [Z, Y, X].
      spacing: static, physical voxel spacing (sx, sy, sz).
      value_range: static, (min, max) of the original values, so that
        ``original = min + data * (max - min)``.
      dtype: static, name of the original dtype (``"uint8"``, ``"float32"``, ...).
      name: static, where it came from (a path or ``scene:NAME``).
      background: static, normalized value below which a sample is "no sample"
        (group id 0); the lower edge of the default palette partition.
      palette_edges: static, a suggested partition of [0, 1] into colour groups
        (m + 1 increasing edges, the first equal to ``background``), or None.
    """

    data: jnp.ndarray
    spacing: tuple[float, float, float] = struct.field(pytree_node=False, default=(1.0, 1.0, 1.0))
    value_range: tuple[float, float] = struct.field(pytree_node=False, default=(0.0, 1.0))
    dtype: str = struct.field(pytree_node=False, default="float32")
    name: str = struct.field(pytree_node=False, default="array")
    background: float = struct.field(pytree_node=False, default=0.0)
    palette_edges: tuple[float, ...] | None = struct.field(pytree_node=False, default=None)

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
        chord of length L holds ``floor(L / dt) + 1`` samples.
        """
        if not (step > 0 and math.isfinite(step)):
            raise ValueError(f"step must be a positive number of voxel units, got {step!r}")
        dt = step * self.voxel_size
        return int(math.floor(self.diagonal / dt * (1 + 1e-6))) + 1

    def original_values(self) -> jnp.ndarray:
        """float32, the data in the original value range, [Z, Y, X]."""
        lo, hi = self.value_range
        return lo + self.data * (hi - lo)


def volume_from_array(
    array,
    *,
    spacing=(1.0, 1.0, 1.0),
    name: str = "array",
    background: float | None = None,
    palette_edges=None,
    value_range=None,
) -> Volume:
    """Build a :class:`Volume` from a numpy array indexed [Z, Y, X].

    Args:
      array: numeric, raw values, [Z, Y, X].
      spacing: float, physical voxel spacing (sx, sy, sz), each > 0.
      name: str, used in error messages and metadata.
      background: float, normalized "no sample" threshold; None picks half of Otsu's
        threshold of the normalized data (air/tissue split, kept on the air side so that
        faint structures still count as samples).
      palette_edges: optional suggested partition (see :class:`Volume`).
      value_range: (lo, hi) used for normalization; default the finite min and max.

    Non-finite values (NaN, +-Inf) are replaced by the lowest finite value ("no sample")
    with a warning. A constant volume, a non-3-D array or an empty one is refused.
    """
    arr = np.asarray(array)
    if arr.ndim != 3:
        raise VolumeError(f"{name}: expected a 3-D volume, got {arr.ndim} dimensions {arr.shape}")
    if arr.size == 0:
        raise VolumeError(f"{name}: the volume is empty (shape {arr.shape})")
    if min(arr.shape) < 2:
        raise VolumeError(f"{name}: every side needs at least 2 voxels, got shape {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
        raise VolumeError(f"{name}: unsupported data type {arr.dtype}")
    spacing = tuple(float(s) for s in spacing)
    if len(spacing) != 3 or not all(s > 0 and math.isfinite(s) for s in spacing):
        raise VolumeError(f"{name}: spacing must be three positive numbers, got {spacing}")
    orig_dtype = str(arr.dtype)
    work = arr.astype(np.float64)
    finite = np.isfinite(work)
    if not finite.all():
        if not finite.any():
            raise VolumeError(f"{name}: every value is NaN or infinite")
        bad = int((~finite).sum())
        warnings.warn(
            f"{name}: {bad} non-finite values (NaN/Inf) replaced by the minimum finite value "
            "(treated as 'no sample')",
            stacklevel=2,
        )
        work = np.where(finite, work, work[finite].min())
    if value_range is None:
        lo, hi = float(work.min()), float(work.max())
    else:
        lo, hi = (float(v) for v in value_range)
    if not hi > lo:
        raise VolumeError(
            f"{name}: the volume is constant (every value is {lo:g}); nothing to render"
        )
    norm = np.clip((work - lo) / (hi - lo), 0.0, 1.0).astype(np.float32)
    if background is None:
        background = default_background(norm)
    if palette_edges is not None:
        palette_edges = tuple(float(e) for e in palette_edges)
    return Volume(
        data=jnp.asarray(norm),
        spacing=spacing,
        value_range=(lo, hi),
        dtype=orig_dtype,
        name=name,
        background=float(background),
        palette_edges=palette_edges,
    )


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
