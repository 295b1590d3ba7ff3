"""Cold import time of ``import pixorjax`` and of its first public name, in fresh
processes, for the checkout it is run in (or ``--checkout DIR``: an older one, to compare).

Each round starts a new Python process that times ``import pixorjax`` (what a notebook or
a script pays before its first line of work), counts the pixorjax modules and checks
whether JAX is loaded, then times the first use of ``pixorjax.render`` (which loads the
renderer and JAX). The rounds of several checkouts alternate, so that load on the
machine hits them alike. Writes JSON with the machine.

  .venv/bin/python experiments/bench_import.py --out experiments/results/bench_import.json \
      --checkout . --checkout ../old-checkout
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
from pathlib import Path

PROBE = """
import json, sys, time
t = time.perf_counter()
import pixorjax
took = time.perf_counter() - t
n = sum(m == "pixorjax" or m.startswith("pixorjax.") for m in sys.modules)
jax_loaded = "jax" in sys.modules
t = time.perf_counter()
pixorjax.render
first = time.perf_counter() - t
print(json.dumps({"import_s": took, "modules": n, "jax_loaded": jax_loaded,
                  "first_name_s": first, "file": pixorjax.__file__}))
"""


def machine() -> dict:
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f
                        if line.startswith("model name")), cpu)
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version()}


def one(checkout: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    out = subprocess.run([sys.executable, "-c", PROBE], cwd=checkout, env=env, check=True,
                         capture_output=True, text=True).stdout
    rec = json.loads(out)
    if not Path(rec["file"]).resolve().is_relative_to(checkout.resolve()):
        raise SystemExit(f"error: {checkout}: imported {rec['file']}, not this checkout")
    return rec


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="the JSON to write")
    ap.add_argument("--checkout", type=Path, action="append", default=None,
                    help="a checkout to time (repeat to compare; default this one)")
    ap.add_argument("--rounds", type=int, default=7, help="fresh processes per checkout")
    args = ap.parse_args()
    if args.rounds < 1:
        ap.error(f"--rounds must be >= 1, got {args.rounds}")
    checkouts = [c.resolve() for c in (args.checkout or [Path(__file__).resolve().parents[1]])]
    for c in checkouts:
        if not (c / "pixorjax" / "__init__.py").is_file():
            ap.error(f"--checkout: no pixorjax/ in {c}")
    runs = {str(c): [] for c in checkouts}
    for _ in range(args.rounds):  # round-robin over the checkouts
        for c in checkouts:
            runs[str(c)].append(one(c))
    summary = {c: {"import_s_median": statistics.median(r["import_s"] for r in rs),
                   "first_name_s_median": statistics.median(r["first_name_s"] for r in rs),
                   "modules": rs[0]["modules"], "jax_loaded": rs[0]["jax_loaded"]}
               for c, rs in runs.items()}
    report = {"machine": machine(), "python": sys.executable, "rounds": args.rounds,
              "summary": summary, "runs": runs}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))
    for c, s in summary.items():
        print(f"{c}: import {s['import_s_median'] * 1e3:.1f} ms ({s['modules']} modules, "
              f"JAX loaded: {s['jax_loaded']}), first public name "
              f"{s['first_name_s_median'] * 1e3:.0f} ms")


if __name__ == "__main__":
    main()
