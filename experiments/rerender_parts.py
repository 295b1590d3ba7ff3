"""Where the cluster re-render's time goes, and what two changes saved. For each
volume: one view, `probe` features, the Viewer's settings (ClusterSettings.interactive),
8.5% of the rays; timed round-robin with the exact DVR (median of --repeats rounds over
--tfs TFs):

  whole          the re-render as the Viewer runs it (Eq. 4's loop over the bits of the
                 view's largest bin count)
  eq4_scene_n    the same with Eq. 4's loop over the bits of the scene's n
  rgb, alpha     its two parts: the representatives' RGB (composited, interpolated) and
                 Eq. 4's alpha of every ray

Writes results/rerender_parts_<size>.json (every image of a row agrees: max_abs_diff).

  .venv/bin/python experiments/rerender_parts.py [--volumes A,B] [--size 256]
  .venv/bin/python experiments/rerender_parts.py --report results/rerender_parts_*.json

Logic lives in pixorjax (applications, cluster, bench); this file orchestrates.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from pathlib import Path

import jax
import numpy as np

from pixorjax.cluster import algorithm1 as cluster

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

import cluster_eval as ce  # noqa: E402

import pixorjax as pj  # noqa: E402

# noqa: E402
from pixorjax.eval.timing import machine_info, time_round_robin  # noqa: E402
from pixorjax.renderer.exact import cached_fn  # noqa: E402

PARTS = ("whole", "eq4_scene_n", "rgb", "alpha")


def run(name: str, args, log) -> dict:
    vol = pj.load_volume(ce._spec(name))
    pal = pj.default_palette(vol)
    cam = pj.Camera.orbit(30.0, 20.0, 3.5, size=(args.size, args.size))
    cv = pj.cluster_view_for(None, vol, pal, pj.ClusterSettings.interactive(), method="probe",
                             camera=cam).bucketed()
    rv = cv.render_view
    views = {"whole": rv, "eq4_scene_n": rv.replace(max_samples=vol.max_samples(1.0))}
    render, rgb, alpha = cached_fn(cluster.make_cluster_render_fns,
                                   cluster.ClusterRenderConfig())
    exact = cached_fn(pj.make_render_fn, pj.RenderConfig())
    tfs = [pj.random_tf(k, pal) for k in jax.random.split(jax.random.key(3), args.tfs)]
    out = {"volume": vol.name, "size": args.size, "clusters": cv.num_clusters,
           "rays": int(cv.labels.size), "eq4_bound": rv.max_samples,
           "scene_n": vol.max_samples(1.0), "bins": int(rv.counts.shape[1]),
           "parts": {p: [] for p in PARTS}, "exact_s": [], "max_abs_diff": 0.0}
    for tf in tfs:
        calls = {p: (render, (v, tf)) for p, v in views.items()}
        calls.update(rgb=(rgb, (rv, tf)), alpha=(alpha, (rv, tf)), exact=(exact, (vol, cam, tf)))
        t = time_round_robin(calls, repeats=args.repeats)
        for p in PARTS:
            out["parts"][p].append(t[p])
        out["exact_s"].append(t["exact"])
        imgs = [np.asarray(render(v, tf)) for v in views.values()]
        out["max_abs_diff"] = max(out["max_abs_diff"],
                                  max(float(np.abs(a - imgs[0]).max()) for a in imgs))
    ex = np.median(out["exact_s"])
    log(f"  {vol.name}: k {cv.num_clusters}, exact {1e3 * ex:.1f} ms; " + ", ".join(
        f"{p} {1e3 * np.median(v):.2f} ms" for p, v in out["parts"].items())
        + f"; images agree to {out['max_abs_diff']:.1e}")
    return out


def report(paths) -> str:
    """The README table: per volume and size, ms of each part (whole / exact DVR)."""
    reps = [json.loads(Path(p).read_text()) for p in paths]
    lines = ["| volume | size | clusters | Eq. 4 bound (scene n) | exact DVR (ms) | "
             + " | ".join(f"{p} (ms)" for p in PARTS) + " | whole / exact |",
             "|---" * (6 + len(PARTS)) + "|"]
    for rep in reps:
        for v in rep["volumes"]:
            ex = np.median(v["exact_s"])
            med = {p: np.median(v["parts"][p]) for p in PARTS}
            lines.append(f"| {Path(v['volume']).name} | {v['size']} | {v['clusters']} | "
                         f"{v['eq4_bound']} ({v['scene_n']}) | {1e3 * ex:.1f} | "
                         + " | ".join(f"{1e3 * med[p]:.2f}" for p in PARTS)
                         + f" | {med['whole'] / ex:.3f} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--volumes", default=",".join(ce.DEFAULT))
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--tfs", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=5)
    ce.add_report_option(ap)
    ce.add_root_options(ap)
    args = ap.parse_args(argv)
    ce.apply_root_options(args)
    if args.report is not None:
        print(report(args.report or sorted(ce.RESULTS.glob("rerender_parts_*.json"))))
        return
    if args.tfs < 1 or args.repeats < 1:
        ap.error("--tfs and --repeats must be >= 1")
    log = functools.partial(print, flush=True)
    out = {"machine": machine_info(), "size": args.size, "volumes": [], "errors": {}}
    ce.run_each(args.volumes, lambda name: run(name, args, log), out,
                ce.RESULTS / f"rerender_parts_{args.size}.json", log)


if __name__ == "__main__":
    main()
