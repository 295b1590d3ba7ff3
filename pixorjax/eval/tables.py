"""Tables 4-5, Fig. 4 and the other reports of :func:`pixorjax.eval.scoring.evaluate_view`
(paper Sec. 5.2): per-method summaries, the markdown tables over volumes, the targets,
the rays each method cast, merging a re-run of some methods into a report, and the
figures (matplotlib). Re-exported by :mod:`pixorjax.eval.scoring`.

Pipeline layer: reads report dicts, computes nothing of the views.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pixorjax.io.safe_io import save_figure
from pixorjax.methods import base


def stats(values) -> dict:
    """Median, 5th percentile and minimum of the finite ``values`` (all of them when none
    is finite), floats."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)] if np.isfinite(v).any() else v
    return {"median": float(np.median(v)), "p5": float(np.percentile(v, 5)),
            "min": float(v.min())}


def summary(report: dict) -> dict:
    """Median / 5th percentile / min of PSNR and SSIM per method, and the timing ratios."""
    t = report.get("timing_s", {})
    out = {}
    for name, m in report["methods"].items():
        time_s = t.get(name)  # None: not timed (a reference, or an untimed TF set)
        out[name] = {"psnr": stats(m["psnr"]), "ssim": stats(m["ssim"]),
                     "time_s": time_s,
                     "time_vs_dvr": None if time_s is None else time_s / t["dvr"],
                     "rays_cast": m["rays_cast"]}
    return out


def markdown_tables(report: dict) -> str:
    """Tables 4 (re-render time) and 5 (image quality) of one report, as markdown."""
    rays, t, s = report["rays"], report["timing_s"], summary(report)
    fg = rays["total"] - rays["background"]
    name = report.get("volume", "")
    lines = [f"Table 4 ({name}, {fg} foreground rays of {rays['total']}):", "",
             "| method | re-render | (alpha update) | rays cast | % of rays | % of DVR time "
             "| % of recomposite time |", "|---|---|---|---|---|---|---|"]
    for m, v in s.items():
        extra = f"+{t[m + '_alpha_update'] * 1e3:.3f} ms" if m + "_alpha_update" in t else ""
        if v["time_s"] is None:  # a reference (the oracle): scored, not timed
            lines.append(f"| {m} | not timed | | {v['rays_cast']} | "
                         f"{100 * v['rays_cast'] / fg:.2f}% | | |")
            continue
        lines.append(f"| {m} | {v['time_s'] * 1e3:.2f} ms | {extra} | {v['rays_cast']} | "
                     f"{100 * v['rays_cast'] / fg:.2f}% | {100 * v['time_vs_dvr']:.2f}% | "
                     f"{100 * v['time_s'] / t['recomposite']:.1f}% |")
    failed = _failed(report)
    lines += [f"| {m} | failed: {msg} | | | | | |" for m, msg in failed.items()]
    lines.append(f"| exact DVR | {t['dvr'] * 1e3:.2f} ms | | {fg} | 100% | 100% | |")
    lines.append(f"| exact recomposite | {t['recomposite'] * 1e3:.2f} ms | | {fg} | 100% | "
                 f"{100 * t['recomposite'] / t['dvr']:.2f}% | 100% |")
    lines += ["", f"Table 5 ({name}, {_num_tfs(report)} random TFs; median / 5th percentile "
              "/ min):", "", "| method | PSNR (dB) | SSIM |", "|---|---|---|"]
    for m, v in s.items():
        p, q = v["psnr"], v["ssim"]
        lines.append(f"| {m} | {p['median']:.2f} / {p['p5']:.2f} / {p['min']:.2f} | "
                     f"{q['median']:.4f} / {q['p5']:.4f} / {q['min']:.4f} |")
    lines += [f"| {m} | failed: {msg} | |" for m, msg in failed.items()]
    return "\n".join(lines + _camera_move_table(report))


def _camera_move_table(report: dict) -> list:
    """What a camera move costs each timed method (``user_costs``), as markdown lines."""
    first = report.get("first_image_s", {})
    if not first:
        return []
    lines = ["", f"A camera move ({volume_name(report)}; sampling pass "
             f"{report['setup_s'].get('sample', 0.0):.2f} s):", "",
             "| method | setup (s) | first image after the move (s) | break-even TF changes |",
             "|---|---|---|---|"]
    for m, f in first.items():
        b = report["break_even_tfs"].get(m)
        lines.append(f"| {m} | {report['setup_total_s'][m]:.2f} | {f:.2f} | "
                     f"{'never' if b is None else f'{b:.0f}'} |")
    return lines


def _failed(report: dict) -> dict:
    """The methods that failed in this report entry and have no scores there: NAME:
    ``"Type: message"``, with ``|`` escaped for markdown."""
    return {m: msg.replace("|", "\\|") for m, msg in report.get("errors", {}).items()
            if m not in report["methods"]}


def _num_tfs(report: dict) -> int:
    """The TFs each method of a report was scored on."""
    for m in report["methods"].values():
        return len(m["psnr"])
    return int(report.get("config", {}).get("tfs", 0))


def target_checks(report: dict) -> dict:
    """The targets of Algorithm 1 on one report (its main ratio): pixornet's median PSNR
    at least 8 dB over slic, 4 dB over lowres and not below probe, its 5th percentile at
    least 28 dB, its re-render time at most 1/12 of the DVR's and at most the recomposite's;
    each as value, target, met.

    PSNR gaps compare medians over the TFs; the floor is pixornet's 5th percentile;
    times are median re-render times measured side by side.
    """
    s, t = summary(report), report["timing_s"]
    out = {}

    def check(name, value, target, higher=True):
        out[name] = {"value": value, "target": target,
                     "met": bool(value >= target if higher else value <= target)}

    if "pixornet" not in s:
        return out
    med = {m: v["psnr"]["median"] for m, v in s.items()}
    for other, gap in (("slic", 8.0), ("lowres", 4.0), ("probe", 0.0)):
        if other in med:
            check(f"pixornet - {other} (dB)", med["pixornet"] - med[other], gap)
    check("pixornet p5 (dB)", s["pixornet"]["psnr"]["p5"], 28.0)
    check("pixornet time / dvr", t["pixornet"] / t["dvr"], 1 / 12, higher=False)
    check("pixornet time / recomposite", t["pixornet"] / t["recomposite"], 1.0, higher=False)
    return out


def volume_tables(reports: list) -> str:
    """Tables 4, 5 and the targets over several volumes (one report each), markdown."""
    reports = list(reports)
    names = [m for m in base.names()
             if any(m in r["methods"] or m in r.get("errors", {}) for r in reports)]
    head = ["Table 4 (re-render time, median; pixornet's alpha update in parentheses):", "",
            "| volume | foreground rays | rays cast | pixornet | DVR | recomposite "
            "| % of rays | % of DVR time | % of recomposite |", "|---" * 9 + "|"]
    for r in reports:
        t, rays = r["timing_s"], r["rays"]
        fg = rays["total"] - rays["background"]
        cast = r["methods"].get("pixornet", {}).get("rays_cast", rays["rendered"])
        px = t.get("pixornet", float("nan"))
        au = t.get("pixornet_alpha_update", float("nan"))
        head.append(f"| {volume_name(r)} | {fg} | {cast} | {px * 1e3:.2f} ms "
                    f"(+{au * 1e3:.2f} ms) | "
                    f"{t['dvr'] * 1e3:.1f} ms | {t['recomposite'] * 1e3:.1f} ms | "
                    f"{100 * cast / fg:.2f}% | {100 * px / t['dvr']:.2f}% | "
                    f"{100 * px / t['recomposite']:.1f}% |")
    n_tf = _num_tfs(reports[0]) if reports else 0
    head += ["", f"Table 5 (PSNR in dB, median (5th percentile) over {n_tf} random TFs; "
             "SSIM median):", "", "| volume | " + " | ".join(names) + " |",
             "|---|" + "---|" * len(names)]
    for r in reports:
        s = summary(r)
        failed = _failed(r)
        cells = [f"{s[m]['psnr']['median']:.2f} ({s[m]['psnr']['p5']:.2f}), "
                 f"{s[m]['ssim']['median']:.3f}" if m in s else
                 "failed" if m in failed else "" for m in names]
        head.append(f"| {volume_name(r)} | " + " | ".join(cells) + " |")
    head += ["", *rays_cast_table(reports, names)]
    checks = [target_checks(r) for r in reports]
    keys = list(dict.fromkeys(k for c in checks for k in c))
    head += ["", "Targets (value, and whether it meets the target):", "",
             "| volume | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
    head.append("| target | " + " | ".join(
        ("<= " if "time" in k else ">= ") + f"{next(c[k] for c in checks if k in c)['target']:.3g}"
        for k in keys) + " |")
    for r, c in zip(reports, checks, strict=True):
        head.append(f"| {volume_name(r)} | " + " | ".join(
            f"{c[k]['value']:.3g} {'yes' if c[k]['met'] else '**no**'}" if k in c else ""
            for k in keys) + " |")
    return "\n".join(head)


def rays_cast_table(reports: list, names) -> list:
    """Markdown lines: the rays each method of ``names`` cast per re-render in each
    report, and that as % of the budget (``rays.rendered``, the clusters asked for)."""
    lines = ["Rays cast per re-render (% of the budget):", "",
             "| volume | budget | " + " | ".join(names) + " |",
             "|---|---|" + "---|" * len(names)]

    def cell(r, m):
        fg, cast = r["rays"]["total"] - r["rays"]["background"], r["methods"][m]["rays_cast"]
        return (f"{cast} (every ray)" if cast >= fg else
                f"{cast} ({100 * cast / r['rays']['rendered']:.0f}%)")

    for r in reports:
        budget = r["rays"]["rendered"]
        cells = [cell(r, m) if m in r["methods"] else "" for m in names]
        lines.append(f"| {volume_name(r)} | {budget} | " + " | ".join(cells) + " |")
    return lines


def sweep_table(report: dict) -> str:
    """Fig. 4 as markdown: the median PSNR (dB) of each method at every budget of a
    report with a sweep; a method that cast under 99% of the budget has its share of the
    foreground rays in parentheses."""
    runs = sorted([report, *report.get("sweep", [])], key=lambda r: r["rays"]["ratio"])
    names = [m for m in report["methods"] if all(m in r["methods"] for r in runs)]
    lines = [f"| % of rays | {' | '.join(names)} |", "|---|" + "---|" * len(names)]
    for r in runs:
        fg = r["rays"]["total"] - r["rays"]["background"]
        cells = []
        for m in names:
            e = r["methods"][m]
            cell = f"{np.median(e['psnr']):.2f}"
            if e["rays_cast"] < 0.99 * r["rays"]["rendered"]:
                cell += f" ({100 * e['rays_cast'] / fg:.1f}%)"
            cells.append(cell)
        lines.append(f"| {100 * r['rays']['ratio']:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# what must agree between two reports of one view before their methods are compared
SAME_VIEW = ("size", "view", "distance", "seed", "tfs", "ratio", "step", "align",
             "alpha_max", "spread", "family")


def _check_same_view(a: dict, b: dict) -> None:
    """ValueError unless the reports score the same view, budget and TFs (a setting that
    a report made before it existed does not name counts as its default)."""
    from pixorjax.eval.scoring import EvalConfig  # (the pipeline imports these tables)

    base = EvalConfig().record()
    ca, cb = (json.loads(json.dumps({**base, **r["config"]})) for r in (a, b))  # lists
    bad = [f for f in SAME_VIEW if ca.get(f) != cb.get(f)]
    if bad or a["rays"] != b["rays"]:
        raise ValueError(f"{volume_name(a)}: the reports differ in {bad or 'their rays'}: they do "
                         "not score the same view, budget and TFs")


def _merge_entry(main: dict, later: dict) -> dict:
    """``main`` with ``later``'s methods (scores, timing, setup, errors) in place of its
    own, in each TF family and rendering variant both have. A re-run method's re-render
    seconds are scaled by main's DVR time over later's, so that its ratio to the exact DVR
    is the one measured round-robin in its own run."""
    ms = later["methods"]
    out = {**main, "methods": {**main["methods"], **ms},
           "errors": {m: e for m, e in main.get("errors", {}).items() if m not in ms}}
    for m, e in later.get("errors", {}).items():
        if m not in ms:
            out["methods"].pop(m, None)
            out["errors"][m] = e
    if "timing_s" in main:
        t0, t1 = main["timing_s"], later.get("timing_s", {})
        scale = t0["dvr"] / t1["dvr"] if "dvr" in t0 and "dvr" in t1 else 1.0
        out["timing_s"] = {**t0, **{m: t * scale for m, t in t1.items() if m in ms}}
    for key in ("setup_total_s", "first_image_s", "break_even_tfs"):
        if key in main or key in later:
            out[key] = {**main.get(key, {}), **{m: v for m, v in later.get(key, {}).items()
                                                if m in ms}}
    for key, field in (("families", "family"), ("variants", "settings")):
        by = {json.dumps(e[field], sort_keys=True): e for e in later.get(key, [])}
        if key in main:
            out[key] = [_merge_entry(e, by[k]) if (k := json.dumps(e[field], sort_keys=True))
                        in by else e for e in main[key]]
    return out


def merge_reports(main: dict, later: dict) -> dict:
    """The report ``main`` with the methods of ``later``, a report of the same view,
    budget and TFs (a re-run of some methods), in place of its own: at the main ratio, at
    each swept ratio both have, in each TF family and rendering variant, and in the
    per-view setup steps (``setup_s``). ValueError when the two score different views or
    TFs. ``merged`` lists the methods taken from ``later``."""
    _check_same_view(main, later)
    out = _merge_entry(main, later)
    by_ratio = {e["rays"]["ratio"]: e for e in later.get("sweep", [])}
    out["sweep"] = [_merge_entry(e, by_ratio[e["rays"]["ratio"]])
                    if e["rays"]["ratio"] in by_ratio else e for e in main.get("sweep", [])]
    if "setup_s" in later:
        own = tuple(f"{m}_" for m in later["methods"])
        out["setup_s"] = {**main.get("setup_s", {}),
                          **{k: v for k, v in later["setup_s"].items() if k.startswith(own)}}
    out["merged"] = sorted(later["methods"])
    return out


def before_after_table(pairs) -> str:
    """Markdown: for (main, later) report pairs of one view (:func:`merge_reports`), each
    method of ``later`` at each ratio both have: the budget, the rays cast and the median
    PSNR (5th percentile) and SSIM in ``main`` -> in ``later``; for SLIC, its own
    superpixels and the splits that made up the rest (``info``)."""
    lines = ["| volume | method | % of rays | budget | rays cast | of which SLIC's own / "
             "split | PSNR median (p5), dB | SSIM median |", "|---" * 8 + "|"]
    for main, later in pairs:
        _check_same_view(main, later)
        entries = [(main, later)] + [(e, f) for e in main.get("sweep", [])
                                     for f in later.get("sweep", [])
                                     if e["rays"]["ratio"] == f["rays"]["ratio"]]
        for a, b in sorted(entries, key=lambda ab: ab[0]["rays"]["ratio"]):
            sa, sb = summary(a), summary(b)
            for m in later["methods"]:
                if m not in sa or m not in sb:
                    continue
                info = b["methods"][m].get("info", {})
                own = f"{info['slic_superpixels']} / {info['split']}" if info else ""
                pa, pb = sa[m]["psnr"], sb[m]["psnr"]
                lines.append(
                    f"| {volume_name(main)} | {m} | {100 * a['rays']['ratio']:g} | "
                    f"{a['rays']['rendered']} | {sa[m]['rays_cast']} -> {sb[m]['rays_cast']} | "
                    f"{own} | {pa['median']:.2f} ({pa['p5']:.2f}) -> {pb['median']:.2f} "
                    f"({pb['p5']:.2f}) | {sa[m]['ssim']['median']:.3f} -> "
                    f"{sb[m]['ssim']['median']:.3f} |")
    return "\n".join(lines)


def volume_name(report: dict) -> str:
    """The file name of a report's volume (a scene's ``scene:NAME``)."""
    return Path(str(report.get("volume", "?"))).name


def plot_report(report: dict, folder, *, speed: bool = True) -> list:
    """Fig. 4 (median PSNR against % of rays ray-cast, every method) and, with ``speed``,
    the speed-accuracy chart (median PSNR against re-render time / DVR time, log x) as
    PNGs in ``folder``; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    runs = sorted([report, *report.get("sweep", [])], key=lambda r: r["rays"]["ratio"])
    # the methods scored at every budget (references such as the oracle are not swept)
    names = [m for m in report["methods"] if all(m in r["methods"] for r in runs)]
    paths = []
    fig, ax = plt.subplots(figsize=(6, 4))
    fg = [r["rays"]["total"] - r["rays"]["background"] for r in runs]
    levels = []  # methods that cast every ray at every budget (opnet): a level, no curve
    for i, m in enumerate(names):
        x = [100 * r["methods"][m]["rays_cast"] / f for r, f in zip(runs, fg, strict=True)]
        y = [np.median(r["methods"][m]["psnr"]) for r in runs]
        if min(x) >= 100:
            levels.append((i, m, float(np.median(y))))
        else:
            ax.plot(x, y, "o-", color=f"C{i}", label=m)
    for i, m, y in levels:
        ax.axhline(y, ls="--", color=f"C{i}", label=f"{m} (every ray)")
        lo, hi = ax.get_ylim()
        ax.set_ylim(min(lo, y - 1), max(hi, y + 1))
    ax.set(xlabel="% of foreground rays ray-cast", ylabel="median PSNR (dB)",
           title=f"Fig. 4: {Path(report.get('volume', '')).name}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(save_figure(fig, folder / "fig4_psnr_vs_rays.png"))
    if not speed:
        plt.close("all")
        return paths
    fig, ax = plt.subplots(figsize=(6, 4))
    for m in names:  # one line per timed method through its budgets, smallest first
        if not all(m in r.get("timing_s", {}) for r in runs):
            continue
        x = [r["timing_s"][m] / r["timing_s"]["dvr"] for r in runs]
        y = [np.median(r["methods"][m]["psnr"]) for r in runs]
        ax.plot(x, y, "o-", lw=0.8, label=m)
    ax.set_xscale("log")
    ax.set(xlabel="re-render time / exact DVR time (same run)", ylabel="median PSNR (dB)",
           title=f"speed against accuracy: {Path(report.get('volume', '')).name}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(save_figure(fig, folder / "speed_accuracy.png"))
    plt.close("all")
    return paths


def plot_images(report: dict, path, title: str = "") -> Path:
    """The first TF's images of a report made with ``keep_images`` side by side (exact
    DVR first), each titled with its method, rays cast and PSNR, as one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pixorjax.core.image import over_background

    images = report["images"]
    fig, axes = plt.subplots(1, len(images), figsize=(3.2 * len(images), 3.6), squeeze=False)
    for ax, (name, img) in zip(axes[0], images.items(), strict=True):
        ax.imshow(np.clip(over_background(img), 0, 1))
        if name == "exact":
            label = "exact DVR"
        else:
            m = report["methods"][name]
            label = f"{name}\n{m['rays_cast']} rays, {m['psnr'][0]:.2f} dB"
        ax.set_title(label, fontsize=9)
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.92) if title else None)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    out = save_figure(fig, path)
    plt.close("all")
    return out


def plot_worst(worst: dict, report: dict, path, title: str = "") -> Path:
    """Where each method fails, shown: per method (columns) its worst TF's exact image
    (top) and its re-render (bottom), titled with the TF and the PSNR, as one PNG.

    ``worst`` is a ``worst_images`` entry of :func:`evaluate_view` (``keep_worst``) and
    ``report`` the report (or TF-family entry) it came with."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pixorjax.core.image import over_background

    names = list(worst)
    fig, axes = plt.subplots(2, len(names), figsize=(2.6 * len(names), 5.6), squeeze=False)
    for j, name in enumerate(names):
        w, m = worst[name], report["methods"][name]
        for i, (img, label) in enumerate(((w["exact"], f"{name}\nexact, TF {w['tf']}"),
                                          (w["image"], f"{m['psnr'][w['tf']]:.2f} dB "
                                                       f"({m['rays_cast']} rays)"))):
            ax = axes[i][j]
            ax.imshow(np.clip(over_background(img), 0, 1))
            ax.set_title(label, fontsize=8, y=1.0 if i == 0 else -0.16)  # re-render: below
            ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.02, 1, 0.94) if title else (0, 0.02, 1, 1))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    out = save_figure(fig, path)
    plt.close("all")
    return out


def plot_stability(reports: dict, path) -> Path:
    """Median PSNR (bars: 5th percentile to median) against the TFs' within-group
    opacity spread, one panel per volume; ``reports`` maps a volume name to a report of
    :func:`evaluate_view` with ``spreads``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(reports), figsize=(4.2 * len(reports), 3.6), squeeze=False)
    for ax, (vol, report) in zip(axes[0], reports.items(), strict=True):
        runs = sorted(report["spreads"], key=lambda r: r["spread"])
        x = [r["spread"] for r in runs]
        for m in runs[0]["methods"]:
            med = np.array([np.median(r["methods"][m]["psnr"]) for r in runs])
            p5 = np.array([np.percentile(r["methods"][m]["psnr"], 5) for r in runs])
            ax.errorbar(x, med, yerr=[med - p5, np.zeros_like(med)], fmt="o-", capsize=3,
                        label=m)
        ax.set(xlabel="within-group opacity spread of the TFs", ylabel="PSNR (dB)",
               title=Path(vol).name)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    out = save_figure(fig, path)
    plt.close("all")
    return out
