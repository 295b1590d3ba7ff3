"""PixOrNet+OpNet on the CPU: learning-rate and width sweeps, time-to-quality, Tables 2-3.

Three parts, each writing JSON into experiments/results/ (and printing it):

  lr      learning rates (paper's and larger, with and without reduce-on-plateau),
          the same time budget each, on the default scene;
  widths  model widths from small to paper-size, the same time budget each: validation
          loss, Table 2 mean error and network-renderer PSNR per size;
  scenes  one run per scene (two procedural scenes, one real volume) with the default
          settings, through ``train_volume`` (run folders in experiments/runs/):
          validation loss and network-renderer PSNR against wall time (time-to-quality,
          also plotted to results/time_to_quality.png), then Table 2 on the test split
          and Table 3 (network as the renderer against exact DVR, 20 random TFs x 2
          views, premultiplied RGBA).

  report  the README's markdown tables from the three JSON files.

  .venv/bin/python experiments/train_sweep.py lr|widths|scenes|report [--minutes M]

Every number is measured in this run on this machine (described in the JSON). Logic lives
in pixorjax (data, train, evaluate); this file only orchestrates and writes results.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import sys
import time
from pathlib import Path

import jax

import pixorjax as pj
from pixorjax import data, evaluate, train
from pixorjax.bench import machine_info, peak_rss_mb
from pixorjax.models import ModelConfig, param_count

ROOT = Path(__file__).resolve().parent
RESULTS = ROOT / "results"
VOLUMES = ROOT.parent.parent / "shared" / "volumes"
REAL = "volpack_brainsmall_128x128x84_uint8.raw"  # MRI head, n = 198 at step 1
RUNS = ROOT / "runs"  # run folders (checkpoints, patterns); not committed

# The quick score used along training (time-to-quality) and in the sweeps: one view that
# is not a training view, 5 random TFs, 128 x 128.
QUICK = evaluate.QualityConfig(views=((17.0, 23.0),), size=128, tfs=5)

LR_CANDIDATES = [  # (lr_pixornet, lr_opnet, lr_patience)
    (4e-4, 8e-5, 0),  # the paper
    (2e-3, 1e-3, 0),
    (5e-3, 2.5e-3, 0),
    (5e-3, 2.5e-3, 2),
    (1e-2, 5e-3, 2),
]
WIDTHS = [  # (PixOrNet widths, OpNet widths); the latent stays 64 (the paper's)
    ((16, 16, 64), (32, 32, 32)),
    ((32, 32, 64), (64, 64, 64)),
    ((32, 32, 64), (128, 128, 128)),  # the paper's
    ((64, 64, 64), (256, 256, 256)),
    ((128, 128, 64), (512, 512, 512)),
]


def _write(name: str, obj: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / name
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)
    print(json.dumps(obj, indent=1, default=str)[:4000])
    print(path, file=sys.stderr)
    return path


def _quick_callback(volume, palette, every_s: float, step: float):
    """Score the network renderer at most every ``every_s`` training seconds."""
    last = {"t": -1e9}

    def cb(record, model):
        if record["seconds"] - last["t"] < every_s:
            return None
        last["t"] = record["seconds"]
        q = evaluate.network_quality(model, volume, palette, QUICK, step=step)
        print(f"  {record['seconds']:7.1f} s  epoch {record['epoch']:4d}  "
              f"val {record['val_loss']:.3e}  PSNR {q['psnr_median']:.2f} dB", flush=True)
        return {"psnr_median": q["psnr_median"], "psnr_min": q["psnr_min"]}

    return cb


def _summary(model, hist, wall) -> dict:
    best = min(hist, key=lambda h: h["val_loss"])
    return {
        "history": hist, "epochs": len(hist), "steps": hist[-1]["steps"],
        "training_seconds": hist[-1]["seconds"], "wall_seconds_with_scoring": wall,
        "steps_per_second": hist[-1]["steps"] / hist[-1]["seconds"],
        "best_val_loss": best["val_loss"], "best_epoch": best["epoch"],
        "params": param_count(model),
    }


def _run(volume, palette, pool, model_cfg, cfg, *, every_s, step=1.0):
    meta = train.scene_metadata(volume, palette, step)
    t0 = time.perf_counter()
    model, hist = train.train(pool, model_cfg, cfg, metadata=meta, progress=False,
                              callback=_quick_callback(volume, palette, every_s, step))
    return model, _summary(model, hist, time.perf_counter() - t0)


def _default_scene(pattern_cfg):
    vol = pj.make_scene("tooth")
    pal = pj.default_palette(vol)
    t0 = time.perf_counter()
    pool = data.collect_patterns(vol, pal, pattern_cfg)
    return vol, pal, pool, time.perf_counter() - t0


def cmd_lr(args):
    pcfg = data.PatternConfig()
    vol, pal, pool, _ = _default_scene(pcfg)
    runs = []
    for lp, lo, pat in LR_CANDIDATES:
        cfg = dataclasses.replace(train.TrainConfig(), lr_pixornet=lp, lr_opnet=lo,
                                  lr_patience=pat, max_time_s=60 * args.minutes)
        print(f"lr {lp:g} / {lo:g}, lr_patience {pat}", flush=True)
        mcfg = ModelConfig(groups=pal.num_groups, samples=pool.shape[1])
        _, res = _run(vol, pal, pool, mcfg, cfg, every_s=60 * args.minutes / 3)
        runs.append({"lr_pixornet": lp, "lr_opnet": lo, "lr_patience": pat, **res})
    _write("train_lr.json", {"machine": machine_info(), "scene": vol.name,
                             "unique_patterns": len(pool), "minutes_each": args.minutes,
                             "patterns": dataclasses.asdict(pcfg), "runs": runs,
                             "peak_rss_mb": peak_rss_mb()})


def cmd_widths(args):
    pcfg = data.PatternConfig()
    vol, pal, pool, _ = _default_scene(pcfg)
    cfg = dataclasses.replace(train.TrainConfig(), max_time_s=60 * args.minutes)
    runs = []
    for w, ow in WIDTHS:
        print(f"widths {w}, OpNet {ow}", flush=True)
        mcfg = ModelConfig(groups=pal.num_groups, samples=pool.shape[1], widths=w,
                           opnet_widths=ow)
        model, res = _run(vol, pal, pool, mcfg, cfg, every_s=60 * args.minutes / 3)
        err = evaluate.contribution_errors(model, pool, train.data_key(cfg.seed),
                                           cfg.num_cases)
        q = evaluate.network_quality(model, vol, pal, QUICK)
        runs.append({"widths": w, "opnet_widths": ow, **res, "table2_mean": err["mean"],
                     "psnr_median": q["psnr_median"], "psnr_min": q["psnr_min"]})
    _write("train_widths.json", {"machine": machine_info(), "scene": vol.name,
                                 "unique_patterns": len(pool), "minutes_each": args.minutes,
                                 "train": dataclasses.asdict(cfg), "runs": runs,
                                 "peak_rss_mb": peak_rss_mb()})


def cmd_scenes(args):
    sources = ["scene:tooth", "scene:vertebra"]
    if (VOLUMES / REAL).is_file():
        sources.append(str(VOLUMES / REAL))
    else:
        print(f"note: {VOLUMES / REAL} not found, procedural scenes only", file=sys.stderr)
    pcfg = data.PatternConfig()
    cfg = dataclasses.replace(train.TrainConfig(), max_time_s=60 * args.minutes)
    out = {"machine": machine_info(), "minutes_each": args.minutes,
           "patterns": dataclasses.asdict(pcfg), "train": dataclasses.asdict(cfg),
           "quick_quality": dataclasses.asdict(QUICK), "quality": dataclasses.asdict(
               evaluate.QualityConfig()), "scenes": []}
    for src in sources:
        vol = pj.load_volume(src)
        pal = pj.default_palette(vol)
        run_dir = RUNS / re.sub(r"[^A-Za-z0-9_.-]", "_", Path(vol.name).name)
        print(f"{vol.name}: training into {run_dir}", flush=True)
        t0 = time.perf_counter()
        model, hist, pool, pal = train.train_volume(
            vol, run_dir, palette=pal, patterns=pcfg, cfg=cfg, progress=False,
            callback=_quick_callback(vol, pal, 60 * args.minutes / 8, pcfg.step))
        res = _summary(model, hist, time.perf_counter() - t0)
        print(f"{vol.name}: {len(pool)} unique patterns, n = {pool.shape[1]}", flush=True)
        err = evaluate.contribution_errors(model, pool, train.data_key(cfg.seed),
                                           cfg.num_cases)
        quality = evaluate.network_quality(model, vol, pal, evaluate.QualityConfig())
        out["scenes"].append({"volume": vol.name, "shape_zyx": list(vol.data.shape),
                              "samples": pool.shape[1], "unique_patterns": len(pool),
                              "run_folder": str(run_dir.relative_to(ROOT.parent)), **res,
                              "table2": err,
                              "table3": quality})
        _write("train_scenes.json", dict(out, peak_rss_mb=peak_rss_mb()))  # after each scene
    _plot(out)


def _plot(out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    for s in out["scenes"]:
        h = s["history"]
        name = Path(s["volume"]).name.split(".")[0]
        a.semilogy([r["seconds"] for r in h], [r["val_loss"] for r in h], label=name)
        q = [r for r in h if "psnr_median" in r]
        b.plot([r["seconds"] for r in q], [r["psnr_median"] for r in q], "o-", label=name)
    a.set(xlabel="training wall time (s)", ylabel="validation MSE")
    b.set(xlabel="training wall time (s)",
          ylabel="network-renderer PSNR, median (dB)\n(1 view, 5 TFs, 128x128)")
    a.legend(fontsize=8)
    b.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    path = RESULTS / "time_to_quality.png"
    fig.savefig(path.with_name(path.name + ".tmp.png"), dpi=110)
    os.replace(path.with_name(path.name + ".tmp.png"), path)
    print(path, file=sys.stderr)


def cmd_report(args):
    """Markdown tables of the three JSON files (what the README shows)."""
    def load(name):
        path = RESULTS / name
        return json.loads(path.read_text()) if path.is_file() else None

    lr = load("train_lr.json")
    if lr:
        print(f"Learning rates, {lr['minutes_each']:g} min each on {lr['scene']} "
              f"({lr['unique_patterns']} patterns):\n")
        print("| lr PixOrNet / OpNet | plateau patience | steps | best val MSE | PSNR (quick) |")
        print("|---|---|---|---|---|")
        for r in lr["runs"]:
            q = [h for h in r["history"] if "psnr_median" in h][-1]
            print(f"| {r['lr_pixornet']:g} / {r['lr_opnet']:g} | {r['lr_patience'] or '-'} | "
                  f"{r['steps']} | {r['best_val_loss']:.2e} | {q['psnr_median']:.2f} dB |")
        print()
    w = load("train_widths.json")
    if w:
        print(f"Widths, {w['minutes_each']:g} min each on {w['scene']}:\n")
        print("| PixOrNet | OpNet | parameters | steps/s | best val MSE | Table 2 mean "
              "| PSNR (quick) |")
        print("|---|---|---|---|---|---|---|")
        for r in w["runs"]:
            print(f"| {'-'.join(map(str, r['widths']))} | {'-'.join(map(str, r['opnet_widths']))}"
                  f" | {r['params']:,} | {r['steps_per_second']:.1f} | {r['best_val_loss']:.2e}"
                  f" | {r['table2_mean']:.2e} | {r['psnr_median']:.2f} dB |")
        print()
    sc = load("train_scenes.json")
    if sc:
        print(f"Table 2 (test split) and Table 3 ({sc['quality']['tfs']} random TFs x "
              f"{len(sc['quality']['views'])} views, {sc['quality']['size']}^2, RGBA), "
              f"{sc['minutes_each']:g} min of training each:\n")
        print("| volume | n | patterns | epochs | training | abs. error mean | variance | "
              "1-sd | 2-sd | 3-sd | 99.7% quantile | PSNR median (min) | SSIM median (min) |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        for r in sc["scenes"]:
            t2, t3 = r["table2"], r["table3"]
            rng = " | ".join("({:.3f}, {:.3f})".format(*t2["sd_ranges"][f"{k}sd"])
                             for k in (1, 2, 3))
            print(f"| {Path(r['volume']).name} | {r['samples']} | {r['unique_patterns']:,} | "
                  f"{r['epochs']} | {r['training_seconds'] / 60:.1f} min | {t2['mean']:.2e} | "
                  f"{t2['variance']:.1e} | {rng} | {t2['quantiles']['0.997']:.3f} | "
                  f"{t3['psnr_median']:.2f} ({t3['psnr_min']:.2f}) | "
                  f"{t3['ssim_median']:.4f} ({t3['ssim_min']:.4f}) |")
        print("\nTime to quality (training seconds: validation MSE, quick PSNR):\n")
        for r in sc["scenes"]:
            pts = [f"{h['seconds']:.0f} s: {h['val_loss']:.1e}, {h['psnr_median']:.1f} dB"
                   for h in r["history"] if "psnr_median" in h]
            print(f"- {Path(r['volume']).name}: " + "; ".join(pts))
        _plot(sc)  # the figure again, from the JSON


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("part", choices=("lr", "widths", "scenes", "report"))
    p.add_argument("--minutes", type=float, default=None,
                   help="training budget per run (default: 3 for lr and widths, 10 for scenes)")
    args = p.parse_args(argv)
    if args.minutes is None:
        args.minutes = 10.0 if args.part == "scenes" else 3.0
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}", file=sys.stderr)
    {"lr": cmd_lr, "widths": cmd_widths, "scenes": cmd_scenes,
     "report": cmd_report}[args.part](args)


if __name__ == "__main__":
    main()
