"""Ray classification (Algorithm 1) against its baselines on every scene: Tables 4-5,
Fig. 4, the speed-accuracy chart, and the stability of the methods over the TFs.

  run        for each volume with a trained model in experiments/runs/ (``pixorjax
             train`` or ``train_sweep.py scenes``), ``evaluate_view`` at the main ratio
             and a sweep of ratios: results/cluster/<volume>_<size>.json and, with a
             sweep, the figures in results/cluster/<volume>_<size>/
             (fig4_psnr_vs_rays.png, speed_accuracy.png);
  stability  the cluster methods at the main ratio under random TFs whose within-group
             opacity spread goes from 0 (constant opacity per group: what a pattern of
             group ids sees) to 1 (the full random TFs): results/cluster/stability_<size>
             .json and .png;
  report     Tables 4, 5, the rays each method cast, Algorithm 1's targets and Fig. 4 (as
             a table) over the volumes (the reports of one --size), as markdown; with
             --merge TAG, the methods of the <volume>_<size>_<TAG>.json runs replace the
             main reports' ones, a table sets each against the main report's (before ->
             after), and Fig. 4 is drawn again in <volume>_<size>_merged_<TAG>/.

  .venv/bin/python experiments/cluster_eval.py run [--volumes A,B] [--size 512] ...
  .venv/bin/python experiments/cluster_eval.py stability [--volumes A,B] [--size 256]
  .venv/bin/python experiments/cluster_eval.py report [--merge TAG]

Methods that need no trained model (``--methods slic,lowres,histogram,probe``) run
without a run folder, on the volume's default palette with --groups, --step and --align
(the defaults of ``pixorjax train``); --tag then keeps their results apart
(<volume>_<size>_<TAG>.json). A run never replaces a results file that holds methods it
does not run (the PixOrNet rows of an earlier run): give it a --tag.

Every number is measured in the run on this machine (described in the JSON). Logic lives
in pixorjax (pipeline, cluster, baselines); this file only orchestrates.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import re
import sys
import time
from pathlib import Path

import numpy as np

import pixorjax as pj
from pixorjax import methods as classifiers
from pixorjax.eval import scoring as pipeline
from pixorjax.eval import tables
from pixorjax.eval.timing import machine_info, peak_rss_mb
from pixorjax.train import checkpoints

ROOT = Path(__file__).resolve().parent
RESULTS = ROOT / "results"
RUNS = ROOT / "runs"
VOLUMES = ROOT.parent.parent / "shared" / "volumes"
# volume argument -> run folder name (as `pixorjax train --out runs/NAME` names them)
DEFAULT = ["scene:tooth", "scene:vertebra", "scene:miranda", "scene:richtmyer",
           "scene:marschner_lobb", "volpack_brainsmall_128x128x84_uint8.raw",
           "vtkjs_headsq_64x64x93_int16.raw"]
RATIOS = (0.02, 0.05, 0.15, 0.3)  # with the main 8.5%: Fig. 4's 2-30%
SPREADS = (0.0, 0.25, 0.5, 1.0)


def _spec(name: str, volumes: Path | None = None) -> str:
    """A volume argument as pixorjax.load_volume takes it (files are in ``volumes``,
    default VOLUMES)."""
    return name if name.startswith("scene:") else str((volumes or VOLUMES) / name)


def _run_folder(name: str, runs: Path | None = None) -> Path:
    """The run folder of a volume argument in ``runs`` (default RUNS)."""
    runs = runs or RUNS
    for cand in (_stem(name), name.replace(":", "_"), name.removesuffix(".raw")):
        if (runs / cand / "checkpoint" / "config.json").is_file():
            return runs / cand
    out = runs / _stem(name)
    raise FileNotFoundError(f"no trained model for {name} in {runs} (train one with "
                            f"'pixorjax train {_spec(name)} --out {out}')")


def _stem(name: str) -> str:
    """A volume argument as a file name: scene:tooth -> scene_tooth,
    scene:tooth?resolution=48 -> scene_tooth_resolution_48, X.raw -> X."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).removesuffix(".raw")


def add_root_options(ap: argparse.ArgumentParser) -> None:
    """--runs, --results, --volumes-dir: where the scripts find models and volumes and
    write results (run_all.py points them elsewhere for its quick mode)."""
    ap.add_argument("--runs", type=Path, default=None,
                    help=f"run folders of the trained models (default {RUNS})")
    ap.add_argument("--results", type=Path, default=None,
                    help=f"results root (default {RESULTS})")
    ap.add_argument("--volumes-dir", type=Path, default=None,
                    help=f"folder of the real volumes (default {VOLUMES})")


def add_report_option(ap) -> None:
    ap.add_argument("--report", nargs="*", default=None, metavar="JSON",
                    help="print the README table of these results JSON (default: all of "
                         "this script's) and exit")


def int_list(ap, name: str, raw: str, low: int) -> tuple[int, ...]:
    """``raw`` ("1,2,3") as integers >= ``low``; ``ap.error`` naming ``name`` otherwise."""
    try:
        out = tuple(int(i) for i in raw.split(",") if i)
    except ValueError:
        out = ()
    if not out or min(out) < low:
        ap.error(f"{name}: integers >= {low}, comma-separated, got {raw!r}")
    return out


def apply_root_options(args) -> None:
    global RUNS, RESULTS, VOLUMES
    RUNS = args.runs or RUNS
    RESULTS = args.results or RESULTS
    VOLUMES = args.volumes_dir or VOLUMES


def run_each(names: str, run, out: dict, path: Path, log) -> dict:
    """``out["volumes"]`` gains ``run(name)`` for each comma-separated volume of
    ``names``; a failure is recorded in ``out["errors"]``, not fatal; ``out`` is written
    to ``path`` after each volume (partial results survive a crash)."""
    for name in (v for v in names.split(",") if v):
        try:
            out["volumes"].append(run(name))
        except Exception as err:  # recorded, not fatal
            out["errors"][name] = f"{type(err).__name__}: {err}"
            log(f"  {name}: failed: {out['errors'][name]}")
        _write(path, out)
    return out


def _write(path: Path, obj) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)
    print(path, file=sys.stderr, flush=True)
    return path


def _load(name: str, run: str | None = None):
    volume = pj.load_volume(_spec(name))
    model, palette, step, align = checkpoints.load_run(RUNS / run if run else _run_folder(name),
                                                 volume)
    return volume, model, palette, step, align


def needs_model(methods) -> bool:
    """Whether any of ``methods`` (registered names) needs a trained model."""
    return any(classifiers.get(m).needs for m in methods)


def _load_for(name: str, args):
    """(volume, model, palette, step, align, run folder) of a run: the trained model's,
    or, when no method of ``args.methods`` needs one, no model and the volume's default
    palette with ``args.groups`` colour groups, ``args.step`` and ``args.align``."""
    if not needs_model(args.methods):
        volume = pj.load_volume(_spec(name))
        return (volume, None, pj.default_palette(volume, args.groups), args.step,
                args.align, None)
    folder = RUNS / args.run if args.run else _run_folder(name)
    return (*_load(name, args.run), folder)


def results_path(name: str, args) -> Path:
    """<results>/cluster/<run or volume>_<size>[_<tag>].json of a run."""
    tag = f"_{args.tag}" if args.tag else ""
    return RESULTS / "cluster" / f"{args.run or _stem(name)}_{args.size}{tag}.json"


def check_overwrite(path: Path, methods) -> None:
    """SystemExit when ``path`` holds results of methods this run does not make (they
    would be lost: a slic-only run over the PixOrNet rows); a --tag keeps them apart."""
    if not path.is_file():
        return
    kept = set(json.loads(path.read_text()).get("methods", {})) - set(methods)
    if kept:
        raise SystemExit(f"{path} holds results of {sorted(kept)}, which this run does not "
                         "make: give --tag NAME to write <volume>_<size>_<NAME>.json instead")


def cmd_run(args) -> None:
    log = functools.partial(print, flush=True)
    if args.run and len(args.volumes) != 1:
        raise SystemExit("--run names the model of one volume")
    for name in args.volumes:
        check_overwrite(results_path(name, args), args.methods)
    for name in args.volumes:
        volume, model, palette, step, align, folder = _load_for(name, args)
        cfg = pipeline.EvalConfig.of(ratio=args.ratio, tfs=args.tfs, size=args.size, step=step,
                                  align=align, kmeans=args.kmeans, seed=args.seed,
                                  methods=args.methods)
        log(f"== {name} ({volume.name})")
        t0 = time.perf_counter()
        report = pipeline.evaluate_view(model, volume, palette,
                                        dataclasses.replace(cfg,
                                                            ratios=args.ratios), log=log)
        report.update(volume=volume.name, run=None if folder is None else str(folder),
                      seconds=time.perf_counter() - t0, machine=machine_info(),
                      peak_rss_mb=peak_rss_mb())
        if folder is None:
            report["palette_groups"] = palette.num_groups
        out = results_path(name, args)
        _write(out, report)
        out = out.with_suffix("")
        if args.ratios:
            for p in tables.plot_report(report, out):
                print(p, file=sys.stderr)
        print(tables.markdown_tables(report), flush=True)


def cmd_stability(args) -> None:
    log = functools.partial(print, flush=True)
    out = {"machine": machine_info(), "volumes": {}}
    path = RESULTS / "cluster" / f"stability_{args.size}.json"
    for name in args.volumes:
        volume, model, palette, step, align = _load(name)
        cfg = pipeline.EvalConfig.of(ratio=args.ratio, tfs=args.tfs, size=args.size, step=step,
                                  align=align, seed=args.seed, repeats=1, methods=args.methods,
                                  kmeans=args.kmeans)
        log(f"== {name}: spreads {args.spreads}")
        report = pipeline.evaluate_view(
            model, volume, palette, dataclasses.replace(cfg, spreads=tuple(args.spreads)), log=log)
        report["volume"] = volume.name
        out["volumes"][volume.name] = report
        _write(path, out)  # after each volume: nothing measured is lost
    tables.plot_stability(out["volumes"], path.with_suffix(".png"))
    for vol, report in out["volumes"].items():
        print(f"{vol}: " + "; ".join(
            f"spread {r['spread']:g}: " + ", ".join(
                f"{m} {np.median(v['psnr']):.2f}" for m, v in r["methods"].items())
            for r in report["spreads"]))


def cmd_report(args) -> None:
    reports, merged = [], []
    for name in args.volumes:
        path = RESULTS / "cluster" / f"{_stem(name)}_{args.size}.json"
        if not path.is_file():
            print(f"(no {path.name} yet)", file=sys.stderr)
            continue
        report = json.loads(path.read_text())
        other = path.with_name(f"{path.stem}_{args.merge}.json") if args.merge else None
        if other is not None and other.is_file():
            later = json.loads(other.read_text())
            merged.append((report, later))
            report = tables.merge_reports(report, later)
            if report.get("sweep"):  # Fig. 4 again, with the re-run methods (no speed
                # chart: the times of the re-run methods come from another run)
                out = path.with_name(f"{path.stem}_merged_{args.merge}")
                for p in tables.plot_report(report, out, speed=False):
                    print(p, file=sys.stderr)
        elif other is not None:
            print(f"(no {other.name}: {_stem(name)} as it was)", file=sys.stderr)
        reports.append(report)
    print(tables.volume_tables(reports))
    for r in reports:
        if r.get("sweep"):
            print(f"\nFig. 4 ({tables.volume_name(r)}; median PSNR in dB):\n")
            print(tables.sweep_table(r))
    if merged:
        print(f"\nThe methods of the runs tagged {args.merge!r} against the main reports':\n")
        print(tables.before_after_table(merged))


def build_parser() -> argparse.ArgumentParser:
    ec = pipeline.EvalConfig().record()  # the defaults by their flat names
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("part", choices=("run", "stability", "report"))
    ap.add_argument("--volumes", default=",".join(DEFAULT),
                    help="scene:NAME or a file name in shared/volumes, comma-separated")
    ap.add_argument("--size", type=int, default=None,
                    help=f"image side (default {ec['size']} for run and report, 256 for "
                         "stability)")
    ap.add_argument("--tfs", type=int, default=ec['tfs'])
    ap.add_argument("--ratio", type=float, default=ec['ratio'])
    ap.add_argument("--ratios", default=",".join(map(str, RATIOS)),
                    help="run: further ratios for the figures ('' for none)")
    ap.add_argument("--spreads", default=",".join(map(str, SPREADS)))
    ap.add_argument("--methods", default=None,
                    help="the methods compared (default: all for run; pixornet, slic, "
                         "histogram, probe for stability)")
    ap.add_argument("--run", default=None,
                    help="run: the model's folder in experiments/runs/ (one volume; its name "
                         "names the results), instead of the volume's default run")
    ap.add_argument("--kmeans", default=ec['kmeans'], choices=("kmeans", "minibatch"))
    ap.add_argument("--seed", type=int, default=ec['seed'])
    ap.add_argument("--tag", default=None,
                    help="run: name the results <volume>_<size>_<TAG>.json (a run that "
                         "leaves out methods of an existing results file needs one)")
    ap.add_argument("--merge", default=None, metavar="TAG",
                    help="report: the methods of the runs tagged TAG replace the main "
                         "reports' ones, and a before -> after table follows")
    add_model_free_options(ap, "runs without a trained model (only methods that need none)",
                           ec['step'], ec['align'])
    add_root_options(ap)
    return ap


def add_model_free_options(ap, title: str, step: float, align: str) -> None:
    """--groups, --step, --align: the scene settings a trained model would otherwise give."""
    m = ap.add_argument_group(title)
    m.add_argument("--groups", type=int, default=None,
                   help="colour groups of the default palette (default: the volume's, as "
                        "'pixorjax train' builds it)")
    m.add_argument("--step", type=float, default=step, help=f"default {step:g}")
    m.add_argument("--align", default=align, choices=("first", "entry"))


def main(argv=None) -> None:
    ap = build_parser()
    args = ap.parse_args(argv)
    apply_root_options(args)
    args.volumes = [v for v in args.volumes.split(",") if v]
    args.ratios = tuple(float(r) for r in args.ratios.split(",") if r)
    args.spreads = tuple(float(r) for r in args.spreads.split(",") if r)
    if args.methods is None and args.part == "stability":
        args.methods = "pixornet,slic,histogram,probe"
    args.methods = tuple(m for m in (args.methods or "").split(",") if m)
    if args.part == "run":
        args.methods = args.methods or pipeline.METHODS
        try:
            classifiers.check_names(args.methods)
        except ValueError as exc:
            ap.error(str(exc))
    if args.tag is not None and not re.fullmatch(r"[A-Za-z0-9_.-]+", args.tag):
        ap.error(f"--tag: letters, digits, '_', '.', '-' only, got {args.tag!r}")
    if args.size is None:
        args.size = 256 if args.part == "stability" else pipeline.EvalConfig().cluster.size
    {"run": cmd_run, "stability": cmd_stability, "report": cmd_report}[args.part](args)


if __name__ == "__main__":
    main()
