"""The sweep behind Algorithm 1's rendering settings: Eq. 4's value bins per
colour group, the representatives averaged per ray and the ridge of the regression.

For each volume: one view clustered once per method (probe, probe64), then every setting
of the grid scored on those clusterings under 20 random and 20 narrow-peak TFs, with the
re-render timed round-robin against the exact DVR (``evaluate_view(variants=...)``).
Writes results/interpolation_sweep.json (after each volume) and prints the table.

  .venv/bin/python experiments/interpolation_sweep.py [--volumes A,B] [--size 128]
  .venv/bin/python experiments/interpolation_sweep.py report
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

import cluster_eval as ce  # noqa: E402
import numpy as np  # noqa: E402

import pixorjax as pj  # noqa: E402
from pixorjax.eval import scoring as pipeline  # noqa: E402
from pixorjax.eval.timing import machine_info  # noqa: E402

METHODS = ("probe", "probe64", "exact_rgb")
BASE = {"alpha_bins": 1, "rgb_neighbours": 1, "rgb_regression": False, "rgb_ridge": 1e-3}
GRID = ([{"alpha_bins": b} for b in (2, 4, 8, 16)]
        + [{"alpha_bins": 8, "rgb_neighbours": q} for q in (2, 4, 8, 16)]
        + [{"alpha_bins": 8, "rgb_neighbours": q, "rgb_regression": True} for q in (1, 4, 8)]
        + [{"alpha_bins": 8, "rgb_neighbours": 4, "rgb_regression": True, "rgb_ridge": r}
           for r in (1e-6, 1e-5, 1e-4, 1e-2, 1e-1)])


def cmd_run(args) -> None:
    log = functools.partial(print, flush=True)
    path = ce.RESULTS / "interpolation_sweep.json"
    out = {"machine": machine_info(), "size": args.size, "methods": METHODS, "volumes": {}}
    for name in args.volumes:
        volume = pj.load_volume(ce._spec(name))
        palette = pj.default_palette(volume)
        cfg = pipeline.EvalConfig.of(size=args.size, tfs=args.tfs, kmeans="minibatch",
                                  methods=METHODS, repeats=3, **BASE)
        log(f"== {name}")
        cfg = dataclasses.replace(cfg, families=("gaussian",),
                                  variants=tuple({**BASE, **g} for g in GRID))
        rep = pipeline.evaluate_view(None, volume, palette, cfg, log=log)
        out["volumes"][volume.name] = rep
        ce._write(path, out)  # after each volume: nothing measured is lost
    print(table(out))


def _rows(rep: dict):
    yield rep["config"], rep
    for v in rep["variants"]:
        yield v["settings"], v


def table(out: dict) -> str:
    """Median PSNR per setting (random / gaussian TFs; exact_rgb: every ray's exact RGB
    with the setting's alpha, the cap of the alpha alone) and the re-render time of
    probe64 as % of the DVR time, per volume (markdown)."""
    vols = list(out["volumes"])
    head = ("| Eq. 4 bins | neighbours | ridge | " + " | ".join(
        f"{Path(v).name}: probe / probe64 / exact_rgb, random then gaussian TFs; probe64 "
        "re-render / DVR" for v in vols)
        + " |")
    lines = [head, "|---|---|---|" + "---|" * len(vols)]
    keys = [tuple(s[k] for k in BASE) for s, _ in _rows(out["volumes"][vols[0]])]
    for key in keys:
        s = dict(zip(BASE, key, strict=True))
        cells = []
        for v in vols:
            e = next(e for st, e in _rows(out["volumes"][v])
                     if tuple(st[k] for k in BASE) == key)
            fam = e["families"][0]["methods"]
            med = {m: np.median(e["methods"][m]["psnr"]) for m in METHODS}
            gmed = {m: np.median(fam[m]["psnr"]) for m in METHODS}
            t = e["timing_s"]
            cells.append(f"{med['probe']:.2f} / {med['probe64']:.2f} / {med['exact_rgb']:.2f}, "
                         f"{gmed['probe']:.2f} / {gmed['probe64']:.2f} / "
                         f"{gmed['exact_rgb']:.2f}; {100 * t['probe64'] / t['dvr']:.1f}%")
        ridge = f"{s['rgb_ridge']:g}" if s["rgb_regression"] else "-"
        lines.append(f"| {s['alpha_bins']} | {s['rgb_neighbours']} | {ridge} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("part", nargs="?", default="run", choices=("run", "report"))
    ap.add_argument("--volumes", default="scene:tooth,volpack_brainsmall_128x128x84_uint8.raw")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--tfs", type=int, default=20)
    ce.add_root_options(ap)
    args = ap.parse_args(argv)
    ce.apply_root_options(args)
    args.volumes = [v for v in args.volumes.split(",") if v]
    if args.part == "report":
        print(table(json.loads((ce.RESULTS / "interpolation_sweep.json").read_text())))
    else:
        cmd_run(args)


if __name__ == "__main__":
    main()
