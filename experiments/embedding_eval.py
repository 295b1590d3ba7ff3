"""Which ray embedding is worth learning, measured against the strongest simple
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
  report  the tables: quality per family, the learned embedding's targets, the ablation of the
          rendering settings, re-render times and the learned models' training cost.
  sweep   the learned embedding's size and objective (SWEEP), each trained for
          --train-minutes, beside probe: results/embedding/metric_sweep_<size>.json.

  .venv/bin/python experiments/embedding_eval.py run [--volumes A,B] [--train-minutes 3]
  .venv/bin/python experiments/embedding_eval.py report [--merge TAG]
  .venv/bin/python experiments/embedding_eval.py sweep --volumes scene:tooth --size 128

Logic lives in pixorjax (classifiers, learn.metric, pipeline); this file orchestrates.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import re
import sys
import time
import traceback
from pathlib import Path

from pixorjax.cluster.clustering import KMEANS_CHOICES, KMeansSettings

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

import cluster_eval as ce  # noqa: E402

import pixorjax as pj  # noqa: E402
from pixorjax.eval import report as rp  # noqa: E402
from pixorjax.eval import scoring as pipeline  # noqa: E402
from pixorjax.eval import tables  # noqa: E402
from pixorjax.eval.timing import machine_info, peak_rss_mb  # noqa: E402
from pixorjax.nets.params import param_count  # noqa: E402
from pixorjax.train import checkpoints, loop, runs  # noqa: E402
from pixorjax.train.metric import MetricConfig  # noqa: E402

METHODS = ("probe", "probe16", "probe32", "probe64", "probe_histogram", "histogram", "metric",
           "slic", "lowres", "oracle")
PIXORNET_METHODS = ("pixornet", "pixornet_views", "opnet")  # where a PixOrNet run exists
MAIN = {"alpha_bins": 8, "rgb_neighbours": 4, "rgb_regression": True}
VARIANTS = ({"alpha_bins": 1, "rgb_neighbours": 1, "rgb_regression": False},  # the paper
            {"alpha_bins": 8, "rgb_neighbours": 1, "rgb_regression": False},
            {"alpha_bins": 8, "rgb_neighbours": 4, "rgb_regression": False})
FAMILIES = ("gaussian",)
FIG4 = ("scene:vertebra", "volpack_brainsmall_128x128x84_uint8.raw")


def _metric_model(name: str, volume, palette, minutes: float, fields: dict, log):
    """The volume's learned metric embedding (MetricConfig ``fields``): reused from its run
    folder, else trained."""
    folder = ce.RUNS / f"{ce._stem(name)}_metric"
    if (folder / "checkpoint" / "config.json").is_file():
        model, _, _, _ = checkpoints.load_metric_run(folder, volume)
        conf = checkpoints.read_metric_config(folder)
        log(f"  metric model: {folder} (reused)")
        return model, {**conf["info"], "run": str(folder), "reused": True,
                       "config": conf["metric"]}
    log(f"  metric model: training into {folder} (at most {minutes:g} min)")
    cfg = MetricConfig.of(max_time_s=60.0 * minutes, **fields)
    model, info, _ = runs.metric_volume(volume, folder, palette=palette, cfg=cfg,
                                        options=loop.RunOptions(log=log))
    return model, {k: v for k, v in info.items() if k != "history"} | {
        "run": str(folder), "config": cfg.record()}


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
    fields = {**METRIC_PRESETS[args.metric],
              **({"widths": args.metric_widths} if args.metric_widths else {})}
    models, methods, info = {}, args.methods, {}
    if "metric" in methods:  # (a re-run of other methods needs no metric model)
        models["metric"], info = _metric_model(name, volume, palette, args.train_minutes,
                                               fields, log)
    pix = _pixornet(name, volume)
    if pix is not None:
        models["pixornet"], methods = pix, PIXORNET_METHODS + methods
    cfg = pipeline.EvalConfig.of(ratio=args.ratio, tfs=args.tfs, size=args.size,
                              seed=args.seed, methods=methods,
                              kmeans=KMeansSettings.named(args.kmeans), **MAIN)
    cfg = dataclasses.replace(cfg, families=FAMILIES, variants=VARIANTS,
                              ratios=tuple(args.ratios) if name in FIG4 else ())
    rep = pipeline.evaluate_view(models, volume, palette, cfg, keep_worst=True, log=log)
    out = _path(name, args).with_suffix("")
    worst = {e.get("family", cfg.family): (e.pop("worst_images"), e)
             for e in (rep, *rep["families"])}
    rep.update(volume=volume.name, metric_training=info, seconds=time.perf_counter() - t0,
               machine=machine_info(), peak_rss_mb=peak_rss_mb())
    ce._write(out.with_suffix(".json"), rep)  # the numbers first, then the figures
    figures = [lambda: tables.plot_report(rep, out)] if rep["sweep"] else []
    figures += [lambda f=f, w=w: tables.plot_worst(
        w[0], w[1], out.with_name(f"{out.name}_worst_{f}.png"),
        f"{volume.name}: each method's worst {f} TF") for f, w in worst.items()]
    for draw in figures:
        try:
            draw()
        except Exception:  # a figure that fails is reported; the JSON is kept
            traceback.print_exc()
    return rep


def _path(name: str, args, tag: str | None = None) -> Path:
    """<results>/embedding/<volume>_<size>[_<tag>].json (``tag`` default ``--tag``)."""
    tag = args.tag if tag is None else tag
    return ce.RESULTS / "embedding" / f"{ce._stem(name)}_{args.size}{f'_{tag}' if tag else ''}.json"


def _has_pixornet(name: str) -> bool:
    try:
        ce._run_folder(name)
    except FileNotFoundError:
        return False
    return True


def cmd_run(args) -> None:
    log = functools.partial(print, flush=True)
    for name in args.volumes:  # before any work: a run never drops another run's methods
        ce.check_overwrite(_path(name, args), (*PIXORNET_METHODS, *args.methods)
                           if _has_pixornet(name) else args.methods)
    for name in args.volumes:
        try:
            rep = run_volume(name, args, log)
        except Exception as err:  # recorded, not fatal: the other volumes still run
            traceback.print_exc()
            ce._write(_path(name, args).with_suffix(".error.json"),
                      {"volume": name, "error": f"{type(err).__name__}: {err}"})
            continue
        for fam, e in rp.family_entries(rep).items():
            log(f"  {fam}: " + ", ".join(f"{m} {tables.stats(v['psnr'])['median']:.2f}"
                                         for m, v in e["methods"].items()))


def _reports(args) -> list:
    """The reports of --volumes at --size; with --merge TAG, each with the methods of its
    <volume>_<size>_<TAG>.json run in place of its own (pipeline.merge_reports)."""
    out = []
    for name in args.volumes:
        path = _path(name, args, tag="")
        if not path.is_file():
            print(f"(no {path.name} yet)", file=sys.stderr)
            continue
        report = json.loads(path.read_text())
        other = _path(name, args, tag=args.merge) if args.merge else None
        if other is not None and other.is_file():
            report = tables.merge_reports(report, json.loads(other.read_text()))
        elif other is not None:
            print(f"(no {other.name}: {ce._stem(name)} as it was)", file=sys.stderr)
        out.append(report)
    return out


def cmd_report(args) -> None:
    reports = _reports(args)
    families = ("random", *FAMILIES)
    for fam in families:
        print(f"\nPSNR (dB), median / 5th percentile / min over {args.tfs} {fam} TFs, "
              f"{100 * args.ratio:g}% of the rays, main rendering settings:\n")
        print(rp.quality_table(reports, fam))
    print("\nThe learned embedding's targets (the best learned method of each row):\n")
    print(rp.targets_table(reports, families))
    print("\nAblation (the same clusterings under each rendering setting):\n")
    print(rp.ablation_table(reports, families=families))
    print("\nRe-render time, % of the exact DVR time (round-robin, main settings):\n")
    print(rp.timing_table(reports))
    print("\nWhat each rendering setting costs (round-robin within each setting):\n")
    print(rp.ablation_time_table(reports))
    print("\nPer-view setup (features + clustering, seconds):\n")
    print(rp.setup_table(reports))
    print("\nLearned metric embedding, training cost:\n")
    print("| volume | parameters | training rays | steps | training (s) | data (s) |")
    print("|---|---|---|---|---|---|")
    for r in reports:
        t = r.get("metric_training", {})
        print(f"| {Path(r['volume']).name} | {t.get('parameters', '')} | "
              f"{t.get('train_rays', '')} | {t.get('steps', '')} | "
              f"{t.get('train_s', float('nan')):.0f} | {t.get('data_s', float('nan')):.0f} |")


# The sweeps of the learned metric embedding: (label, MetricConfig fields) per set, every
# field that differs from the defaults of the time spelled out, so that the labels stay true.
# "size": widths and objective of the distilled net (results/embedding/metric_sweep_128.json,
# run with the DISTILL defaults of the time).
# "objective": the objectives of pixorjax.train.objectives on the recipe of STRESS
# (results/embedding/metric_sweep_objective_128.json); its best, "stress, random pairs",
# became MetricConfig's defaults, whose size "stress_size" then sweeps.
DISTILL = {"objective": "distill", "probe_tfs": 8, "widths": (64,), "activation": "relu",
           "skip": False, "views": 24, "batch": 1024, "schedule": "constant",
           "max_steps": 20000, "gaussian_fraction": 0.25}
STRESS = {"objective": "stress", "probe_tfs": 16, "widths": (256, 256, 256),
          "activation": "gelu", "skip": True, "views": 12, "bank_tfs": 512, "step_tfs": 64,
          "neighbours": 3, "batch": 512, "schedule": "cosine", "max_steps": 4000,
          "gaussian_fraction": 0.0}
SWEEP = {
    "size": (("distill 256-256 / 64", {**DISTILL, "widths": (256, 256)}),
             ("distill 64 / 64", DISTILL),
             ("distill 512-512-512 / 64", {**DISTILL, "widths": (512, 512, 512)}),
             ("distill 256-256 / 16", {**DISTILL, "widths": (256, 256), "latent": 16}),
             ("pairwise 256-256 / 64", {**DISTILL, "widths": (256, 256),
                                        "objective": "pairwise"})),
    "objective": (("stress", STRESS),
                  ("stress, 8 probe TFs", {**STRESS, "probe_tfs": 8}),
                  ("stress, no skip path", {**STRESS, "skip": False}),
                  ("stress, random pairs", {**STRESS, "neighbours": 0}),
                  ("stress, 25% narrow peaks", {**STRESS, "gaussian_fraction": 0.25}),
                  ("decoder (TF-conditioned)", {**STRESS, "objective": "decoder"}),
                  ("stress+decoder", {**STRESS, "objective": "stress+decoder"}),
                  ("distill 64 / 64", DISTILL)),
    # "stress_size": the default recipe's size (results/embedding/metric_sweep_stress_size_128.json)
    "stress_size": (("stress 256-256-256 / 64 (default)", {}),
                    ("stress 64 / 64", {"widths": (64,)}),
                    ("stress 256-256-256 / 32", {"latent": 32}),
                    ("stress 512-512-512 / 64", {"widths": (512, 512, 512)})),
}
METRIC_PRESETS = {"default": {}, "distill": DISTILL}
SWEEP_REFERENCES = ("probe", "probe64")  # non-learned rows scored beside each sweep


def cmd_sweep(args) -> None:
    """Each entry of SWEEP[--sweep] trained for at most ``--train-minutes`` on each volume
    and scored at the main settings beside SWEEP_REFERENCES (``--size``):
    results/embedding/metric_sweep[_<set>]_<size>.json, written after each model."""
    log = functools.partial(print, flush=True)
    tag = "" if args.sweep == "size" else f"_{args.sweep}"
    path = ce.RESULTS / "embedding" / f"metric_sweep{tag}_{args.size}.json"
    out = {"machine": machine_info(), "size": args.size, "sweep": args.sweep, "volumes": {}}
    for name in args.volumes:
        volume = pj.load_volume(ce._spec(name))
        palette = pj.default_palette(volume)
        rows = {}
        for label, fields in SWEEP[args.sweep]:
            mcfg = MetricConfig.of(max_time_s=60.0 * args.train_minutes, **fields)
            log(f"== {name}: {label}")
            model, info = pj.train_metric(volume, palette, mcfg, progress=False, log=log)
            refs = () if rows else SWEEP_REFERENCES
            cfg = pipeline.EvalConfig.of(ratio=args.ratio, tfs=args.tfs, size=args.size,
                                      kmeans="minibatch", seed=args.seed, repeats=1,
                                      methods=(*refs, "metric"), **MAIN)
            rep = pipeline.evaluate_view({"metric": model}, volume, palette,
                                         dataclasses.replace(cfg, families=FAMILIES), log=log)
            fams = rp.family_entries(rep)
            for ref in refs:
                rows[f"{ref} (no training)"] = {
                    f: tables.stats(e["methods"][ref]["psnr"]) for f, e in fams.items()}
            rows[label] = {f: tables.stats(e["methods"]["metric"]["psnr"]) for f, e in fams.items()}
            rows[label]["training"] = {
                "parameters": param_count(model), "steps": info["steps"],
                "train_s": info["train_s"], "data_s": info["data_s"],
                "best_val_loss": info["best_val_loss"], "config": fields}
            out["volumes"][volume.name] = rows
            ce._write(path, out)  # after each model: nothing measured is lost
    print(sweep_table(out))


def sweep_table(out: dict) -> str:
    lines = ["| volume | model | random median / p5 / min | gaussian median / p5 / min | "
             "parameters | steps | training (s) |", "|---|---|---|---|---|---|---|"]
    for vol, rows in out["volumes"].items():
        for label, r in rows.items():
            t = r.get("training", {})
            cells = [f"{r[f]['median']:.2f} / {r[f]['p5']:.2f} / {r[f]['min']:.2f}"
                     for f in ("random", "gaussian")]
            lines.append(f"| {Path(vol).name} | {label} | {cells[0]} | {cells[1]} | "
                         f"{t.get('parameters', '')} | {t.get('steps', '')} | "
                         f"{t.get('train_s', 0):.0f} |")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("part", choices=("run", "report", "sweep"))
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
    ap.add_argument("--kmeans", choices=KMEANS_CHOICES, default="minibatch",
                    help="the k-means of every clustering (default minibatch, as the 256x256 "
                         "tables; interactive: the Viewer's JAX k-means)")
    ap.add_argument("--sweep", choices=tuple(SWEEP), default="size",
                    help="sweep: which set of SWEEP")
    ap.add_argument("--metric", choices=tuple(METRIC_PRESETS), default="default",
                    help="run: the learned embedding's recipe: MetricConfig's defaults "
                         "(stress), or the distilled net of the first tables (with "
                         "--metric-widths 256,256: results/embedding)")
    ap.add_argument("--metric-widths", default="",
                    help="run: hidden widths of the learned embedding (default the recipe's)")
    ap.add_argument("--methods", default=",".join(METHODS),
                    help="run: the methods (default all of METHODS; leaving out the oracle "
                         "saves a k-means per TF on the largest views)")
    ap.add_argument("--tag", default="",
                    help="run: write <volume>_<size>_<TAG>.json (a re-run of some methods, "
                         "e.g. the PixOrNet rows, beside the main report)")
    ap.add_argument("--merge", default="", metavar="TAG",
                    help="report: the methods of the runs tagged TAG replace the main "
                         "reports' ones")
    ce.add_root_options(ap)
    return ap


def main(argv=None) -> None:
    ap = build_parser()
    args = ap.parse_args(argv)
    for opt in ("tag", "merge"):
        if getattr(args, opt) and not re.fullmatch(r"[A-Za-z0-9_.-]+", getattr(args, opt)):
            ap.error(f"--{opt}: letters, digits, '_', '.', '-' only, got {getattr(args, opt)!r}")
    ce.apply_root_options(args)
    args.volumes = [v for v in args.volumes.split(",") if v]
    args.ratios = tuple(float(r) for r in args.ratios.split(",") if r)
    args.methods = tuple(m for m in args.methods.split(",") if m)
    args.metric_widths = tuple(int(w) for w in args.metric_widths.split(",") if w)
    {"run": cmd_run, "report": cmd_report, "sweep": cmd_sweep}[args.part](args)


if __name__ == "__main__":
    main()
