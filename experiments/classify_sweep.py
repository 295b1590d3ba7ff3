"""The TF lookup inside every sample's classification, two ways, against the
number of control points per group K (what ``pixorjax.core.tf.RAMP_MAX_CONTROL`` is set from).

``lookup``: the opacity from the control points of the sample's segment (two gathers at
an index computed from the value's place in its group, plus the group's bounds);
``ramps``: the same piecewise-linear function as a sum of K - 1 clipped ramps over one
gather of the group's row (``pixorjax.core.tf._opacity_ramps``). For each volume, in one run,
round-robin: the exact re-render from cached samples (``make_recomposite_fn``, the
classify-and-composite loop with no volume access: the cluster re-render's main part)
of the bench camera's foreground at ``--size``, for K in ``--ks``, and the exact DVR at
the default K (4). Every image pair is compared (max abs difference: float rounding).
Writes results/classify_sweep.json after each volume; ``crossover``: the largest K at
which the ramps were faster on every volume.

  .venv/bin/python experiments/classify_sweep.py [--volumes A,B] [--size 128] [--ks 2,4,8]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import numpy as np

from pixorjax.core import tf as tfmod
from pixorjax.renderer.samples import make_recomposite_fn, make_sample_fn
from pixorjax.renderer.skipping import make_space_grid_fn  # noqa: E402

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

import bench_vtk  # noqa: E402
import cluster_eval as ce  # noqa: E402

import pixorjax as pj  # noqa: E402

# noqa: E402
from pixorjax.eval.timing import OPACITY_FORMS as FORMS  # noqa: E402
from pixorjax.eval.timing import machine_info, opacity_form, time_round_robin  # noqa: E402
from pixorjax.renderer.samples import foreground  # noqa: E402

OUT = ROOT / "results" / "classify_sweep.json"


def traced_as(form: str, fn, *args):
    """``fn`` (jitted) called once under :func:`pixorjax.eval.timing.opacity_form`, so that its
    compiled program keeps that form; its output as numpy."""
    with opacity_form(form):
        return np.asarray(fn(*args))


def run(name: str, args) -> dict:
    vol = pj.load_volume(ce._spec(name))
    pal = pj.default_palette(vol)
    cam = pj.Camera.orbit(size=(args.size, args.size), **bench_vtk.CAMERA)
    cfg = pj.RenderConfig()
    fg = foreground(make_sample_fn(cfg)(vol, cam, pal.edges), pal.edges)
    out = {"volume": vol.name, "size": args.size, "rays": int(fg.values.shape[0]),
           "samples": int(np.asarray(fg.length).sum()), "recomposite": {}, "exact": {}}
    cases = [(k, "recomposite") for k in args.ks] + [(4, "exact")]
    for k, what in cases:
        tf = pj.random_tf(jax.random.key(0), pal, alpha_max=0.3, control_points=k)
        calls, imgs = {}, {}
        for form in FORMS:
            if what == "exact":
                fn = pj.make_render_fn(cfg)
                a = (vol, cam, tf, make_space_grid_fn(cfg)(vol, tf.edges[0]))
            else:
                fn, a = make_recomposite_fn(cfg), (fg, tf)
            imgs[form] = traced_as(form, fn, *a)
            calls[form] = (fn, a)
        rounds = [time_round_robin(calls, repeats=args.repeats) for _ in range(args.rounds)]
        med = {f: float(np.median([r[f] for r in rounds])) for f in FORMS}
        out[what][str(k)] = {"seconds": med, "lookup_over_ramps": med["lookup"] / med["ramps"],
                             "max_abs_diff": float(np.abs(imgs["lookup"] - imgs["ramps"]).max()),
                             "rounds": rounds}
        print(f"{vol.name} {what} K={k}: lookup {1e3 * med['lookup']:.1f} ms, ramps "
              f"{1e3 * med['ramps']:.1f} ms ({med['lookup'] / med['ramps']:.2f}x)", flush=True)
    return out


def crossover(runs) -> int | None:
    """The largest K of the sweep at which the ramps were faster on every volume."""
    ks = sorted({int(k) for r in runs for k in r["recomposite"]})
    faster = [k for k in ks if all(r["recomposite"][str(k)]["lookup_over_ramps"] > 1
                                   for r in runs if str(k) in r["recomposite"])]
    return max(faster) if faster else None


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--volumes", default=bench_vtk.VOLUMES)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--ks", default="2,4,8,16,24,32,64")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=Path, default=OUT)
    args = p.parse_args(argv)
    try:
        args.ks = [int(k) for k in args.ks.split(",")]
    except ValueError:
        p.error(f"--ks: give integers >= 2, comma-separated, got {args.ks!r}")
    if min(args.ks) < 2 or args.size < 8 or min(args.rounds, args.repeats) < 1:
        p.error("--ks must be >= 2, --size >= 8, --rounds and --repeats >= 1")
    out = {"machine": machine_info(), "camera": bench_vtk.CAMERA, "size": args.size,
           "ramp_max_control": tfmod.RAMP_MAX_CONTROL, "runs": []}
    for name in args.volumes.split(","):
        out["runs"].append(run(name, args))
        out["crossover"] = crossover(out["runs"])
        ce._write(args.out, out)
    print(f"ramps faster up to K = {out['crossover']} on every volume "
          f"(RAMP_MAX_CONTROL = {tfmod.RAMP_MAX_CONTROL})")


if __name__ == "__main__":
    main()
