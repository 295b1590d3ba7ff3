"""Mutation testing of the core: break the code on purpose, run the tests.

mutmut (the test extra; its settings are ``[tool.mutmut]`` in pyproject.toml) copies
``pixorjax/`` to ``mutants/``, makes every small change it knows to the functions of the
modules of ``MODULES`` (an operator swapped, a number moved by one, an argument dropped,
...) and runs the tests that reach the changed function against each. A *survivor* is a
change no test notices.

A module is named by its path under ``pixorjax/`` without ``.py`` (MOD below, and in
``--modules``): ``core/dvr`` is ``pixorjax/core/dvr.py``, its mutants are
``pixorjax.core.dvr.x_*``, its verdicts ``mutants/pixorjax/core/dvr.py.meta``. The
modules: ``core/dvr`` (sampling and compositing), ``core/space`` (the empty space),
``cluster/clustering``, ``cluster/interpolation`` and ``cluster/algorithm1`` (the ray
clusters, their interpolation and Algorithm 1), ``methods/baselines`` (the clustering
baselines) and the image codec: ``codec/bitio`` (varints and bit fields),
``codec/huffman`` (the Huffman codes), ``codec/stream`` (the stream coder),
``codec/pxjc`` (the file and its 2-D filters) and ``codec/ids`` (the id form of an image).

  run     ``mutmut run`` module by module (``--modules``, in that order) on the mutants
          without a verdict (mutmut keeps its verdicts, so a run that is stopped goes
          on where it was),
          the summary rewritten after each module. ``--sample N``: only N mutants of
          each module drawn at random (``--seed``), the same N for the same seed
  report  the summary of what mutmut has checked so far, as markdown; ``--diffs``
          also writes every survivor's diff (``mutmut show``)
  recheck every survivor not judged equivalent, its change applied to a copy of
          ``--against``'s tree (a newer checkout than the run's) and run against that
          tree's tests of the module (``RECHECK_TESTS``, or ``--tests``; one killed
          before is not run again):
          results/mutation_recheck.json, written after each; ``report`` then counts a
          survivor those tests kill as killed
  save    copy mutmut's verdicts (``mutants/pixorjax/MOD.py.meta``) into
          results/mutation_state/MOD.py.meta (``run`` does it after each call of
          mutmut and restores them on a machine without ``mutants/``): commit them to
          carry a full run from one machine or checkout to the next

Keep a long run's checkout at one commit: mutmut reruns every mutant that a changed test
file reaches (an update of tests/test_cluster.py took back all 404 cluster verdicts), so
newer tests reach old survivors through ``recheck`` instead.

  .venv/bin/python experiments/mutation.py run [--modules core/dvr,cluster/clustering]
                                               [--children 1]
  .venv/bin/python experiments/mutation.py run --sample 100 [--seed 0]
  .venv/bin/python experiments/mutation.py report [--diffs]
  .venv/bin/python experiments/mutation.py recheck --against ../main [--tests A,B]

All of them (4,788 mutants at the full run's commit) take hours on 2 cores: a survivor
runs every test that reaches its function, each compiling its own XLA programs. A random
sample estimates each module's survival rate (a Wilson 95% interval in the report).

Survivors are judged by hand in ``mutation_triage.json`` (beside this file): each entry
matches a survivor by module, function and the changed line before and after, and says
``equivalent`` (no result can change: a performance setting, an axis written two ways,
a path no caller takes) with why, ``killed`` for a mutant that ``recheck`` cannot
put in (lines mutmut joined), planted by hand, or ``removed`` for a line that a later
commit took out of the code (the why says what replaced it and which test guards that).
The report counts survivors as judged (one of the three) or not.

Writes results/mutation.json (counts per module and status, every survivor with its
line, diff and verdict) and, with --diffs, results/mutation_survivors.md. Not in CI.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

from pixorjax.eval.timing import machine_info
from pixorjax.io import safe_io

ROOT = Path(__file__).resolve().parent
REPO = ROOT.parent
RESULTS = ROOT / "results"
# each a path under pixorjax/ without ".py", in [tool.mutmut]'s only_mutate
MODULES = ("core/dvr", "cluster/clustering", "cluster/interpolation", "cluster/algorithm1",
           "methods/baselines", "codec/bitio", "codec/huffman", "codec/stream", "codec/pxjc",
           "codec/ids", "core/space")
CODEC_TESTS = ("tests/test_compress.py", "tests/test_compress_errors.py")
MUTMUT = Path(sys.executable).with_name("mutmut")
TRIAGE = ROOT / "mutation_triage.json"
SAMPLE = RESULTS / "mutation_sample.json"  # seed 0's; another seed's: mutation_sample_seedS


RECHECK = RESULTS / "mutation_recheck.json"
STATE = RESULTS / "mutation_state"  # mutmut's verdicts per module, kept between machines
# the test files that reach each module
RECHECK_TESTS = {"core/dvr": ("tests/test_render.py", "tests/test_compact.py",
                              "tests/test_space_cache.py"),
                 "cluster/clustering": ("tests/test_cluster.py", "tests/test_kmeans.py",
                                        "tests/test_viewer.py"),
                 "cluster/interpolation": ("tests/test_cluster.py", "tests/test_viewer.py"),
                 "cluster/algorithm1": ("tests/test_cluster.py", "tests/test_viewer.py"),
                 "methods/baselines": ("tests/test_baselines.py", "tests/test_scoring.py"),
                 "codec/bitio": CODEC_TESTS, "codec/huffman": CODEC_TESTS,
                 "codec/stream": CODEC_TESTS, "codec/pxjc": CODEC_TESTS,
                 "codec/ids": CODEC_TESTS,
                 "core/space": ("tests/test_render.py", "tests/test_space_cache.py",
                                "tests/test_compact.py")}


def dotted(mod: str) -> str:
    """The Python name of module MOD ("core/dvr": "pixorjax.core.dvr"), the start of its
    mutants' keys."""
    return "pixorjax." + mod.replace("/", ".")


def _named(stem: str, seed: int, ext: str) -> Path:
    """results/STEM.EXT for seed 0 (and a full run), results/STEM_seedS.EXT otherwise."""
    return RESULTS / (f"{stem}.{ext}" if seed == 0 else f"{stem}_seed{seed}.{ext}")
# the XLA programs of unchanged code compile once for every mutant (tests/conftest.py)
JAX_CACHE = REPO / "mutants" / "jax-cache"
# mutmut's exit codes (mutmut.stats.status_by_exit_code), the ones a run gives
STATUS = {None: "not checked", 0: "survived", 1: "killed", 3: "killed", 5: "no tests",
          33: "no tests", 34: "skipped", 36: "timeout", 24: "timeout", -24: "timeout",
          152: "timeout", 255: "timeout", 37: "caught by type check", -9: "segfault",
          -11: "segfault"}


def _diff(key: str) -> tuple[str, str]:
    """The changed line of a mutant, before and after (``mutmut show``)."""
    out = subprocess.run([str(MUTMUT), "show", key], cwd=REPO, capture_output=True,
                         text=True).stdout.splitlines()
    old = [x[1:].strip() for x in out if x.startswith("-") and not x.startswith("---")]
    new = [x[1:].strip() for x in out if x.startswith("+") and not x.startswith("+++")]
    return " / ".join(old), " / ".join(new)


VERDICTS = ("equivalent", "killed", "removed")  # of mutation_triage.json's entries
MESSAGE = ("raise ", "Error(", "warnings.warn(", ".say(", "print(", "log(")


def _verdict(mod: str, function: str, before: str, after: str, triage: list) -> dict | None:
    """The verdict of ``triage`` on one survivor; a message's words spelled otherwise
    (mutmut's "XX" wrap or case change of a string on a line that raises, warns or logs)
    is equivalent without an entry: the message still says the same to its reader."""
    spelled = any(after == before.replace(q, r) for q in _strings(before)
                  for r in (f"XX{q}XX", q.upper(), q.lower()) if r != q)
    if spelled and any(m in before for m in MESSAGE):
        return {"verdict": "equivalent", "why": "a message's text, spelled otherwise"}
    for t in triage:
        if (t["module"], t["function"], t["before"], t["after"]) == (mod, function, before,
                                                                      after):
            return {"verdict": t["verdict"], "why": t["why"]}
    return None


def _strings(line: str) -> list[str]:
    """The contents of the string literals of one line (without the quotes)."""
    import re

    return [m.group(2) for m in re.finditer(r"(['\"])(.*?)(?<!\\)\1", line) if m.group(2)]


def wilson(hits: int, n: int, z: float = 1.96) -> list[float]:
    """The Wilson score interval of a proportion hits / n (95% for z = 1.96)."""
    if n == 0:
        return [0.0, 1.0]
    p = hits / n
    mid = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [max(0.0, mid - half), min(1.0, mid + half)]


def module_results(mod: str, keys=None, triage=(), rechecked=None) -> dict | None:
    """mutmut's results for pixorjax/MOD.py (only ``keys`` if given): counts by status and
    the survivors (key, function, line, the changed line before and after, the verdict
    of ``triage``, else "killed" where ``rechecked`` {key: result} says newer tests kill
    it), or None before mutmut has made its mutants."""
    meta = _meta(mod)
    if not meta.is_file():
        return None
    data = json.loads(meta.read_text())
    codes, spans = data["exit_code_by_key"], data.get("source_span_by_key", {})
    total = len(codes)
    if keys is not None:
        codes = {k: codes[k] for k in keys if k in codes}
    counts = Counter(STATUS.get(c, "suspicious") for c in codes.values())
    survivors = []
    for key, code in sorted(codes.items()):
        if STATUS.get(code) not in ("survived", "no tests"):  # no test reaches it: one too
            continue
        function = key.split(".x_")[-1].split("__mutmut_")[0]
        before, after = _diff(key)
        verdict = _verdict(mod, function, before, after, triage)
        again = (rechecked or {}).get(key, {})
        if verdict is None and again.get("result") == "killed":
            verdict = {"verdict": "killed", "why": f"killed by {', '.join(again['tests'])} "
                                                   f"at {again['against'][:12]}"}
        survivors.append({"key": key, "function": function, "status": STATUS[code],
                          "line": spans.get(key, [0])[0], "before": before, "after": after,
                          **(verdict or {})})
    checked = sum(v for k, v in counts.items() if k != "not checked")
    bad = sum(1 for s in survivors if s.get("verdict") not in VERDICTS)
    return {"mutants": len(codes), "module_mutants": total, "counts": dict(counts),
            "checked": checked,
            "survivors_not_equivalent": bad,  # survived or no test, not judged equivalent
            "survival_rate_95": wilson(len(survivors), checked),
            "not_equivalent_rate_95": wilson(bad, checked),
            "survivors": survivors}


def summary(modules, seed: int = 0) -> dict:
    path = _named("mutation_sample", seed, "json")
    sample = json.loads(path.read_text()) if path.is_file() else None
    triage = json.loads(TRIAGE.read_text()) if TRIAGE.is_file() else []
    rechecked = json.loads(RECHECK.read_text()) if RECHECK.is_file() else {}
    out = {"machine": machine_info(), "sample": sample and {k: v for k, v in sample.items()
                                                              if k != "keys"},
           "modules": {}}
    for mod in modules:
        keys = sample["keys"].get(mod) if sample else None
        res = module_results(mod, keys, triage, rechecked)
        if res is not None:
            out["modules"][mod] = res
    return out


def write_summary(modules, seed: int = 0) -> Path:
    path = _named("mutation", seed, "json")
    safe_io.write_text(path, json.dumps(summary(modules, seed), indent=1))
    return path


def _mutmut(names, children: int) -> int:
    env = {**os.environ, "PIXORJAX_TEST_JAX_CACHE": str(JAX_CACHE)}
    JAX_CACHE.mkdir(parents=True, exist_ok=True)
    return subprocess.run([str(MUTMUT), "run", "--max-children", str(children), *names],
                          cwd=REPO, env=env).returncode


def draw_sample(mod: str, n: int, seed: int) -> list[str]:
    """N mutant keys of pixorjax/MOD.py at random, added to results/mutation_sample.json
    (seed 0; mutation_sample_seedS.json for seed S).
    Drawn from mutmut's mutants as the last ``mutmut run`` made them (every run remakes
    those of changed files), so each module is drawn just before its own run."""
    meta = _meta(mod)
    if not meta.is_file():
        raise SystemExit(f"error: no mutants of pixorjax/{mod}.py yet: run "
                         f"'experiments/mutation.py run --modules {mod}' once first")
    all_keys = sorted(json.loads(meta.read_text())["exit_code_by_key"])
    sample_path = _named("mutation_sample", seed, "json")
    old = json.loads(sample_path.read_text()) if sample_path.is_file() else {}
    if (old.get("per_module"), old.get("seed")) != (n, seed):
        old = {"per_module": n, "seed": seed, "keys": {}}
    if mod in old["keys"]:  # drawn before: the same mutants again (a rerun after fixes),
        have = set(all_keys)  # less those whose function is gone
        keys = [k for k in old["keys"][mod] if k in have]
        if len(keys) < len(old["keys"][mod]):
            print(f"   {len(old['keys'][mod]) - len(keys)} sampled mutants of "
                  f"pixorjax/{mod}.py no longer exist (their code changed or went)",
                  flush=True)
    else:
        rng = np.random.default_rng([seed, MODULES.index(mod)])
        keys = sorted(rng.choice(all_keys, size=min(n, len(all_keys)),
                                 replace=False).tolist())
    old["keys"][mod] = keys
    safe_io.write_text(sample_path, json.dumps(old, indent=1))
    return keys


def unchecked(mod: str) -> list[str]:
    """The mutants of pixorjax/MOD.py that mutmut has no verdict for yet (all of them, as
    a pattern, before its first run). mutmut re-runs every mutant it is given by name,
    checked or not, so a full run that was stopped must name only these to go on where
    it stopped (a pattern such as ``pixorjax.core.dvr.*`` would start it over)."""
    meta = _meta(mod)
    if not meta.is_file():
        return [f"{dotted(mod)}.*"]
    codes = json.loads(meta.read_text())["exit_code_by_key"]
    return sorted(k for k, v in codes.items() if v is None)


STATS = REPO / "mutants" / "mutmut-stats.json"


def _meta(mod: str) -> Path:
    """Where mutmut keeps its verdicts of pixorjax/MOD.py."""
    return REPO / "mutants" / "pixorjax" / f"{mod}.py.meta"


def _saved(mod: str) -> Path:
    """Where the repository keeps them (``save``)."""
    return STATE / f"{mod}.py.meta"


def save_state(mod: str) -> bool:
    """Copy mutmut's verdicts of MOD (``mutants/pixorjax/MOD.py.meta``) into the repo
    (``results/mutation_state/MOD.py.meta``), so that a full run spread over several
    calls, and over machines whose ``mutants/`` is gone, goes on where it stopped. False
    when there is nothing to save."""
    if not _meta(mod).is_file():
        return False
    safe_io.write_text(_saved(mod), _meta(mod).read_text())
    if STATS.is_file():  # which tests reach which function (an hour to collect here)
        safe_io.write_text(STATE / STATS.name, STATS.read_text())
    return True


def restore_state(mod: str) -> bool:
    """Put the saved verdicts of MOD back where mutmut reads them when ``mutants/`` has
    none. mutmut keeps a saved verdict only for functions whose code hash is unchanged
    (it remakes the mutants of a changed function without a verdict), so a state saved
    from older code is safe to restore. True when one was restored."""
    saved = _saved(mod)
    if _meta(mod).is_file() or not saved.is_file():
        return False
    _meta(mod).parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(saved, _meta(mod))
    if not STATS.is_file() and (STATE / STATS.name).is_file():
        shutil.copyfile(STATE / STATS.name, STATS)  # mutmut re-collects what changed
    return True


def cmd_run(args) -> None:
    if not args.sample and SAMPLE.is_file():
        SAMPLE.unlink()  # a full run (named as seed 0): the summary counts every mutant
    for mod in args.modules:
        t0 = time.perf_counter()
        print(f"== mutmut on pixorjax/{mod}.py", flush=True)
        restored = not args.sample and restore_state(mod)
        if restored:
            print(f"   verdicts restored from {_saved(mod)}", flush=True)
        names, rc = None, 0
        # a full run names the unchecked mutants of the meta it has; once mutmut has
        # remade the mutants of changed functions (the first call; after a restore with
        # nothing unchecked, a call on one mutant), a second call names those too
        for attempt in range(1 if args.sample else 3):
            now = draw_sample(mod, args.sample, args.seed) if args.sample else unchecked(mod)
            if restored and attempt == 0 and not now:
                now = sorted(json.loads(_meta(mod).read_text())["exit_code_by_key"])[:1]
            if not now or now == names:
                break
            names = now
            rc = _mutmut(names, args.children)
            if not args.sample:
                save_state(mod)
        if names is None:
            print(f"== {mod}: every mutant checked already", flush=True)
            continue
        path = write_summary(MODULES, args.seed)
        print(f"== {mod}: exit {rc} after {time.perf_counter() - t0:.0f} s; {path}", flush=True)


def cmd_save(args) -> None:
    for mod in args.modules:
        print(f"{mod}: {'saved' if save_state(mod) else 'no verdicts to save'}")


def markdown(summ: dict) -> str:
    cols = ("killed", "survived", "no tests", "timeout", "suspicious", "not checked")
    rows = ["| module | mutants (of the module's) | " + " | ".join(cols)
            + " | survivors not equivalent | survived or untested | not equivalent |",
            "|---|---|" + "---|" * (len(cols) + 3)]
    for mod, res in summ["modules"].items():
        c, (lo, hi) = res["counts"], res["survival_rate_95"]
        blo, bhi = res["not_equivalent_rate_95"]
        rows.append(f"| `{mod}.py` | {res['mutants']} ({res['module_mutants']}) | "
                    + " | ".join(str(c.get(k, 0)) for k in cols)
                    + f" | {res['survivors_not_equivalent']} | {100 * lo:.0f}-{100 * hi:.0f}% "
                    f"| {100 * blo:.0f}-{100 * bhi:.1f}% |")
    rows.append("\n(rates: Wilson 95% intervals of the module's share of mutants, from the "
                "sample when there is one)")
    return "\n".join(rows)


def cmd_report(args) -> None:
    path = write_summary(MODULES, args.seed)
    summ = json.loads(path.read_text())
    print(markdown(summ))
    if args.diffs:
        parts = [f"### {s['key']} (line {s['line']}, {s['status']}): "
                 f"{s.get('verdict', 'not judged')}\n\n"
                 f"- before: `{s['before']}`\n- after: `{s['after']}`\n"
                 + (f"- why: {s['why']}\n" if "why" in s else "")
                 for res in summ["modules"].values() for s in res["survivors"]]
        out = safe_io.write_text(_named("mutation_survivors", args.seed, "md"),
                                 "\n".join(parts))
        print(f"{len(parts)} survivors: {out}")


def mutated(source: str, function: str, key: str) -> str | None:
    """``source`` with mutant ``key``'s changed lines (``mutmut show``) put in, searched
    from ``def FUNCTION(`` on; None when a line is no longer there (its code changed)."""
    out = subprocess.run([str(MUTMUT), "show", key], cwd=REPO, capture_output=True,
                         text=True).stdout.splitlines()
    old = [x[1:] for x in out if x.startswith("-") and not x.startswith("---")]
    new = [x[1:] for x in out if x.startswith("+") and not x.startswith("+++")]
    pos = source.find(f"def {function}(")
    if pos < 0 or not old or len(old) != len(new):
        return None
    for a, b in zip(old, new, strict=True):
        j = source.find(a, pos)
        if j < 0:
            return None
        source, pos = source[:j] + b + source[j + len(a):], j
    return source


def _retest(against: Path, mod: str, text: str, tests) -> str:
    """"killed", "survived" or "error N": ``tests`` of a copy of ``against``'s tree whose
    pixorjax/MOD.py is ``text``."""
    with tempfile.TemporaryDirectory() as tmp:
        skip = shutil.ignore_patterns("__pycache__")
        for part in ("pixorjax", "tests"):
            shutil.copytree(against / part, Path(tmp) / part, ignore=skip)
        shutil.copy(against / "pyproject.toml", tmp)
        (Path(tmp) / "pixorjax" / f"{mod}.py").write_text(text)
        rc = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-n", "0", "-p",
                             "no:cacheprovider", *tests], cwd=tmp, capture_output=True).returncode
    return {0: "survived", 1: "killed"}.get(rc, f"error {rc}")


# functions that moved to another module (or name) since a run's snapshot: a survivor of
# the old place is rechecked in the new one (the empty-space code went from core/dvr.py
# to core/space.py)
MOVED = {("core/dvr", "occupancy"): ("core/space", "occupancy"),
         ("core/dvr", "_probe"): ("core/space", "_probe"),
         ("core/dvr", "probe_spacing"): ("core/space", "probe_spacing"),
         ("core/dvr", "ray_ranges"): ("core/space", "probe_ranges")}


def cmd_recheck(args) -> None:
    against = Path(args.against).resolve()
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=against, capture_output=True,
                            text=True).stdout.strip() or "unknown"
    done = json.loads(RECHECK.read_text()) if RECHECK.is_file() else {}
    for mod, res in summary(args.modules, args.seed)["modules"].items():
        for s in res["survivors"]:
            seen = done.get(s["key"], {})  # killed once: tests are only added, not removed
            if s.get("verdict") in ("equivalent", "removed") or seen.get("against") == commit or \
                    seen.get("result") == "killed":
                continue
            t0 = time.perf_counter()
            where, function = MOVED.get((mod, s["function"]), (mod, s["function"]))
            tests = args.tests or RECHECK_TESTS[where]
            path = against / "pixorjax" / f"{where}.py"
            text = mutated(path.read_text(), function, s["key"]) if path.is_file() else None
            result = "code changed" if text is None else _retest(against, where, text, tests)
            done[s["key"]] = {"result": result, "against": commit, "tests": list(tests),
                              "module": where, "function": function}
            safe_io.write_text(RECHECK, json.dumps(done, indent=1))
            print(f"  {s['key']}: {result} ({time.perf_counter() - t0:.0f} s)", flush=True)
    print(f"{RECHECK}; now 'report' counts the killed ones as killed")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("part", choices=("run", "report", "recheck", "save"))
    ap.add_argument("--against", default=str(REPO),
                    help="recheck: the checkout whose pixorjax/ and tests/ re-test the "
                         "survivors (default this one)")
    ap.add_argument("--tests", default="",
                    help="recheck: test files, comma-separated (default RECHECK_TESTS)")
    ap.add_argument("--modules", default=",".join(MODULES),
                    help="comma-separated, run in this order; each a path under pixorjax/ "
                         f"without .py (default all: {', '.join(MODULES)})")
    ap.add_argument("--children", type=int, default=1,
                    help="mutants run at once (one core each)")
    ap.add_argument("--diffs", action="store_true")
    ap.add_argument("--sample", type=int, default=0,
                    help="mutants drawn at random per module (0: every mutant)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    args.modules = [m.strip() for m in args.modules.split(",") if m.strip()]
    bad = [m for m in args.modules if m not in MODULES]
    if bad or not args.modules:
        ap.error(f"--modules: give some of {', '.join(MODULES)} (paths under pixorjax/ "
                 f"without .py), got {', '.join(bad) or 'none'}")
    if args.sample < 0:
        ap.error(f"--sample must be >= 0, got {args.sample}")
    if args.children < 1:
        ap.error(f"--children must be >= 1, got {args.children}")
    args.tests = tuple(t for t in args.tests.split(",") if t)
    if args.part == "recheck" and not (Path(args.against) / "pixorjax").is_dir():
        ap.error(f"--against: no pixorjax/ in {args.against}")
    {"run": cmd_run, "report": cmd_report, "recheck": cmd_recheck,
     "save": cmd_save}[args.part](args)


if __name__ == "__main__":
    main()
