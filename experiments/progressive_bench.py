"""Progressive re-rendering against the cluster image, the exact recomposite and the
exact DVR frame. For one orbit view of each volume and size, under --tfs TFs of each
family (random, gaussian), every method is timed round-robin per TF: the cluster image
alone, the refinement of each estimator to the exact image (true and estimated PSNR at
every step), the exact recomposite of every foreground ray from the cache, and the
exact DVR frame (pixorjax.bench.progressive.measure_view). Times are fractions of the
exact frame of the same round. Writes results/progressive/<volume>_<size>.json after
each family (partial results) and each volume and size, and a chart
<volume>_<size>.png of PSNR against time, one line per method, one panel per family.

  .venv/bin/python experiments/progressive_bench.py [--volumes scene:tooth,...]
      [--sizes 256,512] [--tfs 20] [--estimators spread,bound,check,random] [--steps 16]
      [--seed 0] [--distance 3.5] [--results DIR]
  .venv/bin/python experiments/progressive_bench.py --report [JSON ...]

Logic lives in pixorjax (bench.progressive, apps.progressive); this file orchestrates.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

import cluster_eval as ce  # noqa: E402

import pixorjax as pj  # noqa: E402
from pixorjax.apps.estimators import ESTIMATORS  # noqa: E402
from pixorjax.apps.progressive import DEFAULT_STEPS  # noqa: E402
from pixorjax.bench import progressive as bench  # noqa: E402
from pixorjax.bench import progressive_summary as summary  # noqa: E402
from pixorjax.eval.timing import machine_info  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--volumes", default=",".join(ce.DEFAULT),
                    help="comma-separated: scene:NAME or a file of --volumes-dir "
                         "(default the development volumes)")
    ap.add_argument("--sizes", default="256,512", help="image sides, comma-separated")
    ap.add_argument("--tfs", type=int, default=20, help="TFs per family (default 20)")
    ap.add_argument("--estimators", default=",".join(ESTIMATORS),
                    help=f"refinement orders, comma-separated (of {', '.join(ESTIMATORS)})")
    ap.add_argument("--steps", type=int, default=DEFAULT_STEPS,
                    help="equal batches from the cluster image to the exact one "
                         "(default: batches that grow geometrically)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--distance", type=float, default=bench.ProgressiveConfig.distance,
                    help="the orbit camera's distance (azimuth 30, elevation 20)")
    ap.add_argument("--report", nargs="*", default=None, metavar="JSON",
                    help="print the table of these results (default: all of results/"
                         "progressive) and exit")
    ce.add_root_options(ap)
    return ap


def parse(argv=None):
    ap = build_parser()
    args = ap.parse_args(argv)
    ce.apply_root_options(args)
    args.volumes = [v for v in args.volumes.split(",") if v]
    args.sizes = ce.int_list(ap, "--sizes", args.sizes, 8)
    args.estimators = tuple(e for e in args.estimators.split(",") if e)
    try:
        args.configs = [bench.ProgressiveConfig(size=s, tfs=args.tfs, steps=args.steps,
                                                seed=args.seed, estimators=args.estimators,
                                                distance=args.distance)
                        for s in args.sizes]
    except ValueError as err:  # refused before any work
        ap.error(str(err))
    return args


def main(argv=None) -> None:
    args = parse(argv)
    log = functools.partial(print, flush=True)
    for name in args.volumes:
        for cfg in args.configs:
            out = ce.RESULTS / "progressive" / f"{ce._stem(name)}_{cfg.size}.json"
            log(f"== {name}, {cfg.size}x{cfg.size}: {cfg.tfs} TFs per family")
            try:
                volume = pj.load_volume(ce._spec(name))
                rep = bench.measure_view(volume, cfg, log=log,
                                         write=functools.partial(ce._write, out))
            except Exception as err:  # recorded, not fatal
                traceback.print_exc()
                rep = {"volume": name, "size": cfg.size, "config": cfg.record(),
                       "machine": machine_info(), "error": f"{type(err).__name__}: {err}"}
            ce._write(out, rep)
            if rep.get("families"):
                summary.plot_view(rep, out.with_suffix(".png"))
                log(summary.table([rep]))


if __name__ == "__main__":
    if "--report" in sys.argv:
        a = build_parser().parse_args()
        ce.apply_root_options(a)
        paths = a.report or sorted((ce.RESULTS / "progressive").glob("*.json"))
        print(summary.table([json.loads(Path(p).read_text()) for p in paths]))
    else:
        main()
