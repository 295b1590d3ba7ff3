"""Algorithm 1 restricted to the sampling pattern of super-resolution (paper
Sec. 3.5.3): only the representatives of the clusters that the pattern's foreground pixels
belong to are composited (:func:`make_partial_cluster_fn`); see
:mod:`!split.partial` for the pattern and its exact rays.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from pixorjax.cluster.algorithm1 import ClusterRenderConfig, ray_alpha
from pixorjax.core.tf import TransferFunction
from pixorjax.renderer.partial import lowres_pixels
from pixorjax.renderer.samples import ForegroundSamples, make_recomposite_fn

DEFAULT_CLUSTER = ClusterRenderConfig()


@struct.dataclass
class PartialClusterView:
    """What input (b) needs of a clustered view at one scale (fixed under TF changes).

    Attributes:
      representatives: cached samples of the representatives of the covered clusters
        only (``index`` = 0..c-1, ``num_rays`` = c), [c, L].
      labels: int32, covered cluster (0..c-1) of each foreground pattern pixel, [P].
      counts: int32, Eq. 4's counts of each foreground pattern pixel's ray (its value
        bins: ``alpha_bins`` per group), [P, m * alpha_bins].
      pixel: int32, low-res pixel (row-major) of each foreground pattern pixel, [P].
      height, width: static, low-res image size.
      max_samples: static, the scene's n (bounds Eq. 4's exponents).
    """

    representatives: ForegroundSamples
    labels: jnp.ndarray
    counts: jnp.ndarray
    pixel: jnp.ndarray
    height: int = struct.field(pytree_node=False, default=0)
    width: int = struct.field(pytree_node=False, default=0)
    max_samples: int = struct.field(pytree_node=False, default=0)
    alpha_bins: int = struct.field(pytree_node=False, default=1)

    @property
    def num_cast(self) -> int:
        """c, the rays composited per TF (covered clusters)."""
        return int(self.representatives.values.shape[0])


def partial_cluster_view(clustered, scale: int) -> PartialClusterView:
    """Restrict a :class:`~pixorjax.apps.clustered.ClusteredView` of the full-res view to the
    sampling pattern (host-side setup, once per view and scale): keep the foreground
    pattern pixels, the clusters they belong to and only those clusters' representatives."""
    height, width = clustered.height, clustered.width
    pix = lowres_pixels(height, width, scale)
    view = clustered.view
    fg_pixel = np.asarray(view.index, np.int64)
    row_of = np.full(height * width, -1, np.int64)
    row_of[fg_pixel] = np.arange(fg_pixel.size)
    rows = row_of[pix]
    low = np.flatnonzero(rows >= 0)  # low-res pixels whose ray meets a sample
    rows = rows[low]
    covered, local = np.unique(np.asarray(view.labels)[rows], return_inverse=True)
    reps = view.representatives
    at = covered if view.order is None else np.asarray(view.order)[covered]  # their rows
    length = np.asarray(reps.length)[at]
    keep_w = max(1, int(length.max())) if covered.size else 1
    sub = ForegroundSamples(values=jnp.asarray(np.asarray(reps.values)[at, :keep_w]),
                            length=jnp.asarray(length, jnp.int32),
                            index=jnp.arange(covered.size, dtype=jnp.int32),
                            num_rays=int(covered.size))
    return PartialClusterView(
        representatives=sub, labels=jnp.asarray(local.reshape(-1), jnp.int32),
        counts=jnp.asarray(np.asarray(view.counts)[rows], jnp.int32),
        pixel=jnp.asarray(low, jnp.int32), height=height // scale, width=width // scale,
        max_samples=view.max_samples, alpha_bins=view.alpha_bins)


def make_partial_cluster_fn(cfg: ClusterRenderConfig = DEFAULT_CLUSTER):
    """Input (b), jitted once per configuration:
    ``fn(pview: PartialClusterView, tf) -> float32 RGBA [H / s, W / s, 4]``.

    Composites only ``pview``'s representatives (the covered clusters), gives each
    foreground pattern pixel its cluster's RGB and its own Eq. 4 alpha; background 0.
    """
    recomposite = make_recomposite_fn(cfg.render)

    def fn(pv: PartialClusterView, tf: TransferFunction):
        out = jnp.zeros((pv.height * pv.width, 4), jnp.float32)
        if pv.labels.shape[0] == 0:  # static: no foreground pixel on the pattern
            return out.reshape(pv.height, pv.width, 4)
        rgb = recomposite(pv.representatives, tf)[pv.labels, :3]
        alpha = ray_alpha(pv.counts, tf, pv.max_samples, alpha_bins=pv.alpha_bins,
                          mode=cfg.alpha_mode, step=cfg.render.step)
        rgba = jnp.concatenate([rgb, alpha[:, None]], axis=-1)
        return out.at[pv.pixel].set(rgba).reshape(pv.height, pv.width, 4)

    return jax.jit(fn)


def partial_cluster(clustered, tf: TransferFunction, scale: int,
                    cfg: ClusterRenderConfig = DEFAULT_CLUSTER) -> jnp.ndarray:
    """Input (b) of one TF, float32 [H / s, W / s, 4] (convenience; for timing build
    :func:`partial_cluster_view` and :func:`make_partial_cluster_fn` once)."""
    return cached_cluster_fn(cfg)(partial_cluster_view(clustered, scale), tf)


@functools.lru_cache(maxsize=8)
def cached_cluster_fn(cfg: ClusterRenderConfig):
    return make_partial_cluster_fn(cfg)
