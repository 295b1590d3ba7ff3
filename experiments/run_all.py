"""Every experiment of the paper, end to end, in one command (Tables 2-6, Fig. 4-7).

  .venv/bin/python experiments/run_all.py --quick          # minutes: a smoke run
  .venv/bin/python experiments/run_all.py                  # hours: the full results
  .venv/bin/python experiments/run_all.py --set tfs=10 --set volumes=scene:tooth,scene:miranda
  .venv/bin/python experiments/run_all.py --only cluster,compress --volumes-dir ../shared/volumes

One config (:class:`RunAllConfig`: the full-mode defaults; ``--quick`` applies
:data:`QUICK`; ``--set key=value`` overrides any field) drives the steps below, each a
call of one experiment script's ``main`` with the arguments it derives from the config:

  train     a PixOrNet+OpNet run folder for every volume that has none (``pixorjax
            train``; Tables 2-3 in each folder's report.json);
  tables23  Tables 2-3 of every volume's run folder (train_sweep.py tables);
  fig5      Fig. 5a/5b: PSNR after ray classification and training time against the
            number of test cases and of unique patterns (train_sweep.py cases, patterns);
  models    the model-size sweep (train_sweep.py models);
  cluster   Tables 4-5 and Fig. 4 for every volume (cluster_eval.py run, then report);
  compress  Table 6 (compress_eval.py);
  superres  Fig. 6-7 (superres_eval.py);
  report    the markdown tables of every step into <results>/report.md.

Results go to ``results`` (quick mode: experiments/results/quick, models to
experiments/runs/quick), with ``run_all.json``: the config, the machine, and every
step's arguments, wall time and status. A step that fails is recorded and the next steps
still run; the exit status is 1 if any failed. This file holds no logic of the method:
the scripts call pixorjax.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import os
import sys
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

import cluster_eval  # noqa: E402
import compress_eval  # noqa: E402
import superres_eval  # noqa: E402
import train_sweep  # noqa: E402

from pixorjax.cli import main as pixorjax_main  # noqa: E402
from pixorjax.eval.timing import machine_info  # noqa: E402

STEPS = ("train", "tables23", "fig5", "models", "cluster", "compress", "superres", "report")


@dataclasses.dataclass(frozen=True)
class RunAllConfig:
    """What run_all runs (the full mode; see :data:`QUICK` for the smoke run).

    Attributes:
      volumes: scene:NAME or file names in ``volumes_dir``.
      volumes_dir: folder of the real volumes.
      results, runs: where results and the run folders (trained models) go.
      train_minutes: training budget of each volume's model (``train`` step).
      size, tfs, ratios: image side, random TFs and further ray budgets of Tables 4-5
        and Fig. 4 (the main budget is 8.5%).
      smoke: run the train_sweep.py parts (Tables 2-3, and the Fig. 5 and model-size
        sweeps, which use the default scene) in their smoke mode (``--quick``).
      sweep_minutes, sweep_size, sweep_tfs: training cap per sweep point, and the image
        side and TFs of its PSNR after ray classification.
      sweep_points_cases, sweep_points_patterns, sweep_points_models: the sweep values
        ('' = the script's).
      compress_size, compress_tfs: Table 6's image side and TFs per volume.
      sr_volumes: volumes of the super-resolution step ('' = ``volumes``).
      sr_size, sr_views, sr_tfs, sr_scales, sr_train_time, sr_train_steps, sr_width,
        sr_blocks: its image side, evaluation views x TFs, upscale factors, training
        budget per network and network size.
    """

    volumes: str = ",".join(cluster_eval.DEFAULT)
    volumes_dir: str = str(cluster_eval.VOLUMES)
    results: str = str(ROOT / "results")
    runs: str = str(ROOT / "runs")
    train_minutes: float = 10.0
    size: int = 256
    tfs: int = 20
    ratios: str = "0.02,0.05,0.15,0.3"
    smoke: bool = False
    sweep_minutes: float = 3.0
    sweep_size: int = 128
    sweep_tfs: int = 10
    sweep_points_cases: str = ""
    sweep_points_patterns: str = ""
    sweep_points_models: str = ""
    compress_size: int = 256
    compress_tfs: int = 3
    sr_volumes: str = ""
    sr_size: int = 256
    sr_views: int = 10
    sr_tfs: int = 2
    sr_scales: str = "2,4"
    sr_train_time: float = 180.0
    sr_train_steps: int = 2000
    sr_width: int = 32  # the network of the README's Fig. 6-7 table (before the size sweep)
    sr_blocks: int = 4


# The smoke run: one small procedural scene, tiny images and budgets, its own folders.
QUICK = {
    "volumes": "scene:tooth?resolution=40",
    "results": str(ROOT / "results" / "quick"),
    "runs": str(ROOT / "runs" / "quick"),
    "train_minutes": 0.3,
    "size": 48,
    "tfs": 3,
    "ratios": "0.3",
    "smoke": True,
    "sweep_minutes": 0.1,
    "sweep_size": 48,
    "sweep_tfs": 3,
    "sweep_points_cases": "3000,12000",
    "sweep_points_patterns": "300,1000",
    "sweep_points_models": "16-16-16/32-32-32,32-32-32/64-64-64",
    "compress_size": 48,
    "compress_tfs": 1,
    "sr_size": 48,
    "sr_views": 2,
    "sr_tfs": 1,
    "sr_scales": "2",
    "sr_train_time": 10.0,
    "sr_train_steps": 20,
}


def apply_overrides(cfg: RunAllConfig, pairs) -> RunAllConfig:
    """``cfg`` with ``key=value`` strings applied (values parsed as the field's type)."""
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    changes = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or key not in fields:
            raise SystemExit(f"--set {pair!r}: expected KEY=VALUE with KEY one of "
                             f"{', '.join(fields)}")
        kind = type(getattr(cfg, key))
        if kind is bool:
            if value.lower() not in ("true", "false", "1", "0"):
                raise SystemExit(f"--set {pair!r}: {key} takes true or false")
            changes[key] = value.lower() in ("true", "1")
            continue
        try:
            changes[key] = kind(value)
        except ValueError:
            raise SystemExit(f"--set {pair!r}: {key} takes a {kind.__name__}") from None
    return dataclasses.replace(cfg, **changes)


def _roots(cfg: RunAllConfig) -> list[str]:
    return ["--runs", cfg.runs, "--results", cfg.results, "--volumes-dir", cfg.volumes_dir]


def _volumes(cfg: RunAllConfig) -> list[str]:
    return [v for v in cfg.volumes.split(",") if v]


def step_calls(step: str, cfg: RunAllConfig) -> list[tuple[str, object, list[str]]]:
    """The (label, main function, argv) calls of one step."""
    roots = _roots(cfg)
    vols = ",".join(_volumes(cfg))
    if step == "train":
        calls = []
        for name in _volumes(cfg):
            try:  # a run folder already there: its model is used as it is
                cluster_eval._run_folder(name, Path(cfg.runs))
                continue
            except FileNotFoundError:
                pass
            spec = cluster_eval._spec(name, Path(cfg.volumes_dir))
            out = str(Path(cfg.runs) / cluster_eval._stem(name))
            calls.append((f"pixorjax train {name}", pixorjax_main,
                          ["train", spec, "--out", out, "--max-minutes", str(cfg.train_minutes),
                           "--no-eval"]))  # Tables 2-3: the tables23 step
        return calls
    if step == "tables23":
        return [("train_sweep tables", train_sweep.main,
                 ["tables", "--volumes", vols, *(["--quick"] if cfg.smoke else []), *roots])]
    if step == "fig5":
        common = [*(["--quick"] if cfg.smoke else []), "--minutes", str(cfg.sweep_minutes),
                  "--size", str(cfg.sweep_size), "--tfs", str(cfg.sweep_tfs),
                  "--results", cfg.results]
        cases = ["--points", cfg.sweep_points_cases] if cfg.sweep_points_cases else []
        pats = ["--points", cfg.sweep_points_patterns] if cfg.sweep_points_patterns else []
        return [("train_sweep cases", train_sweep.main, ["cases", *common, *cases]),
                ("train_sweep patterns", train_sweep.main, ["patterns", *common, *pats])]
    if step == "models":
        return [("train_sweep models", train_sweep.main,
                 ["models", *(["--quick"] if cfg.smoke else []),
                  "--minutes", str(cfg.sweep_minutes),
                  "--size", str(cfg.sweep_size), "--tfs", str(cfg.sweep_tfs),
                  "--results", cfg.results,
                  *(["--points", cfg.sweep_points_models] if cfg.sweep_points_models else [])])]
    if step == "cluster":
        return [("cluster_eval run", cluster_eval.main,
                 ["run", "--volumes", vols, "--size", str(cfg.size), "--tfs", str(cfg.tfs),
                  "--ratios", cfg.ratios, "--kmeans", "minibatch", *roots])]
    if step == "compress":
        return [("compress_eval", compress_eval.main,
                 ["run", "--volumes", vols, "--size", str(cfg.compress_size),
                  "--tfs", str(cfg.compress_tfs), *roots])]
    if step == "superres":
        return [("superres_eval", superres_eval.main,
                 ["--volumes", cfg.sr_volumes or vols, "--size", str(cfg.sr_size),
                  "--views", str(cfg.sr_views), "--tfs", str(cfg.sr_tfs),
                  "--scales", cfg.sr_scales, "--train-time", str(cfg.sr_train_time),
                  "--train-steps", str(cfg.sr_train_steps), "--width", str(cfg.sr_width),
                  "--blocks", str(cfg.sr_blocks), *roots])]
    if step == "report":
        return [("train_sweep report", train_sweep.main, ["report", "--results", cfg.results]),
                ("cluster_eval report", cluster_eval.main,
                 ["report", "--volumes", vols, "--size", str(cfg.size), *roots]),
                ("compress_eval report", compress_eval.main,
                 ["report", "--size", str(cfg.compress_size), *roots])]
    raise ValueError(f"unknown step {step!r}; steps: {', '.join(STEPS)}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="the smoke run (minutes)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a RunAllConfig field (repeatable)")
    ap.add_argument("--only", default=None, help=f"comma-separated steps of {', '.join(STEPS)}")
    ap.add_argument("--volumes-dir", default=None, help="folder of the real volumes")
    args = ap.parse_args(argv)
    cfg = RunAllConfig(**QUICK) if args.quick else RunAllConfig()
    if args.volumes_dir:
        cfg = dataclasses.replace(cfg, volumes_dir=args.volumes_dir)
    cfg = apply_overrides(cfg, args.set)
    steps = STEPS if args.only is None else tuple(s for s in args.only.split(",") if s)
    bad = [s for s in steps if s not in STEPS]
    if bad:
        raise SystemExit(f"--only: unknown steps {bad}; steps: {', '.join(STEPS)}")
    results = Path(cfg.results)
    manifest = {"command": " ".join([sys.executable, *sys.argv]), "quick": args.quick,
                "config": dataclasses.asdict(cfg), "machine": machine_info(), "steps": []}
    path = results / "run_all.json"
    report_md = []
    t_all = time.perf_counter()
    for step in steps:
        for label, fn, call_argv in step_calls(step, cfg):
            print(f"\n#### {step}: {' '.join(call_argv)}", flush=True)
            t0 = time.perf_counter()
            record = {"step": step, "call": label, "argv": call_argv}
            buf = io.StringIO()
            try:
                out = buf if step == "report" else sys.stdout
                with contextlib.redirect_stdout(out):
                    rc = fn(call_argv)
                record["status"] = "ok" if rc in (None, 0) else f"exit {rc}"
            except SystemExit as exc:
                record["status"] = "ok" if exc.code in (None, 0) else f"exit {exc.code}"
            except Exception as exc:  # recorded; the next steps still run
                traceback.print_exc()
                record["status"] = f"error: {type(exc).__name__}: {exc}"
            record["seconds"] = time.perf_counter() - t0
            if step == "report":
                report_md.append(f"## {label}\n\n{buf.getvalue()}")
                print(buf.getvalue(), flush=True)
            manifest["steps"].append(record)
            manifest["seconds"] = time.perf_counter() - t_all
            cluster_eval._write(path, manifest)  # atomic, after every call
            print(f"#### {label}: {record['status']} in {record['seconds']:.0f} s", flush=True)
    if report_md:
        md = results / "report.md"
        tmp = md.with_name(md.name + ".tmp")
        tmp.write_text(f"# pixorjax results ({'quick' if args.quick else 'full'} run)\n\n"
                       f"Machine: {manifest['machine']['cpu']}; config in run_all.json.\n\n"
                       + "\n".join(report_md))
        os.replace(tmp, md)
    failed = [r for r in manifest["steps"] if r["status"] != "ok"]
    print(f"\nrun_all: {len(manifest['steps'])} calls in {manifest['seconds']:.0f} s, "
          f"{len(failed)} failed; {path}", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
