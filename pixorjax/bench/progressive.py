"""Progressive re-rendering measured: how fast each estimator's refinement
(:func:`pixorjax.apps.progressive.refine`) climbs from the cluster image to the exact
one, against the cluster image alone, the exact recomposite of every foreground ray from
the view's cache (one batch) and the exact DVR frame.

:func:`measure_view` times one orbit view of a volume under the TFs of each family
(:mod:`pixorjax.core.tf_families`), round-robin per TF: the exact DVR frame, then the
other methods in a rotating order. Every time is a fraction of the exact frame of the
same round (same view, same TF). A refinement is timed by a clock that stops while its
steps are scored, so the scoring (true PSNR of the step's image against the exact
image) costs it nothing. VTK's ray caster is timed on the same view where it is
installed. :mod:`pixorjax.bench.progressive_summary` gives the time to a PSNR, the PSNR
at a time, the rays to a PSNR and how well each estimator ranks the rays' errors, and
charts PSNR against time.

Arrays are "dtype, meaning, [shape]"; F foreground rays, k clusters.

Benchmarks layer: built on :class:`pixorjax.apps.viewer.Viewer`.
"""

from __future__ import annotations

import dataclasses
import math
import time
import traceback

import jax
import numpy as np

from pixorjax.apps import progressive
from pixorjax.apps.estimators import ESTIMATORS
from pixorjax.apps.progressive import DEFAULT_STEPS
from pixorjax.apps.viewer import Viewer
from pixorjax.bench.progressive_summary import curves, summarize
from pixorjax.core.camera import Camera
from pixorjax.core.image import psnr_of_mse
from pixorjax.core.tf_families import TF_FAMILIES, family_tf
from pixorjax.eval.timing import machine_info, timed
from pixorjax.renderer.exact import cached_fn
from pixorjax.renderer.samples import make_recomposite_fn


@dataclasses.dataclass(frozen=True)
class ProgressiveConfig:
    """Settings of the progressive benchmark.

    Attributes:
      size: image side in pixels.
      tfs: TFs per family (after one warm-up TF per family, which pays the compiles).
      families: TF families (:data:`pixorjax.core.tf_families.TF_FAMILIES`).
      estimators: refinement orders (:data:`pixorjax.apps.estimators.ESTIMATORS`).
      steps: batches from the cluster image to the exact one (``refine``'s ``steps``).
      seed: the TFs' keys and the estimators' draws.
      azimuth, elevation, distance: the orbit camera of the view (degrees, degrees,
        volume units).
      thresholds: dB, the PSNRs of ``time_to_db`` and ``rays_to_db``.
      fractions: times, as fractions of the exact frame, of ``psnr_at``.
    """

    size: int = 256
    tfs: int = 20
    families: tuple[str, ...] = ("random", "gaussian")
    estimators: tuple[str, ...] = ("spread", "bound", "check", "random")
    steps: int | None = DEFAULT_STEPS
    seed: int = 0
    azimuth: float = 30.0
    elevation: float = 20.0
    distance: float = 3.5
    thresholds: tuple[float, ...] = (35.0, 40.0)
    fractions: tuple[float, ...] = (1 / 12, 1 / 6, 1 / 3)

    def __post_init__(self):
        for name in ("size", "tfs", "steps"):
            v = getattr(self, name)
            if name == "steps" and v is None:  # refine's doubling batches
                continue
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        bad = [f for f in self.families if f not in TF_FAMILIES]
        bad += [e for e in self.estimators if e not in ESTIMATORS]
        if bad or not self.families or not self.estimators:
            raise ValueError(f"unknown or no families/estimators: {bad} (families "
                             f"{sorted(TF_FAMILIES)}, estimators {sorted(ESTIMATORS)})")
        if not self.fractions or min(self.fractions) <= 0:
            raise ValueError(f"fractions must be > 0, got {self.fractions}")

    def camera(self) -> Camera:
        """The view's orbit camera."""
        return Camera.orbit(self.azimuth, self.elevation, self.distance,
                            size=(self.size, self.size))

    def record(self) -> dict:
        """The settings, JSON-ready."""
        return {f.name: (list(v) if isinstance(v, tuple) else v)
                for f in dataclasses.fields(self) for v in [getattr(self, f.name)]}


class PausableClock:
    """``time.perf_counter`` less the time spent inside :meth:`paused` blocks (the
    scoring between a refinement's steps)."""

    def __init__(self):
        self.excluded = 0.0

    def __call__(self) -> float:
        return time.perf_counter() - self.excluded

    def exclude(self, seconds: float) -> None:
        self.excluded += seconds


def _mse(image: np.ndarray, exact: np.ndarray) -> float:
    d = np.asarray(image, np.float64) - np.asarray(exact, np.float64)
    return float(np.mean(d * d))


def run_refinement(viewer: Viewer, tf, estimator: str, exact: np.ndarray, *, steps: int | None,
                   seed: int) -> dict:
    """One refinement of the current view under ``tf`` to the exact image, each step
    scored against ``exact`` (float32 [H, W, 4]) with the clock stopped.

    Returns:
      dict of lists, one entry per step (the cluster image first): ``elapsed_s`` (s,
      from the TF change, scoring excluded), ``rays_refined``, ``psnr`` (dB, true),
      ``estimated_psnr`` (dB; None before any error is seen); and ``rays`` (F).
    """
    view, clock = viewer.current, PausableClock()
    out = {"elapsed_s": [], "rays_refined": [], "rays_bounded": [], "psnr": [],
           "estimated_psnr": []}
    gen = progressive.refine(view.refine_inputs(), tf,
                             lambda: view.image_and_representatives(tf),
                             estimator=estimator, steps=steps, seed=seed, clock=clock)
    step = None
    for step in gen:
        t0 = time.perf_counter()
        out["elapsed_s"].append(step.elapsed_s)
        out["rays_refined"].append(step.rays_refined)
        out["rays_bounded"].append(step.rays_bounded)
        out["psnr"].append(psnr_of_mse(_mse(step.image, exact)))
        out["estimated_psnr"].append(step.estimated_psnr)
        clock.exclude(time.perf_counter() - t0)
    out["rays"] = step.rays
    return out


def _ranks(x: np.ndarray) -> np.ndarray:
    """float64, the rank of each value of ``x`` (ties get their mean rank), [n]."""
    order = np.argsort(x, kind="stable")
    ranks = np.empty(x.size, np.float64)
    ranks[order] = np.arange(x.size)
    _, tie = np.unique(x, return_inverse=True)
    return (np.bincount(tie, weights=ranks) / np.bincount(tie))[tie]


def rank_correlation(a, b) -> float | None:
    """Spearman's rank correlation of two float vectors [n]: the Pearson correlation of
    their ranks, ties averaged (scipy.stats.spearmanr's); None for n < 3 or a constant
    vector."""
    a, b = np.asarray(a, np.float64).ravel(), np.asarray(b, np.float64).ravel()
    if a.size < 3 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return None
    r = float(np.corrcoef(_ranks(a), _ranks(b))[0, 1])
    return r if math.isfinite(r) else None


def first_batch_spearman(viewer: Viewer, tf, estimator: str, cluster: np.ndarray,
                         exact: np.ndarray, *, seed: int) -> float | None:
    """How well ``estimator`` ranks the rays' errors once its first rows are exact: the
    Spearman correlation, over the rays still neither refined nor bounded, between its
    per-ray estimate (:meth:`~pixorjax.apps.estimators.Estimator.estimate`) and the true
    squared error of their values then, against ``exact`` (float32 [H, W, 4]). ``cluster``
    is the cluster image of ``tf``; as in ``refine``, the values are clipped to their
    bounds (if the estimator uses them), the representatives are exact, and the first
    rows are those ``refine`` draws with the same ``seed``. None for an estimator
    without a per-ray estimate (``random``)."""
    view = viewer.current
    run = progressive.Refinement(view.refine_inputs(), tf, cluster, estimator)
    rng = np.random.default_rng(seed)
    if run.estimator.needs_bound:
        run.clip_to_bounds()
    run.take_representatives(view.image_and_representatives(tf)[1], view.labels.size)
    run.refine(np.asarray(run.estimator.first(run.state, rng), np.int64))
    estimate = run.estimator.estimate(run.state)
    if estimate is None:
        return None
    left = run.state.left
    truth = np.asarray(exact, np.float64).reshape(-1, 4)[view.index]
    true = np.sum((truth - run.state.values) ** 2, axis=1)
    return rank_correlation(estimate[left], true[left])


def _attempt(errors: dict, name: str, fn, *args):
    """``fn(*args)``, or None with the failure recorded in ``errors[name]``."""
    try:
        return fn(*args)
    except Exception as err:  # recorded, not fatal
        traceback.print_exc()
        errors[name] = f"{type(err).__name__}: {err}"
        return None


def measure_tf(viewer: Viewer, tf, config: ProgressiveConfig, turn: int = 0,
               vtk=None) -> dict:
    """Every method once on the current view under ``tf``: the exact frame first (the
    reference), VTK's frame of the same view (``vtk``: a
    :class:`~pixorjax.bench.vtk_peer.VTKRayCaster` of its camera, or None), then the
    others in an order rotated by ``turn``.

    Returns:
      dict: ``exact_s``; ``vtk_s`` (with ``vtk``); ``cluster`` and ``recomposite``
      {time_s, psnr}; ``progressive`` {estimator: :func:`run_refinement`'s dict plus
      ``spearman``}; ``errors`` {method: message} of the methods that failed.
    """
    errors, rec = {}, {"progressive": {}}
    exact, rec["exact_s"] = timed(viewer.exact, tf)
    exact = np.asarray(exact)
    if vtk is not None:
        _attempt(errors, "vtk", vtk.set_tf, tf)  # the TF's tables: not timed
        out = _attempt(errors, "vtk", timed, vtk.render)
        if out is not None:
            rec["vtk_s"] = out[1]
    recomp_fn = cached_fn(make_recomposite_fn, viewer.current.render_config)
    view = viewer.current
    names = ["cluster", *config.estimators, "recomposite"]
    turn %= len(names)
    images = {}
    for name in names[turn:] + names[:turn]:
        if name in ("cluster", "recomposite"):
            call = ((lambda: viewer.render(tf)) if name == "cluster" else
                    lambda: np.asarray(recomp_fn(view.samples, tf)).reshape(exact.shape))
            out = _attempt(errors, name, timed, call)
            if out is not None:
                images[name] = np.asarray(out[0])
                rec[name] = {"time_s": out[1], "psnr": psnr_of_mse(_mse(out[0], exact))}
            continue
        run = _attempt(errors, name, lambda e: run_refinement(
            viewer, tf, e, exact, steps=config.steps, seed=config.seed), name)
        if run is not None:
            rec["progressive"][name] = run
    if "cluster" in images:
        for name, run in rec["progressive"].items():
            run["spearman"] = _attempt(errors, f"{name} spearman", lambda e: first_batch_spearman(
                viewer, tf, e, images["cluster"], exact, seed=config.seed), name)
    rec["errors"] = errors
    return rec


def family_tfs(family: str, palette, config: ProgressiveConfig) -> list:
    """The warm-up TF and the ``config.tfs`` measured TFs of ``family`` (the same seed
    gives the same TFs)."""
    key = jax.random.fold_in(jax.random.key(config.seed), sorted(TF_FAMILIES).index(family))
    return [family_tf(family, k, palette) for k in jax.random.split(key, config.tfs + 1)]


def warm_up(viewer: Viewer, tf, config: ProgressiveConfig, vtk=None) -> dict:
    """Every method once on the current view under ``tf`` (the compiles paid):
    seconds of each, cold (:func:`measure_tf`'s record, times only)."""
    rec = measure_tf(viewer, tf, config, vtk=vtk)
    cold = {"exact": rec["exact_s"]}
    cold.update({m: rec[m]["time_s"] for m in ("cluster", "recomposite") if m in rec})
    cold.update({e: r["elapsed_s"][-1] for e, r in rec["progressive"].items()})
    return {"cold_s": cold, "errors": rec["errors"]}


def measure_view(volume, config: ProgressiveConfig, *, log=None, write=None) -> dict:
    """The benchmark on one view of ``volume`` (its default palette, the Viewer's
    interactive settings): each family's warm-up TF, then its ``config.tfs`` TFs
    (:func:`measure_tf`, round-robin), summarized (:func:`summarize`).

    Args:
      log: optional ``log(line)``: a line per TF.
      write: optional ``write(report)`` after each family (partial results).

    Returns:
      dict: ``volume``, ``size``, ``config``, ``machine``, ``settings`` (the Viewer's),
      ``setup_s``, ``rays`` (F), ``clusters`` (k), ``viewer_frame_time_s``
      (:meth:`Viewer.frame_time`) and ``families`` {family: {``cold_s`` (the warm-up's
      seconds per method), ``cold`` (as fractions of the family's median warm exact
      frame), ``summary``, ``tfs`` (the records), ``errors``}}.
    """
    say = log or (lambda s: None)
    viewer = Viewer(volume)
    t0 = time.perf_counter()
    view = viewer.view(config.camera())
    rep = {"volume": volume.name, "size": config.size, "config": config.record(),
           "machine": machine_info(), "settings": viewer.settings.record(),
           "setup_s": time.perf_counter() - t0, "rays": int(view.labels.size),
           "clusters": int(view.num_clusters), "families": {}}
    vtk = _vtk_peer(volume, viewer, config, rep)
    say(f"  view: {rep['rays']} foreground rays, {rep['clusters']} clusters, setup "
        f"{rep['setup_s']:.2f} s")
    for family in config.families:
        tfs = family_tfs(family, viewer.palette, config)
        warm = warm_up(viewer, tfs[0], config, vtk)
        rep.setdefault("viewer_frame_time_s", viewer.frame_time(tfs[0]))
        fam = {"cold_s": warm["cold_s"], "errors": warm["errors"], "tfs": []}
        rep["families"][family] = fam
        for i, tf in enumerate(tfs[1:]):
            rec = measure_tf(viewer, tf, config, turn=i, vtk=vtk)
            fam["tfs"].append(rec)
            c = curves(rec)
            say(f"  {family} TF {i + 1}/{config.tfs}: exact {1e3 * rec['exact_s']:.1f} ms; "
                + ", ".join(f"{m} {c[m]['t'][-1]:.2f} frames" for m in c if m != "exact")
                + (f"; cluster {rec['cluster']['psnr']:.1f} dB" if "cluster" in rec else "")
                + (f"; failed: {', '.join(rec['errors'])}" if rec["errors"] else ""))
        fam["summary"] = summarize(fam["tfs"], config)
        frame = fam["summary"]["frame_s"] or math.nan
        fam["cold"] = {m: s / frame for m, s in fam["cold_s"].items()}
        if write is not None:
            write(rep)
    return rep


def _vtk_peer(volume, viewer: Viewer, config: ProgressiveConfig, rep: dict):
    """VTK's ray caster of the benchmark's view (its default threads), or None when VTK
    is not installed (``rep["vtk"]`` says which)."""
    from pixorjax.bench.vtk_peer import VTKRayCaster, require_vtk

    try:
        rep["vtk"] = require_vtk().vtkVersion.GetVTKVersion()
    except ImportError as err:
        rep["vtk"] = str(err)
        return None
    peer = VTKRayCaster(volume, (config.size, config.size),
                        sample_distance=viewer.settings.step)
    peer.set_camera(config.camera())
    return peer


