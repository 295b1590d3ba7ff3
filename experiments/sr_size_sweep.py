"""The size of the super-resolution network a scene needs: a short
sweep of width and depth, the smallest network at the plateau kept, its inference time
counted in the total latency.

For one volume and scale, every width x blocks network is trained with the same step
budget and the same pairs (the settings of the README's auxiliary-input table by
default), its checkpoint kept in <sr-root>/<run>/x<scale>/w<width>_b<blocks>/ (a stage
that dies keeps the networks already trained); then all of them are scored in one run on
superres_eval.py's held-out views and TFs, each network's inference timed round-robin
with the full-res exact DVR. Equal steps, not equal time, so that the training of two
sweeps can run at once, each on its own core (``taskset``), without changing what they
learn; the scoring stage times, so run it alone.

  .venv/bin/python experiments/sr_size_sweep.py --volume scene:vertebra --scale 2 \\
      [--widths 8,16,32 --blocks 1,2,4 --train-steps 3000] [--stage train|score|all]
  .venv/bin/python experiments/sr_size_sweep.py --report    # the table of every sweep

Writes results/sr_size/<run>_x<scale>.json and _size.png. Logic lives in
pixorjax.superres; this file only orchestrates.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
import time
from pathlib import Path

import cluster_eval as ce
import jax
from cluster_eval import _write
from superres_eval import _scene, _sr_model

from pixorjax.bench import sr_size
from pixorjax.bench.superres import SREvalConfig
from pixorjax.eval.timing import machine_info, peak_rss_mb
from pixorjax.nets import sr as nets_sr
from pixorjax.renderer import partial
from pixorjax.train import sr


def _models(args, log) -> dict:
    """Train (or load) every width x blocks network of the sweep: {name: SRNet}, and
    their training records."""
    volume, _, palette, step, _, run = _scene(args.volume, "histogram")
    tcfg = dataclasses.replace(args.tcfg, step=step)

    @functools.cache
    def images():
        t = time.perf_counter()
        imgs, maps = sr.render_training_images(volume, palette, tcfg, aux=True)
        log(f"  {len(imgs)} training images in {time.perf_counter() - t:.1f} s")
        return imgs, maps

    models, info = {}, {}
    for w in args.widths:
        for b in args.blocks:
            name = f"w{w}_b{b}"
            net = nets_sr.SRConfig(width=w, blocks=b, aux=args.aux,
                             groups=palette.num_groups if "groups" in args.aux else 0)
            folder = args.sr_root / run / f"x{args.scale}" / name
            models[name], info[name] = _sr_model(volume, palette, args.scale, tcfg, net,
                                                 folder, images, args.retrain, log)
    return (volume, palette, step, run), models, info


def run(args, log) -> dict | None:
    t0 = time.perf_counter()
    (volume, palette, step, run_name), models, info = _models(args, log)
    if args.stage == "train":
        return None
    views = sr.random_views(jax.random.fold_in(jax.random.key(args.seed), 1000), args.views)
    cfg = SREvalConfig.of(tfs_per_view=args.tfs, size=args.size, step=step, seed=args.seed,
                          repeats=args.repeats)
    report = sr_size.score_sr_models(volume, palette, models, views, cfg, log=log)
    keep = sr_size.smallest_at_plateau(report["summary"]["networks"], args.tolerance)
    for k, n in report["summary"]["networks"].items():
        n["training"] = {x: info[k].get(x) for x in ("train_seconds", "steps", "final_loss",
                                                      "checkpoint")}
    report.update(volume=volume.name, run=run_name, scale=args.scale, keep=keep,
                  tolerance_db=args.tolerance, sweep={"widths": args.widths,
                                                      "blocks": args.blocks},
                  seconds=time.perf_counter() - t0, machine=machine_info(),
                  peak_rss_mb=peak_rss_mb())
    out = args.results / f"{run_name}_x{args.scale}"
    _write(Path(f"{out}.json"), report)
    print(sr_size.plot_size_sweep(report["summary"], Path(f"{out}_size.png"),
                            f"{volume.name}, x{args.scale}, {report['summary']['pairs']} "
                            f"view/TF pairs", keep=keep), file=sys.stderr)
    log(table([report]))
    return report


def table(reports) -> str:
    """Markdown: a row per network of each sweep (medians over the pairs)."""
    lines = ["| volume | x | width x blocks | parameters | GFLOPs | steps | training (s) | "
             "PSNR SR(a) | gain over bicubic(a) | over bicubic(a) x mask | SSIM | SR (ms) | "
             "full DVR (ms) | SR / full DVR |", "|---" * 14 + "|"]
    for r in reports:
        sm = r["summary"]
        for k, n in sorted(sm["networks"].items(), key=lambda kv: kv[1]["conv_gflops"]):
            tr = n["training"]
            mark = " (kept)" if k == r["keep"] else ""
            lines.append(
                f"| {Path(r['volume']).name} | {r['scale']} | {n['model']['width']} x "
                f"{n['model']['blocks']}{mark} | {n['params']:,} | {n['conv_gflops']:.3f} | "
                f"{tr['steps'] or ''} | {tr['train_seconds'] or 0:.0f} | {n['psnr']:.2f} | "
                f"{n['gain_db']:+.2f} | {_over(n)} | {n['ssim']:.3f} | {n['sr_ms']:.1f} | "
                f"{sm['full_dvr_ms']:.1f} | {n['sr_over_full_dvr']:.2f} |")
    return "\n".join(lines)


def _over(n: dict) -> str:
    m = n.get("gain_over_masked_db")
    return "" if m is None else f"{m:+.2f}"


def kept(reports, tolerance: float) -> str:
    """Markdown: the network kept for every sweep of one scale, and each network's
    largest shortfall from a sweep's best gain."""
    lines = []
    for scale in sorted({r["scale"] for r in reports}):
        rs = [r for r in reports if r["scale"] == scale]
        name, short = sr_size.kept_across([r["summary"]["networks"] for r in rs], tolerance)
        lines.append(f"- x{scale}, over {len(rs)} sweeps: keep {name} (the fewest FLOPs within "
                     f"{tolerance:g} dB of the best gain on every sweep); largest shortfalls: "
                     + ", ".join(f"{k} {d:.2f}" for k, d in short.items()))
    return "\n".join(lines)


def _ints(text: str, flag: str, low: int) -> list[int]:
    try:
        vals = [int(v) for v in text.split(",") if v]
    except ValueError:
        raise SystemExit(f"{flag}: comma-separated integers, got {text!r}") from None
    if not vals or min(vals) < low:
        raise SystemExit(f"{flag}: integers >= {low}, got {text!r}")
    return vals


def main(argv=None) -> None:
    tc = sr.SRTrainConfig()
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--report", action="store_true", help="print every sweep's table")
    ap.add_argument("--volume", default="scene:vertebra")
    ap.add_argument("--scale", type=int, default=2)
    ap.add_argument("--widths", default="8,16,32")
    ap.add_argument("--blocks", default="1,2,4")
    ap.add_argument("--stage", default="all", choices=("train", "score", "all"),
                    help="train: only train the missing networks; score: (train and) score")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--views", type=int, default=10)
    ap.add_argument("--tfs", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5, help="round-robin timing rounds")
    ap.add_argument("--tolerance", type=float, default=0.2,
                    help="dB below the best gain that still counts as the plateau (each "
                         "network is one seed)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--train-steps", type=int, default=3000)
    ap.add_argument("--train-time", type=float, default=1200.0,
                    help="wall-time cap of each training, seconds (default: the 20 CPU "
                         "minutes of the training target)")
    ap.add_argument("--train-colors", type=int, default=8)
    ap.add_argument("--background-weight", type=float, default=0.1)
    ap.add_argument("--loss", default=tc.loss, choices=sr.LOSSES)
    ap.add_argument("--aux", default="groups,depth,mask")
    ap.add_argument("--retrain", action="store_true")
    ap.add_argument("--sr-root", type=Path, default=None,
                    help="checkpoints in SR_ROOT/<run>/x<scale>/ (default: --runs/sr_size)")
    ce.add_root_options(ap)
    args = ap.parse_args(argv)
    ce.apply_root_options(args)
    args.results = ce.RESULTS / "sr_size"
    if args.report:
        reports = [json.loads(p.read_text()) for p in sorted(args.results.glob("*_x*.json"))]
        if not reports:
            raise SystemExit(f"no sweep results in {args.results}")
        print(table(reports))
        print("\n" + kept(reports, args.tolerance))
        return
    args.sr_root = args.sr_root or ce.RUNS / "sr_size"
    args.widths = _ints(args.widths, "--widths", 1)
    args.blocks = _ints(args.blocks, "--blocks", 0)
    args.aux = tuple(a for a in args.aux.split(",") if a)
    try:
        nets_sr.SRConfig(aux=args.aux, groups=1)
    except ValueError as err:
        raise SystemExit(f"--aux: {err}") from None
    # every setting checked before the first training starts
    try:
        partial.check_scale(args.size, args.size, args.scale)
        args.tcfg = sr.SRTrainConfig(steps=args.train_steps, max_time_s=args.train_time or None,
                                    background_weight=args.background_weight,
                                    colors_per_tf=args.train_colors, loss=args.loss,
                                    size=args.size, seed=args.seed)
    except ValueError as err:
        raise SystemExit(f"sr_size_sweep: {err}") from None
    for flag, v in (("--views", args.views), ("--tfs", args.tfs), ("--repeats", args.repeats)):
        if v < 1:
            raise SystemExit(f"{flag} must be >= 1, got {v}")
    if not args.tolerance >= 0:
        raise SystemExit(f"--tolerance must be >= 0 dB, got {args.tolerance}")
    log = functools.partial(print, flush=True)
    log(f"== {args.volume}, x{args.scale}: widths {args.widths} x blocks {args.blocks}, "
        f"{args.train_steps} steps each")
    run(args, log)


if __name__ == "__main__":
    main()
