"""Member colours interpolated from several representatives instead of copied
from one (ridge-regularised barycentric weights in feature space).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from pixorjax.cluster.clustering import Clustering
from pixorjax.cluster.kmeans import (
    K_BUCKET,
    centre_graph,
    make_nearest_k_fn,
    nearest_k_candidates,
)
from pixorjax.core.buckets import bucket, geometric

# Default relative ridge of the representatives' regression (``interpolation``): lambda =
# RIDGE x the mean diagonal of X_r^T X_r; chosen by experiments/interpolation_sweep.py
# (results/interpolation_sweep.json; the README gives the table).
RIDGE = 1e-3
EPS = 1e-30  # the least distance term of the inverse-distance weights (a normal float32)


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
        nearest its own cluster's (:func:`pixorjax.cluster.kmeans.centre_graph`): [F, m]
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
        scale = jnp.sum(jnp.where(valid[:, None], d2, 0.0)) / (jnp.sum(valid) * q)
        # a ray at a representative (d2 = 0) takes nearly all the weight; the floor is a
        # normal float32 (1e-9 x a tiny mean would flush to 0: 1 / 0, then inf / inf)
        w = 1.0 / (d2 + jnp.maximum(1e-9 * scale, EPS))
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
        # is slower (the same sums; timed at 512x512, no script)
        rgb = rgb + jnp.sum(interp.delta[:, :, None] * coef[None], axis=1)
    return jnp.clip(rgb, 0.0, 1.0)
