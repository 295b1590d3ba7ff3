"""Progressive re-rendering with error control: the cluster image of a TF at once, then
its foreground rays made exact in order of an estimated error, ending at the exact
image.

A TF change first gives Algorithm 1's image (paper Sec. 3.5.1): every member takes an
RGB interpolated from representatives and its own Eq. 4 alpha. :func:`refine` then
clips it to the box of values each ray's exact RGBA can take (from its Eq. 4 counts;
rays whose box is a point are then exact, "bounded") and recomposites the other rays
from the view's cached samples (Eq. 1, no volume access), a batch at a time, into one
image buffer. The order comes from an estimator (:mod:`pixorjax.apps.estimators`),
which also says how wrong the rest of the image still is (``estimated_psnr``). When
every foreground ray is refined or bounded the image is the exact one.

Arrays are "dtype, meaning, [shape]"; F foreground rays, k clusters, R pixels.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterator

import numpy as np

from pixorjax.apps.estimators import Estimator, RefineState, get_estimator
from pixorjax.cluster.error import make_error_fns
from pixorjax.core.image import psnr_of_mse
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.exact import cached_fn
from pixorjax.renderer.samples import ForegroundSamples, make_rows_fn

DEFAULT_STEPS = None  # batches grow geometrically from the first (see refine)
GROWTH = 4  # each batch this many times the last: a call has a fixed cost besides its
# rays, and batches cost more per ray than one pass over all of them
# (experiments/rows_chunk_sweep.py), so the calls stay few, about log4(F / first batch),
# while the first batches stay small. (Not tuned: it quantizes rays_to_db in
# experiments/progressive_bench.py to steps of about 17% and 51% of the rays.)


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
      image: float32, premultiplied RGBA [H, W, 4]: the first step's is the cluster
        image as rendered (read-only); every later step's is one buffer, a copy of it
        made once, that each step writes into (copy a step's image to keep it).
      rays_refined: foreground rays made exact by compositing so far.
      rays_bounded: foreground rays exact from their bounds alone (no compositing).
      rays: foreground rays of the view.
      estimated_psnr: dB, the estimator's PSNR of ``image`` against the exact image
        (inf once every ray is exact; None before any error was seen).
      elapsed_s: seconds since the TF change.
      done: every foreground ray is exact (``image`` is the exact image).
    """

    image: np.ndarray
    rays_refined: int
    rays_bounded: int
    rays: int
    estimated_psnr: float | None
    elapsed_s: float
    done: bool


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
      counts: float32 (or int), Eq. 4's samples per value bin of every ray, [F', m *
        bins] (F' >= F rows padded with zeros, on the device); None: no bounds.
      representatives: int64, the foreground row of each cluster's representative, [k].
      neighbours, weights: int32 and float32, each ray's interpolating representatives
        and their weights, [F', q] (:class:`pixorjax.cluster.interpolation.
        Interpolation`; q = 1 and weight 1 for a view that copies its representative's
        RGB).
      clusters_padded: k' >= k, the rows ``neighbours`` index into after padding.
    """

    samples: ForegroundSamples
    rays: int
    labels: np.ndarray
    num_clusters: int
    pixels: np.ndarray
    shape: tuple[int, int]
    render_config: RenderConfig = RenderConfig()
    counts: object = None
    representatives: np.ndarray | None = None
    neighbours: object = None
    weights: object = None
    clusters_padded: int = 0


RESOLVED = 1e-12  # squared error bound under which a ray counts as exact: 1e-6 a channel


class Refinement:
    """The host-side bookkeeping of one refinement: the image buffer, the estimator's
    :class:`RefineState` and the jitted exact rows.

    Args:
      inputs: the view (:class:`RefineInputs`).
      tf: the TF (of the view's palette).
      image: float32, the cluster image of ``tf``, [H, W, 4] (copied into the buffer).
      estimator: a registered name (:data:`pixorjax.apps.estimators.ESTIMATORS`) or an
        :class:`~pixorjax.apps.estimators.Estimator`.
    """

    def __init__(self, inputs: RefineInputs, tf, image, estimator="spread"):
        self.inputs, self.tf = inputs, tf
        self.estimator: Estimator = get_estimator(estimator)
        h, w = inputs.shape
        self.buffer = np.array(image, np.float32).reshape(h * w, 4)
        self.image = self.buffer.reshape(h, w, 4)  # the one image every step shows
        f = inputs.rays
        self.state = RefineState(labels=inputs.labels, num_clusters=inputs.num_clusters,
                                 num_pixels=h * w, values=self.buffer[inputs.pixels],
                                 refined=np.zeros(f, bool), bounded=np.zeros(f, bool),
                                 free=np.zeros(f, bool), error=np.zeros(f), inputs=inputs)
        self._rows = _batch_fn(inputs, tf)

    def clip_to_bounds(self) -> None:
        """Clip every ray's value to its box of possible exact values, fill the state's
        ``bound`` and ``alpha_width`` and mark the rays whose bound is at most
        ``RESOLVED`` as bounded (exact without compositing)."""
        inputs, f = self.inputs, self.inputs.rays
        if inputs.counts is None:
            raise ValueError(f"estimator {self.estimator.name!r} needs the view's Eq. 4 "
                             "counts (RefineInputs.counts)")
        box = cached_fn(make_error_fns, inputs.render_config)[0]
        approx = np.zeros((int(inputs.counts.shape[0]), 4), np.float32)
        approx[:f] = self.state.values
        clipped, bound, width = (np.asarray(x)[:f] for x in box(inputs.counts, self.tf, approx))
        self.state.values[:] = clipped
        self.buffer[inputs.pixels] = clipped
        self.state.bound = bound.astype(np.float64)
        self.state.alpha_width = width.astype(np.float64)
        self.state.bounded[:] = self.state.bound <= RESOLVED

    def refine(self, rows: np.ndarray) -> None:
        """Make the foreground rows ``rows`` (int [B]) exact in the buffer."""
        if rows.size == 0:
            return
        exact = self._rows(rows)
        self.state.record(rows, exact)
        self.buffer[self.inputs.pixels[rows]] = exact

    def take_representatives(self, exact: np.ndarray, limit: int) -> None:
        """Write the representatives' exact values ``exact`` (float32 [k, 4], cluster
        order: what the cluster render composited anyway) into the buffer, as refined
        rays that cost nothing (``RefineState.free``); at most ``limit`` of them."""
        reps = np.asarray(self.inputs.representatives, np.int64)
        keep = np.flatnonzero(self.state.left[reps])[:max(0, limit)]
        rows = reps[keep]
        self.state.record(rows, np.asarray(exact, np.float32)[keep])
        self.state.free[rows] = True
        self.buffer[self.inputs.pixels[rows]] = self.state.values[rows]

    def step(self, elapsed_s: float, estimated: float | None) -> RefineStep:
        """The :class:`RefineStep` of the buffer now."""
        s = self.state
        done = not s.left.any()
        return RefineStep(image=self.image,
                          rays_refined=int(s.refined.sum()), rays_bounded=int(s.bounded.sum()),
                          rays=self.inputs.rays,
                          estimated_psnr=math.inf if done else estimated,
                          elapsed_s=elapsed_s, done=done)

    def estimated_psnr(self) -> float | None:
        """dB, the estimator's PSNR of the buffer against the exact image (None when it
        has no estimate yet)."""
        s = self.state
        if not s.left.any():
            return math.inf
        left = self.estimator.remaining(s)
        return None if left is None else psnr_of_mse(left / (s.num_pixels * 4))


def refine(inputs: RefineInputs, tf, first_image: Callable[[], np.ndarray], *,
           estimator="spread", budget: Budget | None = None, steps: int | None = DEFAULT_STEPS,
           seed: int = 0, clock: Callable[[], float] = time.perf_counter
           ) -> Iterator[RefineStep]:
    """Yield the cluster image of ``tf``, then images refined batch by batch, until the
    budget is spent or the image is exact.

    Args:
      inputs: the view (:class:`RefineInputs`).
      tf: the TF (of the view's palette).
      first_image: returns float32 [H, W, 4], the cluster-rendered image of ``tf``
        (timed as part of the refinement), or that image and the exact RGBA of the
        representatives, float32 [k, 4] (the cluster render composites them anyway:
        :meth:`~pixorjax.apps.clustered.ClusteredView.image_and_representatives`), which
        are then shown at once with the bounds.
      estimator: a registered name (:data:`pixorjax.apps.estimators.ESTIMATORS`) or an
        :class:`~pixorjax.apps.estimators.Estimator`.
      budget: when to stop (:class:`Budget` with ``fraction`` already converted; None:
        at the exact image).
      steps: None (default): after the estimator's first rows, each batch is ``GROWTH``
        times the one before; an int >= 1: batches of F / ``steps`` rays after those.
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
    image, reps = first_image(), None
    if isinstance(image, tuple):
        image, reps = image
    # the cluster image as rendered, before any bookkeeping (the buffer is a copy)
    current = RefineStep(image=image, rays_refined=0, rays_bounded=0, rays=inputs.rays,
                         estimated_psnr=None, elapsed_s=clock() - t0, done=inputs.rays == 0)
    yield current
    run = Refinement(inputs, tf, image, est)
    rng = np.random.default_rng(seed)
    limit = inputs.rays if budget.rays is None else min(inputs.rays, budget.rays)
    if (est.needs_bound or reps is not None) and not _spent(current, budget, limit):
        if est.needs_bound:
            run.clip_to_bounds()  # no compositing
        if reps is not None and inputs.representatives is not None:
            run.take_representatives(reps, limit)
        current = run.step(clock() - t0, run.estimated_psnr())
        yield current
    first = np.asarray(est.first(run.state, rng), np.int64)
    batch = (max(1, -(-inputs.rays // steps)) if steps is not None
             else max(1, first.size * GROWTH if first.size else inputs.num_clusters))
    queue = None
    while not _spent(current, budget, limit):
        if first.size:
            rows, first = first, first[:0]
        else:
            queue = est.order(run.state, rng) if queue is None else queue
            rows, queue = queue[:batch], queue[batch:]
            batch = batch if steps is not None else batch * GROWTH
        run.refine(rows[:limit - current.rays_refined])
        current = run.step(clock() - t0, run.estimated_psnr())
        yield current


def _spent(step: RefineStep, budget: Budget, limit: int) -> bool:
    if step.done or step.rays_refined >= limit:
        return True
    if budget.seconds is not None and step.elapsed_s >= budget.seconds:
        return True
    return (budget.target_psnr is not None and step.estimated_psnr is not None
            and step.estimated_psnr >= budget.target_psnr)


def _batch_fn(inputs: RefineInputs, tf) -> Callable[[np.ndarray], np.ndarray]:
    """``rows -> float32 [len(rows), 4]``: the exact RGBA of those rows, from one jitted
    function of a fixed batch (the view's padded rows; the count is traced), so that no
    batch size compiles anew. The chunks are the renderer's: smaller ones, which stop
    sooner in a sparse batch of rows, were faster only on some volumes below a quarter of
    the rays, and slower from a quarter up (experiments/rows_chunk_sweep.py)."""
    fn = cached_fn(make_rows_fn, inputs.render_config)
    values, length = inputs.samples.values, inputs.samples.length
    size = int(length.shape[0])

    def run(rows: np.ndarray) -> np.ndarray:
        order = np.argsort(rows)  # ascending rows: ascending lengths
        n = rows.size
        padded = np.full(size, rows[order[-1]], np.int32)
        padded[:n] = rows[order]
        out = np.asarray(fn(values, length, padded, np.int32(n), tf))[:n]
        result = np.empty_like(out)
        result[order] = out
        return result

    return run
