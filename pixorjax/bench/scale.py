"""How the exact renderer scales with the volume and the devices: one volume loaded and
rendered in this process, on one device or over a mesh, with its time and peak memory.

:func:`measure_render` is one point of ``experiments/bench_scale.py``, which runs each
point in a fresh process (so that its peak RSS is its own, and so that the number of
simulated devices can be set before jax starts).

Applications layer.
"""

from __future__ import annotations

import time

import jax
import numpy as np

from pixorjax.core.camera import Camera
from pixorjax.core.tf import default_palette
from pixorjax.core.tf_families import random_tf
from pixorjax.eval.timing import peak_rss_mb, reset_peak_rss
from pixorjax.io.readers import load_volume
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.exact import make_render_fn
from pixorjax.renderer.mesh import device_mesh
from pixorjax.renderer.sharded import (
    make_bricked_render_fn,
    make_sharded_render_fn,
    shard_volume,
)
from pixorjax.renderer.skipping import make_space_grid_fn

MODES = ("single", "sharded", "bricked")


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = np.asarray(fn(*args))  # waits for the device, brings the image to the host
    return out, time.perf_counter() - t0


def measure_render(spec: str, size: int, *, mode: str = "single", devices: int | None = None,
                   repeats: int = 2, reference: bool = False) -> dict:
    """Load ``spec`` and render it at size x size (the benchmark camera: azimuth 30,
    elevation 20, distance 4, fov 35; TF ``random_tf(key(0), default_palette,
    alpha_max=0.3)``).

    Args:
      spec: a volume file or ``scene:NAME?resolution=R``.
      size: image side in pixels.
      mode: "single" (one device), "sharded" (rays over the mesh) or "bricked" (the
        volume split along z over the mesh).
      devices: mesh size (default every device); "single" uses one.
      repeats: timed renders after the first (which compiles); ``render_s`` is their min.
      reference: also render on one device and report ``max_abs_diff`` against it.

    Returns:
      JSON-ready dict: volume, volume_shape, volume_dtype (as stored), volume_bytes,
      load_s, first_s (compile + render), render_s, the process's peak RSS while loading
      (peak_rss_load_bytes), while rendering (peak_rss_render_bytes; the reference
      render left out) and their max (peak_rss_bytes), devices, mode, mean_alpha, and
      max_abs_diff with ``reference``.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    reset_peak_rss()
    t0 = time.perf_counter()
    volume = load_volume(spec)
    jax.block_until_ready(volume.data)
    load_s = time.perf_counter() - t0
    load_rss = peak_rss_mb()
    palette = default_palette(volume)
    tf = random_tf(jax.random.key(0), palette, alpha_max=0.3)
    cam = Camera.orbit(30.0, 20.0, 4.0, size=(size, size), fov=35.0)
    cfg = RenderConfig()
    n = 1 if mode == "single" else (devices or jax.device_count())
    mesh = device_mesh(jax.devices()[:n])
    if mode == "single":
        # the grid, built once per volume by its owner
        fn, args = make_render_fn(cfg), (volume, cam, tf,
                                         make_space_grid_fn(cfg)(volume, tf.edges[0]))
    elif mode == "sharded":
        fn, args = make_sharded_render_fn(cfg, mesh), (volume, cam, tf)
    else:
        fn, args = make_bricked_render_fn(cfg, mesh), (shard_volume(volume, mesh), cam, tf)
    reset_peak_rss()  # from here: the peak while rendering (the volume resident)
    image, first_s = _timed(fn, *args)
    render_s = min(_timed(fn, *args)[1] for _ in range(max(1, repeats)))
    render_rss = peak_rss_mb()
    out = {"volume": volume.name, "volume_shape": [int(s) for s in volume.data.shape],
           "volume_dtype": str(volume.data.dtype),
           "volume_bytes": int(np.prod(volume.data.shape)) * volume.data.dtype.itemsize,
           "size": size, "mode": mode, "devices": n, "load_s": load_s, "first_s": first_s,
           "render_s": render_s, "mean_alpha": float(image[..., 3].mean()),
           "peak_rss_load_bytes": int(load_rss * 2**20)}
    if reference:
        ref = np.asarray(make_render_fn(cfg)(volume, cam, tf))
        out["max_abs_diff"] = float(np.abs(image - ref).max())
    out["peak_rss_render_bytes"] = int(render_rss * 2**20)
    out["peak_rss_bytes"] = int(max(load_rss, render_rss) * 2**20)
    return out
