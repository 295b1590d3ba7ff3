"""Our renderer against the CPU ray caster a Python user already has, on the
same image. For each volume and size, in one run, round-robin: our exact DVR, our DVR with
early ray termination at 1e-2, the exact DVR before Chebyshev leaps and tiles, the exact
DVR and the cluster re-render classifying by the TF's segment lookup (before the ramps
of ``pixorjax.core.tf._opacity_ramps``: ``exact_lookup``, ``cluster_lookup``), our
cluster re-render (Algorithm 1 at 8.5%, the Viewer's settings, `probe` features), and
VTK's vtkFixedPointVolumeRayCastMapper with the same TF (tabulated at 4096 values),
camera and sample distance (pixorjax.bench.vtk_peer). The PSNR between our exact image
and VTK's is the check that both render the same thing.
Writes results/bench_vtk.json (a list `runs`, one entry per volume and size).

  pip install -e '.[bench]'     # VTK
  .venv/bin/python experiments/bench_vtk.py [--volumes A,B] [--sizes 256,512]
  .venv/bin/python experiments/bench_vtk.py --report [results/bench_vtk.json]

Logic lives in pixorjax (apps.vtk_peer, apps.viewer, renderer, bench); this file
orchestrates.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import multiprocessing
import sys
from pathlib import Path

import jax
import numpy as np

from pixorjax.cluster import algorithm1 as cluster

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

import cluster_eval as ce  # noqa: E402

import pixorjax as pj  # noqa: E402
from pixorjax.bench import vtk_peer  # noqa: E402
from pixorjax.eval import timing as bench  # noqa: E402
from pixorjax.eval.timing import machine_info, peak_rss_mb, reset_peak_rss, time_round_robin  # noqa: E402,E501
from pixorjax.renderer.exact import cached_fn, view_geometry  # noqa: E402
from pixorjax.renderer.skipping import make_space_grid_fn  # noqa: E402

VOLUMES = "vispy_mri_head_256x256x256_uint8.raw,volpack_brainsmall_128x128x84_uint8.raw"
CAMERA = {"azimuth": 30.0, "elevation": 20.0, "distance": 4.0, "fov": 35.0}  # bench_scale's
EARLY_STOP = 1e-2


def peak_of(fn, *args) -> float:
    """MiB, the process's peak resident memory during one call of ``fn`` (what it holds
    already plus what the call adds)."""
    reset_peak_rss()
    jax.block_until_ready(fn(*args))
    return peak_rss_mb()


def run(name: str, size: int, args, log) -> dict:
    reset_peak_rss()
    vol = pj.load_volume(ce._spec(name))
    pal = pj.default_palette(vol)
    tf = pj.random_tf(jax.random.key(0), pal, alpha_max=0.3)
    cam = pj.Camera.orbit(size=(size, size), **CAMERA)
    exact = cached_fn(pj.make_render_fn, pj.RenderConfig())
    ert = cached_fn(pj.make_render_fn, pj.RenderConfig(early_stop=EARLY_STOP))
    # the empty-space grid, built once per volume (as VTK builds its space-leaping tables)
    occ = make_space_grid_fn(pj.RenderConfig())(vol, tf.edges[0])
    viewer = pj.Viewer(vol, palette=pal, method="probe",
                       settings=pj.ClusterSettings.interactive(distance=CAMERA["distance"]))
    viewer.view(cam)
    peer = vtk_peer.VTKRayCaster(vol, (size, size), threads=args.vtk_threads)
    peer.set_tf(tf)
    peer.set_camera(cam)
    # exact_before: the exact DVR as it was before Chebyshev leaps and tiles (fixed-stride
    # probes of the occupancy grid, every ray sorted on its own, chunks of 8192 rays)
    before_cfg = pj.RenderConfig(space="probe", tile=1, chunk=8192)
    before = cached_fn(pj.make_render_fn, before_cfg)
    occ_before = make_space_grid_fn(before_cfg)(vol, tf.edges[0])
    # *_lookup: the same, classifying by the segment lookup of the TF (before the ramps)
    with bench.opacity_form("lookup"):
        exact_lookup = pj.make_render_fn(pj.RenderConfig())
        exact_lookup(vol, cam, tf, occ)
        render_lookup = cluster.make_cluster_render_fns(
            cluster.ClusterRenderConfig(render=viewer.current.render_config))[0]
        lookup_view = dataclasses.replace(viewer.current, _render=render_lookup)
        lookup_view.image(tf)
    calls = {"exact": (exact, (vol, cam, tf, occ)), "ert": (ert, (vol, cam, tf, occ)),
             "cluster": (viewer.render, (tf,)), "vtk": (peer.render, ()),
             "exact_before": (before, (vol, cam, tf, occ_before)),
             "exact_lookup": (exact_lookup, (vol, cam, tf, occ)),
             "cluster_lookup": (lookup_view.image, (tf,))}
    rounds = [time_round_robin(calls, repeats=args.repeats) for _ in range(args.rounds)]
    peaks = {"run": peak_rss_mb()}  # so far: loading, setups, VTK's copy, compiles, timing
    peaks.update({k: peak_of(fn, *a) for k, (fn, a) in calls.items()})
    ours = np.asarray(exact(vol, cam, tf, occ))
    in_chord = view_geometry(vol, cam, pj.RenderConfig())[1].n_valid.sum()
    peer.render()
    theirs = peer.image()
    out = {"volume": vol.name, "size": size, "rays_cast_cluster": viewer.current.num_clusters,
           "volume_dtype": str(vol.data.dtype), "volume_mb": vol.data.nbytes / 2**20,
           "in_chord_samples": int(in_chord),
           **{f"{k}_s": float(np.median([r[k] for r in rounds])) for k in calls},
           "rounds": rounds,
           "psnr_vs_vtk": pj.psnr(ours[..., :3], theirs),
           "psnr_ert_vs_exact": pj.psnr(ours, np.asarray(ert(vol, cam, tf, occ))),
           "msamples_per_s_in_chord": float(in_chord) / float(np.median(
               [r["exact"] for r in rounds])) / 1e6,
           "mean_alpha": float(ours[..., 3].mean()),
           # the rays early termination can shorten: transmittance below EARLY_STOP
           "share_of_rays_reaching_ert": float((ours[..., 3] > 1.0 - EARLY_STOP).mean()),
           "peak_rss_mb": peaks["run"],
           "peak_rss_mb_by_method": peaks}
    log(f"  {Path(vol.name).name} {size}: exact {out['exact_s']:.3f} s, ERT {out['ert_s']:.3f}"
        f" s, cluster {out['cluster_s']:.4f} s, VTK {out['vtk_s']:.3f} s; "
        f"PSNR vs VTK {out['psnr_vs_vtk']:.1f} dB")
    return out


def _cell(d: dict, key: str, fmt: str) -> str:
    return format(d[key], fmt) if key in d else ""


def report(path: Path) -> str:
    rep = json.loads(Path(path).read_text())
    lines = ["| volume | size | exact DVR (s) | exact DVR before leaps (s) | exact DVR, segment"
             " lookup (s) | with ERT 1e-2 (s) | cluster re-render (s) | cluster, segment lookup"
             " (s) | VTK (s) | exact / VTK | ERT / VTK | VTK / cluster |"
             " in-chord Msamples/s | PSNR ours vs VTK (dB) | peak RSS: run, exact, VTK (MiB) |",
             "|---" * 15 + "|"]
    for r in rep["runs"]:
        if "error" in r:
            lines.append(f"| {r['volume']} | {r['size']} | {r['error']} |")
            continue
        peak = r.get("peak_rss_mb_by_method", {})
        lines.append(f"| {Path(r['volume']).name} | {r['size']} | {r['exact_s']:.3f} | "
                     f"{_cell(r, 'exact_before_s', '.3f')} | "
                     f"{_cell(r, 'exact_lookup_s', '.3f')} | "
                     f"{r['ert_s']:.3f} | {r['cluster_s']:.4f} | "
                     f"{_cell(r, 'cluster_lookup_s', '.4f')} | {r['vtk_s']:.3f} | "
                     f"{r['exact_s'] / r['vtk_s']:.2f} | {r['ert_s'] / r['vtk_s']:.2f} | "
                     f"{r['vtk_s'] / r['cluster_s']:.1f} | "
                     f"{_cell(r, 'msamples_per_s_in_chord', '.0f')} | {r['psnr_vs_vtk']:.1f} | "
                     + ", ".join(_cell(peak, k, ".0f") for k in ("run", "exact", "vtk")) + " |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--volumes", default=VOLUMES)
    ap.add_argument("--sizes", default="256,512")
    ap.add_argument("--rounds", type=int, default=3, help="round-robin rounds (default 3)")
    ap.add_argument("--repeats", type=int, default=5, help="frames per method per round")
    ap.add_argument("--vtk-threads", type=int, default=None,
                    help="VTK's worker threads (default: VTK's, every core it may use)")
    ce.add_report_option(ap)
    ce.add_root_options(ap)
    args = ap.parse_args(argv)
    ce.apply_root_options(args)
    path = ce.RESULTS / "bench_vtk.json"
    if args.report is not None:
        print(report(Path(args.report[0]) if args.report else path))
        return
    sizes = ce.int_list(ap, "--sizes", args.sizes, 1)
    if args.rounds < 1 or args.repeats < 1:
        ap.error("--rounds and --repeats must be >= 1")
    try:
        vtk_peer.require_vtk()
    except ImportError as err:
        ap.exit(2, f"error: {err}\n")
    log = functools.partial(print, flush=True)
    out = {"machine": machine_info(), "camera": CAMERA, "early_stop": EARLY_STOP,
           "tf": "random_tf(key(0), default_palette, alpha_max=0.3)", "runs": []}
    # each case in a fresh process: in one process the MRI head's re-render at 512x512
    # took 82 ms after the 256x256 case against 33 to 40 ms on its own (runs 2 and 3)
    spawn = multiprocessing.get_context("spawn")
    for name in (v for v in args.volumes.split(",") if v):
        for size in sizes:
            try:
                with spawn.Pool(1) as pool:
                    out["runs"].append(pool.apply(_case, (name, size, args)))
            except Exception as err:  # recorded, not fatal
                out["runs"].append({"volume": name, "size": size,
                                    "error": f"{type(err).__name__}: {err}"})
                log(f"  {name} {size}: failed: {out['runs'][-1]['error']}")
            ce._write(path, out)


def _case(name: str, size: int, args) -> dict:
    ce.apply_root_options(args)  # (the child's module state)
    return run(name, size, args, functools.partial(print, flush=True))


if __name__ == "__main__":
    main()
