"""Families of transfer functions for training, tests and evaluation (paper Sec. 4.1).

* :func:`random_tf`: the paper's random TFs: uniform colours, a random opacity range
  [a, b] per group and K random control points inside it (what PixOrNet trains on and
  the tables are evaluated under);
* :func:`gaussian_tf`: an opacity that is a sum of Gaussians (Kniss et al. 2003, the
  paper's ref. [14]) sampled at the knots of every group, and :func:`random_gaussian_tf`,
  one of narrow random peaks (isosurface-like images);
* :data:`TF_FAMILIES` and :func:`family_tf`: the families by name ("random",
  "gaussian"), as the evaluation and the metric's teacher TFs take them.

Every TF is a :class:`~pixorjax.core.tf.TransferFunction` over the edges of a given
:class:`~pixorjax.core.tf.Palette`; the same key gives the same TF.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from pixorjax.core.tf import Palette, TransferFunction, make_tf


def random_tf(key: jax.Array, palette: Palette, *, control_points: int = 4,
              alpha_max: float = 1.0, spread: float = 1.0) -> TransferFunction:
    """A random TF for training, tests and evaluation (paper Sec. 4.1).

    Colours are uniform in [0, 1]^3; each group draws a range [a, b] uniformly in
    [0, alpha_max] (sorted); the opacity shape inside a group is K random control points.

    Args:
      key: a ``jax.random.key``; the same key gives the same TF.
      palette: the colour-group partition (its colours are replaced).
      control_points: K, control points per group (>= 2).
      alpha_max: upper bound of every group's opacity range, in (0, 1].
      spread: in [0, 1], shrinks each range [a, b] about its midpoint: 1 keeps it, 0
        makes every group's opacity constant (the within-group variation that a
        pattern of group ids cannot see; the stability sweep of ray classification).
        The same key gives the same midpoints and shapes for every spread.
    """
    if control_points < 2:
        raise ValueError(f"control_points must be >= 2, got {control_points}")
    if not 0 < alpha_max <= 1:
        raise ValueError(f"alpha_max must be in (0, 1], got {alpha_max}")
    if not 0 <= spread <= 1:
        raise ValueError(f"spread must be in [0, 1], got {spread}")
    m = palette.num_groups
    kc, ka, kk = jax.random.split(key, 3)
    colors = jax.random.uniform(kc, (m, 3))
    ab = jnp.sort(jax.random.uniform(ka, (m, 2), maxval=alpha_max), axis=-1)
    if spread != 1.0:
        mid = ab.mean(-1, keepdims=True)
        ab = mid + spread * (ab - mid)
    control = jax.random.uniform(kk, (m, control_points))
    return TransferFunction(edges=jnp.asarray(palette.edges, jnp.float32), colors=colors,
                            alpha_range=ab, control=control)


def gaussian_tf(palette: Palette, centers, widths, peaks, *, control_points: int = 16
                ) -> TransferFunction:
    """A TF whose opacity is a sum of Gaussians (Kniss et al. 2003, the paper's ref. [14]).

    The opacity ``sum_k peaks_k * exp(-(v - centers_k)^2 / (2 widths_k^2))`` (clipped to
    [0, 1]) is sampled at ``control_points`` knots per group; each group's [a, b] is the
    min and max over its knots, so the piecewise-linear TF interpolates the Gaussians.

    Args:
      centers, widths, peaks: float, one per Gaussian in normalized value units, [G].
    """
    c, w, p = (np.atleast_1d(np.asarray(x, np.float64)) for x in (centers, widths, peaks))
    if not (c.shape == w.shape == p.shape) or np.any(w <= 0):
        raise ValueError("centers, widths and peaks need equal lengths and widths > 0")
    e = np.asarray(palette.edges, np.float64)
    u = np.linspace(0.0, 1.0, control_points)
    v = e[:-1, None] + (e[1:] - e[:-1])[:, None] * u[None, :]  # [m, K]
    op = np.clip((p * np.exp(-0.5 * ((v[..., None] - c) / w) ** 2)).sum(-1), 0.0, 1.0)
    lo, hi = op.min(-1), op.max(-1)
    span = np.where(hi > lo, hi - lo, 1.0)
    control = np.where((hi > lo)[:, None], (op - lo[:, None]) / span[:, None], 0.0)
    return make_tf(palette, np.stack([lo, hi], -1), control)


def random_gaussian_tf(key: jax.Array, palette: Palette, *, peaks: tuple[int, int] = (1, 3),
                       width: tuple[float, float] = (0.01, 0.03), alpha_max: float = 1.0,
                       control_points: int = 32) -> TransferFunction:
    """A random TF of narrow opacity peaks (:func:`gaussian_tf`): a TF family that fixed
    probe TFs of :func:`random_tf` do not resemble (isosurface-like images).

    ``peaks`` (inclusive range) Gaussians with centres uniform over the palette's value
    range [edges[0], edges[-1]], standard deviations uniform in ``width`` (normalized
    value units), heights uniform in [0.2, 1] * ``alpha_max``; colours uniform in
    [0, 1]^3 per group. The same key gives the same TF.
    """
    lo_p, hi_p = peaks
    if not 1 <= lo_p <= hi_p:
        raise ValueError(f"peaks must be a range (lo, hi) with 1 <= lo <= hi, got {peaks}")
    if not 0 < width[0] <= width[1]:
        raise ValueError(f"width must be a range (lo, hi) with 0 < lo <= hi, got {width}")
    if not 0 < alpha_max <= 1:
        raise ValueError(f"alpha_max must be in (0, 1], got {alpha_max}")
    kn, kc, kw, kh, kcol = jax.random.split(key, 5)
    e = np.asarray(palette.edges, np.float64)
    count = int(jax.random.randint(kn, (), lo_p, hi_p + 1))
    centers = e[0] + (e[-1] - e[0]) * np.asarray(jax.random.uniform(kc, (count,)))
    widths = width[0] + (width[1] - width[0]) * np.asarray(jax.random.uniform(kw, (count,)))
    heights = alpha_max * (0.2 + 0.8 * np.asarray(jax.random.uniform(kh, (count,))))
    tf = gaussian_tf(palette, centers, widths, heights, control_points=control_points)
    return tf.with_colors(jax.random.uniform(kcol, (palette.num_groups, 3)))


def _random_family(key, palette, *, alpha_max=1.0, spread=1.0):
    return random_tf(key, palette, alpha_max=alpha_max, spread=spread)


def _gaussian_family(key, palette, *, alpha_max=1.0, spread=1.0):
    del spread  # a peak has no within-group range to shrink
    return random_gaussian_tf(key, palette, alpha_max=alpha_max)


# TF families of the evaluation: name -> fn(key, palette, *, alpha_max, spread) -> TF
TF_FAMILIES = {"random": _random_family, "gaussian": _gaussian_family}


def family_tf(family: str, key: jax.Array, palette: Palette, *, alpha_max: float = 1.0,
              spread: float = 1.0) -> TransferFunction:
    """A TF of a named family (:data:`TF_FAMILIES`: "random" is :func:`random_tf`,
    "gaussian" is :func:`random_gaussian_tf`); ValueError for an unknown family."""
    if family not in TF_FAMILIES:
        raise ValueError(f"unknown TF family {family!r}; known: {', '.join(TF_FAMILIES)}")
    return TF_FAMILIES[family](key, palette, alpha_max=alpha_max, spread=spread)
