"""How few Lloyd iterations the per-view k-means needs. One view, `probe`
features (8 TFs), 8.5% of the rays, main rendering settings; the JAX k-means at each
--iters bound, seeding batch and --candidates (the restricted nearest-centre searches of
the Lloyd steps and the RGB interpolation; 0: exact) against scikit-learn's KMeans and
MiniBatchKMeans on the same features: clustering seconds (second call, compiled), the
packing seconds (interpolation and Eq. 4 counts, second call) and the median PSNR over
--tfs random TFs. Writes results/kmeans_iters_<volume>_<size>.json (partial results as
each row arrives).

  .venv/bin/python experiments/kmeans_iters.py [--volumes scene:tooth,...] [--size 256]
      [--iters 0,1,2,5,100] [--seed-batches 1,16,32,64] [--candidates 0,16,32]
      [--no-sklearn] [--add]
  .venv/bin/python experiments/kmeans_iters.py --report [results/kmeans_iters_*.json]

Logic lives in pixorjax (baselines, cluster, kmeans); this file orchestrates.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

from pixorjax.cluster import algorithm1, interpolation
from pixorjax.cluster import clustering as cluster_clustering
from pixorjax.renderer.samples import foreground, make_sample_fn

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

import cluster_eval as ce  # noqa: E402

import pixorjax as pj  # noqa: E402
from pixorjax.eval.timing import machine_info  # noqa: E402
from pixorjax.methods import baselines  # noqa: E402
from pixorjax.renderer.exact import cached_fn  # noqa: E402


def pack(fg, feats, clustering, edges, max_samples, candidates):
    interp = interpolation.interpolation(feats, clustering, neighbours=4, ridge=interpolation.RIDGE,
                                   candidates=candidates)
    return algorithm1.cluster_view(fg, clustering, edges, max_samples, alpha_bins=8,
                                interp=interp)


def score(view, tfs, refs):
    render = cached_fn(algorithm1.make_cluster_render_fns, algorithm1.ClusterRenderConfig())[0]
    h, w = refs[0].shape[:2]
    return [pj.psnr(r, np.asarray(render(view, tf)).reshape(h, w, 4))
            for tf, r in zip(tfs, refs, strict=True)]


def run(name, args, log) -> dict:
    vol = pj.load_volume(ce._spec(name))
    pal = pj.default_palette(vol)
    cam = pj.Camera.orbit(30.0, 20.0, 3.5, size=(args.size, args.size))
    fg = foreground(make_sample_fn(pj.RenderConfig())(vol, cam, pal.edges), pal.edges)
    feats = baselines.probe_features(fg, baselines.probe_tfs(jax.random.key(1), pal, 8))
    k = cluster_clustering.num_clusters_for(int(fg.values.shape[0]), 0.085)
    tfs = [pj.random_tf(kk, pal) for kk in jax.random.split(jax.random.key(7), args.tfs)]
    refs = [np.asarray(pj.render(vol, cam, tf)) for tf in tfs]
    runs = ([("jax", it, b, m) for m in args.candidates for b in args.seed_batches
             for it in args.iters]
            + [("kmeans", None, 1, 0), ("minibatch", None, 1, 0)][:None if args.sklearn else 0])
    out = {"volume": vol.name, "size": args.size, "rays": int(fg.values.shape[0]), "k": k,
           "machine": machine_info(), "rows": {}}
    path = ce.RESULTS / f"kmeans_iters_{ce._stem(name)}_{args.size}.json"
    if args.add and path.exists():  # the same view and TFs: earlier rows kept
        old = json.loads(path.read_text())
        if (old["rays"], old["k"]) != (out["rays"], out["k"]):
            raise SystemExit(f"error: --add: {path} holds another view ({old['rays']} rays)")
        out["rows"] = old["rows"]
    for method, it, b, m in runs:
        km = cluster_clustering.KMeansSettings(
            method, **({"max_iter": it, "seed_batch": b, "candidates": m}
                       if method == "jax" else {}))
        fit = functools.partial(cluster_clustering.cluster_rays, feats, k, km, seed=0)
        if method == "jax":
            fit()  # compiled (scikit-learn's compile nothing: one call)
        t0 = time.perf_counter()
        c = fit()
        dt = time.perf_counter() - t0
        packed = functools.partial(pack, fg, feats, c, pal.edges, vol.max_samples(1.0), m)
        packed()
        t0 = time.perf_counter()
        view = packed()
        dp = time.perf_counter() - t0
        p = score(view, tfs, refs)
        label = (f"jax, <= {it} iterations" + (f", seeding {b} per round" if b > 1 else "")
                 + (f", {m} candidates" if m else "") if method == "jax" else method)
        out["rows"][label] = {"seconds": dt, "pack_seconds": dp, "psnr": p,
                              "clusters": c.num_clusters, "max_iter": it, "seed_batch": b,
                              "candidates": m}
        log(f"  {label:40s} {dt:6.2f} s + pack {dp:5.2f} s, PSNR median "
            f"{np.median(p):.2f} dB")
        ce._write(path, out)
    return out


def report(paths) -> str:
    """The README table of the results JSON given: per row, seconds and median PSNR per
    volume, and the difference to scikit-learn's KMeans."""
    reps = [json.loads(Path(p).read_text()) for p in paths]
    head = "| k-means | " + " | ".join(
        f"{Path(r['volume']).name} {r['size']}: s + pack s, dB (vs KMeans)" for r in reps) + " |"
    lines = [head, "|---" * (len(reps) + 1) + "|"]
    for label in reps[0]["rows"]:
        cells = []
        for r in reps:
            row, ref = r["rows"].get(label), r["rows"].get("kmeans")
            if row is None:
                cells.append("")
                continue
            p = np.median(row["psnr"])
            vs = "" if ref is None else f" ({p - np.median(ref['psnr']):+.2f})"
            pk = f" + {row['pack_seconds']:.2f}" if "pack_seconds" in row else ""
            cells.append(f"{row['seconds']:.2f}{pk}, {p:.2f}{vs}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--volumes", default="scene:tooth,volpack_brainsmall_128x128x84_uint8.raw")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--tfs", type=int, default=10)
    ap.add_argument("--iters", default="2,5,10,20,100")
    ce.add_report_option(ap)
    ap.add_argument("--seed-batches", default="1",
                    help="k-means++ centres per seeding round, comma-separated powers of 2")
    ap.add_argument("--candidates", default="0",
                    help="centres searched per row after the seeding, comma-separated (0: all)")
    ap.add_argument("--add", action="store_true",
                    help="add the rows to the volume's results JSON instead of replacing it")
    ap.add_argument("--no-sklearn", dest="sklearn", action="store_false",
                    help="leave out scikit-learn's KMeans and MiniBatchKMeans")
    ce.add_root_options(ap)
    args = ap.parse_args(argv)
    ce.apply_root_options(args)
    if args.report is not None:
        print(report(args.report or sorted(ce.RESULTS.glob("kmeans_iters_*.json"))))
        return
    args.iters = ce.int_list(ap, "--iters", args.iters, 0)
    args.seed_batches = ce.int_list(ap, "--seed-batches", args.seed_batches, 1)
    args.candidates = ce.int_list(ap, "--candidates", args.candidates, 0)
    if any(b & (b - 1) for b in args.seed_batches):
        ap.error(f"--seed-batches: powers of 2, got {args.seed_batches}")
    log = functools.partial(print, flush=True)
    for name in args.volumes.split(","):
        log(f"== {name}")
        run(name, args, log)


if __name__ == "__main__":
    main()
