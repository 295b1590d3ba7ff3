"""Algorithm 1 (paper Sec. 3.5.1): only the representatives are ray-cast
under a new TF; every member takes its cluster's RGB and its own alpha from Eq. 4 over its
group counts.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from pixorjax.cluster.clustering import Clustering
from pixorjax.cluster.interpolation import RIDGE, Interpolation, interpolate_rgb
from pixorjax.core.buckets import bucket, geometric
from pixorjax.core.dvr import PAD, eq4_transmittance, group_counts, num_bits
from pixorjax.core.tf import (
    REFERENCE_STEP,
    TransferFunction,
    bin_mean_alpha,
    group_ids,
    group_mean_alpha,
    opacity_correction,
    refine_edges,
    refined_ids,
)
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.samples import ForegroundSamples, make_recomposite_fn, pad_foreground


@dataclasses.dataclass(frozen=True)
class MemberSettings:
    """How Algorithm 1 gives each member its RGBA (changes how a clustering re-renders,
    not the clustering).

    Attributes:
      alpha_bins: Eq. 4 over this many equal value bins per colour group (1: the paper's
        one alpha per group; :func:`ray_alpha`).
      rgb_neighbours, rgb_regression: 1 and False copy each member's representative's RGB
        (the paper); otherwise members take the inverse-distance mean of the
        ``rgb_neighbours`` representatives nearest in feature space, corrected (with
        ``rgb_regression``) by a ridge regression of RGB on the features fitted on the
        representatives under each TF, with the relative ridge ``rgb_ridge``
        (:func:`pixorjax.cluster.interpolation.interpolation`).
    """

    alpha_bins: int = 1
    rgb_neighbours: int = 1
    rgb_regression: bool = False
    rgb_ridge: float = RIDGE

    def __post_init__(self):
        for name in ("alpha_bins", "rgb_neighbours"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if not (self.rgb_ridge > 0 and np.isfinite(self.rgb_ridge)):
            raise ValueError(f"rgb_ridge must be > 0, got {self.rgb_ridge}")

    @property
    def interpolates(self) -> bool:
        """Members' RGB interpolated (not copied from one representative)."""
        return self.rgb_neighbours > 1 or self.rgb_regression

    def key(self) -> str:
        """A short name of the settings (cache keys, labels)."""
        reg = f"_r{self.rgb_ridge:g}" if self.rgb_regression else ""
        return f"a{self.alpha_bins}_q{self.rgb_neighbours}{reg}"


@struct.dataclass
class ClusterView:
    """Everything Algorithm 1 keeps of a view between TF changes.

    Attributes:
      representatives: the cached samples of each cluster's representative ray
        (``index`` = 0..k-1, ``num_rays`` = k), [k, L].
      labels: int32, cluster of each foreground ray, [F].
      counts: int32, samples of each value bin on each foreground ray (Eq. 4's n_i; a bin
        is a colour group when ``alpha_bins`` is 1), [F, m * alpha_bins].
      index: int32, pixel of each foreground ray, [F].
      num_rays: static, R, pixels of the view.
      max_samples: static, a bound on Eq. 4's exponents: the view's largest bin count
        rounded up to 2^b - 1, at most the scene's n (fast exponentiation loops over its
        b bits, so a view whose counts stay small pays fewer squarings).
      alpha_bins: static, equal value bins per colour group of Eq. 4 (1: the paper's).
      interp: how members' RGB follow from the representatives' (:class:`Interpolation`);
        None: every member takes its representative's RGB (the paper's Algorithm 1).
      order: int32, row of cluster j's representative in ``representatives``, [k]
        (:func:`cluster_view` sorts them by length, so that each chunk of the
        re-render stops at its own longest ray); None: row j.
    """

    representatives: ForegroundSamples
    labels: jnp.ndarray
    counts: jnp.ndarray
    index: jnp.ndarray
    num_rays: int = struct.field(pytree_node=False, default=0)
    max_samples: int = struct.field(pytree_node=False, default=0)
    alpha_bins: int = struct.field(pytree_node=False, default=1)
    interp: Interpolation | None = None
    order: jnp.ndarray | None = None


def bin_counts(values, edges, alpha_bins: int = 1):
    """int32, samples of each value bin on each ray (``alpha_bins`` equal bins per colour
    group, group-major), [..., m * alpha_bins]: Eq. 4's n_i."""
    e = refine_edges(jnp.asarray(edges, jnp.float32), alpha_bins)
    bins = int(e.shape[0]) - 1
    if bins <= 16:
        return group_counts(group_ids(values, e), bins)
    # many bins: each value's bin from its group and its place in it, then one
    # histogram of (ray, bin) pairs, instead of one pass per bin
    ids = refined_ids(values, edges, alpha_bins)  # == group_ids(values, e)
    flat = ids.reshape(-1, ids.shape[-1])
    rays = flat.shape[0]
    pair = (jnp.arange(rays, dtype=jnp.int32)[:, None] * (bins + 1) + flat).reshape(-1)
    counts = jax.ops.segment_sum(jnp.ones_like(pair), pair, rays * (bins + 1))
    return counts.reshape(rays, bins + 1)[:, 1:].reshape(*ids.shape[:-1], bins)


@functools.lru_cache(maxsize=8)
def _bin_counts_fn(alpha_bins: int):
    """:func:`bin_counts`, jitted once per ``alpha_bins`` (rows padded by the caller)."""
    return jax.jit(functools.partial(bin_counts, alpha_bins=alpha_bins))


def ray_alpha(counts, tf: TransferFunction, max_samples: int, *, alpha_bins: int = 1,
              mode: str = "midrange", step: float = REFERENCE_STEP):
    """Each ray's alpha from its own bin counts by fast exponentiation (Eq. 4), float32
    [...]. With one bin per group the per-group alpha is the paper's ``mode``
    (:func:`pixorjax.core.tf.group_mean_alpha`); with ``alpha_bins`` > 1 every bin takes the
    TF's mean opacity over it (:func:`pixorjax.core.tf.bin_mean_alpha`), which tends to the
    exact Eq. 3 product as the bins narrow (value-binned Eq. 4). ``step`` (static,
    voxels) corrects the group alphas as the renderer corrects every sample's
    (:func:`pixorjax.core.tf.opacity_correction`)."""
    ga = group_mean_alpha(tf, mode) if alpha_bins == 1 else bin_mean_alpha(tf, alpha_bins)
    return 1.0 - eq4_transmittance(counts, opacity_correction(ga, step), max_samples)


def cluster_view(fg: ForegroundSamples, clustering: Clustering, edges, max_samples: int,
                 *, alpha_bins: int = 1, interp: Interpolation | None = None) -> ClusterView:
    """Pack a view for re-rendering with a clustering of its foreground rays (its Eq. 4
    counts over ``alpha_bins`` value bins per colour group; members' RGB copied from
    their representative, or interpolated by ``interp``). ``max_samples`` is the scene's
    n; the view keeps the smaller bound its own counts allow (:class:`ClusterView`)."""
    if alpha_bins < 1:
        raise ValueError(f"alpha_bins must be >= 1, got {alpha_bins}")
    rep = np.asarray(clustering.representative)
    length = np.asarray(fg.length)
    by_length = np.argsort(length[rep], kind="stable")  # representatives, shortest first
    order = np.empty(rep.size, np.int32)
    order[by_length] = np.arange(rep.size, dtype=np.int32)
    rep = rep[by_length]
    # host-side gathers and slices: eager device ops would compile for every view's shape
    reps = ForegroundSamples(values=np.asarray(fg.values)[rep], length=length[rep],
                             index=np.arange(rep.size, dtype=np.int32), num_rays=int(rep.size))
    f = int(fg.values.shape[0])
    counts = np.asarray(_bin_counts_fn(alpha_bins)(pad_foreground(fg).values,
                                                   np.asarray(edges, np.float32)))[:f]
    top = int(counts.max()) if counts.size else 0
    bound = min(int(max_samples), (1 << num_bits(top)) - 1)  # the exponents' bits only
    return ClusterView(representatives=reps, labels=clustering.labels,
                       counts=counts, index=fg.index,
                       num_rays=fg.num_rays, max_samples=bound, alpha_bins=alpha_bins,
                       interp=interp, order=order)


def _pad_rows(x, rows: int, value=0):
    x = np.asarray(x)  # on the host (no eager compile per shape)
    return np.pad(x, ((0, rows - x.shape[0]),) + ((0, 0),) * (x.ndim - 1),
                  constant_values=value)


RAYS_STEP = 8192  # pad_view's bucket for many rays


def pad_view(view: ClusterView, *, rays_step: int | None = None, clusters_step: int = 256,
             samples_step: int = 64) -> ClusterView:
    """The same view with its arrays padded to buckets (foreground rays to a multiple of
    ``rays_step``, or by default the smaller of a :func:`~pixorjax.core.buckets.geometric` size
    and a multiple of ``RAYS_STEP``: at most 25% more rows, and fewer for large views;
    clusters of ``clusters_step``, samples per ray of ``samples_step``), so
    that the jitted re-render of views of similar sizes compiles once (what a camera move
    costs before its first frame). The image is unchanged: padded rays write no pixel
    (their index lies past the view), padded representatives are empty and referenced
    by no ray."""
    reps = view.representatives
    k, width = int(reps.values.shape[0]), int(reps.values.shape[1])
    kp, wp = bucket(k, clusters_step), bucket(width, samples_step)
    vals = np.pad(np.asarray(reps.values), ((0, kp - k), (0, wp - width)),
                  constant_values=PAD)
    reps = ForegroundSamples(values=vals, length=_pad_rows(reps.length, kp),
                             index=np.arange(kp, dtype=np.int32), num_rays=kp)
    f = int(view.labels.shape[0])
    fp = (min(geometric(f), bucket(f, RAYS_STEP)) if rays_step is None
          else bucket(f, rays_step))
    interp = view.interp
    if interp is not None:
        interp = Interpolation(
            neighbours=_pad_rows(interp.neighbours, fp), weights=_pad_rows(interp.weights, fp),
            delta=None if interp.delta is None else _pad_rows(interp.delta, fp),
            solve=None if interp.solve is None else
            np.pad(np.asarray(interp.solve), ((0, 0), (0, kp - k))))
    order = None if view.order is None else np.concatenate(
        [np.asarray(view.order, np.int32), np.arange(k, kp, dtype=np.int32)])
    return view.replace(representatives=reps, labels=_pad_rows(view.labels, fp), order=order,
                        counts=_pad_rows(view.counts, fp),
                        index=_pad_rows(view.index, fp, view.num_rays), interp=interp)


# representatives per chunk of the re-render: experiments/rep_chunks.py (README, "The
# interactive loop")
REP_CHUNK = 512


@dataclasses.dataclass(frozen=True)
class ClusterRenderConfig:
    """Static settings of the cluster renderer.

    Attributes:
      render: settings of the exact compositing of the representatives.
      alpha_mode: the per-group alpha of Eq. 4 (:func:`pixorjax.core.tf.group_mean_alpha`):
        "midrange" (the paper) or "mean".
      rep_chunk: representatives composited per chunk (each chunk stops at its longest
        ray; the representatives are sorted by length).
    """

    render: RenderConfig = RenderConfig()
    alpha_mode: str = "midrange"
    rep_chunk: int = REP_CHUNK


def make_cluster_render_fns(cfg: ClusterRenderConfig = ClusterRenderConfig()):
    """Algorithm 1, jitted once per configuration. Returns three functions:

    ``render(view, tf) -> float32 RGBA [R, 4]`` (the whole re-render; with
    ``representatives=True``, ``(image, reps)`` where ``reps`` is float32 [k', 4], the
    exact RGBA of each cluster's representative, which the re-render composites anyway:
    rows past the view's k are padding),
    ``rgb(view, tf) -> float32 [F, 3]`` (representatives composited, RGB shared, or
    interpolated when the view carries an :class:`Interpolation`) and
    ``alpha(view, tf) -> float32 [F]`` (Eq. 4 with each ray's own counts), so that the
    alpha update can be timed on its own (paper Table 4).
    """
    recomposite = make_recomposite_fn(dataclasses.replace(cfg.render, chunk=cfg.rep_chunk))

    def shade(view: ClusterView, tf: TransferFunction):
        reps = recomposite(view.representatives, tf)  # exact RGBA, [k, 4]
        if view.order is not None:
            reps = reps[view.order]  # cluster order
        rep_rgb = reps[:, :3]
        if view.interp is None:
            return rep_rgb[view.labels], reps
        return interpolate_rgb(view.interp, rep_rgb), reps

    def rgb(view: ClusterView, tf: TransferFunction):
        return shade(view, tf)[0]

    def alpha(view: ClusterView, tf: TransferFunction):
        return ray_alpha(view.counts, tf, view.max_samples, alpha_bins=view.alpha_bins,
                         mode=cfg.alpha_mode, step=cfg.render.step)

    def place(view: ClusterView, rgb, alpha):
        rgba = jnp.concatenate([rgb, alpha[:, None]], axis=-1)
        # mode="drop": the rows of pad_view write no pixel
        return jnp.zeros((view.num_rays, 4), jnp.float32).at[view.index].set(rgba,
                                                                              mode="drop")

    shade, rgb, alpha, place = jax.jit(shade), jax.jit(rgb), jax.jit(alpha), jax.jit(place)

    def render(view: ClusterView, tf: TransferFunction, *, representatives: bool = False):
        # three programs, not one: XLA's CPU backend fuses the two halves into one
        # program about 1.5x slower than the two apart (48 against 31 ms at 512x512)
        colour, reps = shade(view, tf)
        image = place(view, colour, alpha(view, tf))
        return (image, reps) if representatives else image

    return render, rgb, alpha
