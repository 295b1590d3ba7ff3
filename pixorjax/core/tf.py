"""Transfer functions built on a palette of colour groups (paper Sec. 3.1, 4.1).

A palette partitions the normalized value range into m intervals (the colour groups).
Values below the first interval are "no sample" (group id 0, alpha 0). Each group owns
an RGB colour and an opacity mapping inside its interval: K piecewise-linear control
points (uniformly spaced over the interval, values in [0, 1]) scaled into the group's
alpha range [a, b]:

    alpha(v) = a_g + (b_g - a_g) * pl_g((v - e_{g-1}) / (e_g - e_{g-1}))

Random and Gaussian TFs, and the TF families of the evaluation, are in
:mod:`pixorjax.core.tf_families`. Arrays are "dtype, meaning, [shape]"; m groups, K
control points per group.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from flax import struct

from pixorjax.core import limits


@struct.dataclass
class Palette:
    """A colour-group partition and its colours.

    Attributes:
      edges: float32, increasing interval edges in [0, 1]; group g (1-based) owns
        [edges[g-1], edges[g]) (the last one closed), [m + 1].
      colors: float32, RGB in [0, 1] per group, [m, 3].
    """

    edges: jnp.ndarray
    colors: jnp.ndarray

    @property
    def num_groups(self) -> int:
        return int(self.colors.shape[-2])


@struct.dataclass
class TransferFunction:
    """Colour-group transfer function (a pytree: every field is differentiable).

    Attributes:
      edges: float32, group partition, [m + 1] (see :class:`Palette`).
      colors: float32, RGB per group, [m, 3].
      alpha_range: float32, per-group opacity bounds (a, b) with a, b in [0, 1], [m, 2].
      control: float32, opacity shape inside each group, values in [0, 1], [m, K], K >= 2.
    """

    edges: jnp.ndarray
    colors: jnp.ndarray
    alpha_range: jnp.ndarray
    control: jnp.ndarray

    @property
    def num_groups(self) -> int:
        return int(self.colors.shape[-2])

    @property
    def palette(self) -> Palette:
        return Palette(edges=self.edges, colors=self.colors)

    def with_colors(self, colors) -> TransferFunction:
        return self.replace(colors=jnp.asarray(colors, jnp.float32))


def _ramp_colors(m: int) -> np.ndarray:
    """m distinct colours along a perceptual-ish ramp (dark blue -> teal -> yellow -> red)."""
    stops = np.array([[0.18, 0.20, 0.55], [0.15, 0.55, 0.65], [0.35, 0.75, 0.35],
                      [0.95, 0.85, 0.25], [0.90, 0.35, 0.20], [0.95, 0.95, 0.95]])
    t = np.linspace(0.0, 1.0, m) * (len(stops) - 1)
    i = np.minimum(np.floor(t).astype(int), len(stops) - 2)
    f = (t - i)[:, None]
    return stops[i] * (1 - f) + stops[i + 1] * f


def validate_edges(edges, *, what: str = "edges") -> np.ndarray:
    """Check a partition: >= 2 finite, strictly increasing values in [0, 1]."""
    e = np.asarray(edges, dtype=np.float64)
    if e.ndim != 1 or e.size < 2:
        raise ValueError(f"{what}: need a 1-D list of at least 2 edges, got shape {e.shape}")
    if not np.all(np.isfinite(e)) or e.min() < 0 or e.max() > 1:
        raise ValueError(f"{what}: edges must be finite and within [0, 1], got {e.tolist()}")
    if not np.all(np.diff(e) > 0):
        raise ValueError(f"{what}: edges must be strictly increasing, got {e.tolist()}")
    return e


def default_palette(volume, groups: int | None = None) -> Palette:
    """The default palette of a volume.

    Uses the volume's suggested ``palette_edges`` (procedural scenes carry one) when
    ``groups`` is None or matches it; otherwise splits the values above the volume's
    ``background`` level into ``groups`` intervals holding equal numbers of voxels
    (quantiles), so that every group is populated. ``groups`` must be an integer in
    [1, :data:`pixorjax.core.limits.MAX_GROUPS`] (ValueError otherwise, before any work).
    """
    if groups is not None:
        groups = limits.check_int(groups, "groups", 1, limits.MAX_GROUPS)
    suggested = getattr(volume, "palette_edges", None)
    if suggested is not None and (groups is None or groups == len(suggested) - 1):
        edges = validate_edges(suggested, what=f"{volume.name} palette_edges")
    else:
        m = 9 if groups is None else groups
        edges = quantile_edges(np.asarray(volume.values), volume.background, m)
    m = len(edges) - 1
    return Palette(edges=jnp.asarray(edges, jnp.float32),
                   colors=jnp.asarray(_ramp_colors(m), jnp.float32))


def refine_edges(edges, factor: int):
    """Split every group interval into ``factor`` equal sub-intervals.

    Args:
      edges: float32, a partition, [m + 1].
      factor: static int >= 1.

    Returns:
      float32, the refined partition, [m * factor + 1]: refined group j (1-based) lies
      inside group ``(j - 1) // factor + 1`` and every original edge is kept.
    """
    e = jnp.asarray(edges, jnp.float32)
    t = jnp.arange(factor, dtype=jnp.float32) / factor
    inner = e[:-1, None] + (e[1:] - e[:-1])[:, None] * t[None, :]
    return jnp.concatenate([inner.reshape(-1), e[-1:]])


def refine_palette(palette: Palette, factor: int) -> Palette:
    """A palette whose groups split each of ``palette``'s into ``factor`` equal parts
    (each part keeps its parent's colour). Patterns over it carry where a sample's value
    lies inside its colour group: the value-aware patterns of ray classification."""
    if int(factor) != factor or factor < 1:
        raise ValueError(f"refine factor must be an integer >= 1, got {factor}")
    factor = int(factor)
    return Palette(edges=refine_edges(palette.edges, factor),
                   colors=jnp.repeat(jnp.asarray(palette.colors, jnp.float32), factor, axis=0))


def quantile_edges(data: np.ndarray, background: float, m: int) -> np.ndarray:
    """m intervals over (background, 1] holding equal voxel counts, [m + 1]."""
    fg = data[data >= background]
    if fg.size == 0:
        raise ValueError(f"no voxel is at or above the background level {background:g}")
    q = np.quantile(fg, np.linspace(0, 1, m + 1))
    q[0], q[-1] = background, 1.0
    # Ties (e.g. a flat region) would give empty groups: enforce a minimal spread.
    for i in range(1, m + 1):
        q[i] = max(q[i], q[i - 1] + 1e-4)
    if q[-1] > 1.0:  # squeeze back into [background, 1]
        q = background + (q - background) * (1.0 - background) / (q[-1] - background)
    return q


def make_tf(palette: Palette, alpha_range=None, control=None, *, control_points: int = 2
            ) -> TransferFunction:
    """A TF from a palette; default a linear ramp from a=0.05 to b=0.5 in every group."""
    m = palette.num_groups
    if alpha_range is None:
        alpha_range = np.tile([0.05, 0.5], (m, 1))
    if control is None:
        control = np.tile(np.linspace(0.0, 1.0, control_points), (m, 1))
    tf = TransferFunction(
        edges=jnp.asarray(palette.edges, jnp.float32),
        colors=jnp.asarray(palette.colors, jnp.float32),
        alpha_range=jnp.asarray(alpha_range, jnp.float32),
        control=jnp.asarray(control, jnp.float32),
    )
    check_tf(tf)
    return tf


def group_tf(base, colors=None, opacities=None) -> TransferFunction:
    """A TF set group by group (what the TF explorer's colour and opacity controls give).

    Args:
      base: a :class:`Palette` (its edges and colours, with :func:`make_tf`'s default
        opacities) or a :class:`TransferFunction` (everything not replaced is kept).
      colors: RGB per group, float in [0, 1], [m, 3]; or m colour strings that matplotlib
        reads (``"#1f77b4"``, ``"tab:red"``, as an ipywidgets ColorPicker gives); None
        keeps ``base``'s.
      opacities: float in [0, 1] per group: [m], a constant opacity inside each group;
        or [m, 2], each group's opacity range (a, b), the base's opacity shape inside the
        group kept (a linear ramp from a to b for a Palette); None keeps ``base``'s.

    Returns:
      a validated TransferFunction with ``base``'s edges.

    Raises ValueError, naming the argument, for a wrong shape, an unreadable colour or a
    value outside [0, 1].
    """
    if isinstance(base, Palette):
        tf = make_tf(base)
    elif isinstance(base, TransferFunction):
        check_tf(base, what="base")
        tf = base
    else:
        raise ValueError(f"base must be a Palette or a TransferFunction, got {type(base).__name__}")
    m = tf.num_groups
    if colors is not None:
        if len(colors) and all(isinstance(c, str) for c in colors):
            from matplotlib.colors import to_rgb

            try:
                colors = [to_rgb(c) for c in colors]
            except ValueError as err:
                raise ValueError(f"colors: {err}") from None
        c = np.asarray(colors, np.float64)
        if c.shape != (m, 3):
            raise ValueError(f"colors: need RGB for each of the {m} groups, shape [{m}, 3], "
                             f"got shape {c.shape}")
        if not np.all(np.isfinite(c)) or c.min() < 0 or c.max() > 1:
            raise ValueError("colors: values must be finite and within [0, 1]")
        tf = tf.replace(colors=jnp.asarray(c, jnp.float32))
    if opacities is not None:
        o = np.asarray(opacities, np.float64)
        if o.shape == (m,):
            o = np.stack([o, o], axis=-1)
        elif o.shape != (m, 2):
            raise ValueError(f"opacities: need one opacity per group [{m}] or a range per "
                             f"group [{m}, 2], got shape {o.shape}")
        if not np.all(np.isfinite(o)) or o.min() < 0 or o.max() > 1:
            raise ValueError("opacities: values must be finite and within [0, 1]")
        tf = tf.replace(alpha_range=jnp.asarray(o, jnp.float32))
    return tf


def check_tf(tf: TransferFunction, *, what: str = "transfer function") -> None:
    """Validate shapes and ranges (host-side; call outside jit)."""
    m = tf.colors.shape[0] if tf.colors.ndim == 2 else -1
    validate_edges(np.asarray(tf.edges), what=f"{what} edges")
    if tf.colors.ndim != 2 or tf.colors.shape[1] != 3:
        raise ValueError(f"{what}: colors must have shape [m, 3], got {tf.colors.shape}")
    if tf.edges.shape != (m + 1,):
        raise ValueError(f"{what}: {m} colours need {m + 1} edges, got {tf.edges.shape[0]}")
    if tf.alpha_range.shape != (m, 2):
        raise ValueError(f"{what}: alpha_range must have shape [{m}, 2], "
                         f"got {tf.alpha_range.shape}")
    if tf.control.ndim != 2 or tf.control.shape[0] != m or tf.control.shape[1] < 2:
        raise ValueError(f"{what}: control must have shape [{m}, K>=2], got {tf.control.shape}")
    for name, arr in (("colors", tf.colors), ("alpha_range", tf.alpha_range),
                      ("control", tf.control)):
        a = np.asarray(arr)
        if not np.all(np.isfinite(a)) or a.min() < 0 or a.max() > 1:
            raise ValueError(f"{what}: {name} must be finite and within [0, 1]")


def group_ids(values, edges):
    """Colour-group id of each value: int32 in 0..m (0 below ``edges[0]``, "no sample"),
    [...], for float32 values [...] and edges [m + 1] (the pattern of Sec. 3.2)."""
    return jnp.sum(values[..., None] >= edges[:-1], axis=-1).astype(jnp.int32)


def refined_ids(values, edges, factor: int):
    """Refined-group id of each value over :func:`refine_edges` ``(edges, factor)``, int32
    in 0..m * factor (0 below ``edges[0]``), [...]: ``searchsorted(refined[:-1], values,
    side="right")`` found from the colour group (m compares) and the position inside it
    (one division, then one check against each neighbouring refined edge, so that a
    value on an edge lands where the search puts it), instead of a search over
    m * factor edges."""
    e = jnp.asarray(edges, jnp.float32)
    fine = refine_edges(e, factor)
    g = group_ids(values, e)  # 0..m
    lo, hi = e[jnp.maximum(g - 1, 0)], e[jnp.maximum(g, 1)]
    t = (values - lo) / jnp.maximum(hi - lo, jnp.finfo(jnp.float32).tiny) * factor
    j = jnp.clip(jnp.floor(jnp.where(g > 0, t, 0.0)), 0, factor - 1).astype(jnp.int32)
    base = jnp.maximum(g - 1, 0) * factor
    j = j - ((j > 0) & (values < fine[base + j])).astype(jnp.int32)
    j = j + ((j < factor - 1) & (values >= fine[base + j + 1])).astype(jnp.int32)
    return jnp.where(g > 0, base + j + 1, 0).astype(jnp.int32)


REFERENCE_STEP = 1.0  # voxels: the step at which a TF's opacities are per sample


def opacity_correction(alpha, step: float):
    """Opacities of a TF defined per ``REFERENCE_STEP`` taken at spacing ``step`` (static,
    voxels): ``1 - (1 - alpha) ** (step / REFERENCE_STEP)``, so that the opacity of a
    slab does not depend on the step (the standard correction). ``alpha`` itself at the
    reference step (no arithmetic: images at step 1 are unchanged bit for bit)."""
    if float(step) == REFERENCE_STEP:
        return alpha
    e = float(step) / REFERENCE_STEP
    opaque = alpha >= 1.0
    safe = jnp.where(opaque, 0.0, alpha)  # (the gradient stays finite at alpha 1)
    return jnp.where(opaque, 1.0, -jnp.expm1(e * jnp.log1p(-safe)))  # accurate for small


def classify(values, tf: TransferFunction, step: float = REFERENCE_STEP):
    """Colour-group id and opacity of each sample.

    Args:
      values: float32, normalized sample values (anything < edges[0], e.g. the -1 padding
        sentinel, is "no sample"), [...].
      tf: the transfer function.
      step: static, the sample spacing in voxels: the opacities are corrected to it
        (:func:`opacity_correction`; none at the reference step of 1 voxel).

    Returns:
      ids: int32, group id in 0..m (0 = no sample), [...].
      alpha: float32, opacity in [0, 1] (0 where id is 0), [...].

    The group parameters come from small-table gathers. (A chain of m selects is faster
    on CPU for whole [R, n] arrays but slower inside the renderer's marching loop, which
    is what matters; timed on the CPU, no script kept.)
    """
    ids = group_ids(values, tf.edges)
    alpha = jnp.where(ids > 0, opacity_correction(_opacity(values, ids, tf), step), 0.0)
    return ids, alpha


def sample_colors(ids, colors):
    """RGB of each sample's group (black for id 0), float32 [..., 3].

    Args:
      ids: int32, group ids 0..m, [...].
      colors: float32, group colours, [m, 3].
    """
    table = jnp.concatenate([jnp.zeros((1, 3), jnp.float32), colors], axis=0)
    return table[ids]


def opacity_bounds(tf: TransferFunction):
    """Per-group min and max opacity over the group's interval, float32 [m] each."""
    a, b = tf.alpha_range[:, 0], tf.alpha_range[:, 1]
    cmin, cmax = tf.control.min(-1), tf.control.max(-1)
    x1 = a + (b - a) * cmin
    x2 = a + (b - a) * cmax
    return jnp.minimum(x1, x2), jnp.maximum(x1, x2)


def bin_opacity_bounds(tf: TransferFunction, bins: int, step: float = REFERENCE_STEP):
    """The least and the greatest opacity over each of ``bins`` equal value bins of every
    group (the bins of :func:`refine_edges`, group-major), corrected to ``step``, float32
    [m * bins] each: exact, as the opacity is linear between control points, so its
    extremes over a bin are at the bin's ends or at a control point inside it. Every
    sample whose value lies in a bin has an opacity within its bin's bounds (to float
    rounding), whatever the ray: what bounds the exact alpha of a ray from its Eq. 4
    counts alone."""
    m, k = tf.num_groups, tf.control.shape[-1]
    fine = refine_edges(tf.edges, bins)
    lo_v, hi_v = fine[:-1, None], fine[1:, None]  # [m * bins, 1]
    g = jnp.repeat(jnp.arange(m), bins)
    knots = tf.edges[g][:, None] + (tf.edges[g + 1] - tf.edges[g])[:, None] * (
        jnp.arange(k, dtype=jnp.float32) / (k - 1))[None, :]
    where = jnp.concatenate([lo_v, hi_v, jnp.clip(knots, lo_v, hi_v)], axis=1)  # [., K + 2]
    op = _opacity(where, jnp.broadcast_to((g + 1)[:, None], where.shape), tf)
    return (opacity_correction(jnp.min(op, axis=1), step),
            opacity_correction(jnp.max(op, axis=1), step))


def group_mean_alpha(tf: TransferFunction, mode: str = "midrange"):
    """The per-group alpha used by Eq. 4, float32 [m].

    Modes:
      "midrange": (min + max) / 2 of the group's opacity, as the paper suggests (Sec. 3.5.1).
      "mean": the average of the piecewise-linear opacity over the interval (exact for
        values spread uniformly inside the group).
    """
    if mode == "midrange":
        lo, hi = opacity_bounds(tf)
        return 0.5 * (lo + hi)
    if mode == "mean":
        c = tf.control
        trap = (0.5 * (c[:, :-1] + c[:, 1:])).mean(-1)
        a, b = tf.alpha_range[:, 0], tf.alpha_range[:, 1]
        return a + (b - a) * trap
    raise ValueError(f"mode must be 'midrange' or 'mean', got {mode!r}")


def bin_mean_alpha(tf: TransferFunction, bins: int, points: int = 16):
    """The mean opacity of each of ``bins`` equal value bins of every group, float32
    [m * bins] (group-major: group 1's bins first), by the midpoint rule with ``points``
    values per bin. The alpha of value-binned Eq. 4: with ``bins`` = 1 it is
    :func:`group_mean_alpha` "mean" up to the quadrature."""
    m = tf.num_groups
    e = refine_edges(tf.edges, bins)
    u = (jnp.arange(points, dtype=jnp.float32) + 0.5) / points
    v = e[:-1, None] + (e[1:] - e[:-1])[:, None] * u[None, :]  # [m * bins, points]
    g = jnp.repeat(jnp.arange(1, m + 1), bins)[:, None]  # each bin's group, exactly
    return jnp.mean(_opacity(v, jnp.broadcast_to(g, v.shape), tf), axis=-1)


RAMP_MAX_CONTROL = 16  # K up to which _opacity sums ramps (experiments/classify_sweep.py)


def _opacity(values, ids, tf: TransferFunction):
    """The opacity of ``values`` taken as samples of the groups ``ids`` (1..m): ``a + (b -
    a) * c(pos)`` with ``c`` the group's control points linearly interpolated at ``pos`` =
    the value's place in its group, in [0, K - 1]."""
    m, k = tf.colors.shape[-2], tf.control.shape[-1]
    g = jnp.clip(ids - 1, 0, m - 1)
    if k <= RAMP_MAX_CONTROL:
        return _opacity_ramps(values, g, tf)
    lo, hi = tf.edges[g], tf.edges[g + 1]
    pos = jnp.clip((values - lo) / (hi - lo), 0.0, 1.0) * (k - 1)
    j = jnp.clip(jnp.floor(pos).astype(jnp.int32), 0, k - 2)
    flat = tf.control.reshape(-1)
    c0, c1 = flat[g * k + j], flat[g * k + j + 1]
    a, b = tf.alpha_range[g, 0], tf.alpha_range[g, 1]
    return a + (b - a) * (c0 + (c1 - c0) * (pos - j))


def _opacity_ramps(values, g, tf: TransferFunction):
    """:func:`_opacity` as a sum of K - 1 clipped ramps, ``c(pos) = c_0 + sum_i (c_(i+1) -
    c_i) clip(pos - i, 0, 1)``, over one gather of a [m, K + 2] per-group row (offset,
    scale, base, K - 1 slopes) per value. The same function as the segment lookup (to
    float rounding), 1.2 to 2.7x faster on XLA CPU up to K = 16 and slower from 24
    (experiments/classify_sweep.py): a gather at an index computed from the value's
    position (the segment) costs far more than one at its group's index."""
    k = tf.control.shape[-1]
    lo, hi = tf.edges[:-1], tf.edges[1:]
    a, b = tf.alpha_range[:, 0:1], tf.alpha_range[:, 1:2]
    c = tf.control
    rows = jnp.concatenate([lo[:, None], ((k - 1) / (hi - lo))[:, None],
                            a + (b - a) * c[:, :1], (b - a) * (c[:, 1:] - c[:, :-1])], axis=-1)
    row = rows[g]  # [..., K + 2]
    pos = (values - row[..., 0]) * row[..., 1]
    alpha = row[..., 2]
    for i in range(k - 1):
        alpha = alpha + row[..., 3 + i] * jnp.clip(pos - i, 0.0, 1.0)
    return alpha
