"""Algorithm 1 against its baselines on one view (paper Sec. 4.4, 5.2; Tables 4-5).

:func:`evaluate_view` samples a view once, clusters its foreground rays with every
method at the same ray budget, re-renders under many random TFs and scores each image
against the exact DVR image (PSNR, SSIM on premultiplied RGBA), timing every re-render
side by side (round-robin: one call of each method and of the exact references in turn,
so that load on the machine hits all of them alike). The JSON-ready result has the
schema of issue 4: ``rays``, ``methods`` (per-TF ``psnr`` / ``ssim`` lists),
``timing_s``.
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path

import jax
import numpy as np

from pixorjax import baselines, cluster
from pixorjax.bench import time_round_robin
from pixorjax.camera import Camera
from pixorjax.data import PatternConfig, collect_patterns, trim
from pixorjax.evaluate import make_network_render_fn, refine_factor
from pixorjax.image import psnr, ssim
from pixorjax.renderer import (
    RenderConfig,
    cached_fn,
    foreground,
    make_recomposite_fn,
    make_render_fn,
    make_sample_fn,
)
from pixorjax.tf import Palette, random_tf, refine_palette

METHODS = ("pixornet", "pixornet_views", "slic", "lowres", "histogram", "probe", "opnet")
CLUSTER_METHODS = ("pixornet", "pixornet_views", "slic", "histogram", "probe")  # Algorithm 1
_PATTERNS = PatternConfig()


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """One view, many TFs, every method at the same ray budget.

    Attributes:
      ratio: rays ray-cast per re-render / foreground rays (paper 8.5%).
      tfs: random TFs scored (each method gets the same TFs).
      size: image side in pixels.
      view: (azimuth, elevation) in degrees.
      distance: camera distance.
      seed: fixes the TFs, the initial TF of SLIC, the probe TFs and k-means.
      alpha_max: upper bound of the random TFs' opacities.
      kmeans: "kmeans" or "minibatch" (scikit-learn).
      probe_tfs: K, TFs of the probe-TF features.
      hist_bins: depth bins of the histogram features.
      repeats: timing repeats (median).
      methods: which methods to run (see METHODS).
      step: sample spacing in voxel units (must match the model's).
      align: the model's pattern alignment ("first" or "entry").
      fit_views, fit_size: "pixornet_views" (the view-independent mode) fits its
        centroids on the ray patterns of this many views over the sphere at this image
        side, each pattern weighted by its ray count; the defaults are the views the
        training collects its patterns from (:class:`~pixorjax.data.PatternConfig`).
      spread: the random TFs' within-group opacity spread (:func:`random_tf`; 1 = the
        full range, 0 = constant opacity inside each group).
    """

    ratio: float = 0.085
    tfs: int = 20
    size: int = 512
    view: tuple[float, float] = (30.0, 20.0)
    distance: float = 3.5
    seed: int = 0
    alpha_max: float = 1.0
    kmeans: str = "kmeans"
    probe_tfs: int = 8
    hist_bins: int = 8
    repeats: int = 5
    methods: tuple[str, ...] = METHODS
    step: float = 1.0
    align: str = "first"
    fit_views: int = _PATTERNS.views
    fit_size: int = _PATTERNS.size
    spread: float = 1.0

    def __post_init__(self):
        if not 0 <= self.spread <= 1:
            raise ValueError(f"spread must be in [0, 1], got {self.spread}")
        if not 0 < self.ratio <= 1:
            raise ValueError(f"ratio must be in (0, 1], got {self.ratio}")
        bad = [m for m in self.methods if m not in METHODS]
        if bad:
            raise ValueError(f"unknown methods {bad}; known: {', '.join(METHODS)}")
        for name in ("tfs", "size", "probe_tfs", "hist_bins", "repeats", "fit_views",
                     "fit_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


def _scores(ref, img) -> tuple[float, float]:
    return psnr(ref, img), ssim(ref, img)


def evaluate_view(model, volume, palette: Palette, cfg: EvalConfig = EvalConfig(), *,
                  ratios=(), spreads=(), keep_images: bool = False, log=None) -> dict:
    """Score and time every method of ``cfg.methods`` on one view (see module docstring).

    Args:
      model: a trained PixOrOpNet (needed by "pixornet" and "opnet"; may be None
        otherwise).
      volume, palette: the scene and its colour groups (the model's).
      cfg: the evaluation settings; ``cfg.ratio`` gives the main report.
      ratios: further ray budgets to sweep (Fig. 4, speed against accuracy); each adds
        an entry to ``sweep`` with the same TFs, references and features.
      spreads: within-group opacity spreads of further TF sets (the stability study):
        each adds an entry to ``spreads`` (``spread``, ``rays``, ``methods``, no
        timing) that scores the main ratio's clusterings under TFs drawn from the same
        keys with that spread.
      keep_images: also return ``images``: float32 RGBA [H, W, 4] of the first TF at the
        main ratio, ``exact`` and one per method (not JSON; pop it before writing).
      log: optional ``log(str)`` for progress lines.

    Returns:
      dict with ``rays``, ``methods`` (NAME: ``psnr``, ``ssim`` lists over the TFs and
      ``rays_cast``), ``timing_s`` (median re-render seconds per method, plus ``dvr``,
      ``recomposite`` and ``pixornet_alpha_update``), ``setup_s`` (features and
      clustering, once per view), ``sweep`` (one such dict per ratio), ``spreads`` and
      ``config``.
    """
    say = log or (lambda s: None)
    needs_model = {"pixornet", "pixornet_views", "opnet"} & set(cfg.methods)
    if needs_model and model is None:
        raise ValueError(f"methods {sorted(needs_model)} need a trained model")
    # the model's patterns: the TF's colour groups, or a refinement (value-aware patterns)
    model_palette = refine_palette(palette, refine_factor(model, palette.num_groups)) \
        if needs_model else palette
    for r in ratios:
        if not 0 < r <= 1:
            raise ValueError(f"ratios must be in (0, 1], got {r}")
    for sp in spreads:
        if not 0 <= sp <= 1:
            raise ValueError(f"spreads must be in [0, 1], got {sp}")
    rcfg = RenderConfig(step=cfg.step)
    edges = palette.edges
    cam = Camera.orbit(cfg.view[0], cfg.view[1], cfg.distance, size=(cfg.size, cfg.size))
    h, w = cam.height, cam.width
    exact_fn = cached_fn(make_render_fn, rcfg)
    samples = cached_fn(make_sample_fn, rcfg)(volume, cam, edges)
    fg = foreground(samples, edges, shift=cfg.align == "first")
    num_fg = int(fg.values.shape[0])
    if num_fg == 0:
        raise ValueError(f"view {cfg.view} of {volume.name} shows no sample of any group")
    k_tfs, k_init, k_probe = jax.random.split(jax.random.key(cfg.seed), 3)

    def tf_set(spread):  # the same keys for every spread: paired comparisons
        return [random_tf(kk, palette, alpha_max=cfg.alpha_max, spread=spread)
                for kk in jax.random.split(k_tfs, cfg.tfs)]

    tfs = tf_set(cfg.spread)
    say(f"view {cfg.view}: {num_fg} foreground rays of {h * w}, {cfg.tfs} TFs")
    refs = [np.asarray(exact_fn(volume, cam, tf)) for tf in tfs]
    # the references of every timing round (timed with the methods, in turn)
    base_calls = {"dvr": (exact_fn, (volume, cam, tfs[0])),
                  "recomposite": (cached_fn(make_recomposite_fn, rcfg), (fg, tfs[0]))}
    render, _, alpha = cluster.make_cluster_render_fns(
        cluster.ClusterRenderConfig(render=rcfg))
    features, setup_s = {}, {}

    def progress(name):  # k-means reports, once it has run for a few seconds
        t0 = time.perf_counter()

        def report(iterations, inertia):
            if (dt := time.perf_counter() - t0) > 5:
                say(f"      k-means ({name}): {iterations} iterations in {dt:.0f} s, "
                    f"inertia {inertia:.4g}")
        return report

    def get_features(name):  # once per view, whatever the ratio
        if name == "pixornet_views":  # this view's latents, assigned to fitted centres
            name = "pixornet"
        if name not in features:
            t0 = time.perf_counter()
            if name == "slic":  # the image under an initial TF
                initial = exact_fn(volume, cam, random_tf(k_init, palette,
                                                          alpha_max=cfg.alpha_max))
                features[name] = np.asarray(initial)[..., :3]
            elif name == "pixornet":
                features[name] = np.asarray(cluster.make_encode_fn(model)(fg,
                                                                          model_palette.edges))
            elif name == "histogram":
                features[name] = baselines.histogram_features(fg, edges, cfg.hist_bins)
            else:  # probe
                ptfs = baselines.probe_tfs(k_probe, palette, cfg.probe_tfs,
                                           alpha_max=cfg.alpha_max)
                features[name] = baselines.probe_features(fg, ptfs, rcfg)
            setup_s[f"{name}_features"] = time.perf_counter() - t0
        return features[name]

    opnet_cache, fit = {}, {}  # opnet images per TF set; view-independent fit data
    opnet_time = [None]  # opnet does not depend on the ratio: timed once

    def fit_centers(k):  # view-independent centroids: latents of many views
        if not fit:
            t0 = time.perf_counter()
            pcfg = PatternConfig(views=cfg.fit_views, size=cfg.fit_size, distance=cfg.distance,
                                 step=cfg.step, align=cfg.align)
            pats, counts = collect_patterns(volume, model_palette, pcfg, return_counts=True)
            fit["x"] = cluster.make_pattern_encode_fn(model)(trim(pats))
            fit["w"] = counts
            setup_s["pixornet_views_fit_features"] = time.perf_counter() - t0
            say(f"  view-independent fit: {pats.shape[0]} patterns of {int(counts.sum())} "
                f"rays from {cfg.fit_views} views")
        t0 = time.perf_counter()
        centers = cluster.cluster_rays(fit["x"], min(k, fit["x"].shape[0]), method=cfg.kmeans,
                                       seed=cfg.seed, weights=fit["w"],
                                       progress=progress("pixornet_views fit")).centers
        setup_s[f"pixornet_views_fit_{k}"] = time.perf_counter() - t0
        return centers

    clusterings = {}  # (method, ratio) -> (ClusterView, rays cast), whatever the TFs

    def clustered(name, ratio, k):
        if (name, ratio) not in clusterings:
            feats = get_features(name)
            t0 = time.perf_counter()
            if name == "slic":
                clustering = baselines.slic_clustering(feats, fg, k)
            elif name == "pixornet_views":
                centers = fit_centers(k)
                t0 = time.perf_counter()
                clustering = cluster.clustering_from_centers(feats, centers)
            else:
                clustering = cluster.cluster_rays(feats, k, method=cfg.kmeans, seed=cfg.seed,
                                                  progress=progress(name))
            setup_s[f"{name}_clustering_{ratio:g}"] = time.perf_counter() - t0
            clusterings[(name, ratio)] = (
                cluster.cluster_view(fg, clustering, edges, volume.max_samples(cfg.step)),
                clustering.num_clusters)
        return clusterings[(name, ratio)]

    kept = {}  # the first TF's image per method at the main ratio (keep_images)

    def one_ratio(ratio, tfs, refs, timed=True, tag=None, keep=False):
        k = cluster.num_clusters_for(num_fg, ratio)
        say(f"  ratio {100 * ratio:g}%: {k} rays ray-cast")
        methods, calls = {}, dict(base_calls)  # calls: what this ratio's rounds time
        for name in cfg.methods:
            if name in CLUSTER_METHODS:
                view, cast = clustered(name, ratio, k)
                imgs = [np.asarray(render(view, tf)).reshape(h, w, 4) for tf in tfs]
                calls[name] = (render, (view, tfs[0]))
                if name == "pixornet":
                    calls["pixornet_alpha_update"] = (alpha, (view, tfs[0]))
            elif name == "lowres":
                lw, lh = baselines.lowres_size(w, h, k)
                low_cam = Camera.orbit(cfg.view[0], cfg.view[1], cfg.distance, size=(lw, lh))

                def lowres(tf, low_cam=low_cam):
                    return baselines.upsample(exact_fn(volume, low_cam, tf), h, w)

                imgs = [lowres(tf) for tf in tfs]
                calls[name] = (lowres, (tfs[0],))
                cast = lw * lh
            else:  # opnet: every ray through the network, independent of the ratio
                key = tag  # the TF set
                if key not in opnet_cache:
                    net = make_network_render_fn(model)
                    opnet_cache[key] = [np.asarray(net(fg, tf)).reshape(h, w, 4) for tf in tfs]
                    calls[name] = (net, (fg, tfs[0]))  # timed with the first ratio only
                imgs = opnet_cache[key]
                cast = num_fg
            if keep:
                kept[name] = np.asarray(imgs[0], np.float32)
            s = [_scores(r, i) for r, i in zip(refs, imgs, strict=True)]
            methods[name] = {"psnr": [a for a, _ in s], "ssim": [b for _, b in s],
                             "rays_cast": int(cast)}
            say(f"    {name:9s} PSNR median {np.median(methods[name]['psnr']):6.2f} dB")
        out = {"rays": {"total": h * w, "background": h * w - num_fg, "rendered": k,
                        "ratio": ratio}, "methods": methods}
        if timed:  # every method and both references in turn, round by round
            timing = time_round_robin(calls, repeats=cfg.repeats)
            if "opnet" in cfg.methods and "opnet" not in timing:
                timing["opnet"] = opnet_time[0]
            opnet_time[:] = [timing.get("opnet")]
            say("    re-render (median of round-robin calls): " + ", ".join(
                f"{n} {1e3 * t:.2f} ms" for n, t in timing.items()))
            out["timing_s"] = timing
        return out

    main = one_ratio(cfg.ratio, tfs, refs, keep=keep_images)
    main["sweep"] = [one_ratio(r, tfs, refs) for r in ratios]
    main["spreads"] = []
    for spread in spreads:  # the same clusterings under TFs of another spread
        say(f"  TFs with within-group opacity spread {spread:g}")
        tfs_s = tf_set(spread)
        refs_s = [np.asarray(exact_fn(volume, cam, tf)) for tf in tfs_s]
        main["spreads"].append({"spread": spread, **one_ratio(cfg.ratio, tfs_s, refs_s,
                                                               timed=False, tag=spread)})
    main["setup_s"] = setup_s
    main["config"] = dataclasses.asdict(cfg)
    if keep_images:
        main["images"] = {"exact": refs[0].astype(np.float32), **kept}
    if needs_model:
        main["model"] = {"groups": model.cfg.groups, "samples": model.cfg.samples,
                         "refine": model_palette.num_groups // palette.num_groups,
                         "widths": list(model.cfg.widths)}
    return main


# --------------------------------------------------------------------------- reports

def _stats(values) -> dict:
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)] if np.isfinite(v).any() else v
    return {"median": float(np.median(v)), "p5": float(np.percentile(v, 5)),
            "min": float(v.min())}


def summary(report: dict) -> dict:
    """Median / 5th percentile / min of PSNR and SSIM per method, and the timing ratios."""
    t = report["timing_s"]
    out = {}
    for name, m in report["methods"].items():
        out[name] = {"psnr": _stats(m["psnr"]), "ssim": _stats(m["ssim"]),
                     "time_s": t[name], "time_vs_dvr": t[name] / t["dvr"],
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
        extra = f"+{t['pixornet_alpha_update'] * 1e3:.3f} ms" if m == "pixornet" and \
            "pixornet_alpha_update" in t else ""
        lines.append(f"| {m} | {v['time_s'] * 1e3:.2f} ms | {extra} | {v['rays_cast']} | "
                     f"{100 * v['rays_cast'] / fg:.2f}% | {100 * v['time_vs_dvr']:.2f}% | "
                     f"{100 * v['time_s'] / t['recomposite']:.1f}% |")
    lines.append(f"| exact DVR | {t['dvr'] * 1e3:.2f} ms | | {fg} | 100% | 100% | |")
    lines.append(f"| exact recomposite | {t['recomposite'] * 1e3:.2f} ms | | {fg} | 100% | "
                 f"{100 * t['recomposite'] / t['dvr']:.2f}% | 100% |")
    n_tf = len(next(iter(report["methods"].values()))["psnr"])
    lines += ["", f"Table 5 ({name}, {n_tf} random TFs; median / 5th percentile / min):", "",
              "| method | PSNR (dB) | SSIM |", "|---|---|---|"]
    for m, v in s.items():
        p, q = v["psnr"], v["ssim"]
        lines.append(f"| {m} | {p['median']:.2f} / {p['p5']:.2f} / {p['min']:.2f} | "
                     f"{q['median']:.4f} / {q['p5']:.4f} / {q['min']:.4f} |")
    return "\n".join(lines)


def target_checks(report: dict) -> dict:
    """Issue 4's targets on one report (its main ratio): each as value, target, met.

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
    names = [m for m in METHODS if any(m in r["methods"] for r in reports)]
    head = ["Table 4 (re-render time, median; pixornet's alpha update in parentheses):", "",
            "| volume | foreground rays | rays cast | pixornet | DVR | recomposite "
            "| % of rays | % of DVR time | % of recomposite |", "|---" * 9 + "|"]
    for r in reports:
        t, rays = r["timing_s"], r["rays"]
        fg = rays["total"] - rays["background"]
        cast = r["methods"].get("pixornet", {}).get("rays_cast", rays["rendered"])
        px = t.get("pixornet", float("nan"))
        au = t.get("pixornet_alpha_update", float("nan"))
        head.append(f"| {_vol(r)} | {fg} | {cast} | {px * 1e3:.2f} ms (+{au * 1e3:.2f} ms) | "
                    f"{t['dvr'] * 1e3:.1f} ms | {t['recomposite'] * 1e3:.1f} ms | "
                    f"{100 * cast / fg:.2f}% | {100 * px / t['dvr']:.2f}% | "
                    f"{100 * px / t['recomposite']:.1f}% |")
    n_tf = len(next(iter(reports[0]["methods"].values()))["psnr"]) if reports else 0
    head += ["", f"Table 5 (PSNR in dB, median (5th percentile) over {n_tf} random TFs; "
             "SSIM median):", "", "| volume | " + " | ".join(names) + " |",
             "|---|" + "---|" * len(names)]
    for r in reports:
        s = summary(r)
        cells = [f"{s[m]['psnr']['median']:.2f} ({s[m]['psnr']['p5']:.2f}), "
                 f"{s[m]['ssim']['median']:.3f}" if m in s else "" for m in names]
        head.append(f"| {_vol(r)} | " + " | ".join(cells) + " |")
    checks = [target_checks(r) for r in reports]
    keys = list(dict.fromkeys(k for c in checks for k in c))
    head += ["", "Targets (value, and whether it meets the target):", "",
             "| volume | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
    head.append("| target | " + " | ".join(
        ("<= " if "time" in k else ">= ") + f"{next(c[k] for c in checks if k in c)['target']:.3g}"
        for k in keys) + " |")
    for r, c in zip(reports, checks, strict=True):
        head.append(f"| {_vol(r)} | " + " | ".join(
            f"{c[k]['value']:.3g} {'yes' if c[k]['met'] else '**no**'}" if k in c else ""
            for k in keys) + " |")
    return "\n".join(head)


def _vol(report: dict) -> str:
    return Path(str(report.get("volume", "?"))).name


def plot_report(report: dict, folder) -> list:
    """Fig. 4 (median PSNR against % of rays ray-cast, every method) and the
    speed-accuracy chart (median PSNR against re-render time / DVR time, log x) as PNGs
    in ``folder``; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    runs = sorted([report, *report.get("sweep", [])], key=lambda r: r["rays"]["ratio"])
    names = list(report["methods"])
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
    paths.append(_save(fig, folder / "fig4_psnr_vs_rays.png"))
    fig, ax = plt.subplots(figsize=(6, 4))
    for m in names:  # one line per method through its budgets, smallest first
        x = [r["timing_s"][m] / r["timing_s"]["dvr"] for r in runs]
        y = [np.median(r["methods"][m]["psnr"]) for r in runs]
        ax.plot(x, y, "o-", lw=0.8, label=m)
    ax.set_xscale("log")
    ax.set(xlabel="re-render time / exact DVR time (same run)", ylabel="median PSNR (dB)",
           title=f"speed against accuracy: {Path(report.get('volume', '')).name}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(_save(fig, folder / "speed_accuracy.png"))
    plt.close("all")
    return paths


def plot_images(report: dict, path, title: str = "") -> Path:
    """The first TF's images of a report made with ``keep_images`` side by side (exact
    DVR first), each titled with its method, rays cast and PSNR, as one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pixorjax.image import over_background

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
    out = _save(fig, path)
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
    out = _save(fig, path)
    plt.close("all")
    return out


def _save(fig, path):
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)
    return path
