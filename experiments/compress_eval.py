"""Image compression with ray classification (paper Sec. 3.5.2, Table 6).

For each volume with a trained model in experiments/runs/ (see cluster_eval.py), one
view is clustered once (PixOrNet latents, mini-batch k-means at --ratio) and rendered by
Algorithm 1 under --tfs random TFs; every image is compressed by our lossless codec
(:mod:`pixorjax.compress`, with and without its 2-D prediction) and by JPEG, PNG, WebP
lossless, zlib, lzma and zstd (:mod:`pixorjax.compare_codecs`). Our decode is checked bit
for bit against the 8-bit cluster-rendered image. Writes results/compress/table6_<size>
.json (per-TF sizes, medians, targets, machine, command) and prints Table 6 as markdown
(the median over the TFs of every number).

  .venv/bin/python experiments/compress_eval.py [--volumes A,B] [--size 256] [--tfs 3]
  .venv/bin/python experiments/compress_eval.py report [--size 256]

Logic lives in pixorjax (applications, compress, compare_codecs); this file only
orchestrates.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

import pixorjax as pj
from pixorjax import applications, compare_codecs, compress
from pixorjax.bench import machine_info, peak_rss_mb
from pixorjax.image import to_uint8

sys.path.insert(0, str(Path(__file__).resolve().parent))
import cluster_eval as ce  # noqa: E402
from cluster_eval import DEFAULT, _load, _stem, _write  # noqa: E402

CODECS = compare_codecs.LOSSLESS + compare_codecs.LOSSY
SHOWN = ("ours", "ours_paper", "jpeg75", "jpeg95", "jpeg95_444", "png", "webp", "zlib", "lzma",
         "zstd")


def _median(values) -> float:
    v = [x for x in values if x is not None and np.isfinite(x)]
    return float(np.median(v)) if v else float("nan")


def one_volume(name: str, args, log) -> dict:
    volume, model, palette, step, align = _load(name)
    settings = applications.ClusterSettings(ratio=args.ratio, size=args.size,
                                            view=tuple(args.view), step=step, align=align,
                                            kmeans=args.kmeans, seed=args.seed)
    t0 = time.perf_counter()
    cv = applications.cluster_view_for(model, volume, palette, settings)
    log(f"== {name}: {cv.index.size} foreground rays of {args.size ** 2}, "
        f"{cv.num_clusters} clusters ({time.perf_counter() - t0:.1f} s)")
    keys = jax.random.split(jax.random.key(args.seed), args.tfs)
    runs = []
    for i, key in enumerate(keys):
        tf = pj.random_tf(key, palette, alpha_max=args.alpha_max)
        img = cv.image(tf)
        ids, alpha, colors = compress.cluster_ids(img, cv.index, cv.labels)
        t1 = time.perf_counter()
        data = compress.encode_image(ids, alpha, colors)
        t2 = time.perf_counter()
        back = compress.to_rgba(*compress.decode_image(data))
        t3 = time.perf_counter()
        exact = bool(np.array_equal(back, to_uint8(img)))
        if not exact:
            raise RuntimeError(f"{name}, TF {i}: the decoded image differs from the 8-bit "
                               f"cluster-rendered image")
        sizes = compare_codecs.codec_sizes(ids, alpha, colors, codecs=CODECS)
        table = {c: compare_codecs.table6_entry(v, *ids.shape) for c, v in sizes.items()}
        runs.append({"tf": i, "colors": int(colors.shape[0]), "bit_exact": exact,
                     "encode_s": t2 - t1, "decode_s": t3 - t2, "sizes": sizes,
                     "table6": table})
        log(f"  TF {i}: ours {sizes['ours']['bytes']} B ({table['ours']['pct']:.2f}%), "
            f"jpeg75 {sizes['jpeg75']['bytes']} B ({sizes['jpeg75']['psnr']:.1f} dB), png "
            f"{sizes['png']['bytes']} B, webp {sizes['webp']['bytes']} B; encode "
            f"{1e3 * (t2 - t1):.0f} ms, decode {1e3 * (t3 - t2):.0f} ms")
    codecs = list(runs[0]["sizes"])
    median = {}
    for c in codecs:
        fields = sorted({k for r in runs for k in r["table6"][c]} |
                        {k for r in runs for k in ("bytes", "psnr", "id_bytes", "alpha_bytes")
                         if k in r["sizes"][c]})
        median[c] = {k: _median([r["table6"][c].get(k, r["sizes"][c].get(k)) for r in runs])
                     for k in fields}
    ours = [r["sizes"]["ours"]["bytes"] for r in runs]
    targets = {other: {"tfs_met": int(sum(o <= r["sizes"][other]["bytes"]
                                          for o, r in zip(ours, runs, strict=True))),
                       "tfs": len(runs),
                       "median_ratio": _median([o / r["sizes"][other]["bytes"]
                                                for o, r in zip(ours, runs, strict=True)])}
               for other in ("jpeg75", "png")}
    return {"volume": volume.name, "foreground_rays": int(cv.index.size),
            "pixels": args.size ** 2, "clusters": cv.num_clusters, "setup_s": cv.setup_s,
            "runs": runs, "median": median, "targets": targets,
            "encode_s_median": _median([r["encode_s"] for r in runs]),
            "decode_s_median": _median([r["decode_s"] for r in runs])}


def markdown(report: dict) -> str:
    """Table 6 (long form per volume, medians over the TFs) and an overview."""
    vols = report["volumes"]
    lines = [f"Table 6 ({report['config']['size']}^2 pixels, median over "
             f"{report['config']['tfs']} random TFs; % of the 4 x 8-bit RGBA original; id "
             "part against 3 bytes a pixel, alpha part against 1 byte):", "",
             "| volume | codec | rate | % of original | id part: rate (%) | alpha part: rate "
             "(%) | PSNR (dB) |", "|---|---|---|---|---|---|---|"]
    for name, v in vols.items():
        for c in SHOWN:
            m = v["median"].get(c)
            if m is None:
                continue

            def part(p, m=m):
                return f"{m[p + '_rate']:.2f} ({m[p + '_pct']:.2f}%)" if \
                    np.isfinite(m.get(p + "_rate", np.nan)) else ""
            ps = f"{m['psnr']:.2f}" if np.isfinite(m.get("psnr", np.nan)) else "lossless"
            lines.append(f"| {name} | {c} | {m['rate']:.2f} | {m['pct']:.2f}% | {part('id')} "
                         f"| {part('alpha')} | {ps} |")
    lines += ["", "Targets (ours, 2-D prediction chosen per stream): TFs where ours <= the "
              "other codec, and the median size ratio ours / other:", "",
              "| volume | clusters | ours <= jpeg75 | ours / jpeg75 | ours <= png | ours / png "
              "| encode | decode |", "|---|---|---|---|---|---|---|---|"]
    for name, v in vols.items():
        t = v["targets"]
        lines.append(f"| {name} | {v['clusters']} | {t['jpeg75']['tfs_met']}/{t['jpeg75']['tfs']}"
                     f" | {t['jpeg75']['median_ratio']:.2f} | {t['png']['tfs_met']}/"
                     f"{t['png']['tfs']} | {t['png']['median_ratio']:.2f} | "
                     f"{1e3 * v['encode_s_median']:.0f} ms | "
                     f"{1e3 * v['decode_s_median']:.0f} ms |")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    cs = applications.ClusterSettings()
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("part", nargs="?", default="run", choices=("run", "report"))
    ap.add_argument("--volumes", default=",".join(DEFAULT),
                    help="scene:NAME or a file name in shared/volumes, comma-separated")
    ap.add_argument("--size", type=int, default=256, help="image side (default 256)")
    ap.add_argument("--tfs", type=int, default=3, help="random TFs per volume (default 3)")
    ap.add_argument("--ratio", type=float, default=cs.ratio)
    ap.add_argument("--alpha-max", type=float, default=1.0,
                    help="upper opacity bound of the random TFs (default 1)")
    ap.add_argument("--view", type=lambda t: tuple(float(x) for x in t.split(",")),
                    default=cs.view, help="AZ,EL in degrees (default 30,20)")
    ap.add_argument("--kmeans", default="minibatch", choices=("kmeans", "minibatch"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None,
                    help="results JSON (default <results>/compress/table6_<size>.json)")
    ce.add_root_options(ap)
    return ap


def main(argv=None) -> None:
    ap = build_parser()
    args = ap.parse_args(argv)
    ce.apply_root_options(args)
    path = Path(args.out) if args.out else ce.RESULTS / "compress" / f"table6_{args.size}.json"
    if args.part == "report":
        print(markdown(json.loads(path.read_text())))
        return
    volumes = [v for v in args.volumes.split(",") if v]
    config = {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()
              if k not in ("part", "out")}
    config["volumes"] = volumes
    report = {"command": " ".join([sys.executable, *sys.argv]), "config": config,
              "machine": machine_info(), "volumes": {}}
    t0 = time.perf_counter()
    for name in volumes:
        report["volumes"][_stem(name)] = one_volume(name, args, lambda s: print(s, flush=True))
        report["seconds"] = time.perf_counter() - t0
        report["peak_rss_mb"] = peak_rss_mb()
        _write(path, report)  # after each volume: nothing measured is lost
    print(markdown(report), flush=True)


if __name__ == "__main__":
    main()
