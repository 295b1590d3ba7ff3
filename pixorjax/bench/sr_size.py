"""How large a super-resolution network a scene needs (a sweep of width and depth):
:func:`score_sr_models` scores several trained networks on the held-out views and TFs
of :func:`pixorjax.bench.superres.evaluate_superres` and times their inference
round-robin against the full-res exact DVR, so that quality and latency come from one
run; :func:`smallest_at_plateau` picks the network to keep and :func:`plot_size_sweep`
charts gain over bicubic against inference time.

Pipelines layer: the experiment script only orchestrates.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from pixorjax.bench.superres import SREvalConfig, bicubic_fn, held_out_tfs, sr_scores
from pixorjax.core.tf import Palette
from pixorjax.eval.timing import time_round_robin
from pixorjax.nets.params import param_count
from pixorjax.nets.sr import conv_flops, make_sr_fn
from pixorjax.renderer.exact import cached_fn, make_render_fn
from pixorjax.renderer.partial import cached_partial_exact_fn, check_scale, view_aux
from pixorjax.renderer.samples import make_sample_fn
from pixorjax.renderer.skipping import SpaceGrids

SCORE_READS = ("size", "distance", "step", "seed", "alpha_max", "tfs_per_view", "repeats")
SCORE_DEFAULTS = SREvalConfig(repeats=5)  # the sweep's: five timing rounds


def score_sr_models(volume, palette: Palette, models: dict, views,
                    cfg: SREvalConfig = SCORE_DEFAULTS, *, log=None) -> dict:
    """SR(a) of each network of ``models`` against the full-res exact image, and its
    inference time beside the full-res exact DVR's (paper Sec. 5.5).

    The views and TFs are :func:`evaluate_superres`'s for the same ``views`` and
    ``cfg`` (so the scores compare with its tables). For each view/TF pair the full DVR
    and every network's SR call (input (a), the pattern's exact render, with the view's
    auxiliary maps where the network takes them) are timed in ``cfg.repeats`` round-robin
    rounds (:func:`pixorjax.eval.timing.time_round_robin`).

    Args:
      models: {name: trained SRNet}; scales may differ.
      views: float, (azimuth, elevation) in degrees, [V, 2].
      cfg: read for :data:`SCORE_READS` only; ValueError when another of its settings
        is not at its default.
      log: optional ``log(str)``, a line per pair.

    Returns:
      dict: ``pairs`` (view, tf, ``time_s`` per call, ``scores``: per scale the
      bicubic(a) PSNR/SSIM (and, with auxiliary maps, bicubic(a) times the full-res
      foreground mask's: what the mask alone gives, without learning), per network its
      SR(a)'s), ``summary`` (per network: its settings, parameters, convolution
      FLOPs, median PSNR, SSIM, gain over bicubic(a) in dB, masked bicubic's PSNR and
      the gain over it, SR ms and SR time over the full DVR's, all medians over the
      pairs; gains are medians of the pairs' differences) and ``config``.
    """
    _check_scoring(models, views, cfg)
    say, c = log or (lambda s: None), cfg.cluster
    scales = sorted({m.cfg.scale for m in models.values()})
    rcfg = cfg.render_config()
    full_fn = cached_fn(make_render_fn, rcfg)
    grids = SpaceGrids(rcfg)  # the volume's empty-space grids, for every view
    exact_fns = {s: cached_partial_exact_fn(s, rcfg) for s in scales}
    sr_fns = {k: make_sr_fn(m) for k, m in models.items()}
    pairs = []
    for az, el, tfs in held_out_tfs(views, cfg.tfs_per_view, palette, c.seed, c.alpha_max):
        cam = cfg.camera(az, el)
        aux = None
        if any(m.cfg.aux for m in models.values()):  # TF-independent: once a view
            aux = view_aux(cached_fn(make_sample_fn, rcfg)(
                volume, cam, palette.edges, grids(volume, palette.edges[0])), palette.edges)
        for t, tf in enumerate(tfs):
            occ = grids(volume, tf.edges[0])
            ref = np.asarray(full_fn(volume, cam, tf, occ))
            low = {s: exact_fns[s](volume, cam, tf) for s in scales}
            args = {k: (low[m.cfg.scale], aux if m.cfg.aux else None)
                    for k, m in models.items()}
            scores = _baseline_scores(ref, low, aux)
            scores.update({k: sr_scores(ref, sr_fns[k](*a)) for k, a in args.items()})
            times = time_round_robin({"full_dvr": (full_fn, (volume, cam, tf, occ)),
                                      **{k: (sr_fns[k], a) for k, a in args.items()}},
                                     repeats=cfg.repeats)
            pairs.append({"view": [az, el], "tf": t, "time_s": times,
                          "scores": scores})
            say(f"  view ({az:6.1f}, {el:5.1f}) tf {t}: full DVR "
                f"{1e3 * times['full_dvr']:.1f} ms; " + ", ".join(
                    f"{k} {scores[k]['psnr']:.2f} dB {1e3 * times[k]:.1f} ms" for k in models))
    return {"pairs": pairs, "summary": _summary(models, pairs, c.size),
            "config": {"tfs_per_view": cfg.tfs_per_view, "size": c.size,
                       "distance": c.distance, "step": c.step, "seed": c.seed,
                       "alpha_max": c.alpha_max, "repeats": cfg.repeats}}


def _check_scoring(models: dict, views, cfg: SREvalConfig) -> None:
    cfg.refuse_unused(SCORE_READS, "score_sr_models")
    if not models:
        raise ValueError("models is empty: no super-resolution network to score")
    clash = [k for k in models if k == "full_dvr" or str(k).startswith("bicubic_")]
    if clash:
        raise ValueError(f"models: the names {clash} are taken by the baselines' scores")
    if len(views) < 1:
        raise ValueError(f"views and tfs_per_view must give at least one pair, got "
                         f"{len(views)} views x {cfg.tfs_per_view}")
    for s in sorted({m.cfg.scale for m in models.values()}):
        check_scale(cfg.cluster.size, cfg.cluster.size, s)


def _baseline_scores(ref, low: dict, aux) -> dict:
    """Per scale of ``low`` ({scale: input (a)}), bicubic(a)'s scores against ``ref``
    and, with auxiliary maps, bicubic(a) times the mask's (no learning, the known
    background)."""
    scores = {}
    for s, a in low.items():
        bic = np.asarray(bicubic_fn(a, s))
        scores[f"bicubic_x{s}"] = sr_scores(ref, bic)
        if aux is not None:
            scores[f"bicubic_masked_x{s}"] = sr_scores(ref, bic * aux["mask"])
    return scores


def _summary(models: dict, pairs: list, size: int) -> dict:
    def med(values):
        return float(np.median(list(values)))

    out = {"full_dvr_ms": 1e3 * med(p["time_s"]["full_dvr"] for p in pairs),
           "pairs": len(pairs), "networks": {}}
    for k, m in models.items():
        s = m.cfg.scale
        psnr = np.array([p["scores"][k]["psnr"] for p in pairs])
        bic = np.array([p["scores"][f"bicubic_x{s}"]["psnr"] for p in pairs])
        masked = over_masked = None
        if "mask" in m.cfg.aux:
            mp = np.array([p["scores"][f"bicubic_masked_x{s}"]["psnr"] for p in pairs])
            masked, over_masked = med(mp), med(psnr - mp)
        out["networks"][k] = {
            "model": dataclasses.asdict(m.cfg), "params": param_count(m),
            "conv_gflops": conv_flops(m.cfg, size // s, size // s) / 1e9,
            "psnr": med(psnr), "ssim": med(p["scores"][k]["ssim"] for p in pairs),
            "bicubic_psnr": med(bic), "gain_db": med(psnr - bic),
            "bicubic_masked_psnr": masked, "gain_over_masked_db": over_masked,
            "sr_ms": 1e3 * med(p["time_s"][k] for p in pairs),
            "sr_over_full_dvr": med(p["time_s"][k] / p["time_s"]["full_dvr"] for p in pairs)}
    return out


def smallest_at_plateau(networks: dict, tolerance_db: float) -> str:
    """The network to keep: among those whose gain over bicubic is within
    ``tolerance_db`` of the best (the plateau), the one with the fewest convolution
    FLOPs (ties: the fewer parameters). ``networks``: a :func:`score_sr_models`
    summary's ``networks``."""
    if not networks:
        raise ValueError("networks is empty")
    return kept_across([networks], tolerance_db)[0]


def kept_across(sweeps: list[dict], tolerance_db: float) -> tuple[str, dict]:
    """The network to keep for every scene of several sweeps (the ``networks`` of
    :func:`score_sr_models` summaries over the same names): the one with the fewest
    convolution FLOPs whose gain over bicubic is within ``tolerance_db`` of the best
    on every sweep. Returns (name, {name: its largest shortfall from a sweep's best,
    dB}) over the networks that all sweeps hold."""
    if not sweeps:
        raise ValueError("sweeps is empty")
    if not tolerance_db >= 0:
        raise ValueError(f"tolerance_db must be >= 0, got {tolerance_db!r}")
    names = set.intersection(*(set(n) for n in sweeps))
    if not names:
        raise ValueError("the sweeps have no network in common")
    short = {k: max(max(n["gain_db"] for n in sw.values()) - sw[k]["gain_db"] for sw in sweeps)
             for k in sorted(names)}
    near = [k for k, d in short.items() if d <= tolerance_db]
    if not near:
        raise ValueError(f"no network common to the sweeps is within {tolerance_db:g} dB of "
                         "the best gain on every one")
    net = sweeps[0]
    return min(near, key=lambda k: (net[k]["conv_gflops"], net[k]["params"])), short


def plot_size_sweep(summary: dict, path, title: str = "", keep: str | None = None) -> Path:
    """Gain of SR(a) over bicubic(a) (dB) against SR inference time (ms), a point per
    network labelled width x blocks, the full-res DVR's time as a vertical line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pixorjax.io.safe_io import save_figure

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    for k, n in summary["networks"].items():
        ax.scatter(n["sr_ms"], n["gain_db"], color="C3" if k == keep else "C0", zorder=3)
        ax.annotate(f"{n['model']['width']}x{n['model']['blocks']}", (n["sr_ms"], n["gain_db"]),
                    textcoords="offset points", xytext=(4, 3), fontsize=7)
    ax.axvline(summary["full_dvr_ms"], color="0.5", ls="--", label="full-res exact DVR")
    ax.set_xlabel("SR inference, median ms")
    ax.set_ylabel("SR(a) - bicubic(a), median dB")
    ax.set_title(title or "super-resolution network size", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    out = save_figure(fig, path)
    plt.close("all")
    return out
