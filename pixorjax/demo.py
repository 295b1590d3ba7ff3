"""The demo pipeline behind ``make demo`` / ``pixorjax demo``.

Renders the embedded default scene from a few views spread over the sphere under a few
random TFs, and checks Eq. 2 recolouring on one view against the exact recomposite and
a full render. Writes PNGs, the TFs and ``report.json`` (which carries the config) into
a folder. Later issues extend it to the whole pipeline.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import jax
import numpy as np

import pixorjax as pj
from pixorjax.bench import compile_timed, median_time, timed
from pixorjax.renderer import cached_fn
from pixorjax.scenes import DEFAULT_SCENE

RECOLOR_REPEATS = 20  # timing repeats of the recolor step (median)
FULL_REPEATS = 3  # timing repeats of the matching full render (median)
RECOLOR_TOL = 1e-4  # pixels where Eq. 2 and the full render differ by more are counted


_RECOLOR = jax.jit(pj.recolor)


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """What the demo renders (one default; override fields with ``dataclasses.replace``)."""

    scene: str = f"scene:{DEFAULT_SCENE}"
    views: int = 3
    tfs: int = 3
    size: tuple[int, int] = (256, 256)
    seed: int = 0
    alpha_max: float = 0.3
    groups: int | None = None
    step: float = 1.0
    early_stop: float = 0.0
    distance: float = 4.0
    fov: float = 35.0
    ortho: bool = False


def _write_json(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1) + "\n")
    os.replace(tmp, path)



def run_demo(cfg: DemoConfig, out, *, volume=None, log=print) -> dict:
    """Run the demo into folder ``out``; returns the report (also written as JSON).

    ``volume`` may be given already loaded (else ``cfg.scene`` is loaded); ``log`` gets
    the progress lines.
    """
    out = Path(out)
    t_start = time.perf_counter()
    out_dir = out
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"--out {out_dir}: exists and is not a folder")
    volume = pj.load_volume(cfg.scene) if volume is None else volume
    palette = pj.default_palette(volume, cfg.groups)
    m = palette.num_groups
    rcfg = pj.RenderConfig(step=cfg.step, early_stop=cfg.early_stop)
    n = volume.max_samples(cfg.step)
    w, h = cfg.size

    views = pj.sphere_views(cfg.views)
    cams = [pj.Camera.orbit(float(az), float(el), cfg.distance, fov=cfg.fov, size=(w, h),
                            orthographic=cfg.ortho) for az, el in views]
    keys = jax.random.split(jax.random.key(cfg.seed), cfg.tfs + 1)
    tfs = [pj.random_tf(keys[j], palette, alpha_max=cfg.alpha_max) for j in range(cfg.tfs)]
    new_colors = pj.random_tf(keys[cfg.tfs], palette).colors  # recolour check palette

    out_dir.mkdir(parents=True, exist_ok=True)
    tf_files = []
    for j, tf in enumerate(tfs):
        name = f"tf{j}.json"
        pj.save_tf(tf, out_dir / name)
        tf_files.append(name)

    log(f"demo: {volume.name} {tuple(volume.data.shape)} [z, y, x], {m} groups, "
          f"n = {n} samples per ray, {cfg.views} views x {cfg.tfs} TFs at {w}x{h}",
          flush=True)

    # One sampling pass per view: the background rays (no sample of any group).
    sample_exe, sample_compile_s = compile_timed(cached_fn(pj.make_sample_fn, rcfg), volume,
                                                 cams[0], palette.edges)
    view_records, samples0 = [], None
    for i, cam in enumerate(cams):
        samples, sample_s = timed(sample_exe, volume, cam, palette.edges)
        if i == 0:
            samples0 = samples
        view_records.append({
            "index": i, "azimuth": float(views[i, 0]), "elevation": float(views[i, 1]),
            "background_fraction": float(samples.background(palette.edges).mean()),
            "sample_s": sample_s,
        })
        del samples

    # Exact renders.
    render_exe, render_compile_s = compile_timed(cached_fn(pj.make_render_fn, rcfg), volume,
                                                 cams[0], tfs[0])
    images = []
    for i, cam in enumerate(cams):
        for j, tf in enumerate(tfs):
            image, render_s = timed(render_exe, volume, cam, tf)
            name = f"view{i}_tf{j}.png"
            pj.save_png(out_dir / name, image)
            images.append({
                "file": name, "view": i, "azimuth": view_records[i]["azimuth"],
                "elevation": view_records[i]["elevation"], "tf": tf_files[j],
                "render_s": render_s,
                "background_fraction": view_records[i]["background_fraction"],
                "transparent_fraction": float(np.mean(np.asarray(image[..., 3]) == 0.0)),
            })
            log(f"  {name}: {render_s:.3f} s")

    # Eq. 2 check on view 0, TF 0: contributions once, then recolour to new colours and
    # compare with (a) the exact recomposite of the same cached samples and (b) a full
    # render. (b) can differ on a few pixels whose samples sit within float rounding of a
    # group edge: the full renderer recomputes the sample positions, so such a sample may
    # fall into the neighbouring group; "pixels_over_tol" counts them.
    values = samples0.values
    contrib_exe, contrib_compile_s = compile_timed(
        cached_fn(pj.make_contributions_fn, rcfg), values, tfs[0])
    (contrib, trans, _counts), contrib_s = timed(contrib_exe, values, tfs[0])
    recolor_exe, _ = compile_timed(_RECOLOR, contrib, new_colors)
    recolored = np.asarray(recolor_exe(contrib, new_colors)).reshape(h, w, 3)
    recolor_s = median_time(recolor_exe, contrib, new_colors, repeats=RECOLOR_REPEATS)
    eq2_alpha = (1.0 - np.asarray(trans)).reshape(h, w)
    tf_new = tfs[0].with_colors(new_colors)
    fg = pj.foreground(samples0, palette.edges)
    recomp_exe, _ = compile_timed(cached_fn(pj.make_recomposite_fn, rcfg), fg, tf_new)
    recomp = np.asarray(recomp_exe(fg, tf_new)).reshape(h, w, 4)
    recomp_s = median_time(recomp_exe, fg, tf_new, repeats=FULL_REPEATS)
    full = np.asarray(render_exe(volume, cams[0], tf_new))
    full_s = median_time(render_exe, volume, cams[0], tf_new, repeats=FULL_REPEATS)
    pj.save_png(out_dir / "view0_tf0_recolored.png", full)

    def diff(ref):  # float, per-pixel max abs difference of Eq. 2 RGBA against ref, [H, W]
        return np.maximum(np.abs(recolored - ref[..., :3]).max(-1),
                          np.abs(eq2_alpha - ref[..., 3]))

    d_full, d_recomp = diff(full), diff(recomp)
    recolor_record = {
        "view": 0, "tf": tf_files[0],
        "colors_key": f"split(key({cfg.seed}), {cfg.tfs + 1})[{cfg.tfs}]",
        "image": "view0_tf0_recolored.png",
        "max_abs_diff": float(d_full.max()),
        "tolerance": RECOLOR_TOL,
        "pixels_over_tol": int((d_full > RECOLOR_TOL).sum()),
        "fraction_over_tol": float((d_full > RECOLOR_TOL).mean()),
        "max_abs_diff_recomposite": float(d_recomp.max()),
        "contributions_s": contrib_s,
        "recolor_s": recolor_s,
        "full_render_s": full_s,
        "recomposite_s": recomp_s,
        "speedup_vs_full": full_s / recolor_s if recolor_s > 0 else None,
        "speedup_vs_recomposite": recomp_s / recolor_s if recolor_s > 0 else None,
    }

    report = {
        "pixorjax_version": pj.__version__,
        "config": dataclasses.asdict(cfg),
        "backend": jax.default_backend(),
        "device": str(jax.devices()[0].device_kind),
        "scene": volume.name,
        "volume_shape_zyx": [int(s) for s in volume.data.shape],
        "groups": m,
        "palette_edges": [float(e) for e in np.asarray(palette.edges)],
        "samples_per_ray": n,
        "step": cfg.step,
        "early_stop": cfg.early_stop,
        "image_size": [w, h],
        "camera": {"distance": cfg.distance, "fov": cfg.fov, "orthographic": cfg.ortho},
        "seed": cfg.seed,
        "alpha_max": cfg.alpha_max,
        "compile_s": {"sample": sample_compile_s, "render": render_compile_s,
                      "contributions": contrib_compile_s},
        "views": view_records,
        "tfs": tf_files,
        "images": images,
        "recolor_check": recolor_record,
        "total_s": time.perf_counter() - t_start,
    }
    _write_json(out_dir / "report.json", report)
    rc = recolor_record
    log(f"  Eq. 2 recolour (view 0, tf0): max |diff| {rc['max_abs_diff_recomposite']:.1e} vs "
          f"exact recomposite, {rc['max_abs_diff']:.1e} vs full render "
          f"({rc['pixels_over_tol']} of {w * h} pixels over {RECOLOR_TOL:g})")
    log(f"  recolour {recolor_s * 1e3:.2f} ms vs full render {full_s * 1e3:.1f} ms "
          f"({full_s / recolor_s:.0f}x) and recomposite {recomp_s * 1e3:.1f} ms")
    log(f"  total {report['total_s']:.1f} s; report.json, {len(images)} images, "
          f"{len(tf_files)} TFs in")
    log(str(out_dir.resolve()))
    return report


