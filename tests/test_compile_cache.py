"""JAX's persistent compilation cache (pixorjax.renderer.compile_cache): on by default for
the Viewer and the CLI, in a documented folder, off on request; a second process loads
what the first compiled; an unwritable folder warns and renders anyway (the same code
path as a folder turned off: no cache, the render goes on)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from pixorjax.cli import build_parser
from pixorjax.renderer import compile_cache as cc

SCRIPT = """
import json, sys, warnings
import jax
events = []
jax.monitoring.register_event_listener(lambda name, **kw: events.append(name))
import pixorjax as pj
from pixorjax.renderer.compile_cache import in_use
vol = pj.load_volume("scene:tooth?resolution=12")
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    pj.Viewer(vol)
tf = pj.random_tf(jax.random.key(0), pj.default_palette(vol))
pj.render(vol, pj.Camera.orbit(30, 20, 4.0, size=(8, 8)), tf).block_until_ready()
print(json.dumps({"dir": None if in_use() is None else str(in_use()),
                  "hits": events.count("/jax/compilation_cache/cache_hits"),
                  "misses": events.count("/jax/compilation_cache/cache_misses"),
                  "warnings": [str(w.message) for w in caught]}))
"""


def _run(env_value: str) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ("JAX_COMPILATION_CACHE_DIR", "PIXORJAX_TEST_JAX_CACHE")}
    env[cc.ENV] = env_value
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True,
                         text=True, timeout=300, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_the_default_folder_and_the_switch(monkeypatch, tmp_path):
    monkeypatch.delenv(cc.ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cc.default_dir() == tmp_path / "pixorjax" / "jax"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert cc.default_dir() == Path.home() / ".cache" / "pixorjax" / "jax"
    monkeypatch.setenv(cc.ENV, str(tmp_path / "c"))
    assert cc.default_dir() == tmp_path / "c"
    for off in ("off", "0", "False", ""):
        monkeypatch.setenv(cc.ENV, off)
        assert cc.default_dir() is None
    # a folder already set for JAX (the suite's own) is kept, whatever is asked
    current = cc.in_use()
    assert current is not None
    assert cc.use_compilation_cache(tmp_path / "other") == current
    assert cc.use_compilation_cache(False) == current and cc.in_use() == current
    assert not (tmp_path / "other").exists()


def test_the_cli_switch_parses():
    args = build_parser().parse_args(["--no-compilation-cache", "info", "scene:tooth"])
    assert args.no_compilation_cache
    assert not build_parser().parse_args(["info", "scene:tooth"]).no_compilation_cache


def test_a_second_process_loads_what_the_first_compiled(tmp_path):
    folder = tmp_path / "cache"
    first = _run(str(folder))
    assert first["dir"] == str(folder) and first["misses"] > 0 and first["hits"] == 0
    assert any(folder.iterdir())  # the programs were written
    second = _run(str(folder))
    assert second["hits"] >= first["misses"] and second["misses"] == 0


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc (an unwritable folder)")
def test_an_unwritable_folder_warns_and_renders():
    out = _run("/proc/pixorjax-cache")
    assert out["dir"] is None
    assert len(out["warnings"]) == 1
    message = out["warnings"][0]
    assert "/proc/pixorjax-cache" in message and "cannot be written" in message


def test_the_fresh_process_benchmark_measures_every_step():
    import time

    from pixorjax.bench.cold_start import CAMERAS, measure

    out = measure("scene:tooth?resolution=12", 8, "probe", time.perf_counter())
    assert out["import_s"] > 0 and out["frame_s"] > 0
    assert out["compilation_cache"] == str(cc.in_use())
    for cam in CAMERAS:
        for step in ("first_image", "setup", "exact", "render"):
            s, f = out[cam][f"{step}_s"], out[cam][f"{step}_frames"]
            assert s > 0 and f == pytest.approx(s / out["frame_s"])
