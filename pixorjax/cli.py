"""Command-line entry point: ``pixorjax render | demo | info | train | evaluate |
compress | decompress`` and ``pixorjax --version``.

A thin layer: it parses arguments, calls the library and prints. All maths lives in the
library modules. Bad input (malformed options, missing or unreadable files, unknown
scenes, out-of-range values, requests whose memory estimate (:mod:`pixorjax.limits`)
exceeds what is free) ends with a one-line ``error:`` message on stderr and exit
status 2, before any work or output, never a traceback; warnings print as one
``warning:`` line. ``evaluate`` exits 1, with one ``error:`` line, when some
methods failed; its report then holds the other methods' scores and the errors.

Default transfer function (``render`` without ``--tf`` / ``--random-tf``): the ramp colours
of ``default_palette(volume, --groups)`` with an opacity rising linearly from 0 to 0.1
inside every group (``make_tf(palette, alpha_range=[[0, 0.1]] * m)``): translucent enough
to show inner structure at step 1.
"""

from __future__ import annotations

import argparse
import functools
import math
import sys
import warnings
from pathlib import Path

import jax
import numpy as np

import pixorjax as pj
from pixorjax import cluster, limits
from pixorjax.applications import INTERACTIVE_KMEANS
from pixorjax.bench import compile_timed, timed
from pixorjax.renderer import cached_fn
from pixorjax.scenes import DEFAULT_SCENE

EXIT_USAGE = 2
DEFAULT_ALPHA_RANGE = (0.0, 0.1)  # per-group opacity range of the default TF
RANDOM_ALPHA_MAX = 0.3  # default upper opacity bound of random TFs (--random-tf, demo)


# --------------------------------------------------------------------------- parsing


class _Parser(argparse.ArgumentParser):
    """argparse, but usage errors are one line: ``PROG: error: MESSAGE (see PROG -h)``."""

    def error(self, message):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see '{self.prog} -h')\n")


def _numbers(text: str, count: int, form: str) -> list[float]:
    parts = text.split(",")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected {form}, got {text!r}")
    return values


def _view(text: str) -> tuple[float, float]:
    az, el = _numbers(text, 2, "AZ,EL in degrees (e.g. 30,20)")
    if not -90.0 < el < 90.0:
        raise argparse.ArgumentTypeError(f"elevation must be in (-90, 90) degrees, got {text!r}")
    return az, el


def _size(text: str) -> tuple[int, int]:
    parts = text.split(",")
    try:
        wh = [int(p) for p in parts]
    except ValueError:
        wh = []
    if len(wh) == 1:
        wh = wh * 2
    if len(wh) != 2 or min(wh) < 1:
        raise argparse.ArgumentTypeError(
            f"expected W,H (or N for N,N) as positive integers, got {text!r}")
    _check(limits.image_rays, wh[0], wh[1], "")
    return wh[0], wh[1]


def _check(fn, *args):
    """``fn(*args)`` with its ValueError as an argparse error."""
    try:
        return fn(*args)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err).strip()) from None


def _int_in(lo: int, hi: int, why: str = ""):
    """An argparse type: an integer in [lo, hi]."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            v = None
        if v is None or not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"must be an integer in [{lo}, {hi}]{why}, got "
                                             f"{text!r}")
        return v

    return parse


_positive_int = _int_in(1, limits.INT32_MAX)
_seed = _int_in(0, limits.MAX_SEED, " (32-bit seeds)")
_groups = _int_in(1, limits.MAX_GROUPS)


def _seed_batch(text: str) -> int:
    v = _int_in(1, 4096)(text)
    if v & (v - 1):
        raise argparse.ArgumentTypeError(f"must be a power of two, got {text!r}")
    return v


def _side(text: str, least: int = 1) -> int:
    """An image side N (N x N rays)."""
    n = _int_in(least, limits.INT32_MAX, "" if least == 1 else " (SSIM's 7x7 window)")(text)
    _check(limits.image_rays, n, n, "")
    return n


def _eval_side(text: str) -> int:
    return _side(text, limits.MIN_SSIM_SIDE)


def _rgb(text: str) -> tuple[float, float, float]:
    rgb = _numbers(text, 3, "R,G,B with each value in [0, 1]")
    if not all(0.0 <= c <= 1.0 for c in rgb):
        raise argparse.ArgumentTypeError(f"expected R,G,B with each value in [0, 1], got {text!r}")
    return rgb[0], rgb[1], rgb[2]


def _value_range(text: str) -> tuple[float, float]:
    lo, hi = _numbers(text, 2, "LO,HI as two finite numbers (e.g. 0,255)")
    if not lo < hi:
        raise argparse.ArgumentTypeError(f"LO must be below HI, got {text!r}")
    return lo, hi


def _float_in(lo: float, hi: float, *, lo_open: bool, hi_open: bool, unit: str = ""):
    """An argparse type: a finite float in the interval (lo|[lo, hi)|hi]."""
    text_range = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}{unit}"

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            v = float("nan")
        ok = math.isfinite(v) and (v > lo if lo_open else v >= lo) and (
            v < hi if hi_open else v <= hi)
        if not ok:
            raise argparse.ArgumentTypeError(f"must be in {text_range}, got {text!r}")
        return v

    return parse


_positive_float = _float_in(0.0, math.inf, lo_open=True, hi_open=True)
_early_stop = _float_in(0.0, 1.0, lo_open=False, hi_open=True)
_alpha_max = _float_in(0.0, 1.0, lo_open=True, hi_open=False)
_unit_closed = _float_in(0.0, 1.0, lo_open=False, hi_open=False)
_fov = _float_in(0.0, 180.0, lo_open=True, hi_open=True, unit=" degrees")
_percentile = _float_in(0.0, 50.0, lo_open=False, hi_open=True)


def _add_value_options(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--value-range", type=_value_range, default=None, metavar="LO,HI",
                   help="file values mapped to [0, 1] (outside: clipped), instead of their "
                        "min and max: for fill values or outliers (not for scenes)")
    g.add_argument("--clip-percentile", type=_percentile, default=None, metavar="P",
                   help="map the P-th to the (100 - P)-th percentile to [0, 1] (not for "
                        "scenes)")


def _add_camera_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--distance", type=_positive_float, default=4.0, metavar="D",
                   help="camera distance from the box centre, world units (default 4; the "
                        "box's longest side spans [-1, 1])")
    p.add_argument("--fov", type=_fov, default=35.0, metavar="DEG",
                   help="vertical field of view in degrees (default 35)")
    p.add_argument("--ortho", action="store_true", help="orthographic (parallel) projection")
    p.add_argument("--step", type=_positive_float, default=1.0, metavar="S",
                   help="sample spacing in voxel units (default 1)")
    p.add_argument("--early-stop", type=_early_stop, default=0.0, metavar="T",
                   help="stop a ray once its transmittance drops below T (default 0: exact)")
    p.add_argument("--groups", type=_groups, default=None, metavar="M",
                   help="number of colour groups of the default palette (default: the "
                        "volume's suggested palette, else 9 quantile groups)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="pixorjax", description=__doc__.split("\n\n")[0])
    parser.add_argument("--version", action="version", version=f"pixorjax {pj.__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    r = sub.add_parser("render", help="render one image of a volume",
                       description="Render one exact DVR image of VOLUME to a PNG.")
    r.add_argument("volume", metavar="VOLUME",
                   help="volume file (.raw, .nrrd, .nhdr, .nii, .nii.gz, .npy) or scene:NAME"
                        " (e.g. scene:tooth, scene:tooth?resolution=64)")
    tf_group = r.add_mutually_exclusive_group()
    tf_group.add_argument("--tf", metavar="TF.json", help="transfer function file (save_tf "
                          "format); it carries its own palette edges")
    tf_group.add_argument("--random-tf", type=_seed, metavar="SEED",
                          help="random TF from jax.random.key(SEED) on the default palette")
    r.add_argument("--alpha-max", type=_alpha_max, default=RANDOM_ALPHA_MAX, metavar="A",
                   help=f"upper opacity bound of --random-tf (default {RANDOM_ALPHA_MAX})")
    r.add_argument("--view", type=_view, default=(30.0, 20.0), metavar="AZ,EL",
                   help="azimuth and elevation in degrees (default 30,20; write negative "
                        "values as --view=-30,-20)")
    r.add_argument("--size", type=_size, default=(256, 256), metavar="W,H",
                   help="image size in pixels (default 256,256)")
    _add_camera_options(r)
    r.add_argument("--background", type=_rgb, default=(0.0, 0.0, 0.0), metavar="R,G,B",
                   help="opaque colour behind the volume, values in [0, 1] (default 0,0,0)")
    _add_value_options(r)
    r.add_argument("--out", required=True, metavar="IMAGE.png", help="output PNG (RGB)")
    r.add_argument("--save-tf", metavar="TF.json", help="also write the TF used as JSON")
    r.set_defaults(func=_cmd_render)

    d = sub.add_parser("demo", help="render the embedded scene under several views and TFs",
                       description="Render a scene from several views under several random "
                                   "TFs, check the Eq. 2 recolour, write PNGs, TFs and "
                                   "report.json into a folder.")
    d.add_argument("--out", default="demo_out", metavar="DIR",
                   help="output folder (default demo_out)")
    d.add_argument("--scene", default=f"scene:{DEFAULT_SCENE}", metavar="VOLUME",
                   help=f"scene or volume file (default scene:{DEFAULT_SCENE})")
    d.add_argument("--views", type=_positive_int, default=3, metavar="V",
                   help="number of views, spread over the sphere (default 3)")
    d.add_argument("--tfs", type=_positive_int, default=3, metavar="T",
                   help="number of random TFs (default 3)")
    d.add_argument("--size", type=_size, default=(256, 256), metavar="N",
                   help="image size: N (square) or W,H (default 256)")
    d.add_argument("--seed", type=_seed, default=0, help="PRNG seed of the TFs (default 0)")
    d.add_argument("--alpha-max", type=_alpha_max, default=RANDOM_ALPHA_MAX, metavar="A",
                   help=f"upper opacity bound of the random TFs (default {RANDOM_ALPHA_MAX})")
    _add_camera_options(d)
    from pixorjax.demo import DemoConfig

    dc = DemoConfig()
    _add_value_options(d)
    d.add_argument("--model", metavar="DIR",
                   help="PixOrNet checkpoint or run folder (default: the shipped one if it "
                        "matches the scene, else train one)")
    d.add_argument("--train", action="store_true",
                   help="train a model here even where the shipped one matches")
    d.add_argument("--train-seconds", type=_float_in(0.0, 1e9, lo_open=True, hi_open=False,
                                                     unit="s"),
                   default=dc.train_seconds, metavar="S",
                   help=f"training budget when a model is trained (default {dc.train_seconds:g})")
    d.add_argument("--train-cases", type=_positive_int, default=dc.train_cases, metavar="N",
                   help=f"test cases when a model is trained (default {dc.train_cases})")
    d.add_argument("--eval-size", type=_eval_side, default=dc.eval_size, metavar="N",
                   help=f"image side of the ray-classification view (default {dc.eval_size})")
    d.add_argument("--eval-tfs", type=_positive_int, default=dc.eval_tfs, metavar="T",
                   help=f"new random TFs scored there (default {dc.eval_tfs})")
    d.add_argument("--ratio", type=_ratio, default=dc.ratio,
                   help=f"rays ray-cast / foreground rays (default {dc.ratio})")
    d.add_argument("--ratios", type=_ratios, default=dc.ratios, metavar="R,R,...",
                   help="further budgets for Fig. 4 and the speed chart (default "
                        + ",".join(f"{r:g}" for r in dc.ratios) + ")")
    d.add_argument("--kmeans", choices=cluster.METHODS, default=dc.kmeans)
    d.set_defaults(func=_cmd_demo, distance=dc.distance)  # the patterns' distance

    i = sub.add_parser("info", help="describe a volume",
                       description="Print shape, dtype, value range, spacing, box, "
                                   "background, palette and samples per ray of VOLUME.")
    i.add_argument("volume", metavar="VOLUME", help="volume file or scene:NAME")
    _add_value_options(i)
    i.add_argument("--groups", type=_groups, default=None, metavar="M",
                   help="number of colour groups of the palette shown (default: suggested)")
    i.set_defaults(func=_cmd_info)
    _add_train_parser(sub)
    _add_evaluate_parser(sub)
    _add_compress_parsers(sub)
    return parser


def _widths(text: str) -> tuple[int, ...]:
    try:
        w = tuple(int(p) for p in text.split(","))
    except ValueError:
        w = ()
    if not w or min(w) < 1:
        raise argparse.ArgumentTypeError(f"expected comma-separated positive integers, "
                                         f"got {text!r}")
    return w


def _ratio(text: str) -> float:
    return _float_in(0.0, 1.0, lo_open=True, hi_open=False)(text)


def _ratios(text: str) -> tuple[float, ...]:
    return tuple(_ratio(p) for p in text.split(","))


def _methods(text: str) -> tuple[str, ...]:
    from pixorjax.classifiers import check_names

    try:
        return check_names(m for m in text.split(",") if m)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _families(text: str) -> tuple[str, ...]:
    from pixorjax.tf import TF_FAMILIES

    fams = tuple(f for f in text.split(",") if f)
    bad = [f for f in fams if f not in TF_FAMILIES]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown TF families {bad}; known: "
                                         f"{', '.join(TF_FAMILIES)}")
    return fams


def _add_evaluate_parser(sub) -> None:
    from pixorjax.classifiers import names as method_names
    from pixorjax.pipeline import EvalConfig

    ec = EvalConfig()
    e = sub.add_parser(
        "evaluate", help="Algorithm 1 against its baselines at the same ray budget",
        description="Cluster a view's rays by their PixOrNet latents (and by each baseline) "
                    "at the same ray budget, re-render under random TFs, and score every "
                    "method against exact DVR (PSNR, SSIM) with side-by-side timings. "
                    "Without --model a model is trained first (CPU-budget defaults).")
    e.add_argument("volume", metavar="VOLUME", help="volume file or scene:NAME")
    _add_value_options(e)
    e.add_argument("--model", metavar="DIR", action="append", default=None,
                   help="a run folder of 'pixorjax train' (or its checkpoint/ folder); "
                        "repeat it to give a PixOrNet and a metric model")
    e.add_argument("--train-out", metavar="DIR", default=None,
                   help="where to train a model when --model is not given (default "
                        "runs/<volume>)")
    e.add_argument("--max-minutes", type=_positive_float, default=10.0, metavar="MIN",
                   help="training budget when --model is not given (default 10)")
    e.add_argument("--refine", type=_positive_int, default=1, metavar="S",
                   help="when --model is not given: train on value-aware patterns, every "
                        "colour group split into S parts (default 1, the paper's)")
    e.add_argument("--ratio", type=_ratio, default=ec.ratio,
                   help=f"rays ray-cast / foreground rays (default {ec.ratio:g})")
    e.add_argument("--ratios", type=_ratios, default=(), metavar="R,R,...",
                   help="further ratios to sweep for the figures (e.g. 0.02,0.05,0.15,0.3)")
    e.add_argument("--tfs", type=_positive_int, default=ec.tfs,
                   help=f"random TFs scored (default {ec.tfs})")
    e.add_argument("--size", type=_eval_side, default=ec.size, metavar="N",
                   help=f"image side (default {ec.size})")
    e.add_argument("--view", type=_view, default=ec.view, metavar="AZ,EL",
                   help="azimuth and elevation in degrees (default 30,20)")
    e.add_argument("--seed", type=_seed, default=ec.seed, help="PRNG seed (default 0)")
    e.add_argument("--spread", type=_unit_closed, default=ec.spread, metavar="S",
                   help="within-group opacity spread of the random TFs, in [0, 1] (1, the "
                        "default: the full range; 0: constant opacity per group)")
    e.add_argument("--fit-views", type=_positive_int, default=ec.fit_views, metavar="V",
                   help="views whose ray patterns fit the view-independent centroids "
                        f"(pixornet_views; default {ec.fit_views}, as training collects)")
    e.add_argument("--kmeans", choices=cluster.METHODS, default=ec.kmeans,
                   help="scikit-learn KMeans or MiniBatchKMeans, or the JAX k-means of "
                        "pixorjax.kmeans (default kmeans)")
    e.add_argument("--kmeans-iter", type=_int_in(0, 10_000), default=ec.kmeans_iter,
                   metavar="N", help="--kmeans jax: Lloyd iterations at most (0: the seeds "
                   f"are the centres; default {ec.kmeans_iter}; the Viewer uses "
                   f"{INTERACTIVE_KMEANS['kmeans_iter']})")
    e.add_argument("--kmeans-seed-batch", type=_seed_batch, default=ec.kmeans_seed_batch,
                   metavar="B", help="--kmeans jax: k-means++ centres drawn per seeding round, "
                   f"a power of two (default {ec.kmeans_seed_batch}: classic k-means++; the "
                   f"Viewer uses {INTERACTIVE_KMEANS['kmeans_seed_batch']})")
    e.add_argument("--methods", type=_methods, default=ec.methods, metavar="A,B,...",
                   help=f"methods to run (default {','.join(ec.methods)}; registered: "
                        f"{','.join(method_names())})")
    e.add_argument("--alpha-bins", type=_positive_int, default=ec.alpha_bins, metavar="Q",
                   help="Algorithm 1's alpha: Eq. 4 over Q value bins per colour group "
                        "(default 1, the paper's one alpha per group)")
    e.add_argument("--families", type=_families, default=(), metavar="F,F,...",
                   help="further TF families scored with the same clusterings (e.g. "
                        "gaussian: narrow opacity peaks)")
    e.add_argument("--json", metavar="REPORT.json", default=None,
                   help="write the report here (default: print a summary only)")
    e.add_argument("--figures", metavar="DIR", default=None,
                   help="write Fig. 4 and the speed-accuracy chart (needs --ratios)")
    e.set_defaults(func=_cmd_evaluate)


def _add_compress_parsers(sub) -> None:
    from pixorjax.applications import ClusterSettings

    cs = ClusterSettings()
    c = sub.add_parser(
        "compress", help="lossless compression of a cluster-rendered image (PXJC)",
        description="Compress a cluster-rendered image losslessly (paper Sec. 3.5.2): each "
                    "pixel's RGB becomes its cluster id (0 = background), and the id and "
                    "alpha streams are run-length + Huffman coded. INPUT is an RGBA PNG "
                    "(its distinct RGB colours become the ids, at most 65535 besides "
                    "black), or with --model a volume whose view is rendered by "
                    "Algorithm 1 (PixOrNet clusters at --ratio) under a random TF.")
    c.add_argument("input", metavar="INPUT", help="IMAGE.png, or VOLUME with --model")
    c.add_argument("-o", "--out", required=True, metavar="OUT.pxjc", help="output file")
    c.add_argument("--paper", action="store_true",
                   help="the paper's flattened streams only (no 2-D prediction)")
    g = c.add_argument_group("cluster rendering (with --model)")
    _add_value_options(g)
    g.add_argument("--model", metavar="DIR",
                   help="a run folder of 'pixorjax train' for VOLUME")
    g.add_argument("--size", type=_side, default=cs.size, metavar="N",
                   help=f"image side (default {cs.size})")
    g.add_argument("--ratio", type=_ratio, default=cs.ratio,
                   help=f"rays ray-cast / foreground rays (default {cs.ratio:g})")
    g.add_argument("--view", type=_view, default=cs.view, metavar="AZ,EL",
                   help="azimuth and elevation in degrees (default 30,20)")
    g.add_argument("--distance", type=_positive_float, default=cs.distance, metavar="D",
                   help=f"camera distance (default {cs.distance:g})")
    g.add_argument("--tf-seed", type=_seed, default=0, metavar="SEED",
                   help="random TF from jax.random.key(SEED) (default 0)")
    g.add_argument("--alpha-max", type=_alpha_max, default=1.0, metavar="A",
                   help="upper opacity bound of the random TF (default 1)")
    g.add_argument("--kmeans", choices=("kmeans", "minibatch"), default=cs.kmeans,
                   help=f"scikit-learn KMeans or MiniBatchKMeans (default {cs.kmeans})")
    g.add_argument("--seed", type=_seed, default=cs.seed, help="k-means seed (default 0)")
    c.set_defaults(func=_cmd_compress)
    d = sub.add_parser("decompress", help="decode a PXJC file to an RGBA PNG",
                       description="Decode a file of 'pixorjax compress' to the 8-bit "
                                   "RGBA PNG it holds (bit for bit).")
    d.add_argument("input", metavar="IN.pxjc", help="compressed file")
    d.add_argument("-o", "--out", required=True, metavar="OUT.png", help="output RGBA PNG")
    d.set_defaults(func=_cmd_decompress)


def _add_train_parser(sub) -> None:
    from pixorjax.data import PatternConfig
    from pixorjax.evaluate import QualityConfig
    from pixorjax.models import ModelConfig
    from pixorjax.train import TrainConfig

    pc, tc, mc, qc = PatternConfig(), TrainConfig(), ModelConfig(1, 1), QualityConfig()
    t = sub.add_parser(
        "train", help="train PixOrNet+OpNet on a volume",
        description="Collect the ray patterns of VOLUME from views over the sphere, train "
                    "PixOrNet+OpNet on random test cases (early stopping on the validation "
                    "loss), then score it: contribution errors on the test split (paper "
                    "Table 2) and the network as the renderer against exact DVR (Table 3). "
                    "Writes run.json, patterns.npy, checkpoint/ and report.json into --out.")
    t.add_argument("volume", metavar="VOLUME", help="volume file or scene:NAME")
    t.add_argument("--out", required=True, metavar="DIR", help="run folder")
    _add_value_options(t)
    t.add_argument("--groups", type=_groups, default=None, metavar="M",
                   help="colour groups of the default palette (default: the volume's)")
    t.add_argument("--embedding", choices=("pixornet", "metric"), default="pixornet",
                   help="pixornet: the paper's PixOrNet+OpNet (default); metric: the learned "
                        "metric embedding of 'evaluate --methods metric' (pixorjax.learn."
                        "metric, MetricConfig's defaults: the log-ratio stress on a bank of "
                        "TFs; its options: --max-minutes, --seed, --views, --step)")
    t.add_argument("--resume", action="store_true",
                   help="continue the run saved in --out (same settings; --epochs and "
                        "--max-minutes may change; after a save that died, from its newest "
                        "complete state)")
    t.add_argument("--overwrite", action="store_true",
                   help="replace the run already in --out (without it, and without "
                        "--resume, such a folder is refused)")
    g = t.add_argument_group("ray patterns")
    g.add_argument("--views", type=_positive_int, default=None, metavar="V",
                   help=f"views over the sphere (default {pc.views}; with --embedding "
                        f"metric {pj.MetricConfig().views})")
    g.add_argument("--size", type=_side, default=pc.size, metavar="N",
                   help=f"image side per view, one ray per pixel (default {pc.size})")
    g.add_argument("--step", type=_positive_float, default=pc.step, metavar="S",
                   help=f"sample spacing in voxel units (default {pc.step:g})")
    g.add_argument("--align", choices=("first", "entry"), default=pc.align,
                   help="patterns start at the first sample (default) or at the box entry "
                        "(the paper)")
    g.add_argument("--refine", type=_positive_int, default=1, metavar="S",
                   help="value-aware patterns: split every colour group into S equal parts "
                        "(default 1: the paper's patterns of group ids)")
    g = t.add_argument_group("model")
    g.add_argument("--widths", type=_widths, default=mc.widths, metavar="W,W,L",
                   help=f"PixOrNet layer widths, the last is the latent size (default "
                        f"{','.join(map(str, mc.widths))})")
    g.add_argument("--opnet-widths", type=_widths, default=mc.opnet_widths, metavar="W,W,W",
                   help=f"OpNet hidden widths (default {','.join(map(str, mc.opnet_widths))})")
    g = t.add_argument_group("training")
    g.add_argument("--num-cases", type=_positive_int, default=tc.num_cases, metavar="N",
                   help=f"test cases over the 4:1:1 splits (default {tc.num_cases})")
    g.add_argument("--batch", type=_positive_int, default=tc.batch,
                   help=f"cases per step (default {tc.batch})")
    g.add_argument("--epochs", type=_positive_int, default=tc.epochs,
                   help=f"at most this many epochs (default {tc.epochs})")
    g.add_argument("--patience", type=_positive_int, default=tc.patience,
                   help=f"early-stopping patience in epochs (default {tc.patience})")
    g.add_argument("--lr-pixornet", type=_positive_float, default=tc.lr_pixornet,
                   metavar="LR", help=f"Adam learning rate of PixOrNet (default "
                                      f"{tc.lr_pixornet:g})")
    g.add_argument("--lr-opnet", type=_positive_float, default=tc.lr_opnet, metavar="LR",
                   help=f"Adam learning rate of OpNet (default {tc.lr_opnet:g})")
    g.add_argument("--max-minutes", type=_positive_float, default=None, metavar="MIN",
                   help="stop after the epoch that passes this training time")
    g.add_argument("--seed", type=_seed, default=tc.seed, help=f"PRNG seed (default {tc.seed})")
    g = t.add_argument_group("evaluation")
    g.add_argument("--no-eval", action="store_true", help="skip the scoring after training")
    g.add_argument("--eval-tfs", type=_positive_int, default=qc.tfs, metavar="T",
                   help=f"random TFs per view for Table 3 (default {qc.tfs})")
    g.add_argument("--eval-size", type=_eval_side, default=qc.size, metavar="N",
                   help=f"image side for Table 3 (default {qc.size})")
    t.set_defaults(func=_cmd_train)


# --------------------------------------------------------------------------- helpers


def _load_volume(source: str, args=None):
    """``load_volume`` with ``--value-range`` / ``--clip-percentile`` from ``args``; errors
    that do not name the source get it as a prefix."""
    kwargs = {k: getattr(args, k) for k in ("value_range", "clip_percentile")
              if getattr(args, k, None) is not None}
    try:
        return pj.load_volume(source, **kwargs)
    except FileNotFoundError:
        raise
    except ValueError as exc:
        if source in str(exc):
            raise
        raise ValueError(f"{source}: {exc}") from exc


def _check_view(volume, side: int, step: float, groups: int, option: str, *,
                alpha_bins: int = 1, views: int = 1) -> int:
    """Samples per ray at ``step``; refuses (ValueError) a sampling pass of ``side`` x
    ``side`` rays (``views`` of them, pooled as int8 patterns) that cannot fit."""
    n = limits.samples_per_ray(volume, step, "--step")
    rays = side * side
    need = limits.sampling_bytes(rays, n) + rays * groups * alpha_bins * 8
    if views > 1:
        need += views * rays * n
    limits.check_memory(need, f"{option} {side} ({rays} rays x {n} samples per ray"
                        + (f", {views} views" if views > 1 else "") + ")", device=True)
    return n


def _default_tf(volume, groups):
    palette = pj.default_palette(volume, groups)
    return pj.make_tf(palette, alpha_range=[list(DEFAULT_ALPHA_RANGE)] * palette.num_groups)


def _check_out_file(path: Path, option: str) -> None:
    """Refuse, before any work, an output that cannot be written as a file: a directory,
    a device node or FIFO, a path under a file (:func:`pixorjax.safe_io.check_output`)."""
    from pixorjax.safe_io import check_output

    check_output(path, option)


def _check_run_folder(out: Path, resume: bool, overwrite: bool) -> None:
    """``train --out``: a folder (or one to make), and not a run with a checkpoint to
    replace unless ``--overwrite`` (``--resume`` continues it)."""
    from pixorjax.safe_io import check_folder

    check_folder(out, "--out")
    if resume or overwrite:
        return
    held = [n for n in ("checkpoint", "checkpoint.tmp", "checkpoint.old") if (out / n).exists()]
    if held:
        raise ValueError(f"--out {out}: holds a run ({', '.join(held)}); give --resume to "
                         "continue it or --overwrite to replace it")


def _fmt(values, digits: int = 4) -> str:
    return "(" + ", ".join(f"{float(v):.{digits}g}" for v in values) + ")"


# --------------------------------------------------------------------------- commands


def _cmd_render(args) -> int:
    out = Path(args.out)
    _check_out_file(out, "--out")
    if args.save_tf:
        _check_out_file(Path(args.save_tf), "--save-tf")
    w, h = args.size
    limits.check_memory(limits.render_bytes(w * h), f"--size {w},{h}", device=True)
    volume = _load_volume(args.volume, args)
    n = limits.samples_per_ray(volume, args.step, "--step")
    if args.tf:
        tf = pj.load_tf(args.tf)
        if args.groups is not None and args.groups != tf.num_groups:
            print(f"pixorjax: note: --groups {args.groups} ignored, {args.tf} has its own "
                  f"{tf.num_groups} groups", file=sys.stderr)
    elif args.random_tf is not None:
        tf = pj.random_tf(jax.random.key(args.random_tf), pj.default_palette(volume, args.groups),
                          alpha_max=args.alpha_max)
    else:
        tf = _default_tf(volume, args.groups)
    limits.check_memory(limits.render_bytes(w * h, tf.num_groups),
                        f"--size {w},{h} with {tf.num_groups} groups", device=True)
    camera = pj.Camera.orbit(args.view[0], args.view[1], args.distance, fov=args.fov,
                             size=args.size, orthographic=args.ortho)
    cfg = pj.RenderConfig(step=args.step, early_stop=args.early_stop)
    exe, compile_s = compile_timed(cached_fn(pj.make_render_fn, cfg), volume, camera, tf)
    image, render_s = timed(exe, volume, camera, tf)
    pj.save_png(out, image, background=args.background)
    print(out)
    if args.save_tf:
        pj.save_tf(tf, args.save_tf)
        print(args.save_tf)
    print(f"rendered {w}x{h}, {tf.num_groups} groups, n = {n} "
          f"samples per ray in {render_s:.3f} s (compile {compile_s:.2f} s)")
    return 0


def _cmd_info(args) -> int:
    v = _load_volume(args.volume, args)
    z, y, x = v.data.shape
    data = np.asarray(v.values)
    palette = pj.default_palette(v, args.groups)
    edges = np.asarray(palette.edges)
    source = "suggested by the volume" if (
        v.palette_edges is not None and len(v.palette_edges) == len(edges)
        and np.allclose(v.palette_edges, edges)) else "quantiles above the background"
    print(f"volume:       {v.name}")
    print(f"shape:        {z} x {y} x {x} [z, y, x] (X={x}, Y={y}, Z={z}), "
          f"{data.size} voxels")
    stored = (f"stored as {v.data.dtype} codes with a lookup table"
              if v.lut is not None else "stored normalized as float32")
    print(f"dtype:        {v.dtype} ({stored}, {v.data.nbytes / 2**20:.1f} MiB)")
    print(f"value range:  {v.value_range[0]:.6g} .. {v.value_range[1]:.6g} (original units); "
          f"normalized data {data.min():.4g} .. {data.max():.4g}")
    print(f"spacing:      {_fmt(v.spacing)} (sx, sy, sz)")
    print(f"box:          {_fmt(v.box_min)} .. {_fmt(v.box_max)} (x, y, z world units)")
    print(f"background:   {v.background:.4g} (normalized; below it = no sample)")
    print(f"palette:      {palette.num_groups} groups ({source}), edges "
          f"{_fmt(edges)}")
    try:
        n = str(v.max_samples(1.0))
    except ValueError:  # extreme spacing: say so instead of failing
        n = f"more than the {limits.MAX_SAMPLES} supported (give a larger --step)"
    print(f"samples/ray:  {n} at step 1 (voxel size {v.voxel_size:.4g} world units)")
    return 0


def _cmd_demo(args) -> int:
    from pixorjax.demo import DemoConfig, run_demo

    cfg = DemoConfig(scene=args.scene, views=args.views, tfs=args.tfs, size=tuple(args.size),
                     seed=args.seed, alpha_max=args.alpha_max, groups=args.groups,
                     step=args.step, early_stop=args.early_stop, distance=args.distance,
                     fov=args.fov, ortho=args.ortho, model=args.model, train=args.train,
                     train_seconds=args.train_seconds, train_cases=args.train_cases,
                     eval_size=args.eval_size, eval_tfs=args.eval_tfs, ratio=args.ratio,
                     ratios=tuple(args.ratios), kmeans=args.kmeans)
    from pixorjax.safe_io import check_folder

    check_folder(args.out, "--out")
    w, h = args.size
    limits.check_memory(limits.render_bytes(w * h), f"--size {w},{h}", device=True)
    volume = _load_volume(args.scene, args)
    limits.samples_per_ray(volume, args.step, "--step")
    _check_view(volume, args.eval_size, args.step, args.groups or 9, "--eval-size")
    run_demo(cfg, args.out, volume=volume, log=functools.partial(print, flush=True))
    return 0


def _cmd_train(args) -> int:
    import dataclasses
    import json

    from pixorjax import evaluate, train
    from pixorjax.data import PatternConfig

    _check_run_folder(Path(args.out), args.resume, args.overwrite)
    if args.embedding == "metric" and args.resume:
        raise ValueError("--resume: a metric embedding run cannot be resumed (give "
                         "--overwrite to train it again)")
    volume = _load_volume(args.volume, args)
    if args.embedding == "metric":
        _check_view(volume, pj.MetricConfig().size, args.step, args.groups or 9, "size",
                    views=args.views or pj.MetricConfig().views)
        return _train_metric(args, volume)
    patterns = PatternConfig(views=args.views or PatternConfig().views, size=args.size,
                             step=args.step, align=args.align)
    _check_training(args, volume, patterns.views)
    cfg = train.TrainConfig(num_cases=args.num_cases, batch=args.batch, epochs=args.epochs,
                            patience=args.patience, lr_pixornet=args.lr_pixornet,
                            lr_opnet=args.lr_opnet, seed=args.seed,
                            max_time_s=None if args.max_minutes is None
                            else 60.0 * args.max_minutes)
    model, history, pool, palette = train.train_volume(
        volume, args.out, groups=args.groups, refine=args.refine, patterns=patterns, cfg=cfg,
        resume=args.resume,
        model={"widths": args.widths, "opnet_widths": args.opnet_widths})
    out = Path(args.out)
    best = min(history, key=lambda h: h["val_loss"]) if history else None
    print(f"{len(pool)} unique ray patterns (n = {model.cfg.samples}); "
          f"{len(history)} epochs in {history[-1]['seconds']:.0f} s; best validation loss "
          f"{best['val_loss']:.3g} (epoch {best['epoch']})" if history else "no epoch run")
    print(out / "checkpoint")
    if args.no_eval:
        return 0
    errors = evaluate.contribution_errors(model, pool, train.data_key(cfg.seed), cfg.num_cases)
    qcfg = dataclasses.replace(evaluate.QualityConfig(), tfs=args.eval_tfs, size=args.eval_size)
    quality = evaluate.network_quality(model, volume, palette, qcfg, step=args.step,
                                       align=args.align)
    report = {"volume": volume.name, "unique_patterns": int(len(pool)), "epochs": len(history),
              "training_seconds": history[-1]["seconds"] if history else 0.0,
              "table2": errors, "table3": quality}
    _write_atomic(out / "report.json", json.dumps(report, indent=1).encode())
    print(f"Table 2: |error| mean {errors['mean']:.3g}, variance {errors['variance']:.3g}; "
          f"Table 3: PSNR median {quality['psnr_median']:.2f} dB (min "
          f"{quality['psnr_min']:.2f}), SSIM median {quality['ssim_median']:.4f}")
    print(out / "report.json")
    return 0


def _check_training(args, volume, views: int) -> None:
    """Refuse, before anything is written, a run whose pattern collection, training
    step or scoring cannot fit in memory."""
    m = (args.groups or 9) * args.refine
    n = _check_view(volume, args.size, args.step, m, "--size", views=views)
    step_bytes = args.batch * n * (sum(args.widths) + m) * limits.ACTIVATION_BYTES
    limits.check_memory(step_bytes + args.num_cases * 8,
                        f"--batch {args.batch} ({n} samples per pattern)", device=True)
    if not args.no_eval:
        _check_view(volume, args.eval_size, args.step, m, "--eval-size")


def _train_metric(args, volume) -> int:
    from pixorjax import train
    from pixorjax.learn import MetricConfig

    minutes = 5.0 if args.max_minutes is None else args.max_minutes
    cfg = MetricConfig(views=args.views or MetricConfig().views, seed=args.seed,
                       max_time_s=60.0 * minutes)
    model, info, _ = train.metric_volume(volume, args.out, groups=args.groups, cfg=cfg,
                                         step=args.step, align=args.align,
                                         log=functools.partial(print, flush=True))
    print(f"metric embedding: {info['parameters']} parameters, {info['steps']} steps in "
          f"{info['train_s']:.0f} s on {info['train_rays']} rays; best validation loss "
          f"{info['best_val_loss']:.3g}")
    print(Path(args.out) / "checkpoint")
    return 0


def _load_models(dirs, volume):
    """The models of run folders (``--model``, repeatable): {kind: model}, with the
    palette, step and alignment they agree on."""
    from pixorjax import train

    models, found = {}, None
    for d in dirs:
        if train.checkpoint_kind(Path(d)) == "metric":
            model, palette, step, align = train.load_metric_run(Path(d), volume)
            kind = "metric"
        else:
            model, palette, step, align = train.load_run(Path(d), volume)
            kind = "pixornet"
        if kind in models:
            raise ValueError(f"--model {d}: a second {kind} model")
        if found is not None and (found[0].num_groups, found[1], found[2]) != (
                palette.num_groups, step, align):
            raise ValueError(f"--model {d}: its groups, step or alignment differ from the "
                             "other model's")
        models[kind], found = model, (palette, step, align)
    return models, found


def _cmd_evaluate(args) -> int:
    import json

    from pixorjax import pipeline, train
    from pixorjax.data import PatternConfig

    if args.json:
        _check_out_file(Path(args.json), "--json")
    if args.figures:
        from pixorjax.safe_io import check_folder

        check_folder(args.figures, "--figures")
    if args.figures and not args.ratios:
        raise ValueError("--figures needs --ratios (the ray budgets to plot)")
    from pixorjax.classifiers import get as method

    methods = args.methods
    needs = {kind for m in methods for kind in method(m).needs}
    volume = _load_volume(args.volume, args)

    def check(step, palette):  # the view's sampling pass, before any work
        _check_view(volume, args.size, step, palette.num_groups, "--size",
                    alpha_bins=args.alpha_bins)

    if args.model:
        model, (palette, step, align) = _load_models(args.model, volume)
        missing = sorted(needs - set(model))
        if missing:
            raise ValueError(f"--methods needs a {' and a '.join(missing)} model: give its "
                             "run folder with --model")
        check(step, palette)
    elif needs - {"pixornet"}:
        raise ValueError("--methods metric needs --model DIR (a run of 'pixorjax train "
                         "--embedding metric')")
    elif not needs:  # no method needs a model: nothing to train
        model, palette, step, align = None, pj.default_palette(volume), 1.0, "first"
        check(step, palette)
    else:
        patterns = PatternConfig()
        check(patterns.step, pj.default_palette(volume))
        out = Path(args.train_out or Path("runs") / Path(volume.name).name.replace(":", "_"))
        print(f"no --model: training one into {out} (at most {args.max_minutes:g} min)")
        cfg = train.TrainConfig(max_time_s=60.0 * args.max_minutes)
        model, _, _, palette = train.train_volume(volume, out, patterns=patterns, cfg=cfg,
                                                  refine=args.refine)
        step, align = patterns.step, patterns.align
    ecfg = pipeline.EvalConfig(ratio=args.ratio, tfs=args.tfs, size=args.size,
                               view=tuple(args.view), seed=args.seed, kmeans=args.kmeans,
                               kmeans_iter=args.kmeans_iter,
                               kmeans_seed_batch=args.kmeans_seed_batch,
                               methods=methods, step=step, align=align, spread=args.spread,
                               fit_views=args.fit_views, alpha_bins=args.alpha_bins)
    write = None
    if args.json:  # written as results arrive ("partial": true), so a crash keeps them
        path = Path(args.json)

        def write(rep):
            _write_atomic(path, json.dumps({**rep, "volume": volume.name}, indent=1).encode())

    report = pipeline.evaluate_view(model, volume, palette, ecfg, ratios=args.ratios,
                                    families=args.families,
                                    log=functools.partial(print, flush=True), on_result=write)
    report["volume"] = volume.name
    print(pipeline.markdown_tables(report))
    if write is not None:
        write(report)
        print(path)
    if args.figures:
        for p in pipeline.plot_report(report, args.figures):
            print(p)
    return _report_errors(report["errors"], len(methods))


def _report_errors(errors: dict, count: int) -> int:
    """Exit status of an evaluation: 0, or 1 with one ``error:`` line naming each method
    that failed (the report holds the others' scores and the errors)."""
    if not errors:
        return 0
    print(f"pixorjax: error: {len(errors)} of {count} methods failed (the report holds the "
          "others): " + "; ".join(f"{m}: {msg}" for m, msg in errors.items()), file=sys.stderr)
    return 1


def _write_atomic(path: Path, data: bytes) -> None:
    from pixorjax.safe_io import write_bytes

    write_bytes(path, data, what="")


def _read_rgba(path: Path) -> np.ndarray:
    """8-bit RGBA of an image to compress (:func:`pixorjax.image.read_rgba8`: size and
    memory checked first, more than 8 bits per sample refused)."""
    from pixorjax.image import read_rgba8

    try:
        return read_rgba8(path, per_pixel=limits.PIXEL_BYTES)
    except ValueError as exc:
        if "not a readable image" not in str(exc):
            raise
        raise ValueError(f"{exc}; to compress a volume's cluster-rendered view give "
                         "--model DIR") from None


def _cmd_compress(args) -> int:
    from pixorjax import compress

    out = Path(args.out)
    _check_out_file(out, "--out")
    filters = "none" if args.paper else "auto"
    if args.model:
        from pixorjax import applications, train

        volume = _load_volume(args.input, args)
        model, palette, step, align = train.load_run(Path(args.model), volume)
        _check_view(volume, args.size, step, palette.num_groups, "--size")
        limits.check_memory(args.size ** 2 * limits.PIXEL_BYTES, f"--size {args.size}")
        settings = applications.ClusterSettings(
            ratio=args.ratio, size=args.size, view=tuple(args.view), distance=args.distance,
            step=step, align=align, kmeans=args.kmeans, seed=args.seed)
        cv = applications.cluster_view_for(model, volume, palette, settings)
        tf = pj.random_tf(jax.random.key(args.tf_seed), palette, alpha_max=args.alpha_max)
        ids, alpha, colors = compress.cluster_ids(cv.image(tf), cv.index, cv.labels)
        what = f"{cv.num_clusters} clusters"
    else:
        src = Path(args.input)
        try:
            ids, alpha, colors = compress.rgba_to_ids(_read_rgba(src))
        except compress.CodecError as exc:
            raise ValueError(f"{src}: {exc}") from None
        what = "image"
    data = compress.encode_image(ids, alpha, colors, filters=filters)
    _write_atomic(out, data)
    s = compress.sizes(data)
    h, w = ids.shape
    print(out)
    print(f"{w}x{h} {what}, {colors.shape[0]} colours: {s['total']} bytes = "
          f"{100 * s['total'] / (4 * h * w):.2f}% of RGBA (ids {s['ids']}, colours "
          f"{s['colors']}, alpha {s['alpha']}; filters {s['id_filter']}/{s['alpha_filter']})")
    return 0


def _cmd_decompress(args) -> int:
    from PIL import Image

    from pixorjax import compress

    src, out = Path(args.input), Path(args.out)
    _check_out_file(out, "--out")
    if not src.is_file():
        raise FileNotFoundError(f"{src}: no such file")
    data = src.read_bytes()
    try:
        shape = compress.sizes(data)
        h, w = shape["height"], shape["width"]
        limits.image_rays(w, h, f"{src}: an image of")
        limits.check_memory(w * h * limits.PIXEL_BYTES, f"{src} ({w}x{h} pixels)")
        rgba = compress.to_rgba(*compress.decode_image(data))
    except compress.CodecError as exc:
        raise ValueError(f"{src}: {exc}") from None
    from pixorjax.safe_io import write_atomic

    write_atomic(out, lambda tmp: Image.fromarray(rgba).save(tmp, format="PNG"), what="")
    print(out)
    return 0


# --------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (0 ok, 1 some evaluated methods
    failed, 2 bad input, 130 interrupted)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help/--version (0) or a usage error (2)
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    shown = warnings.formatwarning
    warnings.formatwarning = _format_warning
    try:
        return args.func(args)
    except (OSError, ValueError) as exc:  # FileNotFoundError, VolumeError, bad TF, ...
        msg = " ".join(str(exc).split()) or type(exc).__name__
        print(f"pixorjax: error: {msg}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("pixorjax: interrupted", file=sys.stderr)
        return 130
    finally:
        warnings.formatwarning = shown


def _format_warning(message, category, filename, lineno, line=None) -> str:
    """A warning as one ``pixorjax: warning:`` line (no source line)."""
    return f"pixorjax: warning: {' '.join(str(message).split())}\n"


if __name__ == "__main__":
    sys.exit(main())
