"""Weighted k-means in jitted JAX (issue 15): k-means++ seeding and Lloyd iterations as
chunked matrix products, so that the per-view clustering of Algorithm 1 runs where the
renderer runs (CPU now, an accelerator later) instead of in scikit-learn on the host.

:func:`make_kmeans_fn` builds the jitted function once per (k, settings);
``cluster.cluster_rays(method="jax")`` calls :func:`kmeans` (deduplication of equal rows, dropping
empty clusters and the representatives stay there, shared with scikit-learn's methods).

Maths layer: pure jnp, one jit at the factory.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class KMeansConfig:
    """Settings of the JAX k-means.

    Attributes:
      max_iter: Lloyd iterations at most.
      tol: stop when the weighted squared centre shift falls below ``tol`` times the
        data's mean weighted variance (scikit-learn's criterion and default).
      chunk: rows per block of the [rows, k] distance products (memory bound).
    """

    max_iter: int = 100
    tol: float = 1e-4
    chunk: int = 8192

    def __post_init__(self):
        if self.max_iter < 1 or self.chunk < 1 or not self.tol >= 0:
            raise ValueError(f"max_iter and chunk must be >= 1 and tol >= 0, got {self}")


def sq_distances(x, c):
    """float32, squared distances of rows ``x`` [N, D] to centres ``c`` [k, D], [N, k]."""
    return jnp.maximum(jnp.sum(x * x, -1)[:, None] - 2.0 * x @ c.T
                       + jnp.sum(c * c, -1)[None, :], 0.0)


def kmeans_plusplus(x, w, k, kmax: int, key):
    """k-means++ seeding (one candidate per step, weighted by ``w``): float32 [kmax, D],
    the first ``k`` rows seeded (``k`` may be traced; the rest stay zero)."""
    n = x.shape[0]
    k0, key = jax.random.split(key)
    first = jax.random.choice(k0, n, p=w / jnp.sum(w))
    centers = jnp.zeros((kmax, x.shape[1]), x.dtype).at[0].set(x[first])
    d2 = jnp.sum((x - x[first]) ** 2, -1)

    def body(i, state):
        centers, d2 = state
        p = w * d2
        p = jnp.where(jnp.sum(p) > 0, p / jnp.sum(p), w / jnp.sum(w))
        j = jax.random.choice(jax.random.fold_in(key, i), n, p=p)
        return centers.at[i].set(x[j]), jnp.minimum(d2, jnp.sum((x - x[j]) ** 2, -1))

    return jax.lax.fori_loop(1, k, body, (centers, d2))[0]


def _nearest(x, c, active, chunk: int):
    """(int32 label [N], float32 squared distance [N]) of each row's nearest active centre
    (``active``: bool [k]), in blocks of ``chunk`` rows."""
    n = x.shape[0]
    pad = (-n) % chunk
    xb = jnp.pad(x, ((0, pad), (0, 0))).reshape(-1, chunk, x.shape[1])

    def block(xs):
        d = jnp.where(active[None, :], sq_distances(xs, c), jnp.inf)
        lab = jnp.argmin(d, axis=1)
        return lab.astype(jnp.int32), jnp.take_along_axis(d, lab[:, None], 1)[:, 0]

    lab, dist = jax.lax.map(block, xb)
    return lab.reshape(-1)[:n], dist.reshape(-1)[:n]


def _update(x, w, centers, chunk: int, active=None):
    """One Lloyd step: weighted means of the members; an empty active cluster takes the
    point farthest from its centre (the farthest first, as scikit-learn relocates them;
    rows of weight 0 are padding, never taken)."""
    k = centers.shape[0]
    active = jnp.ones(k, bool) if active is None else active
    lab, dist = _nearest(x, centers, active, chunk)
    sums = jax.ops.segment_sum(w[:, None] * x, lab, k)
    counts = jax.ops.segment_sum(w, lab, k)
    new = jnp.where(counts[:, None] > 0, sums / jnp.maximum(counts, 1e-30)[:, None], centers)
    empty = (counts <= 0) & active
    far = jax.lax.top_k(jnp.where(w > 0, dist, -jnp.inf), k)[1]  # rows from the farthest
    rank = jnp.clip(jnp.cumsum(empty) - 1, 0, k - 1)
    return jnp.where(empty[:, None], x[far[rank]], new)


def make_kmeans_fn(kmax: int, cfg: KMeansConfig = KMeansConfig()):
    """``fn(x [N, D], w [N], k, key) -> (labels int32 [N], centers float32 [kmax, D],
    inertia, iterations)``, jitted: k-means++ then Lloyd until the shift criterion or
    ``cfg.max_iter``, with ``k <= kmax`` clusters (a traced value: the first k rows of
    ``centers`` are the clusters, labels lie in 0..k-1). Rows of weight 0 are padding: they
    move no centre and are never seeded, so callers pad N and k to buckets
    (:func:`bucket`) and one compilation serves many views. Requires k <= rows of
    weight > 0."""

    def fn(x, w, k, key):
        active = jnp.arange(kmax) < k
        mean = jnp.sum(w[:, None] * x, 0) / jnp.sum(w)
        var = jnp.sum(w[:, None] * (x - mean) ** 2) / jnp.sum(w) / x.shape[1]
        tol = cfg.tol * var  # the mean per-feature variance, as scikit-learn

        def cond(state):
            _, shift, it = state
            return (it < cfg.max_iter) & (shift > tol)

        def body(state):
            c, _, it = state
            new = _update(x, w, c, cfg.chunk, active)
            return new, jnp.sum((new - c) ** 2), it + 1

        c0 = kmeans_plusplus(x, w, k, kmax, key)
        centers, _, iters = jax.lax.while_loop(cond, body, (c0, jnp.inf, 0))
        lab, dist = _nearest(x, centers, active, cfg.chunk)
        return lab, centers, jnp.sum(w * dist), iters

    return jax.jit(fn)


def bucket(n: int, step: int) -> int:
    """``n`` rounded up to a multiple of ``step`` (>= step)."""
    return max(step, -(-int(n) // step) * step)


@functools.lru_cache(maxsize=64)
def cached_kmeans_fn(kmax: int, cfg: KMeansConfig = KMeansConfig()):
    """:func:`make_kmeans_fn`, built once per (kmax, cfg)."""
    return make_kmeans_fn(kmax, cfg)


K_BUCKET = 256  # clusters per compilation bucket


def kmeans(x, w, k: int, key, cfg: KMeansConfig = KMeansConfig()):
    """Weighted k-means of ``x`` [N, D] (float32) with weights ``w`` [N] into ``k``
    clusters, N padded to a multiple of ``cfg.chunk`` (so no block is padded again inside
    the Lloyd loop) and k to one of K_BUCKET, so that views of similar sizes share one
    compilation: (labels int32 [N], centers float32 [k, D], inertia, iterations)."""
    n = x.shape[0]
    rows = bucket(n, cfg.chunk)
    xp = jnp.pad(jnp.asarray(x, jnp.float32), ((0, rows - n), (0, 0)))
    wp = jnp.pad(jnp.asarray(w, jnp.float32), (0, rows - n))
    lab, centers, inertia, iters = cached_kmeans_fn(bucket(k, K_BUCKET), cfg)(
        xp, wp, jnp.int32(k), key)
    return lab[:n], centers[:k], inertia, iters
