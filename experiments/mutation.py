"""Mutation testing of the core (issue 16): break the code on purpose, run the tests.

mutmut (the test extra; its settings are ``[tool.mutmut]`` in pyproject.toml) copies
``pixorjax/`` to ``mutants/``, makes every small change it knows to the functions of
``pixorjax/dvr.py``, ``cluster.py``, ``baselines.py`` and ``compress.py`` (an operator
swapped, a number moved by one, an argument dropped, ...) and runs the tests that reach
the changed function against each. A *survivor* is a change no test notices.

  run     ``mutmut run`` module by module (``--modules``, in that order; results are
          kept by mutmut between runs, so a run that is stopped goes on where it was),
          the summary rewritten after each module
  report  the summary of what mutmut has checked so far, as markdown; ``--diffs``
          also writes every survivor's diff (``mutmut show``)

  .venv/bin/python experiments/mutation.py run [--modules dvr,cluster] [--children 1]
  .venv/bin/python experiments/mutation.py report [--diffs]

Writes results/mutation.json (counts per module and status, every survivor with its
line) and, with --diffs, results/mutation_survivors.md. Not run in CI (hours on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

from pixorjax import safe_io
from pixorjax.bench import machine_info

ROOT = Path(__file__).resolve().parent
REPO = ROOT.parent
RESULTS = ROOT / "results"
MODULES = ("dvr", "cluster", "baselines", "compress")
MUTMUT = Path(sys.executable).with_name("mutmut")
# mutmut's exit codes (mutmut.stats.status_by_exit_code), the ones a run gives
STATUS = {None: "not checked", 0: "survived", 1: "killed", 3: "killed", 5: "no tests",
          33: "no tests", 34: "skipped", 36: "timeout", 24: "timeout", -24: "timeout",
          152: "timeout", 255: "timeout", 37: "caught by type check", -9: "segfault",
          -11: "segfault"}


def module_results(mod: str) -> dict | None:
    """mutmut's results for pixorjax/MOD.py: counts by status and the survivors (key,
    function, line, the original line), or None before mutmut has made its mutants."""
    meta = REPO / "mutants" / "pixorjax" / f"{mod}.py.meta"
    if not meta.is_file():
        return None
    data = json.loads(meta.read_text())
    codes, spans = data["exit_code_by_key"], data.get("source_span_by_key", {})
    lines = (REPO / "pixorjax" / f"{mod}.py").read_text().splitlines()
    counts = Counter(STATUS.get(c, "suspicious") for c in codes.values())
    survivors = []
    for key, code in sorted(codes.items()):
        if code != 0:
            continue
        line = spans.get(key, [0])[0]
        survivors.append({"key": key, "function": key.split(".x_")[-1].split("__mutmut_")[0],
                          "line": line, "source": lines[line - 1].strip() if line else ""})
    return {"mutants": len(codes), "counts": dict(counts), "survivors": survivors}


def summary(modules) -> dict:
    out = {"machine": machine_info(), "modules": {}}
    for mod in modules:
        res = module_results(mod)
        if res is not None:
            out["modules"][mod] = res
    return out


def write_summary(modules) -> Path:
    path = RESULTS / "mutation.json"
    safe_io.write_text(path, json.dumps(summary(modules), indent=1))
    return path


def cmd_run(args) -> None:
    for mod in args.modules:
        t0 = time.perf_counter()
        print(f"== mutmut on pixorjax/{mod}.py", flush=True)
        rc = subprocess.run([str(MUTMUT), "run", "--max-children", str(args.children),
                             f"pixorjax.{mod}.*"], cwd=REPO).returncode
        path = write_summary(MODULES)
        print(f"== {mod}: exit {rc} after {time.perf_counter() - t0:.0f} s; {path}", flush=True)


def markdown(summ: dict) -> str:
    cols = ("killed", "survived", "no tests", "timeout", "suspicious", "not checked")
    rows = ["| module | mutants | " + " | ".join(cols) + " |",
            "|---|---|" + "---|" * len(cols)]
    for mod, res in summ["modules"].items():
        c = res["counts"]
        rows.append(f"| `{mod}.py` | {res['mutants']} | "
                    + " | ".join(str(c.get(k, 0)) for k in cols) + " |")
    return "\n".join(rows)


def cmd_report(args) -> None:
    path = write_summary(MODULES)
    summ = json.loads(path.read_text())
    print(markdown(summ))
    if args.diffs:
        parts = []
        for res in summ["modules"].values():
            for s in res["survivors"]:
                diff = subprocess.run([str(MUTMUT), "show", s["key"]], cwd=REPO,
                                      capture_output=True, text=True).stdout
                parts.append(f"### {s['key']} (line {s['line']})\n\n```diff\n{diff}\n```\n")
        out = safe_io.write_text(RESULTS / "mutation_survivors.md", "\n".join(parts))
        print(f"{len(parts)} survivors' diffs: {out}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("part", choices=("run", "report"))
    ap.add_argument("--modules", default=",".join(MODULES))
    ap.add_argument("--children", type=int, default=1,
                    help="mutants run at once (one core each)")
    ap.add_argument("--diffs", action="store_true")
    args = ap.parse_args(argv)
    args.modules = [m for m in args.modules.split(",") if m]
    bad = [m for m in args.modules if m not in MODULES]
    if bad or not args.modules:
        ap.error(f"--modules: give some of {', '.join(MODULES)}, got {bad or 'none'}")
    if args.children < 1:
        ap.error(f"--children must be >= 1, got {args.children}")
    {"run": cmd_run, "report": cmd_report}[args.part](args)


if __name__ == "__main__":
    main()
