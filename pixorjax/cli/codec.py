"""``pixorjax compress`` and ``decompress``: the lossless codec of cluster-rendered
images."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

import pixorjax as pj
from pixorjax.cli.common import check_paths, check_view, volume_arg, volume_inputs
from pixorjax.core import limits


def write_output(path: Path, data: bytes) -> None:
    from pixorjax.io.safe_io import write_bytes

    write_bytes(path, data, what="")


def _read_rgba(path: Path) -> np.ndarray:
    """8-bit RGBA of an image to compress (:func:`pixorjax.io.png.read_rgba8`: size and
    memory checked first, more than 8 bits per sample refused)."""
    from pixorjax.io.png import read_rgba8

    try:
        return read_rgba8(path, per_pixel=limits.PIXEL_BYTES)
    except ValueError as exc:
        if "not a readable image" not in str(exc):
            raise
        raise ValueError(f"{exc}; to compress a volume's cluster-rendered view give "
                         "--model DIR") from None


def cmd_compress(args) -> int:
    from pixorjax.codec import pxjc
    from pixorjax.codec.bitio import CodecError
    from pixorjax.codec.ids import cluster_ids, rgba_to_ids

    out = Path(args.out)
    check_paths(inputs=[*volume_inputs(args.input, "INPUT"), ("--model", args.model)],
                files=[("--out", out)])
    if not args.model:
        from pixorjax.io.safe_io import check_input

        check_input(args.input, "INPUT")
    filters = "none" if args.paper else "auto"
    if args.model:
        from pixorjax.apps import clustered as applications
        from pixorjax.methods.settings import ClusterSettings
        from pixorjax.train import checkpoints

        volume = volume_arg(args.input, args)
        model, palette, step, align = checkpoints.load_run(Path(args.model), volume)
        check_view(volume, args.size, step, palette.num_groups, "--size")
        limits.check_memory(args.size ** 2 * limits.PIXEL_BYTES, f"--size {args.size}")
        settings = ClusterSettings.of(
            ratio=args.ratio, size=args.size, view=tuple(args.view), distance=args.distance,
            step=step, align=align, kmeans=args.kmeans, seed=args.seed)
        cv = applications.cluster_view_for(model, volume, palette, settings)
        tf = pj.random_tf(jax.random.key(args.tf_seed), palette, alpha_max=args.alpha_max)
        ids, alpha, colors = cluster_ids(cv.image(tf), cv.index, cv.labels)
        what = f"{cv.num_clusters} clusters"
    else:
        src = Path(args.input)
        try:
            ids, alpha, colors = rgba_to_ids(_read_rgba(src))
        except CodecError as exc:
            raise ValueError(f"{src}: {exc}") from None
        what = "image"
    data = pxjc.encode_image(ids, alpha, colors, filters=filters)
    write_output(out, data)
    s = pxjc.sizes(data)
    h, w = ids.shape
    print(out)
    print(f"{w}x{h} {what}, {colors.shape[0]} colours: {s['total']} bytes = "
          f"{100 * s['total'] / (4 * h * w):.2f}% of RGBA (ids {s['ids']}, colours "
          f"{s['colors']}, alpha {s['alpha']}; filters {s['id_filter']}/{s['alpha_filter']})")
    return 0


def cmd_decompress(args) -> int:
    from PIL import Image

    from pixorjax.codec import pxjc
    from pixorjax.codec.bitio import CodecError
    from pixorjax.codec.ids import to_rgba
    from pixorjax.io.png import check_png_path
    from pixorjax.io.safe_io import check_input

    src, out = Path(args.input), check_png_path(args.out, "--out")
    check_paths(inputs=[("IN.pxjc", src)], files=[("--out", out)])
    check_input(src, "")
    data = src.read_bytes()
    try:
        shape = pxjc.sizes(data)
        limits.check_image_size(shape["width"], shape["height"], str(src))
        rgba = to_rgba(*pxjc.decode_image(data))
    except CodecError as exc:
        raise ValueError(f"{src}: {exc}") from None
    from pixorjax.io.safe_io import write_atomic

    write_atomic(out, lambda tmp: Image.fromarray(rgba).save(tmp, format="PNG"), what="")
    print(out)
    return 0
