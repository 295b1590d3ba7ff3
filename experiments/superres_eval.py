"""Super-resolution from partially rendered images (paper Sec. 3.5.3, 5.5, Fig. 6-7).

For each volume and upscale factor: train an SR network on pairs of pattern images and
full-res exact DVR images of random views and TFs (or load it from
<sr-root>/<run>/sr_x<scale>/), then over --views random views x --tfs random TFs (other
views and TFs than the training ones): the time of the partial image by (a) DVR of the
pattern's rays, (a) recompositing their cached samples and (b) the cluster renderer
(only the covered clusters' representatives), the SR inference time and the totals, and
PSNR/SSIM against the full-res exact image of SR(a), SR(b) and bicubic. The clustering
is fitted per view (setup, reported apart in ``setup_s``).

  .venv/bin/python experiments/superres_eval.py [--volumes A,B] [--scales 2,4] [--size 256]
      [--views 10 --tfs 2] [--train-steps 2000 --train-time 600] [--features histogram]
      [--width 32 --blocks 4] [--train-only]
  .venv/bin/python experiments/superres_eval.py --report [--size 256]   # the table

Writes results/superres/<run>_<size>.json, <run>_<size>_fig6_latency.png and
<run>_<size>_fig7_comparison.png. Every number is measured in the run on this machine
(described in the JSON). Logic lives in pixorjax.superres; this file only orchestrates.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import sys
import time
from pathlib import Path

import cluster_eval as ce
import jax
from cluster_eval import DEFAULT, _load, _run_folder, _spec, _stem, _write

import pixorjax as pj
from pixorjax.bench import sr_figures, superres
from pixorjax.eval.timing import machine_info, peak_rss_mb
from pixorjax.methods import baselines
from pixorjax.nets import sr as nets_sr
from pixorjax.nets.params import param_count
from pixorjax.renderer import partial
from pixorjax.train import sr


def _scene(name: str, features: str):
    """(volume, PixOrNet model or None, palette, step, align, run name)."""
    if features == "pixornet":
        volume, model, palette, step, align = _load(name)
        return volume, model, palette, step, align, _run_folder(name).name
    volume = pj.load_volume(_spec(name))
    return volume, None, pj.default_palette(volume), 1.0, "first", _stem(name)


def _sr_model(volume, palette, scale, tcfg, net, folder: Path, images, retrain, log):
    """Load the SR network of ``folder`` (refusing another scene, scale or image size) or
    train it on ``images()`` and save it there: (model, info dict)."""
    meta = sr.sr_metadata(volume, palette, scale, tcfg)
    if (folder / "config.json").is_file() and not retrain:
        try:
            model, conf = sr.load_sr(folder, meta)
        except ValueError as err:
            raise SystemExit(f"{err}\n(pass --retrain to train a new one there)") from None
        log(f"  x{scale}: loaded {folder}")
        hist = conf["history"]
        return model, {"checkpoint": str(folder), "loaded": True, "model": conf["model"],
                       "train": conf["train"], "final_loss": hist[-1]["loss"] if hist else None,
                       "train_seconds": hist[-1]["seconds"] if hist else None,
                       "steps": hist[-1]["step"] if hist else None,
                       "params": param_count(model)}
    cfg = dataclasses.replace(net, scale=scale)
    log(f"  x{scale}: training {cfg} ({tcfg.steps} steps"
        + (f", at most {tcfg.max_time_s:g} s" if tcfg.max_time_s else "") + ")")
    imgs, maps = images()
    model, hist = sr.train_sr(imgs, cfg, tcfg, metadata=meta, out=folder,
                             aux=maps if cfg.aux else None)
    return model, {"checkpoint": str(folder), "loaded": False,
                   "model": dataclasses.asdict(cfg), "train": dataclasses.asdict(tcfg),
                   "final_loss": hist[-1]["loss"], "train_seconds": hist[-1]["seconds"],
                   "steps": hist[-1]["step"], "params": param_count(model)}


def run_volume(name: str, args, log) -> dict:
    t0 = time.perf_counter()
    volume, model, palette, step, align, run = _scene(name, args.features)
    log(f"== {name} ({volume.name}), SR x{args.scales} at {args.size}x{args.size}")
    tcfg = sr.SRTrainConfig(steps=args.train_steps, max_time_s=args.train_time,
                           batch=args.batch, patch=args.patch or None, lr=args.lr,
                           loss=args.loss, views=args.train_views,
                           tfs_per_view=args.train_tfs, colors_per_tf=args.train_colors,
                           background_weight=args.background_weight, size=args.size,
                           distance=args.distance, step=step, seed=args.seed,
                           alpha_max=args.alpha_max)
    net = nets_sr.SRConfig(width=args.width, blocks=args.blocks, aux=args.aux,
                     groups=palette.num_groups if args.aux else 0)

    @functools.cache
    def images():  # once per volume, shared by the scales: (images, aux maps or None)
        t = time.perf_counter()
        got = sr.render_training_images(volume, palette, tcfg, aux=bool(args.aux))
        imgs, maps = got if args.aux else (got, None)
        log(f"  {len(imgs)} training images in {time.perf_counter() - t:.1f} s")
        return imgs, maps

    sr_models, sr_info = {}, {}
    for s in args.scales:
        folder = args.sr_root / run / f"sr_x{s}"
        sr_models[s], sr_info[str(s)] = _sr_model(volume, palette, s, tcfg, net, folder,
                                                  images, args.retrain, log)
    if args.train_only:  # (trainings on separate cores; evaluate alone later)
        return sr_info
    features = None
    if args.features == "histogram":
        features = lambda fg, e: baselines.histogram_features(fg, e, args.hist_bins)
    views = sr.random_views(jax.random.fold_in(jax.random.key(args.seed), 1000), args.views)
    cfg = superres.SREvalConfig.of(
        tfs_per_view=args.tfs, repeats=args.repeats,
        method="probe" if args.features == "probe" else "pixornet", size=args.size,
        distance=args.distance, step=step, align=align, ratio=args.ratio, kmeans=args.kmeans,
        seed=args.seed, alpha_max=args.alpha_max)
    report = superres.evaluate_superres(model, volume, palette, sr_models, views, cfg,
                                        features=features, log=log)
    images_fig = report.pop("images")
    report.update(volume=volume.name, run=run, features=args.features, sr=sr_info,
                  seconds=time.perf_counter() - t0, machine=machine_info(),
                  peak_rss_mb=peak_rss_mb())
    out = args.results / f"{_stem(name)}_{args.size}"  # the names cluster_eval gives
    _write(Path(f"{out}.json"), report)
    if report["pairs"]:
        title = f"{volume.name}, {args.size}x{args.size}, {len(report['pairs'])} view/TF pairs"
        fig6 = sr_figures.plot_latency(report["summary"], Path(f"{out}_fig6_latency.png"),
                                       title)
        fig7 = sr_figures.plot_comparison(images_fig, Path(f"{out}_fig7_comparison.png"),
                                          f"{volume.name}, first view/TF pair")
        for p in (fig6, fig7):
            print(p, file=sys.stderr)
    for s, sm in report["summary"].items():
        t, sc = sm["median_time_s"], sm["median_scores"]
        log(f"  x{s} ({sm['pairs']} pairs, median): full DVR {t['full_dvr'] * 1e3:.1f} ms | "
            f"(a) DVR {t['partial_a_dvr'] * 1e3:.1f} + SR {t['sr'] * 1e3:.1f} = "
            f"{t['total_a_dvr'] * 1e3:.1f} ms | (a) cached {t['partial_a_cached'] * 1e3:.1f} "
            f"ms | (b) cluster {t['partial_b_cluster'] * 1e3:.1f} ms "
            f"({sm['median_rays']['cast_b']:.0f} of {sm['median_rays']['pattern_foreground']:.0f}"
            f" rays) | PSNR SR(a) {sc['sr_a']['psnr']:.2f}, SR(b) {sc['sr_b']['psnr']:.2f}, "
            f"bicubic(a) {sc['bicubic_a']['psnr']:.2f} dB")
    return report


def _spectrum_cells(sm: dict) -> str:
    sp = sm.get("median_spectrum")  # (runs before the spectrum have none)
    if sp is None:
        return " | |"
    return (f"{sp['band_limited_psnr']:.2f} | {100 * sp['sr_a_error_above']:.0f}% / "
            f"{100 * sp['bicubic_a_error_above']:.0f}% |")


def report(results: Path, size: int) -> str:
    """The latency and quality table over every results/superres/<run>_<size>.json, as
    markdown (medians over the view/TF pairs)."""
    import json

    lines = ["| volume | x | pairs | full DVR | (a) ray-cast | (a) cached | (b) cluster | "
             "(b) rays of the pattern's | (a) / (b) | SR | total (a) | total (b) | "
             "PSNR SR(a) | PSNR SR(b) | PSNR bicubic(a) | SSIM SR(a) / SR(b) | "
             "band-limited PSNR | SR(a)'s / bicubic's error above Nyquist |",
             "|---" * 18 + "|"]
    for path in sorted(results.glob(f"*_{size}.json")):
        r = json.loads(path.read_text())
        for s, sm in r["summary"].items():
            t, sc, ry = sm["median_time_s"], sm["median_scores"], sm["median_rays"]
            lines.append(
                f"| {Path(r['volume']).name} | {s} | {sm['pairs']} | {1e3 * t['full_dvr']:.1f} | "
                f"{1e3 * t['partial_a_dvr']:.1f} | {1e3 * t['partial_a_cached']:.2f} | "
                f"{1e3 * t['partial_b_cluster']:.2f} | {ry['cast_b']:.0f} of "
                f"{ry['pattern_foreground']:.0f} | "
                f"{t['partial_a_dvr'] / t['partial_b_cluster']:.1f} | {1e3 * t['sr']:.1f} | "
                f"{1e3 * t['total_a_dvr']:.1f} | {1e3 * t['total_b_cluster']:.1f} | "
                f"{sc['sr_a']['psnr']:.2f} | {sc['sr_b']['psnr']:.2f} | "
                f"{sc['bicubic_a']['psnr']:.2f} | {sc['sr_a']['ssim']:.3f} / "
                f"{sc['sr_b']['ssim']:.3f} | " + _spectrum_cells(sm))
    return "\n".join(lines)


GAIN_TARGET = {"2": 1.5, "4": 1.0}  # SR(a) over bicubic(a), dB, on 5 of 7 volumes
B_TARGET = 0.5  # SR(b) within this of SR(a), dB
TRAIN_TARGET_S = 20 * 60  # CPU seconds of training per network


def targets(results: Path, size: int) -> str:
    """The super-resolution targets over every results/superres/<run>_<size>.json, as markdown: per
    volume and scale the gain of SR(a) over bicubic(a), SR(b) - SR(a), the training
    seconds and whether the total latency of (b) is below the full-res DVR; then the
    count of volumes meeting each target."""
    import json

    lines = ["| volume | x | SR(a) - bicubic(a) (dB) | SR(a) - bicubic(a) x mask (dB) | "
             "SR(b) - SR(a) (dB) | training (s) | total (b) / full DVR |",
             "|---|---|---|---|---|---|---|"]
    met: dict = {}
    for path in sorted(results.glob(f"*_{size}.json")):
        r = json.loads(path.read_text())
        for s, sm in r["summary"].items():
            sc, t = sm["median_scores"], sm["median_time_s"]
            gain = sc["sr_a"]["psnr"] - sc["bicubic_a"]["psnr"]
            gap = sc["sr_b"]["psnr"] - sc["sr_a"]["psnr"]
            train = r.get("sr", {}).get(s, {}).get("train_seconds") or float("nan")
            masked = sc.get("bicubic_masked_a")  # (runs with the mask only)
            over_mask = f"{sc['sr_a']['psnr'] - masked['psnr']:+.2f}" if masked else ""
            # the median of the pairs' ratios where the full DVR was timed round-robin
            ratio = sm.get("median_ratio", {}).get("total_b_cluster_over_full_dvr",
                                                   t["total_b_cluster"] / t["full_dvr"])
            for key, ok in ((("gain", s), gain >= GAIN_TARGET.get(s, 1.0)),
                            (("b", s), gap >= -B_TARGET), (("train", s), train <= TRAIN_TARGET_S),
                            (("latency", s), ratio < 1.0)):
                met.setdefault(key, []).append(ok)
            lines.append(f"| {Path(r['volume']).name} | {s} | {gain:+.2f} | {over_mask} | "
                         f"{gap:+.2f} | "
                         f"{train:.0f} | {ratio:.2f} |")
    lines.append("")
    for (what, s), oks in sorted(met.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        goal = {"gain": f"SR(a) >= bicubic(a) + {GAIN_TARGET.get(s, 1.0):g} dB",
                "b": f"SR(b) within {B_TARGET:g} dB of SR(a)",
                "train": f"training <= {TRAIN_TARGET_S // 60} minutes",
                "latency": "total latency (b) below the full-res DVR"}[what]
        lines.append(f"- x{s}: {goal}: {sum(oks)} of {len(oks)} volumes")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    tc, nc = sr.SRTrainConfig(), nets_sr.SRConfig()
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--report", action="store_true",
                    help="print the table of the results of --size and stop")
    ap.add_argument("--volumes", default=",".join(DEFAULT),
                    help="scene:NAME or a file name in shared/volumes, comma-separated")
    ap.add_argument("--scales", default="2,4")
    ap.add_argument("--size", type=int, default=256, help="full-res image side")
    ap.add_argument("--views", type=int, default=10, help="evaluation views")
    ap.add_argument("--tfs", type=int, default=2, help="random TFs per evaluation view")
    ap.add_argument("--alpha-max", type=float, default=tc.alpha_max,
                    help="opacities of the training and test TFs drawn in [0, ALPHA_MAX]")
    ap.add_argument("--distance", type=float, default=tc.distance)
    ap.add_argument("--ratio", type=float, default=0.085, help="clusters / foreground rays")
    ap.add_argument("--kmeans", default="minibatch", choices=("kmeans", "minibatch"))
    ap.add_argument("--features", default="pixornet", choices=("pixornet", "histogram",
                                                                 "probe"),
                    help="clustering of input (b): the trained PixOrNet of experiments/runs, "
                         "the histogram baseline or the probe-TF contributions (no model "
                         "needed)")
    ap.add_argument("--hist-bins", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=3, help="timed calls per measurement")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--train-steps", type=int, default=tc.steps)
    ap.add_argument("--train-time", type=float, default=600.0,
                    help="wall-time budget of each SR training, seconds (0: none)")
    ap.add_argument("--train-views", type=int, default=tc.views)
    ap.add_argument("--train-tfs", type=int, default=tc.tfs_per_view)
    ap.add_argument("--train-colors", type=int, default=tc.colors_per_tf,
                    help="colourings of each training TF (> 1: pairs from cached samples)")
    ap.add_argument("--background-weight", type=float, default=tc.background_weight,
                    help="loss weight of empty target pixels (1: the plain mean)")
    ap.add_argument("--batch", type=int, default=tc.batch)
    ap.add_argument("--patch", type=int, default=tc.patch, help="low-res crop side (0: whole)")
    ap.add_argument("--lr", type=float, default=tc.lr)
    ap.add_argument("--loss", default=tc.loss, choices=sr.LOSSES)
    ap.add_argument("--width", type=int, default=nc.width)
    ap.add_argument("--blocks", type=int, default=nc.blocks)
    ap.add_argument("--aux", default="",
                    help="auxiliary inputs of the SR network, comma-separated of "
                    f"{nets_sr.AUX_INPUTS} "
                         "(default none)")
    ap.add_argument("--retrain", action="store_true",
                    help="train new SR networks even where a checkpoint exists")
    ap.add_argument("--train-only", action="store_true",
                    help="train (or load) the SR networks and stop: the training of several "
                         "volumes can run at once, each on its own core, and the timed "
                         "evaluation alone afterwards")
    ap.add_argument("--sr-root", type=Path, default=None,
                    help="SR checkpoints go to SR_ROOT/<run>/sr_x<scale>/ (default: --runs)")
    ce.add_root_options(ap)
    return ap


def main(argv=None) -> None:
    ap = build_parser()
    args = ap.parse_args(argv)
    ce.apply_root_options(args)
    args.sr_root = args.sr_root or ce.RUNS
    args.results = ce.RESULTS / "superres"
    if args.report:
        print(report(args.results, args.size))
        print("\nSuper-resolution targets:\n")
        print(targets(args.results, args.size))
        return
    args.volumes = [v for v in args.volumes.split(",") if v]
    try:
        args.scales = [int(s) for s in args.scales.split(",") if s]
    except ValueError:
        ap.error(f"--scales: comma-separated integers, got {args.scales!r}")
    if not 0 < args.alpha_max <= 1:
        ap.error(f"--alpha-max must be in (0, 1], got {args.alpha_max}")
    args.aux = tuple(a for a in args.aux.split(",") if a)
    bad = [a for a in args.aux if a not in nets_sr.AUX_INPUTS]
    if bad or len(set(args.aux)) != len(args.aux):
        ap.error(f"--aux: distinct names of {nets_sr.AUX_INPUTS}, got {','.join(args.aux)!r}")
    args.train_time = args.train_time or None
    if args.views * args.tfs < 20:
        print(f"note: {args.views * args.tfs} view/TF pairs (the targets are set on >= 20)",
              file=sys.stderr)
    for s in args.scales:
        try:
            partial.check_scale(args.size, args.size, s)
        except ValueError as err:
            ap.error(f"--scales: {err}")
    log = functools.partial(print, flush=True)
    for name in args.volumes:
        run_volume(name, args, log)


if __name__ == "__main__":
    main()
