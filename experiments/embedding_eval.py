"""Issue 14: which ray embedding is worth learning, measured against the strongest simple
baselines on every volume, under two TF families, with the worst TF shown.

  run     for each volume: train (or reuse) the learned metric embedding
          (experiments/runs/<volume>_metric), then ``evaluate_view`` at 8.5% of the
          foreground rays, 256x256, 20 TFs of each family (random, and narrow opacity
          peaks), every method of METHODS (plus the PixOrNet rows where a PixOrNet run
          folder exists), under the main rendering settings MAIN and the VARIANTS (the
          paper's Algorithm 1 and the steps between, on the same clusterings);
          Fig. 4 (2-30%) for the FIG4 volumes. Writes results/embedding/<volume>_<size>.json
          after each volume (a failing volume is recorded, the others still run) and the
          worst-TF grids results/embedding/<volume>_<size>_worst_<family>.png.
  report  the tables: quality per family, issue 14's targets, the ablation of the
          rendering settings, re-render times and the learned models' training cost.

  .venv/bin/python experiments/embedding_eval.py run [--volumes A,B] [--train-minutes 3]
  .venv/bin/python experiments/embedding_eval.py report

Logic lives in pixorjax (classifiers, learn.metric, pipeline); this file orchestrates.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

import cluster_eval as ce  # noqa: E402

import pixorjax as pj  # noqa: E402
from pixorjax import pipeline, train  # noqa: E402
from pixorjax.bench import machine_info, peak_rss_mb  # noqa: E402
from pixorjax.classifiers import report as rp  # noqa: E402
from pixorjax.learn import MetricConfig  # noqa: E402

METHODS = ("probe", "probe16", "probe32", "probe64", "probe_histogram", "histogram", "metric",
           "slic", "lowres", "oracle")
PIXORNET_METHODS = ("pixornet", "pixornet_views", "opnet")  # where a PixOrNet run exists
MAIN = {"alpha_bins": 8, "rgb_neighbours": 4, "rgb_regression": True}
VARIANTS = ({"alpha_bins": 1, "rgb_neighbours": 1, "rgb_regression": False},  # the paper
            {"alpha_bins": 8, "rgb_neighbours": 1, "rgb_regression": False},
            {"alpha_bins": 8, "rgb_neighbours": 4, "rgb_regression": False})
FAMILIES = ("gaussian",)
FIG4 = ("scene:vertebra", "volpack_brainsmall_128x128x84_uint8.raw")


def _metric_model(name: str, volume, palette, minutes: float, log):
    """The volume's learned metric embedding: reused from its run folder, else trained."""
    folder = ce.RUNS / f"{ce._stem(name)}_metric"
    if (folder / "checkpoint" / "config.json").is_file():
        model, _, _, _ = train.load_metric_run(folder, volume)
        conf = train.read_metric_config(folder)
        log(f"  metric model: {folder} (reused)")
        return model, {**conf["info"], "run": str(folder), "reused": True}
    log(f"  metric model: training into {folder} (at most {minutes:g} min)")
    model, info, _ = train.metric_volume(volume, folder, palette=palette,
                                         cfg=MetricConfig(max_time_s=60.0 * minutes), log=log)
    return model, {k: v for k, v in info.items() if k != "history"} | {"run": str(folder)}


def _pixornet(name: str, volume):
    try:
        model, palette, step, align = ce._load(name)[1:]
    except FileNotFoundError:
        return None
    return model


def run_volume(name: str, args, log) -> dict:
    volume = pj.load_volume(ce._spec(name))
    palette = pj.default_palette(volume)
    log(f"== {name} ({volume.name})")
    t0 = time.perf_counter()
    metric, info = _metric_model(name, volume, palette, args.train_minutes, log)
    models, methods = {"metric": metric}, METHODS
    pix = _pixornet(name, volume)
    if pix is not None:
        models["pixornet"], methods = pix, PIXORNET_METHODS + METHODS
    cfg = pipeline.EvalConfig(ratio=args.ratio, tfs=args.tfs, size=args.size,
                              kmeans="minibatch", seed=args.seed, methods=methods, **MAIN)
    rep = pipeline.evaluate_view(models, volume, palette, cfg, families=FAMILIES,
                                 variants=VARIANTS, keep_worst=True,
                                 ratios=args.ratios if name in FIG4 else (), log=log)
    out = ce.RESULTS / "embedding" / f"{ce._stem(name)}_{args.size}"
    for entry in (rep, *rep["families"]):
        fam = entry.get("family", cfg.family)
        pipeline.plot_worst(entry.pop("worst_images"), entry,
                            out.with_name(f"{out.name}_worst_{fam}.png"),
                            f"{volume.name}: each method's worst {fam} TF")
    rep.update(volume=volume.name, metric_training=info, seconds=time.perf_counter() - t0,
               machine=machine_info(), peak_rss_mb=peak_rss_mb())
    if rep["sweep"]:
        pipeline.plot_report(rep, out)
    ce._write(out.with_suffix(".json"), rep)
    return rep


def cmd_run(args) -> None:
    log = functools.partial(print, flush=True)
    for name in args.volumes:
        try:
            rep = run_volume(name, args, log)
        except Exception as err:  # recorded, not fatal: the other volumes still run
            traceback.print_exc()
            ce._write(ce.RESULTS / "embedding" / f"{ce._stem(name)}_{args.size}.error.json",
                      {"volume": name, "error": f"{type(err).__name__}: {err}"})
            continue
        for fam, e in rp.family_entries(rep).items():
            log(f"  {fam}: " + ", ".join(f"{m} {rp.stats(v['psnr'])['median']:.2f}"
                                         for m, v in e["methods"].items()))


def _reports(args) -> list:
    out = []
    for name in args.volumes:
        path = ce.RESULTS / "embedding" / f"{ce._stem(name)}_{args.size}.json"
        if path.is_file():
            out.append(json.loads(path.read_text()))
        else:
            print(f"(no {path.name} yet)", file=sys.stderr)
    return out


def cmd_report(args) -> None:
    reports = _reports(args)
    families = ("random", *FAMILIES)
    for fam in families:
        print(f"\nPSNR (dB), median / 5th percentile / min over {args.tfs} {fam} TFs, "
              f"{100 * args.ratio:g}% of the rays, main rendering settings:\n")
        print(rp.quality_table(reports, fam))
    print("\nIssue 14's targets (the best learned method of each row):\n")
    print(rp.targets_table(reports, families))
    print("\nAblation (the same clusterings under each rendering setting):\n")
    print(rp.ablation_table(reports, families=families))
    print("\nRe-render time, % of the exact DVR time (round-robin, main settings):\n")
    print(rp.timing_table(reports))
    print("\nLearned metric embedding, training cost:\n")
    print("| volume | parameters | training rays | steps | training (s) | data (s) |")
    print("|---|---|---|---|---|---|")
    for r in reports:
        t = r.get("metric_training", {})
        print(f"| {Path(r['volume']).name} | {t.get('parameters', '')} | "
              f"{t.get('train_rays', '')} | {t.get('steps', '')} | "
              f"{t.get('train_s', float('nan')):.0f} | {t.get('data_s', float('nan')):.0f} |")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("part", choices=("run", "report"))
    ap.add_argument("--volumes", default=",".join(ce.DEFAULT),
                    help="scene:NAME or a file name in shared/volumes, comma-separated")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--tfs", type=int, default=20)
    ap.add_argument("--ratio", type=float, default=0.085)
    ap.add_argument("--ratios", default=",".join(map(str, ce.RATIOS)),
                    help="Fig. 4's further ratios for the FIG4 volumes ('' for none)")
    ap.add_argument("--train-minutes", type=float, default=3.0,
                    help="training budget of each learned metric embedding")
    ap.add_argument("--seed", type=int, default=0)
    ce.add_root_options(ap)
    return ap


def main(argv=None) -> None:
    args = build_parser().parse_args(argv)
    ce.apply_root_options(args)
    args.volumes = [v for v in args.volumes.split(",") if v]
    args.ratios = tuple(float(r) for r in args.ratios.split(",") if r)
    {"run": cmd_run, "report": cmd_report}[args.part](args)


if __name__ == "__main__":
    main()
