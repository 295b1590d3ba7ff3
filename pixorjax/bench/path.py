"""A camera path timed end to end: what a user pays who moves the camera along
a path and changes the TF ``n`` times at each view, against rendering every frame with the
exact DVR.

At each view the :class:`~pixorjax.apps.viewer.Viewer` moves (the exact image of the
first TF at once, the setup behind it), then re-renders
the TFs one by one; the exact renderer renders the same frames, round-robin with it (view
by view). The path with ``n`` changes per view is the prefix of the longest one, so one
pass gives every ``n`` of ``changes``: each total is a sum of measured times of the frames
it holds.

Applications layer.
"""

from __future__ import annotations

import time

import numpy as np

from pixorjax.apps.viewer import Viewer
from pixorjax.core.image import psnr


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = np.asarray(fn(*args))  # np.asarray waits for the device
    return out, time.perf_counter() - t0


def camera_path(viewer: Viewer, cameras, tfs, changes=(1, 10, 50), *, log=None,
                peer=None) -> dict:
    """Time ``viewer`` along ``cameras`` with ``max(changes)`` TF changes per view.

    Args:
      viewer: a fresh viewer (nothing cached) of the volume; its renderers should be
        compiled already (render one frame of another camera first).
      cameras: the path, a list of :class:`~pixorjax.core.camera.Camera`.
      tfs: the TFs, used in turn (frame j of every view takes ``tfs[j % len(tfs)]``).
      changes: the numbers of TF changes per view to report.
      log: optional ``log(line)`` after each view.
      peer: optional established renderer of the same frames, timed in the same round
        (:class:`~pixorjax.bench.vtk_peer.VTKRayCaster`: ``set_camera``, ``set_tf``, then
        ``render`` is timed).

    Returns:
      dict: ``views`` (per view: setup_s, its steps setup_steps_s (sampling, features,
      clustering, packing), render_s and exact_s lists (and peer_s with ``peer``), psnr
      list; first_image_s: the exact image of :meth:`Viewer.move`, the setup behind it)
      and ``paths`` {n: viewer_s, exact_s, speedup, mean_psnr, min_psnr, setup_s (from the
      move to the setup finished), first_image_s and first_image_frames (the first image
      after a move, in seconds and in exact frames of the view), fast_image_s (setup +
      first re-render: what a move costs before the first fast frame), setup_frames
      (the setup in exact frames); with ``peer`` also peer_s and speedup_vs_peer}.
    """
    changes = tuple(sorted({int(n) for n in changes}))
    if not cameras or not tfs or changes[0] < 1:
        raise ValueError("cameras and tfs must be non-empty and changes >= 1")
    n_max, views = changes[-1], []
    for i, cam in enumerate(cameras):
        t0 = time.perf_counter()
        viewer.move(cam, tfs[0])  # the exact image first, the setup behind it
        first = time.perf_counter() - t0
        steps = dict(viewer.current.setup_s)  # (waits for the setup)
        rec = {"setup_s": time.perf_counter() - t0, "first_image_s": first, "render_s": [],
               "exact_s": [], "psnr": [], "setup_steps_s": steps}
        if peer is not None:
            peer.set_camera(cam)
            rec["peer_s"] = []
        for j in range(n_max):
            tf = tfs[j % len(tfs)]
            img, dt = _timed(viewer.render, tf)
            ref, de = _timed(viewer.exact, tf)
            rec["render_s"].append(dt)
            rec["exact_s"].append(de)
            rec["psnr"].append(psnr(ref, img))
            if peer is not None:
                peer.set_tf(tf)
                t0 = time.perf_counter()
                peer.render()
                rec["peer_s"].append(time.perf_counter() - t0)
        views.append(rec)
        if log is not None:
            log(f"  view {i + 1}/{len(cameras)}: setup {rec['setup_s']:.2f} s, render "
                f"{1e3 * np.median(rec['render_s']):.1f} ms, exact "
                f"{1e3 * np.median(rec['exact_s']):.1f} ms, PSNR {np.mean(rec['psnr']):.2f} dB")
    return {"views": views, "paths": {n: path_totals(views, n) for n in changes}}


def path_totals(views: list, n: int) -> dict:
    """The totals of the path with the first ``n`` TF changes of every view."""
    setup = sum(v["setup_s"] for v in views)
    ours = setup + sum(sum(v["render_s"][:n]) for v in views)
    exact = sum(sum(v["exact_s"][:n]) for v in views)
    p = [x for v in views for x in v["psnr"][:n]]
    fast = [v["setup_s"] + v["render_s"][0] for v in views]
    first = [v.get("first_image_s", f) for v, f in zip(views, fast, strict=True)]
    out = {"viewer_s": ours, "exact_s": exact, "speedup": exact / ours, "setup_s": setup,
           "first_image_s": float(np.mean(first)), "fast_image_s": float(np.mean(fast)),
           "first_image_frames": float(np.mean([f / v["exact_s"][0]
                                                for v, f in zip(views, first, strict=True)])),
           "setup_frames": float(np.mean([v["setup_s"] / np.median(v["exact_s"])
                                          for v in views])),
           "mean_psnr": float(np.mean(p)), "min_psnr": float(np.min(p))}
    if all("peer_s" in v for v in views):
        out["peer_s"] = sum(sum(v["peer_s"][:n]) for v in views)
        out["speedup_vs_peer"] = out["peer_s"] / ours
    return out
