"""How the exact renderer scales with the volume and the devices.

Each point runs in a fresh process (``point``), so that its peak RSS is its own and the
number of simulated CPU devices (``XLA_FLAGS=--xla_force_host_platform_device_count=N``)
is set before jax starts:

- **volume size**: ``scene:miranda`` (float32) at 128^3 .. 1024^3 on one device, rendered
  at 512x512: load and render time, peak RSS against the volume's bytes (target: peak <=
  bytes + 2 GiB at 1024^3), and the largest as a 16-bit raw file (written once to
  ``runs/scale/``, memory-mapped on load and kept as uint16 codes);
- **devices**: the same 256^3 volume at 256x256 over 1, 2, 4 and 8 simulated devices,
  rays sharded and volume bricked, each image against the one-device image. On a 2-core
  CPU more devices share the same cores: this shows the overhead, not a speed-up.

``--quick``: volumes up to 256^3 and 128^3 for the devices, in a few minutes. JSON
(``results/bench_scale[_quick].json``, rewritten after every point) with the points and,
at the top, ``devices``, ``sharded_max_abs_diff``, and the largest volume's
``volume_shape``, ``volume_bytes``, ``peak_rss_bytes`` and ``render_s``; a chart of render
time and peak memory against volume size (``.png`` beside it).

  .venv/bin/python experiments/bench_scale.py [--quick]
  .venv/bin/python experiments/bench_scale.py --report results/bench_scale.json

Logic lives in pixorjax (apps.scale); this file orchestrates.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent
RESULTS = ROOT / "results"
RUNS = ROOT / "runs" / "scale"  # the large raw files (not committed)
GIB = 1 << 30
BUDGET = 2 * GIB  # the target: peak RSS <= the volume's bytes + 2 GiB


def plan(quick: bool) -> list[dict]:
    sizes = (64, 128, 256) if quick else (128, 256, 512, 1024)
    image = 256 if quick else 512
    pts = [{"spec": f"scene:miranda?resolution={r}", "size": image, "mode": "single",
            "devices": 1, "kind": "size"} for r in sizes]
    # the same scene as a user's file would be: 16-bit raw, memory-mapped, kept as codes
    pts.append({"spec": str(RUNS / f"scene_miranda_{sizes[-1]}x{sizes[-1]}x{sizes[-1]}"
                                   "_uint16.raw"), "size": image, "mode": "single",
                "devices": 1, "kind": "file", "make": ("miranda", sizes[-1])})
    res = 128 if quick else 256
    for d in (1, 2, 4, 8):
        for mode in ("sharded", "bricked"):
            pts.append({"spec": f"scene:miranda?resolution={res}", "size": 128 if quick else 256,
                        "mode": mode, "devices": d, "kind": "devices"})
    return pts


def run_point(p: dict, timeout: int) -> dict:
    if "make" in p and not Path(p["spec"]).is_file():  # written once, slab by slab
        from pixorjax.io.scenes import save_scene_raw

        name, res = p["make"]
        save_scene_raw(name, RUNS, resolution=res, dtype="uint16")
    flags = os.environ.get("XLA_FLAGS", "")
    env = {**os.environ, "XLA_FLAGS": f"{flags} --xla_force_host_platform_device_count="
                                      f"{p['devices']}"}
    cmd = [sys.executable, __file__, "point", "--spec", p["spec"], "--size", str(p["size"]),
           "--mode", p["mode"], "--devices", str(p["devices"])]
    t0 = time.perf_counter()
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    if out.returncode != 0:
        return {**p, "error": (out.stderr or out.stdout)[-2000:],
                "wall_s": time.perf_counter() - t0}
    return {**p, **json.loads(out.stdout.strip().splitlines()[-1]),
            "wall_s": time.perf_counter() - t0}


def summary(points: list[dict]) -> dict:
    ok = [p for p in points if "error" not in p]
    sized = [p for p in ok if p["kind"] == "size"]
    out = {"devices": sorted({p["devices"] for p in ok}),
           "sharded_max_abs_diff": max((p["max_abs_diff"] for p in ok if "max_abs_diff" in p),
                                       default=None)}
    if sized:
        big = max(sized, key=lambda p: p["volume_bytes"])
        out.update({k: big[k] for k in ("volume_shape", "volume_bytes", "peak_rss_bytes",
                                         "render_s")})
        out["budget_bytes"] = big["volume_bytes"] + BUDGET
        out["peak_within_budget"] = big["peak_rss_bytes"] <= out["budget_bytes"]
    side = max((max(p["volume_shape"]) for p in ok if p["mode"] == "single"), default=0)
    out["targets"] = [{"volume": p["volume"], "dtype": p["volume_dtype"],
                       "volume_bytes": p["volume_bytes"], "peak_rss_bytes": p["peak_rss_bytes"],
                       "budget_bytes": p["volume_bytes"] + BUDGET, "render_s": p["render_s"],
                       "met": p["peak_rss_bytes"] <= p["volume_bytes"] + BUDGET}
                      for p in ok if p["mode"] == "single" and max(p["volume_shape"]) == side]
    return out


def plot(points: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sized = sorted((p for p in points if p["kind"] == "size" and "error" not in p),
                   key=lambda p: p["volume_bytes"])
    if not sized:
        return
    side = [p["volume_shape"][0] for p in sized]
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.6))
    ax[0].plot(side, [p["render_s"] for p in sized], "o-")
    ax[0].set_ylabel(f"render time at {sized[0]['size']}x{sized[0]['size']} (s)")
    ax[1].plot(side, [p["peak_rss_bytes"] / GIB for p in sized], "o-", label="peak RSS")
    ax[1].plot(side, [p["volume_bytes"] / GIB for p in sized], "k--", label="volume bytes")
    ax[1].plot(side, [(p["volume_bytes"] + BUDGET) / GIB for p in sized], "r:",
               label="target: bytes + 2 GiB")
    ax[1].set_ylabel("GiB")
    ax[1].legend(fontsize=8)
    for a in ax:
        a.set_xscale("log", base=2)
        a.set_xlabel("volume side (scene:miranda, float32)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def report(path: Path) -> None:
    rep = json.loads(path.read_text())
    print("| volume | devices | mode | image | load (s) | render (s) | peak RSS (MiB) | "
          "volume (MiB) | max abs diff vs 1 device |")
    print("|---|---|---|---|---|---|---|---|---|")
    for p in rep["points"]:
        if "error" in p:
            print(f"| {p['spec']} | {p['devices']} | {p['mode']} | {p['size']} | error: "
                  f"{p['error'].splitlines()[-1][:80]} |||||")
            continue
        diff, name = p.get("max_abs_diff"), Path(p["spec"].split(":", 1)[-1]).name
        print(f"| {name} | {p['devices']} | {p['mode']} | {p['size']} | "
              f"{p['load_s']:.1f} | {p['render_s']:.3f} | {p['peak_rss_bytes'] / 2**20:.0f} | "
              f"{p['volume_bytes'] / 2**20:.0f} | {'' if diff is None else f'{diff:.1e}'} |")
    print(json.dumps(rep["summary"], indent=1))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_argument_group("one point (run by the benchmark itself)")
    ap.add_argument("command", nargs="?", default="run", choices=("run", "point"))
    ap.add_argument("--quick", action="store_true", help="volumes up to 256^3, minutes")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--report", type=Path, default=None, help="print a results file")
    ap.add_argument("--timeout", type=int, default=1800, help="seconds per point")
    sub.add_argument("--spec")
    sub.add_argument("--size", type=int)
    sub.add_argument("--mode", default="single")
    sub.add_argument("--devices", type=int, default=1)
    args = ap.parse_args(argv)
    if args.report:
        return report(args.report)
    if args.command == "point":
        from pixorjax.bench.scale import measure_render

        r = measure_render(args.spec, args.size, mode=args.mode, devices=args.devices,
                           reference=args.mode != "single")
        print(json.dumps(r))
        return None
    import pixorjax  # noqa: F401  (fails early when the package is missing)
    from pixorjax.eval.timing import machine_info
    from pixorjax.io import safe_io

    out = args.out or RESULTS / ("bench_scale_quick.json" if args.quick else "bench_scale.json")
    rep = {"machine": machine_info(), "quick": args.quick, "points": [], "summary": {},
           "note": "simulated CPU devices share this machine's cores: the device sweep "
                   "shows overhead, not a speed-up"}
    points = plan(args.quick)
    for i, p in enumerate(points):
        print(f"[{i + 1}/{len(points)}] {p['spec']} {p['mode']} x{p['devices']} "
              f"at {p['size']}", flush=True)
        r = run_point(p, args.timeout)
        rep["points"].append(r)
        rep["summary"] = summary(rep["points"])
        safe_io.write_text(out, json.dumps(rep, indent=1))
        print("   " + ("error: " + r["error"].splitlines()[-1] if "error" in r else
                       f"render {r['render_s']:.3f} s, peak {r['peak_rss_bytes'] / 2**20:.0f} "
                       f"MiB, volume {r['volume_bytes'] / 2**20:.0f} MiB"), flush=True)
    plot(rep["points"], out.with_suffix(".png"))
    print(json.dumps(rep["summary"], indent=1))
    return None


if __name__ == "__main__":
    main()
