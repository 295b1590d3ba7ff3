"""Timing and machine description shared by the benchmark and experiment scripts."""

from __future__ import annotations

import contextlib
import os
import platform
import resource
import statistics
import time

import jax

from pixorjax.core import tf as _tf


def machine_info() -> dict:
    """Where a measurement ran: CPU model, core count, OS, Python, jax and device."""
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "device": str(jax.devices()[0]),
    }


def peak_rss_mb() -> float:
    """Peak resident memory of this process, in MiB: since the last
    :func:`reset_peak_rss` where Linux allows one (``VmHWM``), else since it started."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def reset_peak_rss() -> bool:
    """Start :func:`peak_rss_mb` again from the current resident memory (Linux: writing
    5 to ``/proc/self/clear_refs``); False where the system offers no reset."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def timed(fn, *args):
    """Call ``fn`` and wait for its result: (result, seconds)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0


def time_round_robin(calls: dict, *, repeats: int = 5, warmup: int = 1) -> dict:
    """Median wall time of each call in ``calls`` (name -> (fn, args)), seconds.

    After ``warmup`` calls of each, the calls are timed in ``repeats`` rounds of one
    call each, in turn, so that a burst of load on the machine hits every method alike
    and the ratios between them stay meaningful.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    for fn, args in calls.values():
        for _ in range(warmup):
            timed(fn, *args)
    times = {name: [] for name in calls}
    for _ in range(repeats):
        for name, (fn, args) in calls.items():
            times[name].append(timed(fn, *args)[1])
    return {name: statistics.median(t) for name, t in times.items()}


def compile_timed(jitted, *args):
    """Ahead-of-time compile ``jitted`` for ``args``: (executable, seconds)."""
    t0 = time.perf_counter()
    exe = jitted.lower(*args).compile()
    return exe, time.perf_counter() - t0


def median_time(fn, *args, repeats: int) -> float:
    """Median wall time of ``repeats`` calls of ``fn(*args)``, seconds."""
    return statistics.median(timed(fn, *args)[1] for _ in range(repeats))


def time_call(fn, *args, repeats: int = 5, warmup: int = 1) -> dict:
    """Median and min wall time of ``fn(*args)`` after ``warmup`` calls, seconds."""
    for _ in range(warmup):
        timed(fn, *args)
    times = [timed(fn, *args)[1] for _ in range(repeats)]
    return {"median_s": statistics.median(times), "min_s": min(times), "repeats": repeats}


OPACITY_FORMS = {"lookup": 0, "ramps": 1 << 30}  # RAMP_MAX_CONTROL for each form


@contextlib.contextmanager
def opacity_form(form: str):
    """While tracing inside this block, every classification uses ``form`` ("lookup":
    the control points of the value's segment; "ramps": the sum of clipped ramps;
    :func:`pixorjax.core.tf._opacity`), whatever K: for benchmarks that time both. A jitted
    function keeps the form it was first traced with, so call it once inside."""
    if form not in OPACITY_FORMS:
        raise ValueError(f"form must be one of {sorted(OPACITY_FORMS)}, got {form!r}")
    keep = _tf.RAMP_MAX_CONTROL
    _tf.RAMP_MAX_CONTROL = OPACITY_FORMS[form]
    try:
        yield
    finally:
        _tf.RAMP_MAX_CONTROL = keep
