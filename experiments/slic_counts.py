"""Why masked SLIC casts fewer rays than its budget: on the view and
image the SLIC baseline of cluster_eval.py segments (same camera, palette and initial TF),
the superpixel count scikit-image's masked SLIC makes for a sweep of requests, with the
minimum piece size its connectivity step keeps (int(0.5 * foreground pixels /
request)), and what ``baselines.slic_clustering`` makes at the budget (its search, then
the top-up of splits). Writes results/cluster/slic_counts_<size>.json.

  .venv/bin/python experiments/slic_counts.py [--volumes scene:tooth,...] [--size 256]
  .venv/bin/python experiments/slic_counts.py --report

Logic lives in pixorjax (baselines, classifiers); this file only orchestrates.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from pixorjax.cluster import clustering as cluster
from pixorjax.renderer.samples import foreground, make_sample_fn

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

import cluster_eval as ce  # noqa: E402

import pixorjax as pj  # noqa: E402
from pixorjax import methods as classifiers  # noqa: E402
from pixorjax.eval.timing import machine_info  # noqa: E402
from pixorjax.methods import baselines  # noqa: E402


def slic_view(name: str, size: int, seed: int = 0):
    """(volume name, RGB image SLIC segments [H, W, 3], foreground rays) of cluster_eval's
    view: azimuth 30, elevation 20, distance 3.5, step 1, the volume's default palette,
    the initial TF from ``view_keys(seed)["init"]`` (the Slic classifier's)."""
    vol = pj.load_volume(ce._spec(name))
    pal = pj.default_palette(vol)
    cam = pj.Camera.orbit(30.0, 20.0, 3.5, size=(size, size))
    fg = foreground(make_sample_fn(pj.RenderConfig())(vol, cam, pal.edges), pal.edges)
    tf = pj.random_tf(classifiers.view_keys(seed)[1]["init"], pal, alpha_max=1.0)
    return vol.name, np.asarray(pj.render(vol, cam, tf))[..., :3], fg


def run(name: str, args) -> dict:
    from skimage.segmentation import slic

    vol, img, fg = slic_view(name, args.size)
    index = np.asarray(fg.index)
    mask = np.zeros(args.size * args.size, bool)
    mask[index] = True
    mask = mask.reshape(args.size, args.size)
    budget = cluster.num_clusters_for(index.size, args.ratio)
    rows = []
    for req in np.unique(np.geomspace(budget / 4, budget * 4, args.points).astype(int)):
        seg = slic(img.astype(np.float64), n_segments=int(req), compactness=1.0, mask=mask,
                   start_label=1, channel_axis=-1)
        rows.append({"request": int(req), "min_piece": int(0.5 * index.size / req),
                     "superpixels": int(np.unique(seg[mask & (seg > 0)]).size)})
        print(f"  {name}: request {req}: {rows[-1]}", flush=True)
    info = {}
    c = baselines.slic_clustering(img, fg, budget, info=info)
    return {"volume": vol, "foreground": int(index.size), "budget": budget,
            "sweep": rows, "slic_clustering": {**info, "clusters": c.num_clusters}}


def markdown(report: dict) -> str:
    lines = ["| volume | budget | superpixels over the requests (request (smallest piece "
             "kept, pixels): count) | search: best count | top-up splits | clusters |",
             "|---|---|---|---|---|---|"]
    for v in report["volumes"]:
        steps = ", ".join(f"{r['request']} ({r['min_piece']}): {r['superpixels']}"
                          for r in v["sweep"])
        s = v["slic_clustering"]
        lines.append(f"| {Path(v['volume']).name} | {v['budget']} | {steps} | "
                     f"{s['slic_superpixels']} | {s['split']} | {s['clusters']} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--volumes", default="scene:tooth,scene:vertebra")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--ratio", type=float, default=0.085)
    ap.add_argument("--points", type=int, default=9, help="requests from budget/4 to 4x")
    ap.add_argument("--report", action="store_true", help="print the table and exit")
    ce.add_root_options(ap)
    args = ap.parse_args(argv)
    ce.apply_root_options(args)
    path = ce.RESULTS / "cluster" / f"slic_counts_{args.size}.json"
    if args.report:
        print(markdown(json.loads(path.read_text())))
        return
    report = {"machine": machine_info(), "ratio": args.ratio, "volumes": []}
    for name in (v for v in args.volumes.split(",") if v):
        report["volumes"].append(run(name, args))
        ce._write(path, report)
    print(markdown(report))


if __name__ == "__main__":
    main()
