"""Weighted k-means in jitted JAX: k-means++ seeding and Lloyd iterations as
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
import numpy as np

from pixorjax.core.buckets import block, bucket, geometric


@dataclasses.dataclass(frozen=True)
class KMeansConfig:
    """Settings of the JAX k-means.

    Attributes:
      max_iter: Lloyd iterations at most (0: the seeds are the centres, every row joins
        its nearest seed).
      tol: stop when the weighted squared centre shift falls below ``tol`` times the
        data's mean weighted variance (scikit-learn's criterion and default).
      chunk: rows per block of the [rows, k] distance products (memory bound).
      seed_batch: centres drawn per round of the k-means++ seeding (1: the classic
        one-at-a-time k-means++; b > 1: ceil(k / b) rounds, each drawing b centres by D^2
        sampling without replacement, :func:`kmeans_plusplus_rounds`).
      candidates: m, the Lloyd assignment after the seeding looks only at the m centres
        nearest each row's current centre (itself among them; :func:`centre_graph`,
        rebuilt every iteration), so an iteration costs [rows, m] distances instead of
        [rows, k]; the inertia still never rises (the current centre is a candidate).
        0: every centre (exact Lloyd). One device only.
    """

    max_iter: int = 100
    tol: float = 1e-4
    chunk: int = 8192
    seed_batch: int = 1
    candidates: int = 0

    def __post_init__(self):
        for name, low in (("max_iter", 0), ("chunk", 1), ("candidates", 0)):
            v = getattr(self, name)
            if not isinstance(v, int) or v < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {v!r}")
        if not self.tol >= 0:
            raise ValueError(f"tol must be >= 0, got {self.tol!r}")
        b = self.seed_batch
        if not isinstance(b, int) or b < 1 or b & (b - 1):
            raise ValueError(f"seed_batch must be a power of two >= 1, got {b!r}")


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


def kmeans_plusplus_rounds(x, w, k, kmax: int, key, batch: int, axis: str | None = None):
    """k-means++ seeding in rounds: (centres float32 [kmax, D], the first ``k`` rows
    seeded; each row's nearest seed, int32 [N], and its squared distance, float32 [N]).

    Each round draws ``batch`` rows by D^2 sampling (probability proportional to
    ``w * d2``, d2 the squared distance to the nearest centre so far; the first round by
    ``w`` alone) without replacement (Gumbel top-``batch``), then updates d2 with one
    [rows, batch] distance product: ceil(k / batch) sequential steps instead of k, at
    the cost of one Lloyd assignment in all. ``batch`` = 1 is k-means++ itself. ``kmax`` must
    be a multiple of ``batch``. A batch larger than the rows is cut to the rows (one round
    then draws every centre: k <= the rows). Inside ``shard_map`` over mesh axis ``axis``
    the rows are this device's block of the rows (blocks in device order): the draws are
    the same as on one device (the noise of every row, the top-``batch`` over all of them).
    """
    n = x.shape[0]
    total, offset = _global_rows(n, axis)
    batch = min(batch, total)  # a round cannot draw more rows than there are
    centers = jnp.zeros((kmax, x.shape[1]), x.dtype)

    def body(r, state):
        centers, lab, d2 = state
        logp = jnp.log(w * d2)  # -inf for padding rows and rows already taken
        g = jax.lax.dynamic_slice(jax.random.gumbel(jax.random.fold_in(key, r), (total,)),
                                  (offset,), (n,))
        score = jnp.where(jnp.isfinite(logp), logp + g, -jnp.inf)
        new = _top_rows(score, x, batch, axis)[1]
        centers = jax.lax.dynamic_update_slice(centers, new, (r * batch, 0))
        slot = r * batch + jnp.arange(batch)
        near, d_new = _nearest(x, new, slot < k, SEED_BLOCK)  # last round's extras left out
        closer = (d_new < d2) | (r == 0)
        return (centers, jnp.where(closer, slot[near], lab).astype(jnp.int32),
                jnp.where(closer, d_new, d2))

    rounds = (k + batch - 1) // batch
    init = (centers, jnp.zeros((n,), jnp.int32), jnp.ones((n,), x.dtype))
    centers, lab, d2 = jax.lax.fori_loop(0, rounds, body, init)
    return jnp.where((jnp.arange(kmax) < k)[:, None], centers, 0.0), lab, d2


def _global_rows(n: int, axis: str | None):
    """(rows in all, this block's first row) of a row block (``axis``: the mesh axis the
    rows are split over, equal blocks in device order; None: one device)."""
    if axis is None:
        return n, 0
    return n * jax.lax.axis_size(axis), jax.lax.axis_index(axis) * n


def _top_rows(score, x, q: int, axis: str | None):
    """(scores [q], rows of ``x`` [q, D], their indices [q]) of the q highest ``score``
    over every row, ties to the lowest row (over all devices' blocks with ``axis``: each
    block's top q, gathered in device order, then the top q of those; the indices are
    then positions in that gathered list, not rows)."""
    q_local = min(q, score.shape[0])
    top, j = jax.lax.top_k(score, q_local)
    rows = x[j]
    if axis is not None:
        top = jax.lax.all_gather(top, axis, tiled=True)
        rows = jax.lax.all_gather(rows, axis, tiled=True)
        top, j = jax.lax.top_k(top, q)
        rows = rows[j]
    return top, rows, j


def _sum(v, axis: str | None):
    return v if axis is None else jax.lax.psum(v, axis)


NEAREST_BLOCK = 128  # rows per block of the assignment (fastest of 128-4096 on CPU)
SEED_BLOCK = 512  # rows per block of a seeding round's [rows, B] product (512-2048 tied)


def _nearest(x, c, active, chunk: int = NEAREST_BLOCK):
    """(int32 label [N], float32 squared distance [N]) of each row's nearest active centre
    (``active``: bool [k]; ties go to the lowest index), in blocks of at most ``chunk``
    rows.

    Per block, ``|c|^2 - 2 c.x`` is laid out [k, rows] and reduced over centres with a
    min and then an integer min over the indices attaining it: on XLA's CPU backend this
    is about 4x faster than one argmin over [rows, k] (a variadic reduction)."""
    n = x.shape[0]
    b = block(n, chunk)
    cn = jnp.where(active, jnp.sum(c * c, -1), jnp.inf)
    iota = jnp.arange(c.shape[0], dtype=jnp.int32)[:, None]

    def nearest(xs):
        d = cn[:, None] - 2.0 * (c @ xs.T)  # [k, rows], |x|^2 left out
        m = jnp.min(d, axis=0)
        lab = jnp.min(jnp.where(d == m[None, :], iota, c.shape[0]), axis=0)
        return lab, jnp.maximum(m + jnp.sum(xs * xs, -1), 0.0)

    lab, dist = jax.lax.map(nearest, x.reshape(-1, b, x.shape[1]))
    return lab.reshape(n), dist.reshape(n)


def _update(x, w, centers, chunk: int, active=None):
    """One Lloyd step: weighted means of the members; an empty active cluster takes the
    point farthest from its centre (the farthest first, as scikit-learn relocates them;
    rows of weight 0 are padding, never taken)."""
    active = jnp.ones(centers.shape[0], bool) if active is None else active
    lab, dist = _nearest(x, centers, active, chunk)
    return _means(x, w, lab, dist, centers, active)


def _means(x, w, lab, dist, centers, active, axis: str | None = None,
           relabel: bool = False):
    """The Lloyd update from a known assignment (``lab``, ``dist``: each row's nearest
    active centre and squared distance to it): see :func:`_update`; with ``axis``, over
    every device's rows. ``relabel`` (one device): also return the labels with each row
    that a relocated (empty) centre took moved to it, (centres, labels int32 [N])."""
    k = centers.shape[0]
    sums = _sum(jax.ops.segment_sum(w[:, None] * x, lab, k), axis)
    counts = _sum(jax.ops.segment_sum(w, lab, k), axis)
    new = jnp.where(counts[:, None] > 0, sums / jnp.maximum(counts, 1e-30)[:, None], centers)
    empty = (counts <= 0) & active
    top = min(k, x.shape[0] * (1 if axis is None else jax.lax.axis_size(axis)))
    _, far, j = _top_rows(jnp.where(w > 0, dist, -jnp.inf), x, top, axis)  # farthest first
    rank = jnp.clip(jnp.cumsum(empty) - 1, 0, top - 1)
    out = jnp.where(empty[:, None], far[rank], new)
    if not relabel:
        return out
    taken = jnp.where(empty, j[rank], x.shape[0])  # out of range: dropped
    return out, lab.at[taken].set(jnp.arange(k, dtype=lab.dtype), mode="drop")


GRAPH_BLOCK = 128  # centres per block of the centre graph's [centres, k] product


def centre_graph(c, active, m: int):
    """int32, the ``m`` active centres nearest each centre of ``c`` [k, D] (squared
    Euclidean; an active centre comes first in its own list, ties to the lowest index),
    [k, m]; m <= k and at most the active centres (the rest are padding)."""
    k = c.shape[0]
    cn = jnp.where(active, jnp.sum(c * c, -1), jnp.inf)

    def nearest(cs):  # |cs|^2 left out: the same for a whole row
        return jax.lax.top_k(2.0 * (cs @ c.T) - cn[None, :], m)[1].astype(jnp.int32)

    b = block(k, GRAPH_BLOCK)
    return jax.lax.map(nearest, c.reshape(-1, b, c.shape[1])).reshape(k, m)


CANDIDATE_BLOCK = 1024  # rows per block of the candidate searches' [rows, m, D] gather


def _candidate_sq(xs, c, cand, active):
    """float32, squared distances of rows ``xs`` [b, D] to their candidate centres
    ``c[cand]`` (``cand`` [b, m]; inactive ones inf), summed differences, [b, m]."""
    return jnp.where(active[cand], jnp.sum((xs[:, None, :] - c[cand]) ** 2, -1), jnp.inf)


def _candidate_top(x, c, lab, graph, active, q: int, chunk: int):
    """(int32 [N, q], float32 [N, q]): each row's q nearest active centres among its
    candidates ``graph[lab]`` and their squared distances, nearest first (ties to the
    earlier candidate), in blocks of at most ``chunk`` rows."""
    n = x.shape[0]
    b = block(n, chunk)

    def nearest(args):
        xs, ls = args
        cand = graph[ls]  # [b, m]
        neg, j = jax.lax.top_k(-_candidate_sq(xs, c, cand, active), q)
        return jnp.take_along_axis(cand, j, 1), -neg

    ids, dist = jax.lax.map(nearest, (x.reshape(-1, b, x.shape[1]), lab.reshape(-1, b)))
    return ids.reshape(n, q), dist.reshape(n, q)


def nearest_candidates(x, c, lab, graph, active, chunk: int = CANDIDATE_BLOCK):
    """(int32 label [N], float32 squared distance [N]) of each row's nearest active centre
    among the candidates ``graph[lab]`` (``graph`` [k, m] from :func:`centre_graph`,
    ``lab`` the rows' current centres, ``active`` bool [k]; ties to the earlier candidate),
    in blocks of at most ``chunk`` rows."""
    ids, dist = _candidate_top(x, c, lab, graph, active, 1, chunk)
    return ids[:, 0], dist[:, 0]


def nearest_k_candidates(x, c, lab, graph, active, q: int, chunk: int = CANDIDATE_BLOCK):
    """int32, the ``q`` active centres nearest each row among its candidates
    ``graph[lab]`` (see :func:`nearest_candidates`; q <= m), nearest first, [N, q]."""
    return _candidate_top(x, c, lab, graph, active, q, chunk)[0]


def make_kmeans_fn(kmax: int, cfg: KMeansConfig = KMeansConfig(), mesh=None):
    """``fn(x [N, D], w [N], k, key) -> (labels int32 [N], centers float32 [kmax, D],
    inertia, iterations)``, jitted: k-means++ then Lloyd until the shift criterion or
    ``cfg.max_iter``, with ``k <= kmax`` clusters (a traced value: the first k rows of
    ``centers`` are the clusters, labels lie in 0..k-1; with ``cfg.candidates`` each Lloyd
    assignment looks only at :func:`nearest_candidates`). Rows of weight 0 are padding: they
    move no centre and are never seeded, so callers pad N and k to buckets
    (:func:`bucket`) and one compilation serves many views. Requires k <= rows of
    weight > 0.

    With ``mesh`` (a 1-D mesh, :func:`pixorjax.renderer.mesh.device_mesh`; N a multiple of
    its devices) the rows are split over the devices: every device assigns its own rows
    and the centres are reduced over all of them (``psum``; the seeding's draws and the
    relocations of empty clusters gathered from each device's best candidates), so the
    result is the one-device result up to float rounding. The seeding is always the
    rounds of :func:`kmeans_plusplus_rounds` there (``seed_batch`` 1 draws one centre a
    round).
    """
    axis = None if mesh is None else mesh.axis_names[0]
    if cfg.candidates and mesh is not None:
        raise ValueError("candidates: the restricted assignment runs on one device only")
    m = min(cfg.candidates, kmax)

    def fn(x, w, k, key):
        chunk = block(x.shape[0], cfg.chunk)  # Lloyd: cfg.chunk rows (see the README)
        active = jnp.arange(kmax) < k
        wsum = _sum(jnp.sum(w), axis)
        mean = _sum(jnp.sum(w[:, None] * x, 0), axis) / wsum
        var = _sum(jnp.sum(w[:, None] * (x - mean) ** 2), axis) / wsum / x.shape[1]
        tol = cfg.tol * var  # the mean per-feature variance, as scikit-learn

        def cond(state):
            return (state[4] < cfg.max_iter) & (state[3] > tol)

        def body(state):  # assignment -> means -> assignment: one product per iteration
            c, lab, dist, _, it = state
            if m:  # restricted to the centres near each row's own (cfg.candidates)
                new, lab = _means(x, w, lab, dist, c, active, relabel=True)
                graph = centre_graph(new, active, m)
                lab, dist = nearest_candidates(x, new, lab, graph, active)
            else:
                new = _means(x, w, lab, dist, c, active, axis)
                lab, dist = _nearest(x, new, active, chunk)
            return new, lab, dist, jnp.sum((new - c) ** 2), it + 1

        if cfg.seed_batch == 1 and axis is None:
            c0 = kmeans_plusplus(x, w, k, kmax, key)
            lab, dist = _nearest(x, c0, active, chunk)
        else:  # the seeding assigns every row as it goes
            c0, lab, dist = kmeans_plusplus_rounds(x, w, k, kmax, key, cfg.seed_batch, axis)
        centers, lab, dist, _, iters = jax.lax.while_loop(
            cond, body, (c0, lab, dist, jnp.inf, 0))
        return lab, centers, _sum(jnp.sum(w * dist), axis), iters

    if mesh is None:
        return jax.jit(fn)
    from jax.sharding import PartitionSpec as P

    rows = P(axis)
    return jax.jit(jax.shard_map(fn, mesh=mesh, in_specs=(rows, rows, P(), P()),
                                 out_specs=(rows, P(), P(), P()), check_vma=False))


def make_nearest_k_fn(q: int, chunk: int = 128):
    """``fn(x [N, D], c [K, D], active bool [K]) -> int32 [N, q]``, jitted: the ``q``
    active centres nearest each row, nearest first, in blocks of at most ``chunk`` rows
    (:func:`pixorjax.core.buckets.block`)."""

    def fn(x, c, active):
        def nearest(xs):
            d = jnp.where(active[None, :], sq_distances(xs, c), jnp.inf)
            return jax.lax.top_k(-d, q)[1].astype(jnp.int32)

        n = x.shape[0]
        b = block(n, chunk)
        return jax.lax.map(nearest, x.reshape(-1, b, x.shape[1])).reshape(n, q)

    return jax.jit(fn)


@functools.lru_cache(maxsize=16)
def _cached_nearest_k_fn(q: int, chunk: int):
    return make_nearest_k_fn(q, chunk)


def nearest_k(x, c, q: int, *, chunk: int = 128):
    """int32, the ``q`` rows of ``c`` [K, D] nearest each row of ``x`` [N, D] (squared
    Euclidean, nearest first; q <= K), [N, q]. Rows are padded to a geometric bucket
    (:func:`pixorjax.core.buckets.geometric`) and centres to a multiple of K_BUCKET, so that
    calls of similar sizes share a compilation."""
    x = np.asarray(x, np.float32)  # padded on the host: an eager op on the device
    c = np.asarray(c, np.float32)  # would compile for every new shape
    n, k = int(x.shape[0]), int(c.shape[0])
    if not 1 <= q <= k:
        raise ValueError(f"q must be in [1, {k}] (the centres), got {q}")
    rows, kp = geometric(n), bucket(k, K_BUCKET)
    xp = np.pad(x, ((0, rows - n), (0, 0)))
    cp = np.pad(c, ((0, kp - k), (0, 0)))
    return np.asarray(_cached_nearest_k_fn(int(q), chunk)(xp, cp, np.arange(kp) < k))[:n]


@functools.lru_cache(maxsize=64)
def cached_kmeans_fn(kmax: int, cfg: KMeansConfig = KMeansConfig(), mesh=None):
    """:func:`make_kmeans_fn`, built once per (kmax, cfg, mesh)."""
    return make_kmeans_fn(kmax, cfg, mesh)


K_BUCKET = 256  # clusters per compilation bucket


def kmeans(x, w, k: int, key, cfg: KMeansConfig = KMeansConfig(), mesh=None):
    """Weighted k-means of ``x`` [N, D] (float32) with weights ``w`` [N] into ``k``
    clusters, N padded to a geometric bucket (:func:`pixorjax.core.buckets.geometric`; the
    blocks of the Lloyd loop divide it) and k to a multiple of K_BUCKET, so that views of
    similar sizes share one compilation: (labels int32 [N], centers float32 [k, D],
    inertia, iterations). With ``mesh`` the rows are split over its devices
    (:func:`make_kmeans_fn`; N padded to a multiple of them too)."""
    n = x.shape[0]
    d = 1 if mesh is None else int(mesh.devices.size)
    rows = geometric(n)
    rows = rows if rows % d == 0 else geometric(-(-n // d)) * d
    xp = np.pad(np.asarray(x, np.float32), ((0, rows - n), (0, 0)))  # on the host: no
    wp = np.pad(np.asarray(w, np.float32), (0, rows - n))  # eager compile per shape
    kmax = bucket(k, max(K_BUCKET, cfg.seed_batch))  # a multiple of the seeding's rounds
    fn = cached_kmeans_fn(kmax, cfg) if mesh is None else cached_kmeans_fn(kmax, cfg, mesh)
    lab, centers, inertia, iters = fn(xp, wp, jnp.int32(k), key)
    return np.asarray(lab)[:n], np.asarray(centers)[:k], float(inertia), int(iters)
