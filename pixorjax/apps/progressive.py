"""Progressive re-rendering with error control: the cluster image of a TF at once, then
its foreground rays made exact in order of an estimated error, ending at the exact
image.

A TF change first gives Algorithm 1's image (paper Sec. 3.5.1): every member takes its
representative's RGB and its own Eq. 4 alpha. :func:`refine` then recomposites the
members from the view's cached samples (Eq. 1, no volume access), a batch of rays at a
time, and writes them into one image buffer. The order comes from an
:class:`Estimator`: ``"check"`` makes a few members of every cluster exact first and
refines the clusters whose checked members were most wrong; ``"random"`` is uniform
random order, the baseline an estimator must beat. After each batch the estimator also
says how wrong the rest of the image still is (``estimated_psnr``), from the errors seen
so far. When every foreground ray is refined the image is the exact one.

Arrays are "dtype, meaning, [shape]"; F foreground rays, k clusters, R pixels.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterator

import numpy as np

from pixorjax.core.buckets import geometric
from pixorjax.core.image import psnr_of_mse
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.exact import cached_fn
from pixorjax.renderer.samples import ForegroundSamples, make_alpha_bounds_fn, make_rows_fn

DEFAULT_STEPS = None  # batches double in size from the first (see refine)
GROWTH = 2  # each batch this many times the last: a call costs a fixed ~0.6 ms on the
# CPU besides its rays (experiments/progressive_bench.py), so doubling keeps the calls to
# about log2(F / first batch) while the first improvements come after few rays


@dataclasses.dataclass(frozen=True)
class Budget:
    """When refinement stops: at the first of the limits given (none: at the exact image).

    Attributes:
      seconds: float > 0, wall time from the TF change (the cluster image included); the
        last batch may end past it (at most one batch over).
      fraction: float > 0, the same as a fraction of the view's exact frame time (the
        caller converts it, e.g. :meth:`pixorjax.apps.viewer.Viewer.refine`).
      rays: int >= 0, foreground rays refined at most (exactly this many, when there
        are as many).
      target_psnr: float, dB: stop once the estimated PSNR reaches it.
    """

    seconds: float | None = None
    fraction: float | None = None
    rays: int | None = None
    target_psnr: float | None = None

    def __post_init__(self):
        for name in ("seconds", "fraction"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int | float) and not isinstance(v, bool)
                                      and math.isfinite(v) and v > 0):
                raise ValueError(f"budget {name} must be a finite number > 0, got {v!r}")
        if self.rays is not None and (isinstance(self.rays, bool)
                                      or not isinstance(self.rays, int | np.integer)
                                      or self.rays < 0):
            raise ValueError(f"budget rays must be an integer >= 0, got {self.rays!r}")
        t = self.target_psnr
        if t is not None and not (isinstance(t, int | float) and not isinstance(t, bool)
                                  and math.isfinite(t)):
            raise ValueError(f"budget target_psnr must be a finite number of dB, got {t!r}")

    def with_frame(self, frame_s: float) -> Budget:
        """``fraction`` turned into ``seconds`` (the smaller of the two when both are
        given), for an exact frame of ``frame_s`` seconds."""
        if self.fraction is None:
            return self
        s = self.fraction * frame_s
        return dataclasses.replace(self, fraction=None,
                                   seconds=s if self.seconds is None else min(s, self.seconds))


@dataclasses.dataclass(frozen=True)
class RefineStep:
    """One image of a refinement.

    Attributes:
      image: float32, premultiplied RGBA [H, W, 4]: the one buffer that every step
        writes into (copy it to keep a step's image).
      rays_refined: foreground rays made exact so far.
      rays: foreground rays of the view.
      estimated_psnr: dB, the estimator's PSNR of ``image`` against the exact image
        (inf once every ray is refined; None before any error was seen).
      elapsed_s: seconds since the TF change.
      done: every foreground ray is refined (``image`` is the exact image).
    """

    image: np.ndarray
    rays_refined: int
    rays: int
    estimated_psnr: float | None
    elapsed_s: float
    done: bool


@dataclasses.dataclass
class RefineState:
    """What an estimator sees: the clustering and the errors found so far.

    Attributes:
      labels: int64, cluster of each foreground ray, [F].
      num_clusters: k.
      refined: bool, rays already exact, [F].
      error: float64, squared RGBA error of each refined ray's cluster-rendered value
        against its exact one (0 where not refined), [F].
      num_pixels: R, pixels of the image (the PSNR's mean runs over all of them).
      bound: float64, an upper bound on each ray's squared RGBA error in the cluster
        image (:func:`error_bounds`), [F]; None unless the estimator ``needs_bound``.
    """

    labels: np.ndarray
    num_clusters: int
    refined: np.ndarray
    error: np.ndarray
    num_pixels: int
    bound: np.ndarray | None = None

    def record(self, rows: np.ndarray, error: np.ndarray) -> None:
        self.refined[rows] = True
        self.error[rows] = error


class Estimator:
    """How refinement orders rays and estimates the error left.

    ``first(state, rng)`` gives the rows refined before any error is known;
    ``order(state, rng)`` the remaining rows, most wrong first, once those are seen;
    ``remaining(state)`` the estimated sum of squared errors of the unrefined rays.
    """

    name = "estimator"
    needs_bound = False  # refine computes RefineState.bound for it

    def first(self, state: RefineState, rng: np.random.Generator) -> np.ndarray:
        raise NotImplementedError

    def order(self, state: RefineState, rng: np.random.Generator) -> np.ndarray:
        raise NotImplementedError

    def remaining(self, state: RefineState) -> float:
        raise NotImplementedError


class RandomOrder(Estimator):
    """Uniform random order; the error left is the mean error seen so far times the rays
    left (unbiased: the refined rays are a uniform sample). ``first`` refines as many
    rays as ``checks`` per cluster, so that it starts where :class:`CheckRays` does."""

    name = "random"

    def __init__(self, checks: int = 1):
        self.checks = _checks(checks)

    def first(self, state, rng):
        f = state.labels.size
        n = min(f, self.checks * state.num_clusters)
        return np.sort(rng.choice(f, size=n, replace=False))

    def order(self, state, rng):
        return rng.permutation(np.flatnonzero(~state.refined))

    def remaining(self, state):
        seen = state.refined.sum()
        left = state.refined.size - seen
        return 0.0 if left == 0 else float(state.error[state.refined].mean()) * left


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
        # a random rank of every ray within its cluster; the first `checks` are drawn
        order = rng.permutation(state.labels.size)
        by_cluster = order[np.argsort(state.labels[order], kind="stable")]
        sizes = np.bincount(state.labels, minlength=state.num_clusters)
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        rank = np.empty(state.labels.size, np.int64)
        rank[by_cluster] = np.arange(state.labels.size) - np.repeat(starts, sizes)
        return np.flatnonzero(rank < self.checks)

    def per_ray(self, state) -> np.ndarray:
        """float64, each cluster's expected squared error per ray, [k]: the mean of its
        refined members, shrunk toward the mean of all refined rays by ``prior`` rays
        there. A few checks of a cluster whose errors are skewed (most members right, a
        few far off) miss its rare large errors more often than not; without the
        shrinkage the clusters that looked right are refined last, and the error left
        is underestimated (the estimate optimistic)."""
        k = state.num_clusters
        seen = np.bincount(state.labels, weights=state.refined, minlength=k)
        total = np.bincount(state.labels, weights=state.error, minlength=k)
        overall = state.error[state.refined].mean() if state.refined.any() else 0.0
        return (total + self.prior * overall) / (seen + self.prior)

    def order(self, state, rng):
        rows = rng.permutation(np.flatnonzero(~state.refined))
        worst = -self.per_ray(state)[state.labels[rows]]
        return rows[np.argsort(worst, kind="stable")]

    def remaining(self, state):
        left = np.bincount(state.labels, weights=~state.refined,
                           minlength=state.num_clusters)
        return float(np.dot(self.per_ray(state), left))


class ErrorBound(Estimator):
    """Guaranteed: every ray's squared error is bounded from its samples' opacity bounds
    (:func:`error_bounds`), the rays are refined in decreasing order of their bound, and
    the error left is the sum of the unrefined rays' bounds, so ``estimated_psnr`` is a
    lower bound on the true PSNR (not an estimate). Rays whose samples all lie where
    the TF is (nearly) transparent have bounds near 0 and come last."""

    name = "bound"
    needs_bound = True

    def first(self, state, rng):
        return np.zeros(0, np.int64)

    def order(self, state, rng):
        rows = np.flatnonzero(~state.refined)
        return rows[np.argsort(-state.bound[rows], kind="stable")]

    def remaining(self, state):
        return float(state.bound[~state.refined].sum())


def error_bounds(approx: np.ndarray, alpha_lo: np.ndarray, alpha_hi: np.ndarray,
                 colors: np.ndarray) -> np.ndarray:
    """float64, an upper bound on the squared RGBA error of each ray's approximate value,
    [F]. The exact premultiplied RGB of a ray lies in [0, alpha * max colour] per
    channel and its alpha in [``alpha_lo``, ``alpha_hi``] (float [F] each); the bound is
    the squared distance from ``approx`` (float [F, 4]) to the farthest point of that
    box. ``colors``: the TF's group colours, [m, 3]."""
    top = np.asarray(colors, np.float64).max(axis=0)  # [3]
    a = np.asarray(approx, np.float64)
    hi_rgb = np.asarray(alpha_hi, np.float64)[:, None] * top[None, :]
    rgb = np.maximum(np.abs(a[:, :3]), np.abs(a[:, :3] - hi_rgb))
    alpha = np.maximum(np.abs(a[:, 3] - alpha_lo), np.abs(a[:, 3] - alpha_hi))
    return np.sum(rgb ** 2, axis=1) + alpha ** 2


def _checks(checks) -> int:
    if isinstance(checks, bool) or not isinstance(checks, int) or checks < 1:
        raise ValueError(f"checks must be an integer >= 1, got {checks!r}")
    return checks


ESTIMATORS: dict[str, type[Estimator]] = {"bound": ErrorBound, "check": CheckRays,
                                          "random": RandomOrder}


def get_estimator(estimator) -> Estimator:
    """An :class:`Estimator` instance, or one built from its registered name."""
    if isinstance(estimator, Estimator):
        return estimator
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {sorted(ESTIMATORS)} or an Estimator, "
                         f"got {estimator!r}")
    return ESTIMATORS[estimator]()


@dataclasses.dataclass(frozen=True)
class RefineInputs:
    """A view ready for refinement under one TF.

    Attributes:
      samples: the view's cached foreground samples (rows in :class:`ForegroundSamples`
        order, may be padded), on the device.
      rays: F, foreground rays (the first F rows of ``samples``).
      labels: int64, cluster of each foreground ray, [F].
      num_clusters: k.
      pixels: int64, pixel (row-major) of each foreground ray, [F].
      shape: (H, W), the image size.
      render_config: the renderer's settings (step, early stop) of the exact image.
    """

    samples: ForegroundSamples
    rays: int
    labels: np.ndarray
    num_clusters: int
    pixels: np.ndarray
    shape: tuple[int, int]
    render_config: RenderConfig = RenderConfig()


def refine(inputs: RefineInputs, tf, first_image: Callable[[], np.ndarray], *,
           estimator="check", budget: Budget | None = None, steps: int | None = DEFAULT_STEPS,
           seed: int = 0, clock: Callable[[], float] = time.perf_counter
           ) -> Iterator[RefineStep]:
    """Yield the cluster image of ``tf``, then images refined batch by batch, until the
    budget is spent or the image is exact.

    Args:
      inputs: the view (:class:`RefineInputs`).
      tf: the TF (of the view's palette).
      first_image: returns float32 [H, W, 4], the cluster-rendered image of ``tf``
        (timed as part of the refinement).
      estimator: a registered name (``ESTIMATORS``) or an :class:`Estimator`.
      budget: when to stop (:class:`Budget` with ``fraction`` already converted; None:
        at the exact image).
      steps: None (default): after the estimator's ``first`` rows, each batch is
        ``GROWTH`` times the last; an int >= 1: that many equal batches from the cluster
        image to the exact one (the first being the ``first`` rows).
      seed: the random draws of the estimator (check rays, random order).
      clock: the timer (tests give a fake one).
    """
    est, budget = get_estimator(estimator), budget or Budget()
    if budget.fraction is not None:
        raise ValueError("budget fraction: convert it with Budget.with_frame(frame_s)")
    if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int)
                              or steps < 1):
        raise ValueError(f"steps must be None or an integer >= 1, got {steps!r}")
    t0 = clock()
    h, w = inputs.shape
    buffer = np.array(first_image(), np.float32).reshape(h * w, 4)
    f = inputs.rays
    state = RefineState(labels=inputs.labels, num_clusters=inputs.num_clusters,
                        refined=np.zeros(f, bool), error=np.zeros(f), num_pixels=h * w)
    rng = np.random.default_rng(seed)
    refine_rows = _batch_fn(inputs, tf)
    if est.needs_bound:
        state.bound = _bounds(inputs, tf, buffer[inputs.pixels])

    def step(estimated):
        done = bool(state.refined.all())
        return RefineStep(image=buffer.reshape(h, w, 4), rays_refined=int(state.refined.sum()),
                          rays=f, estimated_psnr=math.inf if done else estimated,
                          elapsed_s=clock() - t0, done=done)

    current = step(None)
    yield current
    limit = f if budget.rays is None else min(f, budget.rays)
    pending = np.asarray(est.first(state, rng), np.int64)
    batch = (max(1, -(-f // steps)) if steps is not None
             else max(1, pending.size or inputs.num_clusters))
    queue = None
    while not current.done and current.rays_refined < limit and not _spent(current, budget):
        if queue is None and pending.size == 0:
            queue = est.order(state, rng)
        if queue is None:
            rows = pending
        else:
            rows, batch = queue[:batch], batch if steps is not None else batch * GROWTH
        rows = rows[:limit - current.rays_refined]
        if queue is not None:
            queue = queue[rows.size:]
        pending = pending[:0]
        exact = refine_rows(rows)
        pix = inputs.pixels[rows]
        state.record(rows, np.sum((exact.astype(np.float64) - buffer[pix]) ** 2, axis=1))
        buffer[pix] = exact
        current = step(psnr_of_mse(est.remaining(state) / (h * w * 4)))
        yield current


def _spent(step: RefineStep, budget: Budget) -> bool:
    if budget.seconds is not None and step.elapsed_s >= budget.seconds:
        return True
    return (budget.target_psnr is not None and step.estimated_psnr is not None
            and step.estimated_psnr >= budget.target_psnr)


def _bounds(inputs: RefineInputs, tf, approx: np.ndarray) -> np.ndarray:
    """:func:`error_bounds` of the foreground rays' cluster-image values ``approx``
    [F, 4] under ``tf`` (alpha bounds from the cached samples; with early stop the exact
    alpha may be lower, so its lower bound is 0)."""
    fn = cached_fn(make_alpha_bounds_fn, inputs.render_config)
    lo, hi = (np.asarray(x, np.float64)[:inputs.rays] for x in fn(inputs.samples.values, tf))
    if inputs.render_config.early_stop > 0:
        lo = np.zeros_like(lo)
    return error_bounds(approx, lo, hi, np.asarray(tf.colors))


def _batch_fn(inputs: RefineInputs, tf) -> Callable[[np.ndarray], np.ndarray]:
    """``rows -> float32 [len(rows), 4]``: the exact RGBA of those rows, from one jitted
    function whose batch is padded to a geometric bucket (one compilation per bucket)."""
    fn = cached_fn(make_rows_fn, inputs.render_config)
    values, length = inputs.samples.values, inputs.samples.length

    def run(rows: np.ndarray) -> np.ndarray:
        order = np.argsort(rows, kind="stable")  # ascending rows: ascending lengths
        n = rows.size
        padded = np.full(geometric(n), rows[order[-1]], np.int32)
        padded[:n] = rows[order]
        out = np.asarray(fn(values, length, padded, tf))[:n]
        result = np.empty_like(out)
        result[order] = out
        return result

    return run
