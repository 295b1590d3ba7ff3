"""What a user waits for in a fresh Python process: the first exact frame, the first
camera's setup (sampling, features, clustering) and its first fast re-render, with
JAX's persistent compilation cache off, empty, and filled by an earlier process
(:mod:`pixorjax.renderer.compile_cache`), against the same steps warm (a second camera
in the same process, everything compiled).

:func:`measure` runs in the child process (:func:`run_child` starts it, with the cache
folder in its environment) and prints one JSON line; every time is also given in exact
frames (the warm exact frame of the same camera).

Benchmarks layer.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import jax
import numpy as np

MODES = ("off", "empty", "filled")  # the cache of the child process
CAMERAS = ("first", "second", "third")


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = np.asarray(fn(*args))  # waits for the device
    return out, time.perf_counter() - t0


def measure(volume: str, size: int, method: str, t_start: float) -> dict:
    """One fresh process's times (seconds and exact frames): ``import_s`` (from
    ``t_start``, the process's clock when it began, through importing pixorjax and
    loading the volume), then for each of three cameras of one orbit (a new view may
    still compile for its own shape buckets; by the third, those of nearby views are):
    ``first_image_s`` (:meth:`~pixorjax.apps.viewer.Viewer.move`'s exact image),
    ``setup_s`` (from the move to the setup finished), ``exact_s`` (an exact frame of the
    camera after it) and ``render_s`` (its first re-render)."""
    import pixorjax as pj  # noqa: PLC0415
    from pixorjax.renderer.compile_cache import in_use  # noqa: PLC0415

    vol = pj.load_volume(volume)
    viewer = pj.Viewer(vol, method=method)
    tf = pj.random_tf(jax.random.key(0), viewer.palette)
    cams = [pj.Camera.orbit(az, 20.0, 3.5, size=(size, size)) for az in (30.0, 75.0, 120.0)]
    out = {"import_s": time.perf_counter() - t_start,
           "compilation_cache": None if in_use() is None else str(in_use())}
    for name, cam in zip(CAMERAS, cams, strict=True):
        t0 = time.perf_counter()
        viewer.move(cam, tf)  # the exact image first; the setup behind it
        first = time.perf_counter() - t0
        viewer.current  # noqa: B018 (waits for the setup)
        setup = time.perf_counter() - t0
        _, exact = _timed(viewer.exact, tf)
        _, render = _timed(viewer.render, tf)
        out[name] = {"first_image_s": first, "setup_s": setup, "exact_s": exact,
                     "render_s": render}
    _, frame = _timed(viewer.exact, tf)  # warm, the last camera
    out["frame_s"] = frame
    for name in CAMERAS:
        out[name].update({k.replace("_s", "_frames"): v / frame
                          for k, v in list(out[name].items())})
    return out


def run_child(volume: str, size: int, method: str, cache_dir: str | None,
              timeout: float = 1800) -> dict:
    """:func:`measure` in a fresh process whose compilation cache is ``cache_dir`` (None:
    off); the child's result, or {"error": ...}."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["PIXORJAX_COMPILATION_CACHE"] = cache_dir if cache_dir is not None else "off"
    code = ("import time; t = time.perf_counter(); import json; "
            "from pixorjax.bench.cold_start import measure; "
            f"print(json.dumps(measure({volume!r}, {size}, {method!r}, t)))")
    try:
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                             text=True, timeout=timeout, check=True)
    except (subprocess.SubprocessError, OSError) as err:
        tail = getattr(err, "stderr", "") or ""
        return {"error": f"{type(err).__name__}: {tail.strip().splitlines()[-1:] or err}"}
    return json.loads(out.stdout.strip().splitlines()[-1])
