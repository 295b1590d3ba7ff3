"""The package's shape: folders are layers that import only the ones below them, no
private name crosses a module, the top-level import is small and lazy."""

from __future__ import annotations

import ast
import json
import shutil
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import pytest

from pixorjax import core as pixorjax_core

ROOT = Path(__file__).resolve().parent.parent
PKG = ROOT / "pixorjax"
LINT = Path(sys.executable).with_name("lint-imports")


def _modules():
    for path in sorted(PKG.rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        yield ".".join(parts), path


def _lint(root: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(LINT), "--no-cache"], cwd=root, capture_output=True, text=True,
                          env={"PATH": "", "PYTHONPATH": str(root)})


def test_every_folder_is_a_layer_of_the_contract():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    (layers,) = [c for c in cfg["contracts"] if c["type"] == "layers"]
    named = {n.strip() for layer in layers["layers"] for n in layer.split("|")}
    folders = {p.name for p in PKG.iterdir() if (p / "__init__.py").is_file()}
    flat = [p.name for p in PKG.glob("*.py") if p.name != "__init__.py"]
    assert named == folders and layers.get("exhaustive") is True
    assert flat == []  # every module lives in a layer


@pytest.mark.skipif(not LINT.is_file(), reason="import-linter is not installed")
def test_the_layers_hold_and_a_planted_upward_import_breaks_them(tmp_path):
    assert _lint(ROOT).returncode == 0, _lint(ROOT).stdout[-2000:]
    shutil.copytree(PKG, tmp_path / "pixorjax", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    core = tmp_path / "pixorjax" / "core" / "buckets.py"
    core.write_text(core.read_text() + "\n\ndef _up():\n    from pixorjax.apps import viewer\n"
                    "    return viewer\n")
    out = _lint(tmp_path)
    assert out.returncode != 0
    assert "pixorjax.core.buckets -> pixorjax.apps.viewer" in out.stdout
    core.write_text(core.read_text().replace("from pixorjax.apps import viewer",
                                             "from pixorjax.core import camera as viewer"))
    # a cycle inside one folder breaks the second contract (tf imports limits)
    limits = tmp_path / "pixorjax" / "core" / "limits.py"
    limits.write_text(limits.read_text() + "\n\ndef _cycle():\n    from pixorjax.core import tf\n"
                      "    return tf\n")
    out = _lint(tmp_path)
    assert out.returncode != 0 and "No cycles are allowed in pixorjax.core" in out.stdout, \
        out.stdout[-2000:]


def test_no_private_name_is_imported_across_modules():
    modules = dict(_modules())
    crossing = []
    for name, path in modules.items():
        tree = ast.parse(path.read_text())
        aliases = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("pixorjax"):
                for a in node.names:
                    if f"{node.module}.{a.name}" in modules:
                        aliases[a.asname or a.name] = node.module
                    elif a.name.startswith("_"):
                        crossing.append(f"{name}: from {node.module} import {a.name}")
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name in modules and a.asname:
                        aliases[a.asname] = a.name
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                    and node.value.id in aliases and node.attr.startswith("_")
                    and not node.attr.startswith("__")):
                crossing.append(f"{name}: {node.value.id}.{node.attr}")
    assert crossing == []


MAX_MODULE_LINES, MAX_FUNCTION_LINES, MAX_PARAMETERS = 500, 80, 8


def test_modules_and_functions_stay_small():
    """No module over 500 lines; outside cli/, no function over 80 lines (decorators and
    docstring included) or with more than 8 parameters (self and cls not counted)."""
    long_modules, long_functions, many_params = [], [], []
    for name, path in _modules():
        text = path.read_text()
        if len(text.splitlines()) > MAX_MODULE_LINES:
            long_modules.append(name)
        if name.startswith("pixorjax.cli"):
            continue
        for node in ast.walk(ast.parse(text)):
            if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                continue
            first = min([d.lineno for d in node.decorator_list], default=node.lineno)
            if node.end_lineno - first + 1 > MAX_FUNCTION_LINES:
                long_functions.append(f"{name}.{node.name}")
            a = node.args
            params = [*a.posonlyargs, *a.args, *a.kwonlyargs, a.vararg, a.kwarg]
            count = sum(p is not None and p.arg not in ("self", "cls") for p in params)
            if count > MAX_PARAMETERS:
                many_params.append(f"{name}.{node.name}")
    assert (long_modules, long_functions, many_params) == ([], [], [])


def test_the_top_level_import_is_small_and_lazy():
    code = textwrap.dedent("""
        import json, sys, time
        t = time.perf_counter()
        import pixorjax as pj
        took = time.perf_counter() - t
        loaded = sorted(m for m in sys.modules if m.startswith("pixorjax"))
        heavy = [m for m in ("jax", "flax", "optax", "sklearn", "skimage") if m in sys.modules]
        cam = pj.Camera  # a public name loads its module on first use
        print(json.dumps({"loaded": loaded, "heavy": heavy, "all": pj.__all__,
                          "camera": cam.__module__, "s": took}))
    """)
    out = json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True,
                                    text=True, check=True, cwd=ROOT).stdout)
    assert out["loaded"] == ["pixorjax"] and out["heavy"] == []
    assert len(out["all"]) <= 30 and out["camera"] == "pixorjax.core.camera"


def test_every_public_name_and_layer_resolves():
    import pixorjax as pj

    for name in pj.__all__:
        assert getattr(pj, name).__name__ == name
    assert set(pj.__all__) <= set(dir(pj))
    assert pixorjax_core.__name__ == "pixorjax.core"
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        pj.nothing  # noqa: B018
