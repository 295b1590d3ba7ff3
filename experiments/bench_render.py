"""Benchmark of the exact renderer, Eq. 2 recolouring, the exact recomposite and Eq. 4.

Prints one JSON object and writes it to results/bench_render.json. Every time is measured
in this one run, side by side; compare ratios, not lone absolute times.

    python experiments/bench_render.py [--size 512] [--repeats 5] [--volumes ../shared/volumes]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import pixorjax as pj
from pixorjax.core import dvr
from pixorjax.core.camera import generate_rays
from pixorjax.core.tf import classify, group_mean_alpha
from pixorjax.eval.timing import machine_info, peak_rss_mb, time_call
from pixorjax.io import safe_io
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.samples import (
    foreground,
    make_contributions_fn,
    make_recomposite_fn,
    make_sample_fn,
)
from pixorjax.renderer.skipping import make_space_grid_fn, space_ranges

REAL = "vispy_mri_head_256x256x256_uint8.raw"


def _error_stats(err):
    """Per-pixel max abs errors over the foreground pixels: quantiles and counts."""
    return {"pixels": int(err.size), "p50": float(np.quantile(err, 0.5)),
            "p999": float(np.quantile(err, 0.999)), "max": float(err.max()),
            "pixels_over_1e-4": int((err > 1e-4).sum()),
            "pixels_over_1e-3": int((err > 1e-3).sum())}


def dvr_figures(vol, size, repeats, key):
    """DVR, recolour and recomposite timings for one volume and one view."""
    pal = pj.default_palette(vol)
    tf = pj.random_tf(key, pal, alpha_max=0.3)
    cam = pj.Camera.orbit(30.0, 20.0, 3.5, size=(size, size))
    cfg = RenderConfig()
    render = pj.make_render_fn(cfg)
    grid = make_space_grid_fn  # each setting's empty-space grid, built once per volume
    t_dvr = time_call(render, vol, cam, tf, grid(cfg)(vol, tf.edges[0]), repeats=repeats)
    # Sample counts: in-chord samples (what a ray caster without skipping must take),
    # samples actually marched after exact empty-space skipping, and rays x n_max.
    n_max = vol.max_samples(cfg.step)
    rays = generate_rays(cam, vol.box_min, vol.box_max)
    geom = dvr.ray_geometry(rays, vol.data.shape, vol.box_min, vol.box_max,
                            cfg.step * vol.voxel_size, n_max)
    first, last = space_ranges(vol.data, tf.edges[0], geom, n_max, cfg,
                               scale=vol.code_scale)
    in_chord = int(geom.n_valid.sum())
    marched = int((last - first).sum())
    t_noskip = time_call(pj.make_render_fn(RenderConfig(skip_empty=False)), vol, cam, tf,
                         repeats=repeats)
    t_ert = time_call(pj.make_render_fn(RenderConfig(early_stop=1e-2)), vol, cam, tf,
                      grid(cfg)(vol, tf.edges[0]), repeats=repeats)
    # The empty-space settings (the full sweep of every setting: render_sweep.py).
    sweep = {}
    for s in ("leap", "probe"):
        for b in (2, 4):
            c = RenderConfig(space=s, brick=b)
            sweep[f"{s}_brick{b}"] = time_call(pj.make_render_fn(c), vol, cam, tf,
                                               grid(c)(vol, tf.edges[0]),
                                               repeats=repeats)["median_s"]
    img = render(vol, cam, tf)
    ert_err = float(jnp.abs(pj.make_render_fn(RenderConfig(early_stop=1e-2))(vol, cam, tf)
                            - img).max())
    # One sampling pass, then the exact recomposite and Eq. 2 from the cache.
    samples = make_sample_fn(cfg)(vol, cam, tf.edges)
    recomp = make_recomposite_fn(cfg)
    fg = foreground(samples, tf.edges)
    t_recomp = time_call(recomp, fg, tf, repeats=repeats)
    contrib, trans, counts = make_contributions_fn(cfg)(samples.values, tf)
    recolor = jax.jit(dvr.recolor)
    new_colors = jax.random.uniform(jax.random.fold_in(key, 1), tf.colors.shape)
    t_recolor = time_call(recolor, contrib, new_colors, repeats=max(repeats, 20))
    full_new = pj.make_render_fn(cfg)(vol, cam, tf.with_colors(new_colors)).reshape(-1, 4)
    recolor_err = np.abs(np.asarray(recolor(contrib, new_colors)) - np.asarray(full_new[:, :3]))
    recomp_err = np.abs(np.asarray(recomp(fg, tf)) - np.asarray(img.reshape(-1, 4)))
    fg_mask = np.zeros(recomp_err.shape[0], bool)
    fg_mask[np.asarray(fg.index)] = True
    return {
        "volume": vol.name,
        "shape_xyz": list(vol.shape_xyz),
        "image": [size, size],
        "samples_per_ray_max": n_max,
        "rays_hitting_box": int(geom.n_valid.astype(bool).sum()),
        "background_rays": int(samples.background(tf).sum()),
        "in_chord_samples": in_chord,
        "marched_samples": marched,
        "dvr_s": t_dvr["median_s"],
        "dvr_no_skip_s": t_noskip["median_s"],
        "dvr_ert_1e-2_s": t_ert["median_s"],
        "dvr_s_by_empty_space_setting": sweep,
        "ert_1e-2_max_abs_error": ert_err,
        "recomposite_s": t_recomp["median_s"],
        "recolor_s": t_recolor["median_s"],
        "msamples_per_s": in_chord / t_dvr["median_s"] / 1e6,
        "msamples_per_s_grid": size * size * n_max / t_dvr["median_s"] / 1e6,
        "msamples_per_s_no_skip": in_chord / t_noskip["median_s"] / 1e6,
        "msamples_per_s_marched": marched / t_dvr["median_s"] / 1e6,
        "msamples_per_s_ert": in_chord / t_ert["median_s"] / 1e6,
        "recolor_speedup": t_dvr["median_s"] / t_recolor["median_s"],
        "recomposite_speedup": t_dvr["median_s"] / t_recomp["median_s"],
        "recolor_error_foreground": _error_stats(recolor_err.max(-1)[fg_mask]),
        "recomposite_error_foreground": _error_stats(recomp_err.max(-1)[fg_mask]),
        "_samples": samples,
        "_counts": counts,
    }


def eq4_figures(samples, counts, pal, key, n_tfs=10):
    """Eq. 4 against the exact Eq. 3 product: arithmetic and approximation errors."""
    n = samples.values.shape[-1]
    # Arithmetic: fast exponentiation against float64 power, n up to 2048, alpha in [0, 1].
    rng = np.random.default_rng(0)
    base = np.concatenate([[0.0, 1.0, 1e-7, 1 - 1e-7], rng.random(100_000)]).astype(np.float32)
    expo = np.concatenate([[2048, 2048, 2048, 2048], rng.integers(0, 2049, 100_000)])
    fp = np.asarray(jax.jit(dvr.fast_pow, static_argnums=2)(base, expo, 2048), np.float64)
    exact = np.power(base.astype(np.float64), expo)
    arith = float(np.abs(fp - exact).max())
    # For scale: the same powers as a sequential float32 product (what Eq. 3 computes).
    sub = slice(0, 2000)
    naive = np.array([np.prod(np.full(e, b, np.float32), dtype=np.float32)
                      for b, e in zip(base[sub], expo[sub], strict=True)], np.float64)
    naive_err = float(np.abs(naive - exact[sub]).max())
    fp_err_sub = float(np.abs(fp[sub] - exact[sub]).max())
    # Approximation: per-group mean alpha instead of each sample's alpha, on real rays.
    fg = ~np.asarray(samples.background(pal.edges))
    vals = samples.values[fg]
    cnt = counts[fg]
    out = {"eq4_max_abs_error": arith, "eq4_finite": bool(np.all(np.isfinite(fp))),
           "eq4_fast_pow_vs_float64_first2000": fp_err_sub,
           "eq4_float32_sequential_product_vs_float64_first2000": naive_err}
    for mode in ("midrange", "mean"):
        errs = []
        for i in range(n_tfs):
            tf = pj.random_tf(jax.random.fold_in(key, 100 + i), pal, alpha_max=0.3)
            _, alpha = classify(vals, tf)
            exact = jnp.prod(1.0 - alpha, axis=-1)  # Eq. 3
            approx = dvr.eq4_transmittance(cnt, group_mean_alpha(tf, mode), n)
            errs.append(np.abs(np.asarray(approx) - np.asarray(exact)))
        e = np.concatenate(errs)
        out[f"eq4_approx_{mode}"] = {"mean_abs_error": float(e.mean()),
                                     "p95_abs_error": float(np.quantile(e, 0.95)),
                                     "max_abs_error": float(e.max())}
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--volumes", default=str(Path(__file__).resolve().parents[1].parent
                                            / "shared" / "volumes"))
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    key = jax.random.key(args.seed)
    vol = pj.load_volume("scene:tooth")
    d = dvr_figures(vol, args.size, args.repeats, key)
    samples, counts = d.pop("_samples"), d.pop("_counts")
    eq4 = eq4_figures(samples, counts, pj.default_palette(vol), key)
    del samples
    out = {
        "dvr_msamples_per_s": d["msamples_per_s"],
        "dvr_msamples_per_s_grid": d["msamples_per_s_grid"],
        "dvr_msamples_per_s_real": None,
        "recolor_speedup": d["recolor_speedup"],
        "recomposite_speedup": d["recomposite_speedup"],
        "eq4_max_abs_error": eq4["eq4_max_abs_error"],
        "default_scene": d,
        "eq4": eq4,
    }
    real = Path(args.volumes) / REAL
    if real.is_file():
        rv = pj.load_volume(real)
        r = dvr_figures(rv, args.size, args.repeats, key)
        r.pop("_samples"), r.pop("_counts")
        out["dvr_msamples_per_s_real"] = r["msamples_per_s"]
        out["real_volume"] = r
    else:
        out["real_volume"] = f"not found: {real}"
    out["samples_definition"] = (
        "msamples_per_s = in-chord samples (every sample a ray caster without empty-space "
        "skipping takes: sum over rays of the samples inside the box) / median DVR time; "
        "_grid counts rays x max samples per ray instead (every ray, every step); "
        "_no_skip disables the exact empty-space skipping, _marched counts only the samples "
        "actually marched, _ert uses early ray termination at 1e-2 (not exact)")
    out["peak_rss_mb"] = peak_rss_mb()
    out["machine"] = machine_info()
    json.dump(out, sys.stdout, indent=1)
    print()
    safe_io.write_text(Path(__file__).resolve().parent / "results" / "bench_render.json",
                       json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
