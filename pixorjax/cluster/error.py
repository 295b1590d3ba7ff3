"""How far Algorithm 1's image of a TF can be, and is likely to be, from the exact one,
from what the cluster view keeps between TF changes (no sample is read):

* :func:`ray_box`: a box that holds every ray's exact premultiplied RGBA, from its Eq. 4
  counts (samples per value bin) and the TF's least and greatest opacity over each bin.
  A ray whose samples all lie where the TF is transparent has the box {0}.
* :func:`farthest`: the squared distance from a value to the farthest corner of its box,
  an upper bound on its squared error.
* :func:`neighbour_spread`: how much the representatives a member's RGB is interpolated
  from disagree under the TF, an estimate of that RGB's squared error.

Arrays are "dtype, meaning, [shape]"; F foreground rays, k clusters, m colour groups,
q interpolating representatives per ray.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from pixorjax.core.tf import REFERENCE_STEP, TransferFunction, bin_opacity_bounds
from pixorjax.renderer.config import RenderConfig

LOG_FLOOR = -1e4  # log(1 - alpha) of an opaque bin: exp(-1e4) is 0, and 0 * -1e4 is 0


def ray_box(counts, tf: TransferFunction, *, step: float = REFERENCE_STEP,
            early_stop: float = 0.0):
    """Bounds on every ray's exact premultiplied RGBA (Eq. 1), float32 ``(lo, hi)``,
    [F, 4] each.

    ``counts``: int or float32 (faster: no conversion), samples of each value bin on
    each ray (Eq. 4's n_i over the bins of ``refine_edges(tf.edges, bins)``), [F, m *
    bins]. A ray's alpha ``1 - prod(1 - a_s)`` lies between the products of its bins'
    greatest and least opacities (:func:`pixorjax.core.tf.bin_opacity_bounds`) raised
    to its counts, whatever the samples' order; its RGB, a sum of weights that add up
    to its alpha times colours of the groups where it meets a non-zero opacity, lies
    between alpha times the least and alpha times the greatest of those colours, per
    channel. With ``early_stop`` > 0 the ray may stop before its last samples, so its
    alpha's lower bound is 0.
    """
    m = tf.num_groups
    nb = counts.shape[-1]
    bins = nb // m
    lo_b, hi_b = bin_opacity_bounds(tf, bins, step)
    log_t = lambda a: jnp.maximum(jnp.log1p(-jnp.minimum(a, 1.0)), LOG_FLOOR)  # noqa: E731
    # one product for all: log transmittances at the bins' greatest and least opacities,
    # and the samples of each group where the TF is not transparent
    member = jnp.repeat(jnp.eye(m, dtype=jnp.float32), bins, axis=0) * (hi_b > 0)[:, None]
    sums = counts.astype(jnp.float32) @ jnp.concatenate(
        [log_t(hi_b)[:, None], log_t(lo_b)[:, None], member], axis=1)  # [F, 2 + m]
    a_hi = -jnp.expm1(sums[:, 0])
    a_lo = jnp.zeros_like(a_hi) if early_stop > 0 else -jnp.expm1(sums[:, 1])
    seen = sums[:, 2:] > 0  # [F, m]
    c_hi, c_lo = jnp.zeros_like(sums[:, :3]), jnp.ones_like(sums[:, :3])  # [F, 3]
    for g in range(m):  # m maxima of [F, 3] (a reduction over the middle axis is slower)
        c_hi = jnp.where(seen[:, g:g + 1], jnp.maximum(c_hi, tf.colors[g]), c_hi)
        c_lo = jnp.where(seen[:, g:g + 1], jnp.minimum(c_lo, tf.colors[g]), c_lo)
    lo = jnp.concatenate([a_lo[:, None] * c_lo, a_lo[:, None]], axis=1)
    hi = jnp.concatenate([a_hi[:, None] * c_hi, a_hi[:, None]], axis=1)
    return lo, jnp.maximum(hi, lo)


def farthest(x, lo, hi):
    """float32, the squared distance from each value ``x`` to the farthest corner of its
    box [``lo``, ``hi``] (float [F, 4] each), [F]: an upper bound on ``x``'s squared error
    when the exact value lies in the box."""
    return jnp.sum(jnp.maximum((x - lo) ** 2, (x - hi) ** 2), axis=-1)


def neighbour_spread(neighbours, weights, rep_rgb, rgb):
    """float32, the weighted mean squared distance of each ray's interpolating
    representatives' exact RGB from the ray's RGB, [F]: ``sum_j w_ij |Y[n_ij] - rgb_i|^2``.

    ``neighbours``: int32, cluster ids [F, q]; ``weights``: float32, [F, q], rows summing
    to 1 (:class:`pixorjax.cluster.interpolation.Interpolation`'s; a member that copies
    its representative has q = 1 and spread 0); ``rep_rgb``: float32, each cluster's
    representative's exact premultiplied RGB under the TF, [k, 3]; ``rgb``: float32, the
    rays' RGB in the cluster image, [F, 3]. Where the representatives around a ray agree
    its interpolated colour is likely right; where they differ, the ray's own colour may
    be any of theirs."""
    d = rep_rgb[neighbours] - rgb[:, None, :]  # [F, q, 3]
    return jnp.sum(weights * jnp.sum(d * d, axis=-1), axis=-1)


def make_error_fns(cfg: RenderConfig = RenderConfig()):
    """Jitted, for the renderer settings ``cfg`` (its step and early stop):

    ``box(counts [F, m * bins], tf, approx [F, 4]) -> (clipped [F, 4], bound [F],
    alpha_width [F])``: ``approx`` clipped to :func:`ray_box` (never farther from the
    exact value, per channel), its :func:`farthest` bound, and the width of the alpha
    bounds; ``spread(neighbours, weights, rep_rgb, rgb) -> [F]``: :func:`neighbour_spread`.
    """

    def box(counts, tf: TransferFunction, approx):
        lo, hi = ray_box(counts, tf, step=cfg.step, early_stop=cfg.early_stop)
        clipped = jnp.clip(approx, lo, hi)
        return clipped, farthest(clipped, lo, hi), hi[:, 3] - lo[:, 3]

    return jax.jit(box), jax.jit(neighbour_spread)
