"""The exact renderer's settings, swept one at a time around the defaults.

For each volume and image size, in one run, round-robin (``--rounds`` rounds of
``--repeats`` frames, medians): the renderer before this sweep (probes, no tiles, chunks
of 8192 rays), the defaults, and the defaults with one setting changed (empty-space
method and its grid cap and leap count, tile, chunk, block, brick). Every image is
checked against the defaults' (exact: the settings only change which empty samples are
skipped and in what order rays are marched). The camera and TF are bench_vtk.py's.
Writes results/render_sweep.json after every volume and size.

  .venv/bin/python experiments/render_sweep.py [--volumes A,B] [--sizes 256,512]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

import bench_vtk  # noqa: E402
import cluster_eval as ce  # noqa: E402

import pixorjax as pj  # noqa: E402
from pixorjax.eval.timing import machine_info, time_round_robin  # noqa: E402
from pixorjax.renderer.config import RenderConfig  # noqa: E402

OUT = ROOT / "results" / "render_sweep.json"
BEFORE = RenderConfig(space="probe", tile=1, chunk=8192)  # the defaults before the sweep
CHANGES = [("space", "probe"), ("leap_cap", 4), ("leap_cap", 16), ("leap_iters", 6),
           ("leap_iters", 8), ("leap_iters", 16), ("leap_iters", 24), ("tile", 1),
           ("tile", 2), ("tile", 8), ("chunk", 1024), ("chunk", 4096), ("chunk", 8192),
           ("block", 8), ("block", 32), ("brick", 4)]


def configs() -> dict:
    """name -> RenderConfig: before, the defaults, and each one-setting change."""
    out = {"before": BEFORE, "defaults": RenderConfig()}
    for field, value in CHANGES:
        out[f"{field}={value}"] = dataclasses.replace(RenderConfig(), **{field: value})
    return out


def run(name: str, size: int, args) -> dict:
    vol = pj.load_volume(ce._spec(name))
    tf = pj.random_tf(jax.random.key(0), pj.default_palette(vol), alpha_max=0.3)
    cam = pj.Camera.orbit(size=(size, size), **bench_vtk.CAMERA)
    fns = {k: pj.make_render_fn(c) for k, c in configs().items()}
    ref = np.asarray(fns["defaults"](vol, cam, tf))
    diff = {k: float(np.abs(np.asarray(f(vol, cam, tf)) - ref).max()) for k, f in fns.items()}
    calls = {k: (f, (vol, cam, tf)) for k, f in fns.items()}
    rounds = [time_round_robin(calls, repeats=args.repeats) for _ in range(args.rounds)]
    med = {k: float(np.median([r[k] for r in rounds])) for k in calls}
    return {"volume": vol.name, "size": size, "seconds": med,
            "vs_defaults": {k: v / med["defaults"] for k, v in med.items()},
            "max_abs_diff_vs_defaults": diff, "rounds": rounds}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--volumes", default=bench_vtk.VOLUMES)
    p.add_argument("--sizes", default="256,512")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=Path, default=OUT)
    args = p.parse_args(argv)
    out = {"configs": {k: dataclasses.asdict(c) for k, c in configs().items()},
           "camera": bench_vtk.CAMERA, "machine": machine_info(), "runs": []}
    for name in args.volumes.split(","):
        for size in map(int, args.sizes.split(",")):
            entry = run(name, size, args)
            out["runs"].append(entry)
            ce._write(args.out, out)
            best = min(entry["seconds"], key=entry["seconds"].get)
            print(f"{entry['volume']} {size}: defaults {entry['seconds']['defaults']:.4f} s, "
                  f"before {entry['vs_defaults']['before']:.2f}x, best {best} "
                  f"{entry['vs_defaults'][best]:.2f}x", flush=True)


if __name__ == "__main__":
    main()
