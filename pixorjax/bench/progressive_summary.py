"""The progressive benchmark's analysis (:mod:`pixorjax.bench.progressive` measures):
each method's images of a TF as a curve of PSNR against time, the summaries over the
TFs of a family (time to a PSNR, PSNR at a time, rays to a PSNR, the estimators' rank
correlations), the chart and the table.

Benchmarks layer.
"""

from __future__ import annotations

import fractions
import math
from pathlib import Path

import numpy as np

PLOT_CAP_DB = 60.0  # the chart's ceiling (the exact image's PSNR is unbounded)


def fraction_label(f: float) -> str:
    """A fraction as a JSON key: 1/12 -> "1/12"."""
    return str(fractions.Fraction(f).limit_denominator(1000))


def curves(rec: dict) -> dict:
    """Each method's images of one TF record (:func:`measure_tf`) as a curve: {method:
    {"t": float64, time as a fraction of the round's exact frame, [S]; "psnr": float64,
    dB, [S]; "rays": float64, fraction of foreground rays refined, [S] (estimators)}}."""
    ex = rec["exact_s"]
    out = {"exact": {"t": np.array([1.0]), "psnr": np.array([math.inf])}}
    for m in ("cluster", "recomposite"):
        if m in rec:
            out[m] = {"t": np.array([rec[m]["time_s"] / ex]), "psnr": np.array([rec[m]["psnr"]])}
    for e, r in rec["progressive"].items():
        out[e] = {"t": np.asarray(r["elapsed_s"], np.float64) / ex,
                  "psnr": np.asarray(r["psnr"], np.float64),
                  "rays": np.asarray(r["rays_refined"], np.float64) / max(r["rays"], 1)}
    return out


def psnr_at(curve: dict, t: float) -> float:
    """dB, the PSNR of the last image of ``curve`` shown at or before time ``t``
    (-inf before the first)."""
    shown = np.flatnonzero(curve["t"] <= t)
    return float(curve["psnr"][shown[-1]]) if shown.size else -math.inf


def first_reaching(curve: dict, db: float, axis: str = "t") -> float:
    """The ``axis`` value ("t" or "rays") of the first image of ``curve`` at ``db`` dB or
    more (inf if none)."""
    hit = np.flatnonzero(curve["psnr"] >= db)
    return float(curve[axis][hit[0]]) if hit.size else math.inf


def _mid(values) -> float:
    """The median (nan for none, or for a middle pair of -inf and inf)."""
    with np.errstate(invalid="ignore"):
        return float(np.median(values)) if len(values) else math.nan


def _median(values) -> float | None:
    """The median; None when it is not finite (never reached / nothing shown yet)."""
    m = _mid(values)
    return m if math.isfinite(m) else None


def _spread(values) -> dict:
    """{median, p5, min} of PSNRs (-inf, nothing shown yet, and nan read None; inf, the
    exact image, stays)."""
    v = np.asarray(values, np.float64)
    out = {"median": _mid(v), "p5": float(np.percentile(v, 5, method="lower")),
           "min": float(v.min())}
    return {k: (None if x == -math.inf or math.isnan(x) else x) for k, x in out.items()}


def _estimate_errors(runs: list) -> dict:
    """Median |estimated - true| and median (estimated - true) PSNR, dB, over the steps
    of ``runs`` where both are finite."""
    d = [e - p for r in runs for e, p in zip(r["estimated_psnr"], r["psnr"], strict=True)
         if e is not None and math.isfinite(e) and math.isfinite(p)]
    return {"abs": _median(np.abs(d)), "bias": _median(d)}


def summarize(records: list, config) -> dict:
    """Medians over the TFs of one family (:func:`measure_tf` records): times are
    fractions of the exact frame of the same round.

    Returns:
      dict: ``time_to_db`` {method: {dB: median time of the first image at dB or more}},
      ``time_to_exact`` {method: median time of the exact image}, ``psnr_at`` {method:
      {fraction: {median, p5, min} PSNR of the last image shown by then}}, ``rays_to_db``
      {estimator: {dB: median fraction of foreground rays refined}},
      ``estimator_spearman`` {estimator: median of :func:`first_batch_spearman`},
      ``estimate_error_db`` / ``estimate_bias_db`` {estimator: median |est - true| /
      (est - true) over the steps}, ``step_time`` {estimator: {first, batch}: median
      times of the first image and of one later batch}, ``frame_s`` (median exact frame,
      s), ``vtk_frames`` (median VTK frame as a fraction of the exact one; None without
      VTK) and ``tfs``.
    """
    cs = [curves(r) for r in records]
    methods = [m for m in ("cluster", *config.estimators, "recomposite", "exact")
               if all(m in c for c in cs)]
    dbs = [f"{d:g}" for d in config.thresholds]
    out = {"tfs": len(records), "frame_s": _median([r["exact_s"] for r in records]),
           "vtk_frames": _median([r["vtk_s"] / r["exact_s"] for r in records
                                  if "vtk_s" in r]),
           "time_to_db": {}, "time_to_exact": {}, "psnr_at": {}, "rays_to_db": {},
           "estimator_spearman": {}, "estimate_error_db": {}, "estimate_bias_db": {},
           "step_time": {}}
    for m in methods:
        out["time_to_db"][m] = {k: _median([first_reaching(c[m], d) for c in cs])
                                for k, d in zip(dbs, config.thresholds, strict=True)}
        out["time_to_exact"][m] = (None if m == "cluster"
                                   else _median([c[m]["t"][-1] for c in cs]))
        out["psnr_at"][m] = {fraction_label(f): _spread([psnr_at(c[m], f) for c in cs])
                             for f in config.fractions}
        if m not in config.estimators:
            continue
        runs = [r["progressive"][m] for r in records]
        out["rays_to_db"][m] = {k: _median([first_reaching(c[m], d, "rays") for c in cs])
                                for k, d in zip(dbs, config.thresholds, strict=True)}
        rho = [r.get("spearman") for r in runs]
        out["estimator_spearman"][m] = _median([x for x in rho if x is not None])
        errs = _estimate_errors(runs)
        out["estimate_error_db"][m], out["estimate_bias_db"][m] = errs["abs"], errs["bias"]
        out["step_time"][m] = {"first": _median([c[m]["t"][0] for c in cs]),
                               "batch": _median([x for c in cs for x in np.diff(c[m]["t"][1:])])}
    return out


def plot_view(rep: dict, path) -> None:
    """PSNR (median over the TFs) against time as a fraction of the exact frame, one
    line per estimator (from the time every TF shows an image), the cluster image and
    the exact recomposite as points, one panel per family; written to ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pixorjax.io.safe_io import save_figure

    fams = [f for f, v in rep["families"].items() if v.get("tfs")]
    fig, axes = plt.subplots(1, max(1, len(fams)), figsize=(5.5 * max(1, len(fams)), 4),
                             squeeze=False)
    for ax, fam in zip(axes[0], fams, strict=False):
        cs = [curves(r) for r in rep["families"][fam]["tfs"]]
        lo = max(1e-3, min(0.05, 0.8 * min(c[m]["t"][0] for c in cs for m in c)))
        grid = np.geomspace(lo, 2.0, 300)
        for m in rep["config"]["estimators"]:
            if all(m in c for c in cs):
                at = np.array([[psnr_at(c[m], t) for c in cs] for t in grid])
                shown = ~(at == -np.inf).any(axis=1)
                y = np.full(grid.size, np.nan)
                y[shown] = np.median(at[shown], axis=1)
                ax.step(grid, np.minimum(y, PLOT_CAP_DB), where="post", label=m)
        for m, mark in (("cluster", "ko"), ("recomposite", "k^")):
            if all(m in c for c in cs):
                ax.plot(np.median([c[m]["t"][0] for c in cs]),
                        min(np.median([c[m]["psnr"][0] for c in cs]), PLOT_CAP_DB), mark,
                        label=f"{m} only")
        ax.axvline(1.0, color="k", ls="--", lw=0.8, label="exact DVR frame")
        vtk = rep["families"][fam].get("summary", {}).get("vtk_frames")
        if vtk is not None:
            ax.axvline(vtk, color="tab:red", ls=":", lw=1.0, label="VTK ray caster frame")
        ax.set_xscale("log")
        ticks = [t for t in sorted({*rep["config"]["fractions"], 0.05, 0.5, 1.0, 2.0})
                 if t >= lo]
        ax.set_xticks(ticks, [fraction_label(t) for t in ticks], minor=False)
        ax.set_xticks([], minor=True)
        ax.set_xlim(lo, 2.0)
        ax.set_ylim(bottom=15, top=PLOT_CAP_DB + 2)
        ax.set_xlabel("time / exact DVR frame")
        ax.set_ylabel(f"PSNR (dB, median of {len(cs)} TFs; {PLOT_CAP_DB:g} = exact)")
        ax.set_title(f"{Path(rep['volume']).name} {rep['size']}x{rep['size']}, {fam} TFs",
                     fontsize=9)
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def table(reps: list, estimator: str = "spread", baseline: str = "random") -> str:
    """A markdown table of reports (:func:`measure_view`), a row per volume, size and TF
    family (medians over the TFs): the cluster image's PSNR at 1/6 of the exact frame and
    ``estimator``'s (median / min), the time to the exact image of ``estimator``,
    ``baseline`` and the one-batch recomposite, the rays refined to 35 dB of
    ``estimator`` and ``baseline``, ``estimator``'s rank correlation, and VTK's frame."""
    def num(x, f="{:.1f}"):
        return "-" if x is None else f.format(x)

    e, b = estimator, baseline
    lines = [f"| volume | size | TFs | PSNR at 1/6 frame (dB): cluster / {e} (min) | "
             f"time to exact (frames): {e} / {b} / recomposite | rays to 35 dB: {e} / {b} "
             f"| Spearman | VTK frame |", "|---" * 8 + "|"]
    for rep in reps:
        for fam, v in rep.get("families", {}).items():
            s = v.get("summary")
            if s is None or e not in s["psnr_at"]:
                continue
            at = {m: s["psnr_at"].get(m, {}).get("1/6", {}) for m in ("cluster", e)}
            tte, rays = s["time_to_exact"], s["rays_to_db"]
            lines.append(
                f"| {Path(rep['volume']).name} | {rep['size']} | {fam} | "
                f"{num(at['cluster'].get('median'))} / {num(at[e].get('median'))} "
                f"({num(at[e].get('min'))}) | "
                + " / ".join(num(tte.get(m), "{:.2f}") for m in (e, b, "recomposite"))
                + " | " + " / ".join(num(rays.get(m, {}).get("35"), "{:.2f}") for m in (e, b))
                + f" | {num(s['estimator_spearman'].get(e), '{:.2f}')} | "
                f"{num(s.get('vtk_frames'), '{:.2f}')} |")
    return "\n".join(lines)
