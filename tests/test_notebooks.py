"""The notebooks in notebooks/ run top to bottom (smoke mode) and are committed without
outputs.

The notebooks run one after the other in one ipykernel of this test's Python (checked by
a cell the test puts first), with ``PIXORJAX_SMOKE=1`` (tiny sizes) and XLA at -O0. Each
starts with ``%reset -f``, so that none sees another's variables or imports; what they
share is what a Python process keeps: imported modules (jax is imported once) and the
library's compiled functions (training, clustering and rendering at the same sizes
compile once). The kernel also uses the suite's persistent XLA compilation cache (see
conftest.py).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
from jupyter_core.utils import run_sync  # noqa: E402  (nbclient depends on it)

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"
EXPECTED = ("quickstart", "tf_explorer", "differentiable_tf")  # run in this order
NAMES = EXPECTED + tuple(sorted({p.stem for p in NOTEBOOKS.glob("*.ipynb")} - set(EXPECTED)))
TIMEOUT_S = 300  # per cell; the three notebooks take well under a minute in smoke mode


def _kernel_env() -> dict:
    env = dict(os.environ)
    env["PIXORJAX_SMOKE"] = "1"
    env["XLA_FLAGS"] = " ".join(filter(None, [
        env.get("XLA_FLAGS", "").replace("--xla_backend_optimization_level=0", "").strip(),
        "--xla_backend_optimization_level=0"]))
    cache = env.get("PIXORJAX_TEST_JAX_CACHE")
    if cache:  # jax reads its settings from JAX_* variables at import
        env["JAX_COMPILATION_CACHE_DIR"] = cache
        env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
        env["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
    return env


def test_the_notebooks_exist():
    assert {p.stem for p in NOTEBOOKS.glob("*.ipynb")} >= set(EXPECTED)


@pytest.fixture(scope="module")
def kernel(tmp_path_factory):
    """One started kernel manager (nbclient's AsyncKernelManager) for the notebooks."""
    km = nbclient.NotebookClient(nbformat.v4.new_notebook(),
                                 kernel_name="python3").create_kernel_manager()
    run_sync(km.start_kernel)(env=_kernel_env(),
                              cwd=str(tmp_path_factory.mktemp("notebooks")))
    yield km
    run_sync(km.shutdown_kernel)(now=True)


@pytest.mark.xdist_group("notebooks")
@pytest.mark.parametrize("name", NAMES)
def test_notebook_runs(name, kernel):
    nb = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    root = str(Path(__file__).resolve().parent.parent)
    check = ("%reset -f\nimport os, sys\n"
             f"assert sys.executable == {sys.executable!r}, sys.executable\n"
             "assert os.environ.get('PIXORJAX_SMOKE') == '1'\n"
             "import pixorjax\n"
             f"assert pixorjax.__file__.startswith({root!r}), pixorjax.__file__\n"
             "del os, sys, pixorjax")
    nb.cells.insert(0, nbformat.v4.new_code_cell(check))
    if not run_sync(kernel.is_alive)():  # an earlier notebook killed it
        run_sync(kernel.restart_kernel)(now=True)
    client = nbclient.NotebookClient(nb, km=kernel, kernel_name="python3", timeout=TIMEOUT_S)
    try:
        client.execute()  # raises CellExecutionError, with the cell and its traceback
    finally:
        if client.kc is not None:
            client.kc.stop_channels()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
              if o.output_type == "error"]
    assert not errors
    images = sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code"
                 for o in c.outputs)
    # a PNG drawn into an ipywidgets Image lands in the saved widget state, as a buffer
    state = nb.metadata.get("widgets", {}).get("application/vnd.jupyter.widget-state+json", {})
    images += sum(m.get("model_name") == "ImageModel" and any(
        b.get("path") == ["value"] and b.get("data") for b in m.get("buffers", []))
        for m in state.get("state", {}).values())
    assert images >= 1, "the notebook plotted nothing"


@pytest.mark.parametrize("name", NAMES)
def test_notebook_is_stripped(name):
    path = NOTEBOOKS / f"{name}.ipynb"
    raw = json.loads(path.read_text())
    assert raw["nbformat"] == 4
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    assert nb.metadata.get("kernelspec", {}).get("name") == "python3"
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code
    for i, cell in enumerate(code):
        assert cell.outputs == [], f"{name}: code cell {i} has outputs"
        assert cell.execution_count is None, f"{name}: code cell {i} has an execution count"
        assert "execution" not in cell.metadata, f"{name}: code cell {i} has timings"
    widgets = nb.metadata.get("widgets")
    assert not widgets, f"{name}: widget state is saved in the notebook metadata"
    src = "\n".join(c.source for c in code)
    assert "PIXORJAX_SMOKE" in src and "import pixorjax" in src
