"""A fresh process's first frames with JAX's persistent compilation cache off, empty and
filled by the process before (pixorjax.bench.cold_start): at each of three cameras, the
first image after the move (exact), the setup finished and the first re-render, in
exact frames. Writes
results/cold_start/<volume>_<size>.json after each volume and prints a table.

  PYTHONPATH=. .venv/bin/python experiments/cold_start.py [--volumes scene:tooth,...]
      [--sizes 256,512] [--method probe]

Logic lives in pixorjax (bench.cold_start); this file orchestrates.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))

import cluster_eval as ce  # noqa: E402

from pixorjax.bench.cold_start import CAMERAS, MODES, run_child  # noqa: E402
from pixorjax.eval.timing import machine_info  # noqa: E402


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--volumes", default=",".join(ce.DEFAULT))
    ap.add_argument("--sizes", default="256,512")
    ap.add_argument("--method", default="probe")
    ce.add_root_options(ap)
    args = ap.parse_args(argv)
    ce.apply_root_options(args)
    rows = ["| volume | size | cache | first image (exact): first / second / third camera "
            "| setup finished: first / second / third | re-render: first / second / third "
            "| import and load (s) |", "|---" * 7 + "|"]
    for name in [v for v in args.volumes.split(",") if v]:
        for size in ce.int_list(ap, "--sizes", args.sizes, 8):
            rep = {"volume": name, "size": size, "method": args.method,
                   "machine": machine_info(), "modes": {}}
            with tempfile.TemporaryDirectory(prefix="pixorjax-cold-") as folder:
                for mode in MODES:
                    out = run_child(ce._spec(name), size, args.method,
                                    None if mode == "off" else folder)
                    rep["modes"][mode] = out
                    if "error" in out:
                        print(f"  {name} {size} {mode}: {out['error']}", flush=True)
                        continue
                    cams = [out[c] for c in CAMERAS]
                    rows.append(f"| {Path(name).name} | {size} | {mode} | "
                                + " / ".join(f"{c['first_image_frames']:.1f}" for c in cams)
                                + " | " + " / ".join(f"{c['setup_frames']:.1f}" for c in cams)
                                + " | " + " / ".join(f"{c['render_frames']:.1f}" for c in cams)
                                + f" | {out['import_s']:.1f} |")
                    print(rows[-1], flush=True)
            ce._write(ce.RESULTS / "cold_start" / f"{ce._stem(name)}_{size}.json", rep)
    print("\n".join(rows))


if __name__ == "__main__":
    main()
