"""How many rays a chunk of progressive refinement's exact rows takes
(pixorjax.apps.progressive: SMALL_BATCH, SMALL_CHUNK). A batch is a sparse subset of
the view's foreground rows (sorted by length), and each chunk stops at its own longest
ray: small chunks stop earlier, but loop more. For each volume: one view with the
Viewer's settings, random batches of each --fractions of the rays, each timed in
chunks of each --chunks size, round-robin with the whole-view recomposite (median of
--repeats rounds over --tfs TFs). Writes results/rows_chunk_sweep_<size>.json.

  PYTHONPATH=. .venv/bin/python experiments/rows_chunk_sweep.py [--volumes A,B] [--size 256]

Logic lives in pixorjax; this file orchestrates.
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

import cluster_eval as ce  # noqa: E402

import pixorjax as pj  # noqa: E402
from pixorjax.eval.timing import machine_info, time_round_robin  # noqa: E402
from pixorjax.renderer.exact import cached_fn  # noqa: E402
from pixorjax.renderer.samples import make_recomposite_fn, make_rows_fn  # noqa: E402


def run(name: str, args) -> dict:
    vol = pj.load_volume(ce._spec(name))
    viewer = pj.Viewer(vol)
    view = viewer.view(pj.Camera.orbit(30.0, 20.0, 3.5, size=(args.size, args.size)))
    inputs = view.refine_inputs()
    cfg, f = inputs.render_config, inputs.rays
    values, length = inputs.samples.values, inputs.samples.length
    size = int(length.shape[0])
    fns = {c: cached_fn(make_rows_fn, dataclasses.replace(cfg, chunk=c)) for c in args.chunks}
    full = cached_fn(make_recomposite_fn, cfg)
    rng = np.random.default_rng(0)
    out = {"volume": vol.name, "rays": f, "whole_s": [],
           "batches": {str(fr): {str(c): [] for c in args.chunks} for fr in args.fractions}}
    for key in jax.random.split(jax.random.key(3), args.tfs):
        tf = pj.random_tf(key, viewer.palette)
        calls = {"whole": (full, (inputs.samples, tf))}
        for fr in args.fractions:
            n = max(1, int(fr * f))
            rows = np.sort(rng.choice(f, size=n, replace=False)).astype(np.int32)
            padded = np.full(size, rows[-1], np.int32)
            padded[:n] = rows
            for c, fn in fns.items():
                calls[(fr, c)] = (fn, (values, length, padded, np.int32(n), tf))
        t = time_round_robin(calls, repeats=args.repeats)
        out["whole_s"].append(t.pop("whole"))
        for (fr, c), s in t.items():
            out["batches"][str(fr)][str(c)].append(s)
    whole = float(np.median(out["whole_s"]))
    out["relative"] = {fr: {c: float(np.median(v)) / whole for c, v in per.items()}
                       for fr, per in out["batches"].items()}
    print(f"  {vol.name}: whole recomposite {1e3 * whole:.2f} ms; batch time / whole: "
          + "; ".join(f"{fr}: " + ", ".join(f"{c} {r:.2f}" for c, r in per.items())
                      for fr, per in out["relative"].items()), flush=True)
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--volumes", default="scene:tooth,volpack_brainsmall_128x128x84_uint8.raw,"
                    "vtkjs_headsq_64x64x93_int16.raw")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--fractions", default="0.05,0.1,0.125,0.25,0.5,1.0")
    ap.add_argument("--chunks", default="256,512,2048")
    ap.add_argument("--tfs", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--results", default=str(ce.RESULTS))
    args = ap.parse_args(argv)
    args.fractions = [float(x) for x in args.fractions.split(",")]
    args.chunks = [int(x) for x in args.chunks.split(",")]
    path = Path(args.results) / f"rows_chunk_sweep_{args.size}.json"
    rep = {"config": {k: v for k, v in vars(args).items()}, "machine": machine_info(),
           "volumes": []}
    for name in args.volumes.split(","):
        rep["volumes"].append(run(name, args))
        ce._write(path, rep)
    print(path)


if __name__ == "__main__":
    main()
