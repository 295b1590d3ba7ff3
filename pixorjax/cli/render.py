"""``pixorjax render``, ``info`` and ``demo``."""

from __future__ import annotations

import functools
import sys

import jax
import numpy as np

import pixorjax as pj
from pixorjax.cli.common import (
    check_paths,
    check_view,
    default_tf,
    fmt,
    volume_arg,
    volume_inputs,
)
from pixorjax.core import limits
from pixorjax.eval.timing import compile_timed, timed
from pixorjax.renderer.exact import cached_fn


def cmd_render(args) -> int:
    from pixorjax.io.png import check_png_path

    out = check_png_path(args.out, "--out")
    check_paths(inputs=[*volume_inputs(args.volume), ("--tf", args.tf)],
                files=[("--out", out), ("--save-tf", args.save_tf)])
    w, h = args.size
    limits.check_memory(limits.render_bytes(w * h), f"--size {w},{h}", device=True)
    volume = volume_arg(args.volume, args)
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
        tf = default_tf(volume, args.groups)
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


def cmd_info(args) -> int:
    v = volume_arg(args.volume, args)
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
    print(f"spacing:      {fmt(v.spacing)} (sx, sy, sz)")
    print(f"box:          {fmt(v.box_min)} .. {fmt(v.box_max)} (x, y, z world units)")
    print(f"background:   {v.background:.4g} (normalized; below it = no sample)")
    print(f"palette:      {palette.num_groups} groups ({source}), edges "
          f"{fmt(edges)}")
    try:
        n = str(v.max_samples(1.0))
    except ValueError:  # extreme spacing: say so instead of failing
        n = f"more than the {limits.MAX_SAMPLES} supported (give a larger --step)"
    print(f"samples/ray:  {n} at step 1 (voxel size {v.voxel_size:.4g} world units)")
    return 0


def cmd_demo(args) -> int:
    from pixorjax.cli.demo import DemoConfig, run_demo

    cfg = DemoConfig(scene=args.scene, views=args.views, tfs=args.tfs, size=tuple(args.size),
                     seed=args.seed, alpha_max=args.alpha_max, groups=args.groups,
                     step=args.step, early_stop=args.early_stop, distance=args.distance,
                     fov=args.fov, ortho=args.ortho, model=args.model, train=args.train,
                     train_seconds=args.train_seconds, train_cases=args.train_cases,
                     eval_size=args.eval_size, eval_tfs=args.eval_tfs, ratio=args.ratio,
                     ratios=tuple(args.ratios), kmeans=args.kmeans)
    check_paths(inputs=[*volume_inputs(args.scene, "--scene"), ("--model", args.model)],
                folders=[("--out", args.out)])
    w, h = args.size
    limits.check_memory(limits.render_bytes(w * h), f"--size {w},{h}", device=True)
    volume = volume_arg(args.scene, args)
    limits.samples_per_ray(volume, args.step, "--step")
    check_view(volume, args.eval_size, args.step, args.groups or 9, "--eval-size")
    run_demo(cfg, args.out, volume=volume, log=functools.partial(print, flush=True))
    return 0
