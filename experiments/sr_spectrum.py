"""How much of each scene's DVR images lies above the Nyquist frequency of the
partial image, which no linear upsampler can recover (no network needed).

For each volume, the evaluation views and TFs of superres_eval.py (same --seed, --views,
--tfs): the full-res exact image, bicubic from its pattern pixels at each scale, the PSNR
of the image's best band-limited approximation (what a perfect linear upsampler would
reach) and the fraction of bicubic's error that lies above the Nyquist frequency
(pixorjax.bench.superres.spectrum_report). Writes results/superres/spectrum_<size>.json after
each volume (a failing volume is recorded, the others still run).

  .venv/bin/python experiments/sr_spectrum.py [--volumes A,B] [--scales 2,4] [--size 256]
  .venv/bin/python experiments/sr_spectrum.py --report [--size 256]

Logic lives in pixorjax.superres; this file only orchestrates.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import traceback
from pathlib import Path

from pixorjax.bench import superres
from pixorjax.train import sr

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

import cluster_eval as ce  # noqa: E402
import jax  # noqa: E402

import pixorjax as pj  # noqa: E402

# noqa: E402
from pixorjax.eval.timing import machine_info  # noqa: E402


def _path(args) -> Path:
    return ce.RESULTS / "superres" / f"spectrum_{args.size}.json"


def run(args) -> dict:
    log = functools.partial(print, flush=True)
    out = {"machine": machine_info(), "volumes": {}, "errors": {},
           "config": {"views": args.views, "tfs": args.tfs, "seed": args.seed}}
    views = sr.random_views(jax.random.fold_in(jax.random.key(args.seed), 1000), args.views)
    for name in args.volumes:
        log(f"== {name}")
        try:
            volume = pj.load_volume(ce._spec(name))
            cfg = superres.SREvalConfig.of(tfs_per_view=args.tfs, size=args.size,
                                           seed=args.seed)
            rep = superres.spectrum_report(volume, pj.default_palette(volume), views, cfg,
                                           scales=args.scales, log=log)
            out["volumes"][volume.name] = rep
        except Exception as err:  # recorded, not fatal
            traceback.print_exc()
            out["errors"][name] = f"{type(err).__name__}: {err}"
        ce._write(_path(args), out)  # after each volume: nothing measured is lost
    return out


def report(out: dict) -> str:
    lines = ["| volume | x | pairs | bicubic PSNR (dB) | band-limited PSNR (dB) | "
             "band-limited - bicubic (dB) | bicubic's error above Nyquist |",
             "|---|---|---|---|---|---|---|"]
    for vol, rep in out["volumes"].items():
        for s, sm in rep["summary"].items():
            lines.append(f"| {Path(vol).name} | {s} | {sm['pairs']} | {sm['bicubic_psnr']:.2f} | "
                         f"{sm['band_limited_psnr']:.2f} | "
                         f"{sm['band_limited_psnr'] - sm['bicubic_psnr']:+.2f} | "
                         f"{100 * sm['bicubic_error_above']:.0f}% |")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--report", action="store_true", help="print the table of --size and stop")
    ap.add_argument("--volumes", default=",".join(ce.DEFAULT),
                    help="scene:NAME or a file name in shared/volumes, comma-separated")
    ap.add_argument("--scales", default="2,4")
    ap.add_argument("--size", type=int, default=256, help="full-res image side")
    ap.add_argument("--views", type=int, default=10, help="evaluation views (superres_eval's)")
    ap.add_argument("--tfs", type=int, default=2, help="random TFs per view (superres_eval's)")
    ap.add_argument("--seed", type=int, default=0)
    ce.add_root_options(ap)
    return ap


def main(argv=None) -> None:
    ap = build_parser()
    args = ap.parse_args(argv)
    ce.apply_root_options(args)
    args.volumes = [v for v in args.volumes.split(",") if v]
    try:
        args.scales = tuple(int(s) for s in args.scales.split(",") if s)
    except ValueError:
        ap.error(f"--scales: comma-separated integers, got {args.scales!r}")
    if args.views < 1 or args.tfs < 1:
        ap.error(f"--views and --tfs must be >= 1, got {args.views} and {args.tfs}")
    for s in args.scales:
        if s < 2 or args.size % s:
            ap.error(f"--scales: each must be >= 2 and divide --size {args.size}, got {s}")
    if args.report:
        path = _path(args)
        if not path.is_file():
            raise SystemExit(f"error: no {path} yet: run the script first")
        print(report(json.loads(path.read_text())))
        return
    print(report(run(args)))


if __name__ == "__main__":
    main()
