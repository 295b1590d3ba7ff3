"""Ray classification and the cluster renderer (paper Sec. 3.5.1, Algorithm 1).

A view's foreground rays (:class:`~pixorjax.renderer.samples.ForegroundSamples`) are described by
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

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct

from pixorjax.cluster.kmeans import KMeansConfig, kmeans
from pixorjax.core.tf import group_ids
from pixorjax.renderer.exact import map_chunks
from pixorjax.renderer.samples import ForegroundSamples

METHODS = ("kmeans", "minibatch", "jax")
# experiments/kmeans_iters.py: at most 5 Lloyd iterations, each row's assignment among the
# 16 centres nearest its own, after a seeding of 64 centres per round (the interactive
# loop's k-means: within 0.3 dB of scikit-learn's KMeans at a fraction of its time)
INTERACTIVE = {"max_iter": 5, "seed_batch": 64, "candidates": 16}
KMEANS_CHOICES = (*METHODS, "interactive")


@dataclasses.dataclass(frozen=True)
class KMeansSettings:
    """Which k-means clusters the rays, and how (paper Sec. 4.4: scikit-learn's KMeans).

    Attributes:
      method: "kmeans" or "minibatch" (scikit-learn), or "jax"
        (:mod:`pixorjax.cluster.kmeans`: k-means++ and Lloyd, jitted where the renderer
        runs).
      max_iter, seed_batch, candidates: "jax": Lloyd iterations at most (0: the seeds are
        the centres), k-means++ centres per seeding round (a power of two) and the
        centres each Lloyd assignment searches (0: all), as in
        :class:`~pixorjax.cluster.kmeans.KMeansConfig`; ``candidates`` also bounds the
        search of the representatives that members interpolate.
      n_init: restarts.
    """

    method: str = "kmeans"
    max_iter: int = KMeansConfig.max_iter
    seed_batch: int = 1
    candidates: int = 0
    n_init: int = 1

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"kmeans must be one of {METHODS}, got {self.method!r}")
        if not isinstance(self.n_init, int) or self.n_init < 1:
            raise ValueError(f"n_init must be an integer >= 1, got {self.n_init!r}")
        self.jax_config()  # the JAX k-means' settings, checked where they are defined

    @classmethod
    def named(cls, choice: str) -> KMeansSettings:
        """The settings of a choice of :data:`KMEANS_CHOICES`: a method with its
        defaults, or "interactive" (the JAX k-means as the Viewer runs it)."""
        if choice == "interactive":
            return cls("jax", **INTERACTIVE)
        if choice not in METHODS:
            raise ValueError(f"kmeans must be one of {KMEANS_CHOICES}, got {choice!r}")
        return cls(choice)

    def jax_config(self) -> KMeansConfig:
        """The JAX k-means' settings."""
        return KMeansConfig(max_iter=self.max_iter, seed_batch=self.seed_batch,
                            candidates=self.candidates)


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


def cluster_rays(features, num_clusters: int, kmeans: KMeansSettings = KMeansSettings(), *,
                 seed: int = 0, weights=None, progress=None, mesh=None) -> Clustering:
    """k-means on per-ray features, with each cluster's representative.

    Args:
      features: float, one feature vector per foreground ray, [F, D].
      num_clusters: k, 1 <= k <= F.
      kmeans: which k-means (:class:`KMeansSettings`): "kmeans" (scikit-learn's
        ``KMeans``, Lloyd) or "minibatch" (``MiniBatchKMeans``; when it leaves clusters
        empty, up to ``PROGRESS_ITERATIONS`` Lloyd iterations from its centres follow,
        which move empty clusters onto the points farthest from their centres, so that
        the ray budget is used), or "jax" (:mod:`pixorjax.cluster.kmeans`: k-means++ and
        Lloyd in jitted JAX, where the renderer runs, with its ``max_iter``,
        ``seed_batch`` and ``candidates``).
      seed: the k-means ``random_state``; the same seed gives the same clusters.
      weights: optional float, the number of rays each row stands for, [F] (rows that
        are distinct patterns of many views, say); default one ray each.
      progress: optional ``progress(iterations, inertia)``, called every
        ``PROGRESS_ITERATIONS`` Lloyd iterations of "kmeans" (the run is resumed from
        its centres, which gives the same result as one uninterrupted run) and once at
        the end of "minibatch".
      mesh: "jax" only: a 1-D device mesh (:func:`pixorjax.renderer.mesh.device_mesh`) over
        which the rows are split (:func:`pixorjax.cluster.kmeans.make_kmeans_fn`).

    Rays with identical features (common: equal patterns give equal latents) are
    clustered once, weighted by their count, so k-means never splits identical points;
    with fewer distinct vectors than ``num_clusters`` each distinct vector is a cluster.
    Clusters that end empty (possible with mini-batches) are dropped, so the result may
    have fewer than ``num_clusters`` clusters, never an empty one.
    """
    x = np.asarray(features, np.float32)
    if x.ndim != 2 or x.shape[0] < 1:
        raise ValueError(f"features must have shape [F, D] with F >= 1, got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("features hold NaN or Inf")
    if not 1 <= num_clusters <= x.shape[0]:
        raise ValueError(f"num_clusters must be in [1, {x.shape[0]}] (the foreground rays), "
                         f"got {num_clusters}")
    if not isinstance(kmeans, KMeansSettings):
        raise ValueError(f"kmeans must be a KMeansSettings, got {type(kmeans).__name__}")
    method, n_init = kmeans.method, kmeans.n_init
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
        labels_u, centers = _jax_kmeans(uniq, weight, k, seed, n_init, progress,
                                        kmeans.jax_config(), mesh)
    elif method == "kmeans" and progress is not None and n_init == 1:
        labels_u, centers = _lloyd_with_progress(uniq, weight, k, seed, progress)
    else:
        labels_u, centers = _sklearn_kmeans(uniq, weight, k, kmeans, seed, progress)
    used, labels = np.unique(labels_u[inverse], return_inverse=True)  # drop empty clusters
    labels = labels.reshape(-1)
    centers = np.asarray(centers)[used]
    rep = nearest_members(x, labels, centers)
    return Clustering(labels=jnp.asarray(labels, jnp.int32),
                      representative=jnp.asarray(rep, jnp.int32),
                      centers=jnp.asarray(centers, jnp.float32))


PROGRESS_ITERATIONS = 10  # Lloyd iterations between progress reports


def _sklearn_kmeans(x, weight, k: int, kmeans: KMeansSettings, seed: int, progress):
    """scikit-learn's ``KMeans`` or ``MiniBatchKMeans`` on weighted rows ``x`` [U, D]:
    (labels [U], centres [k, D]). Mini-batches leave clusters empty when k nears the
    distinct points; a few Lloyd iterations from their centres then move empty clusters
    onto the farthest points."""
    from sklearn.cluster import KMeans, MiniBatchKMeans

    if kmeans.method == "kmeans":
        km = KMeans(n_clusters=k, n_init=kmeans.n_init, random_state=seed)
    else:
        km = MiniBatchKMeans(n_clusters=k, n_init=kmeans.n_init, random_state=seed,
                             batch_size=4096)
    labels = km.fit_predict(x, sample_weight=weight)
    centers = km.cluster_centers_
    if kmeans.method == "minibatch" and np.unique(labels).size < k:
        km = KMeans(n_clusters=k, init=centers, n_init=1, max_iter=PROGRESS_ITERATIONS)
        labels = km.fit_predict(x, sample_weight=weight)
        centers = km.cluster_centers_
    if progress is not None:
        progress(int(km.n_iter_), float(km.inertia_))
    return labels, centers


def _unique_rows(x):
    """(distinct rows of float32 ``x`` [F, D] in byte order, index of each row's, [F]):
    ``np.unique(x, axis=0)`` up to the order of the rows, 4-5x faster (one sort of
    D*4-byte keys). -0.0 is made 0.0 first so that equal rows have equal bytes."""
    x = np.ascontiguousarray(x + np.float32(0.0))
    keys = x.view(np.dtype((np.void, x.dtype.itemsize * x.shape[1]))).reshape(-1)
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    return x[first], inverse.reshape(-1)


def _jax_kmeans(x, weight, k, seed, n_init, progress, cfg: KMeansConfig, mesh=None):
    """The best of ``n_init`` runs of :func:`pixorjax.cluster.kmeans.kmeans` (keys folded from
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
