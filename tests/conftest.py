"""Shared fixtures: one tiny procedural view for the clustering and baseline tests."""

from __future__ import annotations

import os
import shutil
import tempfile

# The tests run tiny programs, so XLA's LLVM optimisation costs far more than it saves:
# compile at -O0 unless XLA_FLAGS says otherwise (set before jax starts its backend).
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = " ".join(filter(None, [os.environ.get("XLA_FLAGS"),
                                                      "--xla_backend_optimization_level=0"]))

import jax  # noqa: E402
import pytest  # noqa: E402

import pixorjax as pj  # noqa: E402
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.exact import cached_fn
from pixorjax.renderer.samples import foreground, make_sample_fn


def pytest_configure(config):
    """One persistent XLA compilation cache per test run, shared by the xdist workers
    (they inherit the controller's environment): the suite compiles the same small
    programs in many tests and both processes, and compiling dominates its CPU time.
    A fresh folder per run, so a run never depends on an earlier one."""
    if "PIXORJAX_TEST_JAX_CACHE" not in os.environ:  # the controller (or a plain run)
        os.environ["PIXORJAX_TEST_JAX_CACHE"] = tempfile.mkdtemp(prefix="pixorjax-jax-cache-")
        config._pixorjax_cache_owner = True
    jax.config.update("jax_compilation_cache_dir", os.environ["PIXORJAX_TEST_JAX_CACHE"])
    # the CLI and Viewers in subprocesses: the same folder, never the user's own cache
    os.environ["PIXORJAX_COMPILATION_CACHE"] = os.environ["PIXORJAX_TEST_JAX_CACHE"]
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def pytest_unconfigure(config):
    if getattr(config, "_pixorjax_cache_owner", False):
        shutil.rmtree(os.environ.pop("PIXORJAX_TEST_JAX_CACHE"), ignore_errors=True)


@pytest.fixture(scope="module")
def view():
    """(volume, palette, camera, foreground samples) of a 16-voxel tooth, 16x14 pixels."""
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    pal = pj.default_palette(vol)
    cam = pj.Camera.orbit(25.0, 15.0, 3.5, size=(16, 14))
    fg = foreground(cached_fn(make_sample_fn, RenderConfig())(vol, cam, pal.edges), pal.edges)
    return vol, pal, cam, fg
