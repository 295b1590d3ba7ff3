"""Ray classification and the cluster renderer (paper Sec. 3.5.1, Algorithm 1).

A view's foreground rays (:class:`~pixorjax.renderer.ForegroundSamples`) are described by
feature vectors (the PixOrNet latent, or a baseline's features) and grouped with k-means;
each cluster's *representative* is its member nearest to the centroid. Under a new TF
only the representatives are composited exactly from their cached samples, every member
takes its representative's RGB, and every ray gets its own alpha from Eq. 4 with its own
group counts (background rays stay transparent).

Pipeline layer: scikit-learn does the clustering on the host; the re-render is one jitted
function per configuration.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct

from pixorjax.buckets import bucket, geometric
from pixorjax.dvr import PAD, eq4_transmittance, group_counts, num_bits
from pixorjax.kmeans import (
    K_BUCKET,
    KMeansConfig,
    centre_graph,
    kmeans,
    make_nearest_k_fn,
    nearest_k_candidates,
)
from pixorjax.renderer import (
    ForegroundSamples,
    RenderConfig,
    make_recomposite_fn,
    map_chunks,
    pad_foreground,
)
from pixorjax.tf import (
    REFERENCE_STEP,
    TransferFunction,
    bin_mean_alpha,
    group_ids,
    group_mean_alpha,
    opacity_correction,
    refine_edges,
    refined_ids,
)

METHODS = ("kmeans", "minibatch", "jax")


@struct.dataclass
class Clustering:
    """Clusters of a view's foreground rays.

    Attributes:
      labels: int32, cluster of each foreground ray (row of the ForegroundSamples), [F].
      representative: int32, row of each cluster's member nearest to its centroid, [k].
      centers: float32, cluster centroids in feature space, [k, D].
    """

    labels: jnp.ndarray
    representative: jnp.ndarray
    centers: jnp.ndarray

    @property
    def num_clusters(self) -> int:
        return int(self.representative.shape[0])


def num_clusters_for(num_rays: int, ratio: float) -> int:
    """Clusters for a ray budget: ``round(ratio * num_rays)``, at least 1.

    Raises ValueError unless 0 < ratio <= 1 and num_rays >= 1.
    """
    if not 0 < ratio <= 1:
        raise ValueError(f"ratio must be in (0, 1], got {ratio}")
    if num_rays < 1:
        raise ValueError("the view has no foreground ray to cluster")
    return max(1, int(round(ratio * num_rays)))


def make_encode_fn(model, *, chunk: int = 16384):
    """PixOrNet latents of foreground rays, jitted once per model:
    ``fn(fg: ForegroundSamples, edges [m + 1]) -> float32 [F, L]``."""
    graphdef, state = nnx.split(model)

    @jax.jit
    def fn(state, fg: ForegroundSamples, edges):
        net = nnx.merge(graphdef, state)
        ids = group_ids(fg.values, edges)
        return map_chunks(net.encode, ids, chunk, 0)

    def call(fg: ForegroundSamples, edges):
        _check_samples(fg.values.shape[-1], model)
        return fn(state, fg, jnp.asarray(edges, jnp.float32))

    return call


def make_pattern_encode_fn(model, *, chunk: int = 16384):
    """PixOrNet latents of ray patterns, jitted once per model:
    ``fn(patterns int [P, k], k <= n) -> float32 [P, L]``. P is padded to a multiple of
    ``chunk`` so that pattern sets of any size share one compilation."""
    graphdef, state = nnx.split(model)

    @jax.jit
    def fn(state, ids):
        return map_chunks(nnx.merge(graphdef, state).encode, ids, chunk, 0)

    def call(patterns):
        p = np.asarray(patterns)
        if p.ndim != 2:
            raise ValueError(f"patterns must have shape [P, k], got {p.shape}")
        _check_samples(p.shape[1], model)
        if p.shape[0] == 0:
            return np.zeros((0, model.cfg.widths[-1]), np.float32)
        pad = (-p.shape[0]) % chunk
        ids = np.pad(p.astype(np.int32), ((0, pad), (0, model.cfg.samples - p.shape[1])))
        return np.asarray(fn(state, jnp.asarray(ids)))[: p.shape[0]]

    return call


def _check_samples(k: int, model) -> None:
    if k > model.cfg.samples:
        raise ValueError(f"rays hold {k} samples but the model was trained for "
                         f"n = {model.cfg.samples}: other step or scene?")


def nearest_members(features, labels, centers) -> np.ndarray:
    """For each cluster, the row of its member nearest to its centre, int64 [k].

    Every cluster must have a member (``labels`` covers 0..k-1).
    """
    f = np.asarray(features, np.float64)
    lab = np.asarray(labels)
    d = np.sum((f - np.asarray(centers, np.float64)[lab]) ** 2, axis=1)
    order = np.lexsort((d, lab))  # by label, then by distance
    first = np.flatnonzero(np.r_[True, np.diff(lab[order]) != 0])
    return order[first]


def cluster_rays(features, num_clusters: int, *, method: str = "kmeans", seed: int = 0,
                 n_init: int = 1, weights=None, progress=None,
                 max_iter: int | None = None, seed_batch: int = 1, candidates: int = 0,
                 mesh=None) -> Clustering:
    """k-means on per-ray features (scikit-learn), with each cluster's representative.

    Args:
      features: float, one feature vector per foreground ray, [F, D].
      num_clusters: k, 1 <= k <= F.
      method: "kmeans" (``KMeans``, Lloyd) or "minibatch" (``MiniBatchKMeans``; when it
        leaves clusters empty, up to ``PROGRESS_ITERATIONS`` Lloyd iterations from its
        centres follow, which move empty clusters onto the points farthest from their
        centres, so that the ray budget is used), or "jax" (:mod:`pixorjax.kmeans`:
        k-means++ and Lloyd in jitted JAX, where the renderer runs).
      seed: the k-means ``random_state``; the same seed gives the same clusters.
      n_init: k-means restarts.
      weights: optional float, the number of rays each row stands for, [F] (rows that
        are distinct patterns of many views, say); default one ray each.
      progress: optional ``progress(iterations, inertia)``, called every
        ``PROGRESS_ITERATIONS`` Lloyd iterations of "kmeans" (the run is resumed from
        its centres, which gives the same result as one uninterrupted run) and once at
        the end of "minibatch".
      max_iter: "jax" only: Lloyd iterations at most (default
        :class:`pixorjax.kmeans.KMeansConfig`'s; 0: the k-means++ seeds are the
        centres).
      seed_batch: "jax" only: centres per round of the k-means++ seeding (1: classic
        k-means++; :class:`pixorjax.kmeans.KMeansConfig`).
      candidates: "jax" only: Lloyd assignments look at the m centres nearest each
        row's own (0: all; :class:`pixorjax.kmeans.KMeansConfig`).
      mesh: "jax" only: a 1-D device mesh (:func:`pixorjax.render.device_mesh`) over
        which the rows are split (:func:`pixorjax.kmeans.make_kmeans_fn`).

    Rays with identical features (common: equal patterns give equal latents) are
    clustered once, weighted by their count, so k-means never splits identical points;
    with fewer distinct vectors than ``num_clusters`` each distinct vector is a cluster.
    Clusters that end empty (possible with mini-batches) are dropped, so the result may
    have fewer than ``num_clusters`` clusters, never an empty one.
    """
    from sklearn.cluster import KMeans, MiniBatchKMeans

    x = np.asarray(features, np.float32)
    if x.ndim != 2 or x.shape[0] < 1:
        raise ValueError(f"features must have shape [F, D] with F >= 1, got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("features hold NaN or Inf")
    if not 1 <= num_clusters <= x.shape[0]:
        raise ValueError(f"num_clusters must be in [1, {x.shape[0]}] (the foreground rays), "
                         f"got {num_clusters}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if mesh is not None and method != "jax":
        raise ValueError(f"mesh: only the 'jax' k-means runs over devices, got {method!r}")
    w = np.ones(x.shape[0]) if weights is None else np.asarray(weights, np.float64)
    if w.shape != (x.shape[0],) or not np.all(np.isfinite(w)) or w.min() <= 0:
        raise ValueError(f"weights must be positive and finite, one per row ({x.shape[0]})")
    uniq, inverse = _unique_rows(x) if method == "jax" else np.unique(
        x, axis=0, return_inverse=True)  # (scikit-learn's row order kept: results reproduce)
    inverse = inverse.reshape(-1)
    weight = np.bincount(inverse, weights=w)
    k = min(num_clusters, uniq.shape[0])
    if k == uniq.shape[0]:  # every distinct feature vector is its own cluster
        labels_u, centers = np.arange(k), uniq
    elif method == "jax":
        cfg = KMeansConfig(seed_batch=seed_batch, candidates=int(candidates),
                           **({} if max_iter is None else {"max_iter": int(max_iter)}))
        labels_u, centers = _jax_kmeans(uniq, weight, k, seed, n_init, progress, cfg, mesh)
    elif method == "kmeans" and progress is not None and n_init == 1:
        labels_u, centers = _lloyd_with_progress(uniq, weight, k, seed, progress)
    else:
        if method == "kmeans":
            km = KMeans(n_clusters=k, n_init=n_init, random_state=seed)
        else:
            km = MiniBatchKMeans(n_clusters=k, n_init=n_init, random_state=seed,
                                 batch_size=4096)
        labels_u = km.fit_predict(uniq, sample_weight=weight)
        centers = km.cluster_centers_
        if method == "minibatch" and np.unique(labels_u).size < k:
            # Mini-batches leave clusters empty when k nears the distinct points; a few
            # Lloyd iterations from its centres move them onto the farthest points.
            km = KMeans(n_clusters=k, init=centers, n_init=1, max_iter=PROGRESS_ITERATIONS)
            labels_u = km.fit_predict(uniq, sample_weight=weight)
            centers = km.cluster_centers_
        if progress is not None:
            progress(int(km.n_iter_), float(km.inertia_))
    used, labels = np.unique(labels_u[inverse], return_inverse=True)  # drop empty clusters
    labels = labels.reshape(-1)
    centers = np.asarray(centers)[used]
    rep = nearest_members(x, labels, centers)
    return Clustering(labels=jnp.asarray(labels, jnp.int32),
                      representative=jnp.asarray(rep, jnp.int32),
                      centers=jnp.asarray(centers, jnp.float32))


PROGRESS_ITERATIONS = 10  # Lloyd iterations between progress reports


def _unique_rows(x):
    """(distinct rows of float32 ``x`` [F, D] in byte order, index of each row's, [F]):
    ``np.unique(x, axis=0)`` up to the order of the rows, 4-5x faster (one sort of
    D*4-byte keys). -0.0 is made 0.0 first so that equal rows have equal bytes."""
    x = np.ascontiguousarray(x + np.float32(0.0))
    keys = x.view(np.dtype((np.void, x.dtype.itemsize * x.shape[1]))).reshape(-1)
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    return x[first], inverse.reshape(-1)


def _jax_kmeans(x, weight, k, seed, n_init, progress, cfg: KMeansConfig, mesh=None):
    """The best of ``n_init`` runs of :func:`pixorjax.kmeans.kmeans` (keys folded from
    ``seed``)."""
    best = None
    for i in range(n_init):
        lab, cen, inertia, iters = kmeans(x, weight, int(k),
                                          jax.random.fold_in(jax.random.key(seed), i), cfg,
                                          mesh=mesh)
        if best is None or float(inertia) < best[2]:
            best = (np.asarray(lab), np.asarray(cen), float(inertia), int(iters))
    if progress is not None:
        progress(best[3], best[2])
    return best[0], best[1]


def _lloyd_with_progress(x, weight, k, seed, progress, max_iter: int = 300):
    """scikit-learn's Lloyd k-means (k-means++ seeding, its default tolerance), run
    ``PROGRESS_ITERATIONS`` iterations at a time from the previous centres."""
    from sklearn.cluster import KMeans

    init, done = "k-means++", 0
    while True:
        step = min(PROGRESS_ITERATIONS, max_iter - done)
        km = KMeans(n_clusters=k, init=init, n_init=1, max_iter=step, random_state=seed)
        labels = km.fit_predict(x, sample_weight=weight)
        done += int(km.n_iter_)
        progress(done, float(km.inertia_))
        if km.n_iter_ < step or done >= max_iter:
            return labels, km.cluster_centers_
        init = km.cluster_centers_


def clustering_from_centers(features, centers) -> Clustering:
    """View-independent mode (paper Sec. 3.5.1): every ray joins its nearest centre
    (centres fitted on the latents of other views); centres with no member in this view
    are dropped, and each remaining cluster's representative is its member nearest to
    the centre.

    Args:
      features: float, one feature vector per foreground ray of this view, [F, D].
      centers: float, the fitted centres, [K, D].
    """
    x = np.asarray(features, np.float32)
    c = np.asarray(centers, np.float32)
    if x.ndim != 2 or x.shape[0] < 1:
        raise ValueError(f"features must have shape [F, D] with F >= 1, got {x.shape}")
    if c.ndim != 2 or c.shape[0] < 1 or c.shape[1] != x.shape[1]:
        raise ValueError(f"centers must have shape [K, {x.shape[1]}] with K >= 1, "
                         f"got {c.shape}")
    used, labels = np.unique(assign(x, c), return_inverse=True)
    labels = labels.reshape(-1)
    rep = nearest_members(x, labels, c[used])
    return Clustering(labels=jnp.asarray(labels, jnp.int32),
                      representative=jnp.asarray(rep, jnp.int32),
                      centers=jnp.asarray(c[used], jnp.float32))


def assign(features, centers, *, chunk: int = 65536) -> np.ndarray:
    """Nearest centre of each feature vector (view-independent mode), int64 [F]."""
    from sklearn.metrics import pairwise_distances_argmin

    f = np.asarray(features, np.float32)
    c = np.asarray(centers, np.float32)
    return np.concatenate([pairwise_distances_argmin(f[s:s + chunk], c)
                           for s in range(0, f.shape[0], chunk)]) if f.shape[0] else \
        np.zeros(0, np.int64)


# --------------------------------------------------------------------------- interpolation

# Default relative ridge of the representatives' regression (``interpolation``): lambda =
# RIDGE x the mean diagonal of X_r^T X_r; chosen by experiments/interpolation_sweep.py
# (results/interpolation_sweep.json; the README gives the table).
RIDGE = 1e-3


@struct.dataclass
class Interpolation:
    """How each ray's RGB follows from the representatives' exact RGB under any TF
    (TF-independent, built once per view by :func:`interpolation`).

    Under a TF, with Y the representatives' RGB [k, 3]:
    ``rgb_i = sum_j weights[i, j] Y[neighbours[i, j]] + delta[i] @ (solve @ Y)``: the
    inverse-distance mean of the q representatives nearest the ray in feature space,
    corrected by a ridge regression of RGB on the features fitted on the representatives
    (exact at the representatives' own rays up to the regression's residual, which
    their zero ``delta`` cancels).

    Attributes:
      neighbours: int32, the q nearest representatives (cluster ids), [F, q].
      weights: float32, their weights (rows sum to 1), [F, q].
      delta: float32, the ray's features (and a bias 1) minus the weighted features of
        its neighbours, [F, D + 1] (None: no regression).
      solve: float32, the ridge operator (X_r^T X_r + lambda I)^-1 X_r^T of the
        representatives' features X_r (with the bias column), [D + 1, k] (None: none).
    """

    neighbours: jnp.ndarray
    weights: jnp.ndarray
    delta: jnp.ndarray | None = None
    solve: jnp.ndarray | None = None


def interpolation(features, clustering: Clustering, *, neighbours: int = 4,
                  ridge: float | None = RIDGE, candidates: int = 0) -> Interpolation:
    """The interpolation of a clustering's representatives for every ray (jitted JAX on
    rows padded to buckets; the small ridge solve on the host, in float64).

    Args:
      features: float, the features the rays were clustered on, [F, D].
      clustering: its clustering (the representatives are rows of ``features``).
      neighbours: q, representatives averaged per ray (1: the nearest one only).
      ridge: relative ridge of the linear correction (lambda = ridge x the mean diagonal
        of X_r^T X_r); None: no correction, the weighted mean only.
      candidates: m > 0: a ray's neighbours are searched among the m representatives
        nearest its own cluster's (:func:`pixorjax.kmeans.centre_graph`): [F, m]
        distances instead of [F, k]; 0 (or m >= k): among all of them.
    """
    x = np.asarray(features, np.float64)
    rep = np.asarray(clustering.representative)
    if x.ndim != 2 or x.shape[0] != np.asarray(clustering.labels).shape[0]:
        raise ValueError(f"features must have one row per clustered ray, got {x.shape}")
    if neighbours < 1:
        raise ValueError(f"neighbours must be >= 1, got {neighbours}")
    if candidates < 0:
        raise ValueError(f"candidates must be >= 0, got {candidates}")
    q = min(neighbours, rep.size)
    f, k = x.shape[0], rep.size
    m = 0 if not 0 < candidates < k else max(int(candidates), q)
    fp, kp = geometric(f), bucket(k, K_BUCKET)  # buckets: one compilation for many views
    xp = np.pad(x.astype(np.float32), ((0, fp - f), (0, 0)))
    xr = np.pad(x[rep].astype(np.float32), ((0, kp - k), (0, 0)))
    lab = np.pad(np.asarray(clustering.labels, np.int32), (0, fp - f))
    nb, w, delta = (np.asarray(a)[:f] for a in _interp_fn(q, ridge is not None, m)(
        xp, xr, np.arange(kp) < k, np.arange(fp) < f, lab))
    out = Interpolation(neighbours=nb, weights=w)
    if ridge is None:
        return out
    xb = np.concatenate([x[rep], np.ones((k, 1))], axis=1)  # the representatives, bias
    gram = xb.T @ xb
    lam = ridge * np.trace(gram) / gram.shape[0]
    solve = np.linalg.solve(gram + lam * np.eye(gram.shape[0]), xb.T)
    return out.replace(delta=delta, solve=solve.astype(np.float32))


@functools.lru_cache(maxsize=8)
def _interp_fn(q: int, regression: bool, m: int = 0):
    """Jitted: (neighbours int32 [F, q], weights float32 [F, q], delta float32 [F, D + 1]
    or None) of :func:`interpolation` from padded rows ``x`` [F, D], representatives
    ``xr`` [K, D], their masks (``active`` [K], ``valid`` [F]) and the rows' clusters
    ``lab`` [F] (m > 0: the neighbours among the m representatives nearest the row's
    own)."""

    def fn(x, xr, active, valid, lab):
        if m:
            nb = nearest_k_candidates(x, xr, lab, centre_graph(xr, active, m), active, q)
        else:
            nb = make_nearest_k_fn(q)(x, xr, active)
        d2 = jnp.sum((x[:, None, :] - xr[nb]) ** 2, axis=-1)  # exact, no cancellation
        order = jnp.argsort(d2, axis=1, stable=True)
        nb, d2 = jnp.take_along_axis(nb, order, 1), jnp.take_along_axis(d2, order, 1)
        scale = jnp.maximum(jnp.sum(jnp.where(valid[:, None], d2, 0.0))
                            / (jnp.sum(valid) * q), 1e-30)
        w = 1.0 / (d2 + 1e-9 * scale)
        w = w / jnp.sum(w, axis=1, keepdims=True)
        if not regression:
            return nb, w, jnp.zeros((x.shape[0], 0), jnp.float32)
        xb = jnp.concatenate([x, jnp.ones((x.shape[0], 1), x.dtype)], axis=1)
        xrb = jnp.concatenate([xr, jnp.ones((xr.shape[0], 1), xr.dtype)], axis=1)
        return nb, w, xb - jnp.einsum("fq,fqd->fd", w, xrb[nb])

    return jax.jit(fn)


def interpolate_rgb(interp: Interpolation, rep_rgb):
    """float32, every ray's RGB from the representatives' ``rep_rgb`` [k, 3] (see
    :class:`Interpolation`), clipped to [0, 1], [F, 3]."""
    rgb = jnp.einsum("fq,fqc->fc", interp.weights, rep_rgb[interp.neighbours])
    if interp.solve is not None:
        coef = interp.solve @ rep_rgb  # [D + 1, 3]
        # a product and a sum, not ``delta @ coef``: XLA's CPU dot with 3 output columns
        # was slower (the same sums; throwaway timings at 512x512, issue 19)
        rgb = rgb + jnp.sum(interp.delta[:, :, None] * coef[None], axis=1)
    return jnp.clip(rgb, 0.0, 1.0)


# --------------------------------------------------------------------------- Algorithm 1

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
    (:func:`pixorjax.tf.group_mean_alpha`); with ``alpha_bins`` > 1 every bin takes the
    TF's mean opacity over it (:func:`pixorjax.tf.bin_mean_alpha`), which tends to the
    exact Eq. 3 product as the bins narrow (value-binned Eq. 4). ``step`` (static,
    voxels) corrects the group alphas as the renderer corrects every sample's
    (:func:`pixorjax.tf.opacity_correction`)."""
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
    ``rays_step``, or by default the smaller of a :func:`~pixorjax.buckets.geometric` size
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
      alpha_mode: the per-group alpha of Eq. 4 (:func:`pixorjax.tf.group_mean_alpha`):
        "midrange" (the paper) or "mean".
      rep_chunk: representatives composited per chunk (each chunk stops at its longest
        ray; the representatives are sorted by length).
    """

    render: RenderConfig = RenderConfig()
    alpha_mode: str = "midrange"
    rep_chunk: int = REP_CHUNK


def make_cluster_render_fns(cfg: ClusterRenderConfig = ClusterRenderConfig()):
    """Algorithm 1, jitted once per configuration. Returns three functions:

    ``render(view, tf) -> float32 RGBA [R, 4]`` (the whole re-render),
    ``rgb(view, tf) -> float32 [F, 3]`` (representatives composited, RGB shared, or
    interpolated when the view carries an :class:`Interpolation`) and
    ``alpha(view, tf) -> float32 [F]`` (Eq. 4 with each ray's own counts), so that the
    alpha update can be timed on its own (paper Table 4).
    """
    recomposite = make_recomposite_fn(dataclasses.replace(cfg.render, chunk=cfg.rep_chunk))

    def rgb(view: ClusterView, tf: TransferFunction):
        rep_rgb = recomposite(view.representatives, tf)[:, :3]
        if view.order is not None:
            rep_rgb = rep_rgb[view.order]
        if view.interp is None:
            return rep_rgb[view.labels]
        return interpolate_rgb(view.interp, rep_rgb)

    def alpha(view: ClusterView, tf: TransferFunction):
        return ray_alpha(view.counts, tf, view.max_samples, alpha_bins=view.alpha_bins,
                         mode=cfg.alpha_mode, step=cfg.render.step)

    def place(view: ClusterView, rgb, alpha):
        rgba = jnp.concatenate([rgb, alpha[:, None]], axis=-1)
        # mode="drop": the rows of pad_view write no pixel
        return jnp.zeros((view.num_rays, 4), jnp.float32).at[view.index].set(rgba,
                                                                              mode="drop")

    rgb, alpha, place = jax.jit(rgb), jax.jit(alpha), jax.jit(place)

    def render(view: ClusterView, tf: TransferFunction):
        # three programs, not one: XLA's CPU backend fuses the two halves into one
        # program about 1.5x slower than the two apart (48 against 31 ms at 512x512)
        return place(view, rgb(view, tf), alpha(view, tf))

    return render, rgb, alpha
