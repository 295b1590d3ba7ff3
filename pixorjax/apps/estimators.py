"""How progressive refinement (:mod:`pixorjax.apps.progressive`) orders the rays of a
cluster image and estimates the error it has left: one small interface,
:class:`Estimator`, and its variants by name in :data:`ESTIMATORS`.

* ``"spread"`` (:class:`NeighbourSpread`): the representatives are made exact first;
  every other ray's error is then estimated by how much the representatives its colour
  is interpolated from disagree under the TF, plus the width of its alpha bounds, and
  capped at its error bound.
* ``"bound"`` (:class:`ErrorBound`): the rays of largest guaranteed error first; the
  error left is the sum of the bounds (so ``estimated_psnr`` is a lower bound).
* ``"check"`` (:class:`CheckRays`): a few random members of every cluster first, then
  the clusters whose checked members were most wrong.
* ``"random"`` (:class:`RandomOrder`): uniform random order, the baseline.

Estimators with ``needs_bound`` start from the cluster image clipped to every ray's box
of possible exact values (:func:`pixorjax.cluster.error.ray_box`); a ray whose box is a
point is exact without compositing ("bounded").

Arrays are "dtype, meaning, [shape]"; F foreground rays, k clusters.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from pixorjax.cluster.error import make_error_fns
from pixorjax.renderer.exact import cached_fn


@dataclasses.dataclass
class RefineState:
    """What an estimator sees of one refinement: the clustering, the values shown and the
    errors found so far.

    Attributes:
      labels: int64, cluster of each foreground ray, [F].
      num_clusters: k.
      num_pixels: R, pixels of the image (the PSNR's mean runs over all of them).
      values: float32, each ray's value in the image now, premultiplied RGBA, [F, 4].
      refined: bool, rays made exact by compositing their samples, [F].
      bounded: bool, rays known exactly (to 1e-6 per channel) from their bounds alone,
        never composited, [F].
      free: bool, refined rays whose exact values came with the cluster image (the
        representatives, which Algorithm 1 composites anyway), [F]: not a sample of
        the other rays' errors.
      error: float64, squared RGBA error of each refined ray's value before it was
        refined (0 elsewhere), [F].
      bound: float64, an upper bound on each ray's squared error now, [F] (None unless
        the estimator ``needs_bound``).
      alpha_width: float64, the width of each ray's alpha bounds, [F] (with ``bound``).
      inputs: the view (:class:`pixorjax.apps.progressive.RefineInputs`): its
        representatives and interpolation.
      score: float64, the estimator's own per-ray estimate, [F], once it has one.
    """

    labels: np.ndarray
    num_clusters: int
    num_pixels: int
    values: np.ndarray
    refined: np.ndarray
    bounded: np.ndarray
    error: np.ndarray
    free: np.ndarray | None = None
    bound: np.ndarray | None = None
    alpha_width: np.ndarray | None = None
    inputs: object = None
    score: np.ndarray | None = None

    @property
    def left(self) -> np.ndarray:
        """bool, rays neither refined nor bounded, [F]."""
        return ~(self.refined | self.bounded)

    @property
    def sampled(self) -> np.ndarray:
        """bool, refined rays other than the free ones, [F]."""
        return self.refined if self.free is None else self.refined & ~self.free

    def record(self, rows: np.ndarray, exact: np.ndarray) -> None:
        """Rows ``rows`` made exact: their values ``exact`` (float32 [B, 4])."""
        self.error[rows] = np.sum((exact.astype(np.float64) - self.values[rows]) ** 2, axis=1)
        self.refined[rows] = True
        self.values[rows] = exact
        if self.bound is not None:
            self.bound[rows] = 0.0


class Estimator:
    """How refinement orders rays and estimates the error left.

    ``first(state, rng)``: the rows refined before any error is known; ``order(state,
    rng)``: the rows left (:attr:`RefineState.left`), most wrong first, once those are
    seen; ``estimate(state)``: float64, each ray's estimated squared error [F] (0 where
    exact; None for an estimator without a per-ray estimate); ``remaining(state)``: the
    estimated sum of squared errors of the rays left.
    """

    name = "estimator"
    needs_bound = False  # refine clips to the bounds and fills RefineState.bound for it

    def first(self, state: RefineState, rng: np.random.Generator) -> np.ndarray:
        raise NotImplementedError

    def order(self, state: RefineState, rng: np.random.Generator) -> np.ndarray:
        rows = np.flatnonzero(state.left)
        return rows[np.argsort(-self.estimate(state)[rows])]

    def estimate(self, state: RefineState) -> np.ndarray | None:
        raise NotImplementedError

    def remaining(self, state: RefineState) -> float:
        return float(self.estimate(state)[state.left].sum())


class RandomOrder(Estimator):
    """Uniform random order; the error left is the mean error seen so far times the rays
    left (unbiased: the refined rays are a uniform sample). ``first`` refines as many
    rays as ``checks`` per cluster, so that it starts where :class:`CheckRays` does."""

    name = "random"

    def __init__(self, checks: int = 1):
        self.checks = _checks(checks)

    def first(self, state, rng):
        rows = np.flatnonzero(state.left)
        n = min(rows.size, self.checks * state.num_clusters)
        return np.sort(rng.choice(rows, size=n, replace=False))

    def order(self, state, rng):
        return rng.permutation(np.flatnonzero(state.left))

    def estimate(self, state):
        return None

    def remaining(self, state):
        left, seen = int(state.left.sum()), state.sampled
        if left == 0:
            return 0.0
        return float(state.error[seen].mean()) * left if seen.any() else None


class CheckRays(Estimator):
    """``checks`` random members of every cluster are made exact first; a cluster's
    error per ray is then the mean squared error of its members refined so far (shrunk
    toward the mean of all refined rays by ``prior`` rays: :meth:`per_ray`), and the
    clusters are refined in decreasing order of it (each cluster's members in random
    order, so the running mean stays a uniform sample of the cluster)."""

    name = "check"

    def __init__(self, checks: int = 1, prior: float = 1.0):
        self.checks = _checks(checks)
        if not (math.isfinite(prior) and prior >= 0):
            raise ValueError(f"prior must be a finite number >= 0, got {prior!r}")
        self.prior = float(prior)

    def first(self, state, rng):
        # a random rank of every ray left within its cluster; the first `checks` drawn
        rows = np.flatnonzero(state.left)
        labels = state.labels[rows]
        order = rng.permutation(rows.size)
        by_cluster = order[np.argsort(labels[order], kind="stable")]
        sizes = np.bincount(labels, minlength=state.num_clusters)
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        rank = np.empty(rows.size, np.int64)
        rank[by_cluster] = np.arange(rows.size) - np.repeat(starts, sizes)
        return rows[rank < self.checks]

    def per_ray(self, state) -> np.ndarray:
        """float64, each cluster's expected squared error per ray, [k]: the mean of its
        refined members, shrunk toward the mean of all refined rays by ``prior`` rays
        there. A few checks of a cluster whose errors are skewed (most members right, a
        few far off) miss its rare large errors more often than not; without the
        shrinkage the clusters that looked right are refined last, and the error left
        is underestimated (the estimate optimistic)."""
        k, sampled = state.num_clusters, state.sampled
        seen = np.bincount(state.labels, weights=sampled, minlength=k)
        total = np.bincount(state.labels, weights=np.where(sampled, state.error, 0.0),
                            minlength=k)
        overall = state.error[sampled].mean() if sampled.any() else 0.0
        return (total + self.prior * overall) / (seen + self.prior)

    def order(self, state, rng):
        rows = rng.permutation(np.flatnonzero(state.left))
        worst = -self.per_ray(state)[state.labels[rows]]
        return rows[np.argsort(worst, kind="stable")]

    def estimate(self, state):
        return np.where(state.left, self.per_ray(state)[state.labels], 0.0)

    def remaining(self, state):
        return float(self.estimate(state)[state.left].sum()) if state.sampled.any() else None


class ErrorBound(Estimator):
    """Guaranteed: every ray's squared error is bounded from its Eq. 4 counts
    (:func:`pixorjax.cluster.error.ray_box`), the rays are refined in decreasing order of
    their bound, and the error left is the sum of the unrefined rays' bounds, so
    ``estimated_psnr`` is a lower bound on the true PSNR (not an estimate)."""

    name = "bound"
    needs_bound = True

    def first(self, state, rng):
        return np.zeros(0, np.int64)

    def estimate(self, state):
        return np.where(state.left, state.bound, 0.0)


class NeighbourSpread(Estimator):
    """The representatives first (exact, they give every cluster's colour under the
    TF); then each ray's squared error is estimated as the spread of its interpolating
    representatives' exact RGB about its own (:func:`pixorjax.cluster.error.
    neighbour_spread`) plus the square of its alpha bounds' width, capped at its error
    bound. The error left is that estimate scaled by the ratio of the true to the
    estimated error of the rays refined since (1 before any), still capped at the
    bounds: never more than the guaranteed bound."""

    name = "spread"
    needs_bound = True

    def first(self, state, rng):
        reps = np.asarray(state.inputs.representatives, np.int64)
        return np.sort(reps[state.left[reps]])

    def scores(self, state) -> np.ndarray | None:
        """float64, each ray's estimate before calibration, [F], once every
        representative is exact (None before)."""
        if state.score is None:
            reps = np.asarray(state.inputs.representatives, np.int64)
            if state.left[reps].any():
                return None
            state.score = np.minimum(_spread(state) + state.alpha_width ** 2, state.bound)
        return state.score

    def estimate(self, state):
        s = self.scores(state)
        if s is None:
            return np.where(state.left, state.bound, 0.0)
        seen = state.sampled.copy()
        seen[state.inputs.representatives] = False
        guess = s[seen].sum()
        ratio = state.error[seen].sum() / guess if guess > 0 else 1.0
        return np.where(state.left, np.minimum(ratio * s, state.bound), 0.0)

    def order(self, state, rng):
        rows = np.flatnonzero(state.left)
        return rows[np.argsort(-self.scores(state)[rows])]


def _spread(state: RefineState) -> np.ndarray:
    """float64, :func:`pixorjax.cluster.error.neighbour_spread` of every ray's value now,
    from the representatives' exact RGB (rows padded to the view's buckets)."""
    inputs = state.inputs
    f = state.labels.size
    nb, w = inputs.neighbours, inputs.weights
    fp = int(nb.shape[0])
    k = state.num_clusters
    kp = max(k, int(inputs.clusters_padded))
    reps = np.asarray(inputs.representatives, np.int64)
    rep_rgb = np.zeros((kp, 3), np.float32)
    rep_rgb[:k] = state.values[reps, :3]
    rgb = np.zeros((fp, 3), np.float32)
    rgb[:f] = state.values[:, :3]
    spread = cached_fn(make_error_fns, inputs.render_config)[1]
    return np.asarray(spread(nb, w, rep_rgb, rgb), np.float64)[:f]


def _checks(checks) -> int:
    if isinstance(checks, bool) or not isinstance(checks, int) or checks < 1:
        raise ValueError(f"checks must be an integer >= 1, got {checks!r}")
    return checks


ESTIMATORS: dict[str, type[Estimator]] = {"bound": ErrorBound, "check": CheckRays,
                                          "random": RandomOrder, "spread": NeighbourSpread}


def get_estimator(estimator) -> Estimator:
    """An :class:`Estimator` instance, or one built from its registered name."""
    if isinstance(estimator, Estimator):
        return estimator
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {sorted(ESTIMATORS)} or an Estimator, "
                         f"got {estimator!r}")
    return ESTIMATORS[estimator]()
