"""How many representatives the cluster re-render composites per chunk. The
representatives are sorted by length (pixorjax.cluster.algorithm1.cluster_view), so a chunk stops at
its own longest ray; smaller chunks stop earlier but loop more. For each volume and size:
one view, `probe` features, the Viewer's k-means (ClusterSettings.interactive), 8.5% of
the rays; the re-render timed for each --chunks value round-robin with the exact DVR
(median of --repeats rounds over --tfs TFs), and the largest difference between the
images of any two chunk sizes (they must agree). Writes results/rep_chunks_<size>.json.

  .venv/bin/python experiments/rep_chunks.py [--volumes A,B] [--size 256] [--chunks ...]
  .venv/bin/python experiments/rep_chunks.py --report results/rep_chunks_*.json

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


def run(name: str, args, log) -> dict:
    vol = pj.load_volume(ce._spec(name))
    pal = pj.default_palette(vol)
    cam = pj.Camera.orbit(30.0, 20.0, 3.5, size=(args.size, args.size))
    cv = pj.cluster_view_for(None, vol, pal, pj.ClusterSettings.interactive(), method="probe",
                             camera=cam).bucketed()
    tfs = [pj.random_tf(k, pal) for k in jax.random.split(jax.random.key(3), args.tfs)]
    fns = {c: cached_fn(cluster.make_cluster_render_fns,
                        cluster.ClusterRenderConfig(rep_chunk=c))[0] for c in args.chunks}
    exact = cached_fn(pj.make_render_fn, pj.RenderConfig())
    out = {"volume": vol.name, "size": args.size, "clusters": cv.num_clusters,
           "rays": int(cv.labels.size), "chunks": {c: [] for c in args.chunks},
           "exact_s": [], "max_abs_diff": 0.0}
    for tf in tfs:
        calls = {c: (fn, (cv.render_view, tf)) for c, fn in fns.items()}
        calls["exact"] = (exact, (vol, cam, tf))
        t = time_round_robin(calls, repeats=args.repeats)
        for c in args.chunks:
            out["chunks"][c].append(t[c])
        out["exact_s"].append(t["exact"])
        imgs = [np.asarray(fn(cv.render_view, tf)) for fn in fns.values()]
        out["max_abs_diff"] = max(out["max_abs_diff"],
                                  max(float(np.abs(a - imgs[0]).max()) for a in imgs))
    ex = np.median(out["exact_s"])
    log(f"  {vol.name}: k {cv.num_clusters}, exact {1e3 * ex:.1f} ms; " + ", ".join(
        f"{c}: {1e3 * np.median(v):.2f} ms ({np.median(v) / ex:.3f})"
        for c, v in out["chunks"].items()) + f"; images agree to {out['max_abs_diff']:.1e}")
    return out


def report(paths) -> str:
    """The README table: per volume and size, re-render ms per chunk size (fraction of the
    exact DVR)."""
    reps = [json.loads(Path(p).read_text()) for p in paths]
    chunks = list(reps[0]["volumes"][0]["chunks"]) if reps and reps[0]["volumes"] else []
    lines = ["| volume | size | clusters | exact DVR (ms) | " + " | ".join(
        f"chunk {c}: ms (/ exact)" for c in chunks) + " |", "|---" * (4 + len(chunks)) + "|"]
    for rep in reps:
        for v in rep["volumes"]:
            ex = np.median(v["exact_s"])
            lines.append(f"| {Path(v['volume']).name} | {v['size']} | {v['clusters']} | "
                         f"{1e3 * ex:.1f} | " + " | ".join(
                             f"{1e3 * np.median(v['chunks'][c]):.2f} "
                             f"({np.median(v['chunks'][c]) / ex:.3f})" for c in chunks) + " |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--volumes", default=",".join(ce.DEFAULT))
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--chunks", default="256,512,1024,8192")
    ap.add_argument("--tfs", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=5)
    ce.add_report_option(ap)
    ce.add_root_options(ap)
    args = ap.parse_args(argv)
    ce.apply_root_options(args)
    if args.report is not None:
        print(report(args.report or sorted(ce.RESULTS.glob("rep_chunks_*.json"))))
        return
    args.chunks = ce.int_list(ap, "--chunks", args.chunks, 1)
    if args.tfs < 1 or args.repeats < 1:
        ap.error("--tfs and --repeats must be >= 1")
    log = functools.partial(print, flush=True)
    out = {"machine": machine_info(), "size": args.size, "chunks": list(args.chunks),
           "volumes": [], "errors": {}}
    ce.run_each(args.volumes, lambda name: run(name, args, log), out,
                ce.RESULTS / f"rep_chunks_{args.size}.json", log)


if __name__ == "__main__":
    main()
