"""Where the exact renderer's time goes: XLA ops by total time, from a jax profiler trace.

    python experiments/profile_render.py [--volume scene:tooth] [--size 512] [--top 12]

Prints one JSON object: per XLA op (fusion) the milliseconds per render and calls per
render, plus the machine. Names are XLA's; group them by the loops they sit in.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import sys
import tempfile

import jax

import pixorjax as pj
from pixorjax.eval.timing import machine_info


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--volume", default="scene:tooth")
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--top", type=int, default=12)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    vol = pj.load_volume(args.volume)
    tf = pj.random_tf(jax.random.key(0), pj.default_palette(vol), alpha_max=0.3)
    cam = pj.Camera.orbit(30.0, 20.0, 3.5, size=(args.size, args.size))
    render = pj.make_render_fn(pj.RenderConfig())
    render(vol, cam, tf).block_until_ready()
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            for _ in range(args.repeats):
                render(vol, cam, tf).block_until_ready()
        trace = sorted(glob.glob(f"{d}/**/*.trace.json.gz", recursive=True))[-1]
        events = [e for e in json.load(gzip.open(trace))["traceEvents"] if e.get("ph") == "X"]
    total, calls = collections.Counter(), collections.Counter()
    for e in events:
        total[e["name"]] += e["dur"]
        calls[e["name"]] += 1
    ops = [{"op": k, "ms_per_render": v / args.repeats / 1e3,
            "calls_per_render": calls[k] // args.repeats}
           for k, v in total.most_common() if not k.startswith(("$", "ThunkExecutor"))]
    out = {"volume": vol.name, "image": [args.size, args.size],
           "render_ms": total["ThunkExecutor::Execute"] / args.repeats / 1e3,
           "top_ops": ops[:args.top], "machine": machine_info()}
    json.dump(out, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
