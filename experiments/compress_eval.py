"""Image compression with ray classification (paper Sec. 3.5.2, Table 6).

For each volume with a trained model in experiments/runs/ (see cluster_eval.py), one
view is clustered once (PixOrNet latents, mini-batch k-means at --ratio) and rendered by
Algorithm 1 under --tfs random TFs; every image is compressed by our lossless codec
(:mod:`pixorjax.codec.pxjc`, with and without its 2-D prediction) and by JPEG, PNG, WebP
lossless, zlib, lzma and zstd (:mod:`pixorjax.eval.codecs`). Our decode is checked bit
for bit against the 8-bit cluster-rendered image. Writes results/compress/table6_<size>
.json (per-TF sizes, medians, targets, machine, command) and prints Table 6 as markdown
(the median over the TFs of every number).

  .venv/bin/python experiments/compress_eval.py [--volumes A,B] [--size 256] [--tfs 3]
  .venv/bin/python experiments/compress_eval.py alpha [--size 256]
  .venv/bin/python experiments/compress_eval.py report [--size 256]

JPEG has no alpha channel: the ``jpeg*_pngalpha`` codecs store it next to the JPEG as an
8-bit greyscale PNG, so that their size holds the same RGBA as every other column, and
those are the JPEG columns of the main table. ``alpha`` adds them to the images of an
earlier run's JSON (made before they existed) without its trained models: Algorithm 1's
alpha is each ray's own Eq. 4 value, which does not depend on the clustering, so the
alpha planes are rendered again with a stand-in clustering of as many clusters and are
checked against the sizes that run recorded for the alpha streams of ours, ours_paper,
zlib, lzma and zstd (any difference is an error); the PNG of each plane is added to that
run's JPEG RGB bytes, and the medians and targets are made again.

Logic lives in pixorjax (applications, codec, compare_codecs); this file only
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
from pixorjax import methods as classifiers
from pixorjax.apps import clustered as applications
from pixorjax.cluster import clustering as cluster
from pixorjax.codec.ids import cluster_ids, to_rgba
from pixorjax.codec.pxjc import decode_image, encode_image
from pixorjax.core.image import to_uint8
from pixorjax.eval import codecs as compare_codecs
from pixorjax.eval.timing import machine_info, peak_rss_mb
from pixorjax.methods.settings import ClusterSettings

sys.path.insert(0, str(Path(__file__).resolve().parent))
import cluster_eval as ce  # noqa: E402
from cluster_eval import DEFAULT, _load, _stem, _write  # noqa: E402

CODECS = compare_codecs.LOSSLESS + compare_codecs.LOSSY
SHOWN = ("ours", "ours_paper", "jpeg75_pngalpha", "jpeg95_pngalpha", "jpeg95_444_pngalpha",
         "jpeg75", "jpeg95", "jpeg95_444", "png", "webp", "zlib", "lzma", "zstd")
TARGETS = ("jpeg75_pngalpha", "jpeg75", "png")  # ours <= each, per TF
JPEG_RGB = ("jpeg75", "jpeg95", "jpeg75_444", "jpeg95_444")  # the RGB-only JPEGs
ALPHA_CHECKED = ("ours", "ours_paper", "zlib", "lzma", "zstd")  # alpha streams kept apart


def _median(values) -> float:
    v = [x for x in values if x is not None and np.isfinite(x)]
    return float(np.median(v)) if v else float("nan")


def one_volume(name: str, args, log) -> dict:
    volume, model, palette, step, align = _load(name)
    settings = ClusterSettings.of(ratio=args.ratio, size=args.size,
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
        ids, alpha, colors = cluster_ids(img, cv.index, cv.labels)
        t1 = time.perf_counter()
        data = encode_image(ids, alpha, colors)
        t2 = time.perf_counter()
        back = to_rgba(*decode_image(data))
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
            f"jpeg75 + PNG alpha {sizes['jpeg75_pngalpha']['bytes']} B "
            f"({sizes['jpeg75']['psnr']:.1f} dB), png {sizes['png']['bytes']} B, webp "
            f"{sizes['webp']['bytes']} B; encode {1e3 * (t2 - t1):.0f} ms, decode "
            f"{1e3 * (t3 - t2):.0f} ms")
    return {"volume": volume.name, "foreground_rays": int(cv.index.size),
            "pixels": args.size ** 2, "clusters": cv.num_clusters, "setup_s": cv.setup_s,
            "runs": runs, **summarize(runs)}


def summarize(runs: list) -> dict:
    """``median`` (every number of every codec, median over the TFs), ``targets`` (per
    codec of TARGETS: TFs where ours is at most its size, and the median size ratio) and
    the median encode and decode seconds of one volume's runs."""
    median = {}
    for c in runs[0]["sizes"]:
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
               for other in TARGETS if other in runs[0]["sizes"]}
    return {"median": median, "targets": targets,
            "encode_s_median": _median([r["encode_s"] for r in runs]),
            "decode_s_median": _median([r["decode_s"] for r in runs])}


class _StandIn(classifiers.Classifier):
    """``clusters`` clusters (at most the budget) of no meaning: ray i in cluster i mod
    k, ray i < k its representative. Algorithm 1's alpha of every ray is its own Eq. 4
    value, the same under any clustering."""

    name = "stand_in"

    def __init__(self, clusters: int):
        self.clusters = clusters

    def clustering(self, view, k):
        f, k = view.num_fg, min(k, self.clusters)
        return cluster.Clustering(labels=np.arange(f, dtype=np.int32) % k,
                                  representative=np.arange(k, dtype=np.int32),
                                  centers=np.zeros((k, 1), np.float32))

    def ray_features(self, view):
        return None


def add_png_alpha(name: str, v: dict, config: dict, args, log) -> dict:
    """One volume's entry of an earlier run (``v``, made with ``config``) with the
    ``_pngalpha`` JPEGs added to every TF's sizes (see the module docstring)."""
    volume = pj.load_volume(ce._spec(name))
    palette = pj.default_palette(volume, args.groups)
    settings = ClusterSettings.of(
        ratio=config["ratio"], size=config["size"], view=tuple(config["view"]),
        step=args.step, align=args.align, kmeans=config["kmeans"], seed=config["seed"])
    cv = applications.cluster_view_for(None, volume, palette, settings,
                                       method=_StandIn(v["clusters"]))
    if (cv.index.size, cv.num_clusters) != (v["foreground_rays"], v["clusters"]):
        raise SystemExit(f"{name}: {cv.index.size} foreground rays and {cv.num_clusters} "
                         f"clusters here, {v['foreground_rays']} and {v['clusters']} in the "
                         "run: not its view")
    keys = jax.random.split(jax.random.key(config["seed"]), config["tfs"])
    h, w = cv.height, cv.width
    for run, key in zip(v["runs"], keys, strict=True):
        tf = pj.random_tf(key, palette, alpha_max=config["alpha_max"])
        alpha = to_uint8(cv.image(tf))[..., 3]
        got = compare_codecs.codec_sizes(np.zeros((h, w), np.uint16), alpha,
                                         np.zeros((1, 3), np.uint8), codecs=ALPHA_CHECKED)
        for c in got:
            if got[c]["alpha_bytes"] != run["sizes"][c]["alpha_bytes"]:
                raise SystemExit(f"{name}, TF {run['tf']}: the alpha plane made here codes "
                                 f"to {got[c]['alpha_bytes']} B by {c}, the run's to "
                                 f"{run['sizes'][c]['alpha_bytes']} B: not the same plane")
        run["alpha_checked"] = sorted(got)
        for base in JPEG_RGB:
            entry = compare_codecs.with_png_alpha(run["sizes"][base], alpha)
            run["sizes"][f"{base}_pngalpha"] = entry
            run["table6"][f"{base}_pngalpha"] = compare_codecs.table6_entry(entry, h, w)
        log(f"  {name}, TF {run['tf']}: alpha plane checked ({', '.join(sorted(got))}); "
            f"PNG alpha {run['sizes']['jpeg75_pngalpha']['alpha_bytes']} B")
    return {**v, **summarize(v["runs"]), "png_alpha": "added by compress_eval.py alpha"}


def main_table(report: dict) -> str:
    """The README's Table 6: every column stores the same 8-bit RGBA (the JPEG columns
    their RGB as JPEG and the alpha as an 8-bit PNG), % of the original, medians."""
    cols = [("ours", "ours"), ("ours_paper", "ours, paper's flat streams")]
    jpegs = [("jpeg75_pngalpha", "JPEG q75 + PNG alpha (PSNR of the RGB)"),
             ("jpeg95_444_pngalpha", "JPEG q95 4:4:4 + PNG alpha (PSNR)")]
    rest = [("png", "PNG"), ("webp", "WebP lossless"), ("lzma", "lzma")]
    lines = ["| volume | clusters | " + " | ".join(t for _, t in cols) + " | id part | alpha "
             "part | " + " | ".join(t for _, t in jpegs + rest) + " |", "|---" * 11 + "|"]
    for name, v in report["volumes"].items():
        m = v["median"]
        if not all(c in m for c, _ in cols + jpegs + rest):
            continue
        cells = [f"{m[c]['pct']:.2f}%" for c, _ in cols]
        cells += [f"{m['ours']['id_pct']:.2f}%", f"{m['ours']['alpha_pct']:.2f}%"]
        cells += [f"{m[c]['pct']:.2f}% ({m[c]['psnr']:.1f} dB)" for c, _ in jpegs]
        cells += [f"{m[c]['pct']:.2f}%" for c, _ in rest]
        lines.append(f"| {name} | {v['clusters']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def markdown(report: dict) -> str:
    """Table 6 as in the README, its long form per volume (medians over the TFs) and the
    targets."""
    vols = report["volumes"]
    lines = [f"Table 6 ({report['config']['size']}^2 pixels, median over "
             f"{report['config']['tfs']} random TFs; % of the 4 x 8-bit RGBA original; id "
             "part against 3 bytes a pixel, alpha part against 1 byte):", "",
             main_table(report), "", "The long form (`_pngalpha`: the JPEG of the RGB plus "
             "the alpha as an 8-bit PNG; plain `jpeg`: the RGB alone, no alpha stored):", "",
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
    heads = [t for t in TARGETS if any(t in v["targets"] for v in vols.values())]
    lines += ["", "Targets (ours, 2-D prediction chosen per stream): TFs where ours <= the "
              "other codec, and the median size ratio ours / other:", "",
              "| volume | clusters | " + " | ".join(f"ours <= {t} | ours / {t}" for t in heads)
              + " | encode | decode |", "|---|---|" + "---|---|" * len(heads) + "---|---|"]
    for name, v in vols.items():
        t = v["targets"]
        cells = [f"{t[o]['tfs_met']}/{t[o]['tfs']} | {t[o]['median_ratio']:.2f}" if o in t
                 else " | " for o in heads]
        lines.append(f"| {name} | {v['clusters']} | " + " | ".join(cells) + " | "
                     f"{1e3 * v['encode_s_median']:.0f} ms | "
                     f"{1e3 * v['decode_s_median']:.0f} ms |")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    cs = ClusterSettings()
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("part", nargs="?", default="run", choices=("run", "alpha", "report"))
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
    ce.add_model_free_options(ap, "alpha (the earlier run's view without its models)",
                              cs.step, cs.align)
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
    if args.part == "alpha":
        report = json.loads(path.read_text())
        names = report["config"]["volumes"]
        for name in names:
            v = report["volumes"][_stem(name)]
            report["volumes"][_stem(name)] = add_png_alpha(name, v, report["config"], args,
                                                           lambda s: print(s, flush=True))
        report.setdefault("commands", [report["command"]]).append(
            " ".join([sys.executable, *sys.argv]))
        _write(path, report)
        print(markdown(report), flush=True)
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
