"""Tables of which ray embedding is worth learning, from reports of
:func:`pixorjax.eval.scoring.evaluate_view` run with ``families`` and ``variants``.

Every PSNR statistic is over the TFs of one family: median, 5th percentile and minimum.
"""

from __future__ import annotations

import numpy as np

from pixorjax.eval.tables import stats, volume_name
from pixorjax.methods.base import get, names

LEARNED = ("metric", "pixornet", "pixornet_views")  # methods with a trained model
BARS = ("probe16", "probe32", "probe64", "probe_histogram")  # stronger non-learned bars


def family_entries(report: dict) -> dict:
    """{family name: entry with ``methods``} of one report: its main TF set first."""
    out = {report.get("config", {}).get("family", "random"): report}
    for f in report.get("families", []):
        out[f["family"]] = f
    return out


def quality_table(reports: list, family: str) -> str:
    """Median / 5th percentile / min PSNR of every method under one TF family, one row
    per volume (markdown)."""
    reports = [r for r in reports if family in family_entries(r)]
    cols = [m for m in names() if any(m in family_entries(r)[family]["methods"]
                                      for r in reports)]
    lines = [f"| volume | {' | '.join(cols)} |", "|---|" + "---|" * len(cols)]
    for r in reports:
        ms = family_entries(r)[family]["methods"]
        cells = []
        for m in cols:
            if m not in ms:
                cells.append("")
                continue
            s = stats(ms[m]["psnr"])
            cells.append(f"{s['median']:.2f} / {s['p5']:.2f} / {s['min']:.2f}")
        lines.append(f"| {volume_name(r)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def best_learned(report: dict, family: str) -> str | None:
    """The learned method with the highest median PSNR in one family of a report."""
    ms = family_entries(report)[family]["methods"]
    cands = [m for m in LEARNED if m in ms]
    return max(cands, key=lambda m: np.median(ms[m]["psnr"])) if cands else None


def embedding_targets(report: dict, family: str) -> dict:
    """The learned embedding's targets for one family of one report: the best learned
    method against ``probe`` (median, 5th percentile, minimum >= max(probe's, 25 dB))
    and against the best stronger non-learned bar (median); each {value, target, met}."""
    ms = family_entries(report)[family]["methods"]
    learned = best_learned(report, family)
    if learned is None or "probe" not in ms:
        return {}
    s, p = stats(ms[learned]["psnr"]), stats(ms["probe"]["psnr"])
    bars = {b: stats(ms[b]["psnr"])["median"] for b in BARS if b in ms}
    out = {"method": learned}

    def check(key, value, target):
        out[key] = {"value": value, "target": target, "met": bool(value >= target)}

    check("median - probe median (dB)", s["median"] - p["median"], 0.0)
    check("p5 - probe p5 (dB)", s["p5"] - p["p5"], 0.0)
    check("min (dB)", s["min"], max(p["min"], 25.0))
    if bars:
        best = max(bars, key=bars.get)
        check(f"median - best bar median (dB), {best}", s["median"] - bars[best], 0.0)
    return out


def targets_table(reports: list, families=("random", "gaussian")) -> str:
    rows = ["| volume | family | best learned | median - probe | p5 - probe p5 | min (target) "
            "| median - best bar |", "|---|---|---|---|---|---|---|"]
    for r in reports:
        for fam in families:
            if fam not in family_entries(r):
                continue
            c = embedding_targets(r, fam)
            if not c:
                continue
            bar = next((k for k in c if k.startswith("median - best bar")), None)

            def cell(key, c=c):
                v = c[key]
                return f"{v['value']:+.2f} {'yes' if v['met'] else '**no**'}"

            mn = c["min (dB)"]
            rows.append(f"| {volume_name(r)} | {fam} | {c['method']} | "
                        f"{cell('median - probe median (dB)')} | {cell('p5 - probe p5 (dB)')} | "
                        f"{mn['value']:.2f} ({mn['target']:.2f}) "
                        f"{'yes' if mn['met'] else '**no**'} | "
                        f"{(cell(bar) + ' (' + bar.rsplit(', ', 1)[1] + ')') if bar else ''} |")
    return "\n".join(rows)


def _settings_label(s: dict) -> str:
    rgb = "copy" if s["rgb_neighbours"] == 1 and not s["rgb_regression"] else (
        f"{s['rgb_neighbours']}-NN" + (" + ridge" if s["rgb_regression"] else ""))
    return f"Eq. 4 over {s['alpha_bins']} bin(s)/group, RGB {rgb}"


def ablation_table(reports: list, methods=("probe", "probe64", "metric", "histogram"),
                   families=("random", "gaussian")) -> str:
    """Median PSNR of some methods under each rendering setting (the variants and the
    main one), averaged over the volumes, per family: which ingredient buys how much."""
    rows = {}
    for r in reports:
        settings = [(v["settings"], v) for v in r.get("variants", [])]
        main = {k: r["config"][k] for k in ("alpha_bins", "rgb_neighbours", "rgb_regression")
                if k in r["config"]}
        settings.append((main, r))
        for s, entry in settings:
            label = _settings_label(s)
            for fam, e in family_entries(entry).items():
                if fam not in families:
                    continue
                for m in methods:
                    if m in e["methods"]:
                        rows.setdefault((label, fam, m), []).append(
                            float(np.median(e["methods"][m]["psnr"])))
    labels = list(dict.fromkeys(k[0] for k in rows))
    cols = [(f, m) for f in families for m in methods if any((lab, f, m) in rows
                                                            for lab in labels)]
    n = len(reports)
    lines = [f"| Algorithm 1's rendering (mean over {n} volumes of the median PSNR, dB) | "
             + " | ".join(f"{m} ({f})" for f, m in cols) + " |", "|---|" + "---|" * len(cols)]
    for lab in labels:
        lines.append(f"| {lab} | " + " | ".join(
            f"{np.mean(rows[(lab, f, m)]):.2f}" if (lab, f, m) in rows else ""
            for f, m in cols) + " |")
    return "\n".join(lines)


def timing_table(reports: list) -> str:
    """Re-render time of each timed method as % of the exact DVR time (main settings)."""
    cols = [m for m in names() if not get(m).reference and any(
        m in r.get("timing_s", {}) for r in reports)]
    lines = ["| volume | DVR (ms) | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
    for r in reports:
        t = r.get("timing_s", {})
        lines.append(f"| {volume_name(r)} | {1e3 * t['dvr']:.1f} | " + " | ".join(
            f"{100 * t[m] / t['dvr']:.2f}%" if m in t else "" for m in cols) + " |")
    return "\n".join(lines)


def setup_table(reports: list) -> str:
    """Per-view setup of each classifier at the main budget: features and clustering
    seconds (``setup_s``; the first feature pass of a run also holds compilation)."""
    cols = [m for m in names() if any(f"{m}_features" in r.get("setup_s", {})
                                      for r in reports)]
    lines = ["| volume | " + " | ".join(f"{m} features + clustering (s)" for m in cols) + " |",
             "|---|" + "---|" * len(cols)]
    for r in reports:
        s, k = r.get("setup_s", {}), r["rays"]["rendered"]
        cells = []
        for m in cols:
            f, c = s.get(f"{m}_features"), s.get(f"{m}_clustering_k{k}")
            cells.append(f"{f:.1f} + {c:.1f}" if f is not None and c is not None else "")
        lines.append(f"| {volume_name(r)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def ablation_time_table(reports: list, method: str = "probe64") -> str:
    """Re-render time of one method as % of the exact DVR time (same round-robin run)
    under each rendering setting, per volume: what each ingredient costs."""
    labels, cells = [], {}
    for r in reports:
        settings = [(v["settings"], v) for v in r.get("variants", [])]
        main = {k: r["config"][k] for k in ("alpha_bins", "rgb_neighbours", "rgb_regression")
                if k in r["config"]}
        for st, e in [*settings, (main, r)]:
            t = e.get("timing_s", {})
            if method in t:
                lab = _settings_label(st)
                labels.append(lab)
                cells[(lab, volume_name(r))] = 100 * t[method] / t["dvr"]
    labels = list(dict.fromkeys(labels))
    vols = [volume_name(r) for r in reports]
    lines = [f"| {method} re-render / DVR | " + " | ".join(vols) + " |",
             "|---|" + "---|" * len(vols)]
    for lab in labels:
        lines.append(f"| {lab} | " + " | ".join(
            f"{cells[(lab, v)]:.2f}%" if (lab, v) in cells else "" for v in vols) + " |")
    return "\n".join(lines)
