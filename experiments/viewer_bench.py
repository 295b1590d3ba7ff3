"""A camera path timed end to end. Along --views views of an orbit (45 degrees
apart, default VIEWS), the user
changes the TF n times per view (n in --changes); each method pays its per-view setup
(sampling, features, k-means, cluster view) and then re-renders, against the exact DVR of
every frame, round-robin per view (pixorjax.bench.path.camera_path). Writes
results/viewer/<volume>_<size>.json after each method (a failing method is recorded) and a
chart of total time against TF changes per view, one line per method.

  .venv/bin/python experiments/viewer_bench.py [--volumes scene:tooth,...] [--size 256]
      [--methods probe:minibatch,probe:interactive,metric:interactive]
      [--metric-runs experiments/runs/stress] [--views 8]
      (KMEANS: a k-means method or "interactive")

Logic lives in pixorjax (apps.viewer, apps.path); this file orchestrates.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import traceback
from pathlib import Path

import jax
import numpy as np

from pixorjax.cluster.clustering import KMEANS_CHOICES, KMeansSettings
from pixorjax.methods import base

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

import cluster_eval as ce  # noqa: E402

import pixorjax as pj  # noqa: E402
from pixorjax.bench.path import camera_path  # noqa: E402
from pixorjax.eval.timing import machine_info  # noqa: E402
from pixorjax.train import checkpoints  # noqa: E402

MAIN = {"alpha_bins": 8, "rgb_neighbours": 4, "rgb_regression": True}  # embedding_eval's
VIEWS = 8  # views along the orbit, 45 degrees apart, elevation 20
WARMUP_AZIMUTH = 5.0  # a view off the path that compiles every function first


def _models(name: str, volume, method: str, runs: Path) -> dict | None:
    if method != "metric":
        return None
    model, _, _, _ = checkpoints.load_metric_run(runs / f"{ce._stem(name)}_metric", volume)
    return {"metric": model}


def run_method(name, volume, palette, method, kmeans, args, log) -> dict:
    settings = pj.ClusterSettings.of(ratio=args.ratio, kmeans=KMeansSettings.named(kmeans),
                                     **MAIN)
    models = _models(name, volume, method, args.metric_runs)
    tfs = [pj.random_tf(k, palette) for k in jax.random.split(jax.random.key(args.seed), 20)]
    cam = functools.partial(pj.Camera.orbit, elevation=20.0, distance=3.5,
                            size=(args.size, args.size))
    warm = pj.Viewer(volume, models, palette=palette, method=method, settings=settings)
    warm.view(cam(WARMUP_AZIMUTH))
    np.asarray(warm.render(tfs[0]))
    np.asarray(warm.exact(tfs[0]))
    path = [cam(30.0 + 45.0 * i) for i in range(args.views)]
    peer = None
    if args.vtk:  # VTK's fixed-point ray caster on the same frames (pixorjax.bench.vtk_peer)
        from pixorjax.bench import vtk_peer

        peer = vtk_peer.VTKRayCaster(volume, (args.size, args.size))
        peer.set_camera(cam(WARMUP_AZIMUTH))
        peer.set_tf(tfs[0])
        peer.render()
    runs = []
    for i in range(args.passes):  # pass 1: every new shape bucket compiles on first use
        if i:
            log(f"  pass {i + 1}: the same path, a fresh viewer, everything compiled")
        viewer = pj.Viewer(volume, models, palette=palette, method=method, settings=settings)
        runs.append(camera_path(viewer, path, tfs, args.changes, log=log, peer=peer))
    out = runs[0]
    if len(runs) > 1:
        out["compiled"] = runs[-1]
    return out


def plot(rep: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    exact = None
    for label, r in rep["methods"].items():
        if "paths" not in r:
            continue
        ns = sorted(int(n) for n in r["paths"])
        ax.plot(ns, [r["paths"][str(n)]["viewer_s"] for n in ns], "o-",
                label=f"{label} ({np.mean([r['paths'][str(n)]['mean_psnr'] for n in ns]):.1f}"
                      " dB)")
        exact = [r["paths"][str(n)]["exact_s"] for n in ns], ns
    if exact:
        ax.plot(exact[1], exact[0], "k--", label="exact DVR of every frame")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("TF changes per view")
    ax.set_ylabel(f"total time of the {rep['views']}-view path (s)")
    ax.set_title(f"{Path(rep['volume']).name}, {rep['size']}x{rep['size']}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def parse(argv=None):
    ap = build_parser()
    args = ap.parse_args(argv)
    ce.apply_root_options(args)
    args.volumes = [v for v in args.volumes.split(",") if v]
    args.changes = tuple(int(n) for n in args.changes.split(",") if n)
    args.methods = [m for m in args.methods.split(",") if m]
    for spec in args.methods:  # refused before any work
        method, _, kmeans = spec.partition(":")
        choices = KMEANS_CHOICES
        if method not in base.names() or kmeans not in choices:
            ap.error(f"--methods: {spec!r} is not METHOD:KMEANS (methods: "
                     f"{', '.join(base.names())}; k-means: {', '.join(choices)})")
    if not args.changes or min(args.changes) < 1:
        ap.error("--changes: positive integers, comma-separated")
    return args


def main(argv=None) -> None:
    args = parse(argv)
    log = functools.partial(print, flush=True)
    for name in args.volumes:
        volume = pj.load_volume(ce._spec(name))
        palette = pj.default_palette(volume)
        out = ce.RESULTS / "viewer" / f"{ce._stem(name)}_{args.size}"
        rep = {"volume": volume.name, "size": args.size, "ratio": args.ratio, "views": args.views,
               "changes": list(args.changes), "settings": MAIN, "machine": machine_info(),
               "methods": {}}
        if args.merge and out.with_suffix(".json").is_file():  # rerun some methods only
            old = json.loads(out.with_suffix(".json").read_text())
            rep["methods"] = {k: v for k, v in old["methods"].items() if k not in args.methods}
        for spec in args.methods:
            method, kmeans = spec.split(":")
            log(f"== {name}: {method}, k-means {kmeans}")
            try:
                r = run_method(name, volume, palette, method, kmeans, args, log)
                for x in (r, r.get("compiled", {})):
                    if "paths" in x:
                        x["paths"] = {str(n): v for n, v in x["paths"].items()}
            except Exception as err:  # recorded, not fatal
                traceback.print_exc()
                r = {"error": f"{type(err).__name__}: {err}"}
            r["kmeans"] = {k: v for k, v in pj.ClusterSettings(
                kmeans=KMeansSettings.named(kmeans)).record().items()
                if k in ("kmeans", "kmeans_iter", "kmeans_seed_batch", "candidates")}
            rep["methods"][spec] = r
            ce._write(out.with_suffix(".json"), rep)
            for n, p in r.get("paths", {}).items():
                vs = (f", VTK {p['peer_s']:.1f} s ({p['speedup_vs_peer']:.2f}x)"
                      if "peer_s" in p else "")
                log(f"  {n} changes/view: {p['viewer_s']:.1f} s against {p['exact_s']:.1f} s "
                    f"exact ({p['speedup']:.2f}x){vs}, {p['mean_psnr']:.2f} dB mean")
        plot(rep, out.with_suffix(".png"))


def _row(volume: str, label: str, r: dict) -> str:
    setup = [v["setup_s"] for v in r["views"]]
    first = next(iter(r["paths"].values())).get("fast_image_s",
                                                  next(iter(r["paths"].values()))["first_image_s"])
    ren = np.median([x for v in r["views"] for x in v["render_s"][1:]] or [np.nan])
    ex = np.median([x for v in r["views"] for x in v["exact_s"]])
    cells = [f"{r['paths'][str(n)]['speedup']:.2f}x, {r['paths'][str(n)]['mean_psnr']:.2f} dB"
             if str(n) in r["paths"] else "" for n in (1, 10, 50)]
    return (f"| {volume} | {label} | {np.mean(setup):.2f} ({np.mean(setup) / ex:.0f}) | "
            f"{np.median(setup):.2f} ({np.median(setup) / ex:.0f}) | {first:.2f} | "
            f"{1e3 * ren:.1f} / {1e3 * ex:.1f} | " + " | ".join(cells) + " |")


def report(paths) -> str:
    """The README table of every results/viewer JSON given (a method's second pass, with
    everything compiled, on its own row)."""
    lines = ["| volume | method:k-means | setup per view, mean (exact frames) | median "
             "(frames) | first image after a move (s) | render / exact frame (ms) | "
             + " | ".join(f"{n} changes/view: speed-up, mean PSNR" for n in (1, 10, 50)) + " |",
             "|---" * 9 + "|"]
    for p in paths:
        rep = json.loads(Path(p).read_text())
        name = Path(rep["volume"]).name
        for label, r in rep["methods"].items():
            if "paths" not in r:
                lines.append(f"| {name} | {label} | {r.get('error')} |")
                continue
            lines.append(_row(name, label, r))
            if "compiled" in r:
                lines.append(_row(name, f"{label}, 2nd pass", r["compiled"]))
    return "\n".join(lines)


def setup_table(paths) -> str:
    """The README table of the per-view setup of each method's compiled pass (the first
    where there is one pass): median seconds and exact frames of the setup and of each
    step (sampling, features, k-means, packing)."""
    lines = ["| volume | size | method:k-means | clusters (median) | exact frame (ms) | setup: s "
             "(exact frames) | sampling | features | k-means | packing |", "|---" * 10 + "|"]
    for p in paths:
        rep = json.loads(Path(p).read_text())
        for label, r in rep["methods"].items():
            r = r.get("compiled", r)
            if "views" not in r:
                lines.append(f"| {Path(rep['volume']).name} | {rep['size']} | {label} | "
                             f"{r.get('error')} |")
                continue
            ex = float(np.median([x for v in r["views"] for x in v["exact_s"]]))
            steps = {}
            for v in r["views"]:
                for name, sec in v["setup_steps_s"].items():
                    kind = ("sample" if name == "sample" else "features" if name.endswith(
                        "_features") else "kmeans" if "_clustering_" in name else "pack")
                    steps.setdefault(kind, []).append(sec)
            k = [int(n.split("_clustering_k")[1]) for v in r["views"]
                 for n in v["setup_steps_s"] if "_clustering_k" in n]
            setup = float(np.median([v["setup_s"] for v in r["views"]]))
            cells = [f"{np.median(steps[s]) / ex:.1f}" if s in steps else ""
                     for s in ("sample", "features", "kmeans", "pack")]
            lines.append(f"| {Path(rep['volume']).name} | {rep['size']} | {label} | "
                         f"{int(np.median(k)) if k else ''} | {1e3 * ex:.1f} | {setup:.2f} "
                         f"({setup / ex:.1f}) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--volumes", default="scene:tooth,volpack_brainsmall_128x128x84_uint8.raw")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--views", type=int, default=VIEWS, choices=range(1, VIEWS + 1),
                    metavar="N", help=f"views of the path, 1 to {VIEWS} (default {VIEWS})")
    ap.add_argument("--ratio", type=float, default=0.085)
    ap.add_argument("--changes", default="1,10,50")
    ap.add_argument("--methods", default="probe:minibatch,probe:interactive,metric:interactive",
                    help="METHOD:KMEANS, comma-separated (KMEANS: kmeans, minibatch, jax, "
                         "interactive)")
    ap.add_argument("--metric-runs", type=Path, default=ROOT / "runs" / "stress",
                    help="run folders <volume>_metric of the learned embedding")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--vtk", action="store_true",
                    help="also time VTK's fixed-point ray caster on every frame (pip install "
                         "-e '.[bench]')")
    ap.add_argument("--merge", action="store_true",
                    help="keep the other methods of an existing JSON (rerun these only)")
    ap.add_argument("--passes", type=int, default=2, choices=(1, 2),
                    help="2: the path again with a fresh viewer once everything compiled")
    ap.add_argument("--report", nargs="*", default=None,
                    help="print the table of these JSON files and exit")
    ap.add_argument("--setup-table", action="store_true",
                    help="with --report: the per-view setup of the compiled pass only, with "
                         "its steps, in exact frames")
    ce.add_root_options(ap)
    return ap


if __name__ == "__main__":
    if "--report" in sys.argv:
        a = build_parser().parse_args()
        print(setup_table(a.report) if a.setup_table else report(a.report))
    else:
        main()
