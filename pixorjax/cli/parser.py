"""The command line's parser: every subcommand, its options and its defaults."""

from __future__ import annotations

import argparse
import dataclasses
import types

import pixorjax as pj
from pixorjax.cli.codec import cmd_compress, cmd_decompress
from pixorjax.cli.evaluate import cmd_evaluate
from pixorjax.cli.options import (
    RANDOM_ALPHA_MAX,
    Parser,
    add_camera_options,
    add_value_options,
    alpha_max,
    cases_arg,
    eval_side,
    families_arg,
    fit_views_arg,
    float_in,
    groups_arg,
    int_in,
    methods_arg,
    opnet_widths_arg,
    positive_float,
    positive_int,
    ratio_arg,
    ratios_arg,
    refine_arg,
    rgb_arg,
    seed_arg,
    seed_batch,
    side_arg,
    size_arg,
    tfs_arg,
    unit_closed,
    view_arg,
    widths_arg,
)
from pixorjax.cli.render import cmd_demo, cmd_info, cmd_render
from pixorjax.cli.training import cmd_train
from pixorjax.cluster import clustering as cluster
from pixorjax.cluster.clustering import INTERACTIVE
from pixorjax.io.scenes import DEFAULT_SCENE
from pixorjax.train.metric import MetricConfig


def build_parser() -> argparse.ArgumentParser:
    import pixorjax.cli  # (its docstring is the program's description)

    parser = Parser(prog="pixorjax", description=pixorjax.cli.__doc__.split("\n\n")[0])
    parser.add_argument("--version", action="version", version=f"pixorjax {pj.__version__}")
    parser.add_argument("--no-compilation-cache", action="store_true",
                        help="compile without JAX's persistent compilation cache (default: "
                             "on, in $PIXORJAX_COMPILATION_CACHE or ~/.cache/pixorjax/jax)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    r = sub.add_parser("render", help="render one image of a volume",
                       description="Render one exact DVR image of VOLUME to a PNG.")
    r.add_argument("volume", metavar="VOLUME",
                   help="volume file (.raw, .nrrd, .nhdr, .nii, .nii.gz, .npy) or scene:NAME"
                        " (e.g. scene:tooth, scene:tooth?resolution=64)")
    tf_group = r.add_mutually_exclusive_group()
    tf_group.add_argument("--tf", metavar="TF.json", help="transfer function file (save_tf "
                          "format); it carries its own palette edges")
    tf_group.add_argument("--random-tf", type=seed_arg, metavar="SEED",
                          help="random TF from jax.random.key(SEED) on the default palette")
    r.add_argument("--alpha-max", type=alpha_max, default=RANDOM_ALPHA_MAX, metavar="A",
                   help=f"upper opacity bound of --random-tf (default {RANDOM_ALPHA_MAX})")
    r.add_argument("--view", type=view_arg, default=(30.0, 20.0), metavar="AZ,EL",
                   help="azimuth and elevation in degrees (default 30,20; write negative "
                        "values as --view=-30,-20)")
    r.add_argument("--size", type=size_arg, default=(256, 256), metavar="W,H",
                   help="image size in pixels (default 256,256)")
    add_camera_options(r)
    r.add_argument("--background", type=rgb_arg, default=(0.0, 0.0, 0.0), metavar="R,G,B",
                   help="opaque colour behind the volume, values in [0, 1] (default 0,0,0)")
    add_value_options(r)
    r.add_argument("--out", required=True, metavar="IMAGE.png", help="output PNG (RGB)")
    r.add_argument("--save-tf", metavar="TF.json", help="also write the TF used as JSON")
    r.set_defaults(func=cmd_render)

    d = sub.add_parser("demo", help="render the embedded scene under several views and TFs",
                       description="Render a scene from several views under several random "
                                   "TFs, check the Eq. 2 recolour, write PNGs, TFs and "
                                   "report.json into a folder.")
    d.add_argument("--out", default="demo_out", metavar="DIR",
                   help="output folder (default demo_out)")
    d.add_argument("--scene", default=f"scene:{DEFAULT_SCENE}", metavar="VOLUME",
                   help=f"scene or volume file (default scene:{DEFAULT_SCENE})")
    d.add_argument("--views", type=positive_int, default=3, metavar="V",
                   help="number of views, spread over the sphere (default 3)")
    d.add_argument("--tfs", type=positive_int, default=3, metavar="T",
                   help="number of random TFs (default 3)")
    d.add_argument("--size", type=size_arg, default=(256, 256), metavar="N",
                   help="image size: N (square) or W,H (default 256)")
    d.add_argument("--seed", type=seed_arg, default=0, help="PRNG seed of the TFs (default 0)")
    d.add_argument("--alpha-max", type=alpha_max, default=RANDOM_ALPHA_MAX, metavar="A",
                   help=f"upper opacity bound of the random TFs (default {RANDOM_ALPHA_MAX})")
    add_camera_options(d)
    from pixorjax.cli.demo import DemoConfig

    dc = types.SimpleNamespace(**{f.name: f.default for f in dataclasses.fields(DemoConfig)})
    add_value_options(d)
    g = d.add_mutually_exclusive_group()
    g.add_argument("--model", metavar="DIR",
                   help="PixOrNet checkpoint or run folder (default: the shipped one if it "
                        "matches the scene, else train one)")
    g.add_argument("--train", action="store_true",
                   help="train a model here even where the shipped one matches")
    d.add_argument("--train-seconds", type=float_in(0.0, 1e9, lo_open=True, hi_open=False,
                                                     unit="s"),
                   default=dc.train_seconds, metavar="S",
                   help=f"training budget when a model is trained (default {dc.train_seconds:g})")
    d.add_argument("--train-cases", type=cases_arg, default=dc.train_cases, metavar="N",
                   help=f"test cases when a model is trained (default {dc.train_cases})")
    d.add_argument("--eval-size", type=eval_side, default=dc.eval_size, metavar="N",
                   help=f"image side of the ray-classification view (default {dc.eval_size})")
    d.add_argument("--eval-tfs", type=positive_int, default=dc.eval_tfs, metavar="T",
                   help=f"new random TFs scored there (default {dc.eval_tfs})")
    d.add_argument("--ratio", type=ratio_arg, default=dc.ratio,
                   help=f"rays ray-cast / foreground rays (default {dc.ratio})")
    d.add_argument("--ratios", type=ratios_arg, default=dc.ratios, metavar="R,R,...",
                   help="further budgets for Fig. 4 and the speed chart (default "
                        + ",".join(f"{r:g}" for r in dc.ratios) + ")")
    d.add_argument("--kmeans", choices=cluster.METHODS, default=dc.kmeans)
    d.set_defaults(func=cmd_demo, distance=dc.distance)  # the patterns' distance
    d.add_check(_check_demo)

    i = sub.add_parser("info", help="describe a volume",
                       description="Print shape, dtype, value range, spacing, box, "
                                   "background, palette and samples per ray of VOLUME.")
    i.add_argument("volume", metavar="VOLUME", help="volume file or scene:NAME")
    add_value_options(i)
    i.add_argument("--groups", type=groups_arg, default=None, metavar="M",
                   help="number of colour groups of the palette shown (default: suggested)")
    i.set_defaults(func=cmd_info)
    _add_train_parser(sub)
    _add_evaluate_parser(sub)
    _add_compress_parsers(sub)
    return parser




def _add_evaluate_parser(sub) -> None:
    from pixorjax.eval.scoring import EvalConfig
    from pixorjax.methods.base import names as method_names

    ec = EvalConfig.default_record()  # the defaults, by their flat (option) names
    e = sub.add_parser(
        "evaluate", help="Algorithm 1 against its baselines at the same ray budget",
        description="Cluster a view's rays by their PixOrNet latents (and by each baseline) "
                    "at the same ray budget, re-render under random TFs, and score every "
                    "method against exact DVR (PSNR, SSIM) with side-by-side timings. "
                    "Without --model a model is trained first (CPU-budget defaults).")
    e.add_argument("volume", metavar="VOLUME", help="volume file or scene:NAME")
    add_value_options(e)
    e.add_argument("--model", metavar="DIR", action="append", default=None,
                   help="a run folder of 'pixorjax train' (or its checkpoint/ folder); "
                        "repeat it to give a PixOrNet and a metric model")
    e.add_argument("--train-out", metavar="DIR", default=None,
                   help="where to train a model when --model is not given (default "
                        "runs/<volume>)")
    e.add_argument("--max-minutes", type=positive_float, default=10.0, metavar="MIN",
                   help="training budget when --model is not given (default 10)")
    e.add_argument("--refine", type=refine_arg, default=1, metavar="S",
                   help="when --model is not given: train on value-aware patterns, every "
                        "colour group split into S parts (default 1, the paper's)")
    e.add_argument("--ratio", type=ratio_arg, default=ec['ratio'],
                   help=f"rays ray-cast / foreground rays (default {ec['ratio']:g})")
    e.add_argument("--ratios", type=ratios_arg, default=(), metavar="R,R,...",
                   help="further ratios to sweep for the figures (e.g. 0.02,0.05,0.15,0.3)")
    e.add_argument("--tfs", type=tfs_arg, default=ec['tfs'],
                   help=f"random TFs scored (default {ec['tfs']})")
    e.add_argument("--size", type=eval_side, default=ec['size'], metavar="N",
                   help=f"image side (default {ec['size']})")
    e.add_argument("--view", type=view_arg, default=ec['view'], metavar="AZ,EL",
                   help="azimuth and elevation in degrees (default 30,20)")
    e.add_argument("--seed", type=seed_arg, default=ec['seed'], help="PRNG seed (default 0)")
    e.add_argument("--spread", type=unit_closed, default=ec['spread'], metavar="S",
                   help="within-group opacity spread of the random TFs, in [0, 1] (1, the "
                        "default: the full range; 0: constant opacity per group)")
    e.add_argument("--fit-views", type=fit_views_arg, default=ec['fit_views'], metavar="V",
                   help="views whose ray patterns fit the view-independent centroids "
                        f"(pixornet_views; default {ec['fit_views']}, as training collects)")
    e.add_argument("--kmeans", choices=cluster.METHODS, default=ec['kmeans'],
                   help="scikit-learn KMeans or MiniBatchKMeans, or the JAX k-means of "
                        "pixorjax.cluster.kmeans (default kmeans)")
    e.add_argument("--kmeans-iter", type=int_in(0, 10_000), default=ec['kmeans_iter'],
                   metavar="N", help="--kmeans jax: Lloyd iterations at most (0: the seeds "
                   f"are the centres; default {ec['kmeans_iter']}; the Viewer uses "
                   f"{INTERACTIVE['max_iter']})")
    e.add_argument("--kmeans-seed-batch", type=seed_batch, default=ec['kmeans_seed_batch'],
                   metavar="B", help="--kmeans jax: k-means++ centres drawn per seeding round, "
                   f"a power of two (default {ec['kmeans_seed_batch']}: classic k-means++; the "
                   f"Viewer uses {INTERACTIVE['seed_batch']})")
    e.add_argument("--candidates", type=int_in(0, 1_000_000), default=ec['candidates'],
                   metavar="M", help="nearest-centre searches after the seeding (--kmeans "
                   "jax's Lloyd steps, the RGB interpolation) look only at the M centres "
                   f"nearest each ray's own (default {ec['candidates']}: all; the Viewer uses "
                   f"{INTERACTIVE['candidates']})")
    e.add_argument("--methods", type=methods_arg, default=ec['methods'], metavar="A,B,...",
                   help=f"methods to run (default {','.join(ec['methods'])}; registered: "
                        f"{','.join(method_names())})")
    e.add_argument("--alpha-bins", type=positive_int, default=ec['alpha_bins'], metavar="Q",
                   help="Algorithm 1's alpha: Eq. 4 over Q value bins per colour group "
                        "(default 1, the paper's one alpha per group)")
    e.add_argument("--families", type=families_arg, default=(), metavar="F,F,...",
                   help="further TF families scored with the same clusterings (e.g. "
                        "gaussian: narrow opacity peaks)")
    e.add_argument("--json", metavar="REPORT.json", default=None,
                   help="write the report here (default: print a summary only)")
    e.add_argument("--figures", metavar="DIR", default=None,
                   help="write Fig. 4 and the speed-accuracy chart (needs --ratios)")
    e.set_defaults(func=cmd_evaluate)


def _add_compress_parsers(sub) -> None:
    from pixorjax.methods.settings import ClusterSettings

    cs = ClusterSettings().record()  # the defaults, by their flat (option) names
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
    add_value_options(g)
    g.add_argument("--model", metavar="DIR",
                   help="a run folder of 'pixorjax train' for VOLUME")
    g.add_argument("--size", type=side_arg, default=cs['size'], metavar="N",
                   help=f"image side (default {cs['size']})")
    g.add_argument("--ratio", type=ratio_arg, default=cs['ratio'],
                   help=f"rays ray-cast / foreground rays (default {cs['ratio']:g})")
    g.add_argument("--view", type=view_arg, default=cs['view'], metavar="AZ,EL",
                   help="azimuth and elevation in degrees (default 30,20)")
    g.add_argument("--distance", type=positive_float, default=cs['distance'], metavar="D",
                   help=f"camera distance (default {cs['distance']:g})")
    g.add_argument("--tf-seed", type=seed_arg, default=0, metavar="SEED",
                   help="random TF from jax.random.key(SEED) (default 0)")
    g.add_argument("--alpha-max", type=alpha_max, default=1.0, metavar="A",
                   help="upper opacity bound of the random TF (default 1)")
    g.add_argument("--kmeans", choices=("kmeans", "minibatch"), default=cs['kmeans'],
                   help=f"scikit-learn KMeans or MiniBatchKMeans (default {cs['kmeans']})")
    g.add_argument("--seed", type=seed_arg, default=cs['seed'], help="k-means seed (default 0)")
    c.set_defaults(func=cmd_compress)
    d = sub.add_parser("decompress", help="decode a PXJC file to an RGBA PNG",
                       description="Decode a file of 'pixorjax compress' to the 8-bit "
                                   "RGBA PNG it holds (bit for bit).")
    d.add_argument("input", metavar="IN.pxjc", help="compressed file")
    d.add_argument("-o", "--out", required=True, metavar="OUT.png", help="output RGBA PNG")
    d.set_defaults(func=cmd_decompress)


def _add_train_parser(sub) -> None:
    from pixorjax.eval.networks import QualityConfig
    from pixorjax.nets.pixornet import ModelConfig
    from pixorjax.train.patterns import PatternConfig
    from pixorjax.train.pixornet import TrainConfig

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
    add_value_options(t)
    t.add_argument("--groups", type=groups_arg, default=None, metavar="M",
                   help="colour groups of the default palette (default: the volume's)")
    t.add_argument("--embedding", choices=("pixornet", "metric"), default="pixornet",
                   help="pixornet: the paper's PixOrNet+OpNet (default); metric: the learned "
                        "metric embedding of 'evaluate --methods metric' (pixorjax.learn."
                        "metric, MetricConfig's defaults: the log-ratio stress on a bank of "
                        "TFs; its options: --max-minutes, --seed, --views, --step)")
    g = t.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true",
                   help="continue the run saved in --out (same settings; --epochs and "
                        "--max-minutes may change; after a save that died, from its newest "
                        "complete state)")
    g.add_argument("--overwrite", action="store_true",
                   help="replace the run already in --out (without it, and without "
                        "--resume, such a folder is refused)")
    g = t.add_argument_group("ray patterns")
    g.add_argument("--views", type=positive_int, default=None, metavar="V",
                   help=f"views over the sphere (default {pc.views}; with --embedding "
                        f"metric {MetricConfig().record()['views']})")
    g.add_argument("--size", type=side_arg, default=pc.size, metavar="N",
                   help=f"image side per view, one ray per pixel (default {pc.size})")
    g.add_argument("--step", type=positive_float, default=pc.step, metavar="S",
                   help=f"sample spacing in voxel units (default {pc.step:g})")
    g.add_argument("--align", choices=("first", "entry"), default=pc.align,
                   help="patterns start at the first sample (default) or at the box entry "
                        "(the paper)")
    g.add_argument("--refine", type=refine_arg, default=1, metavar="S",
                   help="value-aware patterns: split every colour group into S equal parts "
                        "(default 1: the paper's patterns of group ids)")
    g = t.add_argument_group("model")
    g.add_argument("--widths", type=widths_arg, default=mc.widths, metavar="W,W,L",
                   help=f"PixOrNet layer widths, the last is the latent size (default "
                        f"{','.join(map(str, mc.widths))})")
    g.add_argument("--opnet-widths", type=opnet_widths_arg, default=mc.opnet_widths,
                   metavar="W,W,W",
                   help=f"OpNet hidden widths (default {','.join(map(str, mc.opnet_widths))})")
    g = t.add_argument_group("training")
    g.add_argument("--num-cases", type=cases_arg, default=tc.num_cases, metavar="N",
                   help=f"test cases over the 4:1:1 splits (default {tc.num_cases})")
    g.add_argument("--batch", type=positive_int, default=tc.batch,
                   help=f"cases per step (default {tc.batch})")
    g.add_argument("--epochs", type=positive_int, default=tc.epochs,
                   help=f"at most this many epochs (default {tc.epochs})")
    g.add_argument("--patience", type=positive_int, default=tc.patience,
                   help=f"early-stopping patience in epochs (default {tc.patience})")
    g.add_argument("--lr-pixornet", type=positive_float, default=tc.lr_pixornet,
                   metavar="LR", help=f"Adam learning rate of PixOrNet (default "
                                      f"{tc.lr_pixornet:g})")
    g.add_argument("--lr-opnet", type=positive_float, default=tc.lr_opnet, metavar="LR",
                   help=f"Adam learning rate of OpNet (default {tc.lr_opnet:g})")
    g.add_argument("--max-minutes", type=positive_float, default=None, metavar="MIN",
                   help="stop after the epoch that passes this training time")
    g.add_argument("--seed", type=seed_arg, default=tc.seed, help=f"PRNG seed (default {tc.seed})")
    g = t.add_argument_group("evaluation")
    g.add_argument("--no-eval", action="store_true", help="skip the scoring after training")
    g.add_argument("--eval-tfs", type=positive_int, default=qc.tfs, metavar="T",
                   help=f"random TFs per view for Table 3 (default {qc.tfs})")
    g.add_argument("--eval-size", type=eval_side, default=qc.size, metavar="N",
                   help=f"image side for Table 3 (default {qc.size})")
    t.set_defaults(func=cmd_train)
    t.add_check(_check_train)


# --------------------------------------------------------------------------- the checks
# of several options together, run once they are parsed (before any work): the checks
# of the library's configurations (pixorjax.core.limits), each count named by its option


def _check_demo(args) -> None:
    from pixorjax.cli.demo import check_counts

    check_counts(args.views, args.tfs, args.size, args.eval_tfs, args.eval_size,
                 names={"views": "--views", "tfs": "--tfs", "size": "--size",
                        "eval_tfs": "--eval-tfs"}, out=args.out, groups=args.groups)


def _check_train(args) -> None:
    from pixorjax.core import limits

    if args.groups is not None:
        limits.check_pattern_groups(args.groups, args.refine, "--refine")
    if not args.no_eval:  # Table 3: every TF held, two views' scores each
        limits.check_count(args.eval_tfs, "--eval-tfs",
                           limits.TF_BYTES + 2 * limits.IMAGE_RECORD_BYTES,
                           "a random TF and its two views' score records")
