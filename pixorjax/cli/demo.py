"""The demo pipeline behind ``make demo`` / ``pixorjax demo``: the whole method, once.

1. Exact DVR of the embedded default scene from a few views spread over the sphere
   under a few random TFs, and the Eq. 2 recolour check on one view against the exact
   recomposite and a full render.
2. A PixOrNet+OpNet model of the scene: the checkpoint shipped in
   ``pixorjax/assets/demo_model`` (made by ``experiments/make_demo_model.py``) when it
   matches the scene, palette and step, else one trained here within a time budget.
3. Algorithm 1 on one view (:func:`pixorjax.eval.scoring.evaluate_view`): the rays are
   clustered by their latents, only the representatives are ray-cast under new random
   TFs, against SLIC superpixels and the low-resolution render at the same ray budget,
   at the main budget and a sweep of budgets, all timed side by side with exact DVR.

Writes the PNGs (exact, PixOrNet, SLIC, low-res and a side-by-side), the TFs, Fig. 4,
the speed-against-accuracy chart, ``report.md`` (Tables 4-5) and ``report.json`` (with
the config) into a folder.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import numpy as np

import pixorjax as pj
from pixorjax.core import limits
from pixorjax.core.camera import sphere_views
from pixorjax.eval import scoring as pipeline
from pixorjax.eval import tables
from pixorjax.eval.timing import compile_timed, machine_info, median_time, timed
from pixorjax.io.safe_io import write_text
from pixorjax.io.scenes import DEFAULT_SCENE
from pixorjax.renderer.exact import cached_fn
from pixorjax.renderer.samples import (
    foreground,
    make_contributions_fn,
    make_recomposite_fn,
    make_sample_fn,
)
from pixorjax.renderer.skipping import SpaceGrids
from pixorjax.train import checkpoints, runs
from pixorjax.train.patterns import PatternConfig
from pixorjax.train.pixornet import TrainConfig

DEMO_MODEL = Path(__file__).resolve().parents[1] / "assets" / "demo_model"
DEMO_METHODS = ("pixornet", "slic", "lowres")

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
    distance: float = 3.5
    fov: float = 35.0
    ortho: bool = False
    # the ray-classification part (3.); model None: the shipped one if it fits, else train
    model: str | None = None
    train: bool = False
    train_seconds: float = 60.0
    train_cases: int = 200_000
    eval_size: int = 256
    eval_tfs: int = 10
    view: tuple[float, float] = (30.0, 20.0)
    ratio: float = 0.085
    ratios: tuple[float, ...] = (0.02, 0.05, 0.15)
    kmeans: str = "minibatch"
    repeats: int = 3

    def __post_init__(self):
        """The counts checked before any work (:func:`check_counts`), the training cases
        (``limits.check_cases``), and the evaluation of step 3 built once."""
        if self.model is not None and self.train:
            raise ValueError("model and train: give one (train makes a model, model "
                             "loads one)")
        check_counts(self.views, self.tfs, self.size, self.eval_tfs, self.eval_size)
        limits.check_cases(self.train_cases, "train_cases")
        eval_config(self)


def check_counts(views, tfs, size, eval_tfs, eval_size, *, names=None, out=None,
                 groups=None) -> None:
    """Refuse (ValueError) before any work a demo whose ``views`` x ``tfs`` renders at
    ``size`` (W, H) cannot fit in memory (their cameras, TFs and report records) or,
    given ``out``, whose PNGs and TF files cannot fit on its disk
    (``limits.check_image_grid``; ``groups`` colour groups, default 9), or whose
    ``eval_tfs`` scored TFs at ``eval_size`` cannot fit (``limits.check_tfs``).
    ``names`` maps these field names to the names the messages use (the CLI's options)."""
    n = {k: k for k in ("views", "tfs", "size", "eval_tfs")} | dict(names or {})
    limits.check_int(views, n["views"], 1, limits.INT32_MAX)
    limits.check_int(tfs, n["tfs"], 1, limits.INT32_MAX)
    w, h = size
    limits.check_image_grid(views, tfs, (w, h), f"{n['views']} {views} x {n['tfs']} {tfs} "
                            f"at {n['size']} {w},{h}", out=out, groups=groups or 9)
    limits.check_tfs(eval_tfs, eval_size ** 2, n["eval_tfs"])


def eval_config(cfg: DemoConfig) -> pipeline.EvalConfig:
    """The evaluation of step 3 (one view, ``DEMO_METHODS``, ``cfg.eval_tfs`` TFs)."""
    return pipeline.EvalConfig.of(ratio=cfg.ratio, tfs=cfg.eval_tfs, size=cfg.eval_size,
                                  view=cfg.view, distance=cfg.distance, seed=cfg.seed,
                                  kmeans=cfg.kmeans, repeats=cfg.repeats,
                                  methods=DEMO_METHODS, step=cfg.step, ratios=cfg.ratios)


def _write_json(path: Path, obj) -> None:
    write_text(path, json.dumps(obj, indent=1) + "\n", what="")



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
    check_counts(cfg.views, cfg.tfs, cfg.size, cfg.eval_tfs, cfg.eval_size, out=out_dir,
                 groups=m)  # the files' disk, before any is written
    rcfg = pj.RenderConfig(step=cfg.step, early_stop=cfg.early_stop)
    n = volume.max_samples(cfg.step)
    w, h = cfg.size

    model, model_info = demo_model(cfg, volume, palette, out_dir, log)  # fails before work

    views = sphere_views(cfg.views)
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
    grids = SpaceGrids(rcfg)  # the volume's empty-space grids, built once
    occ = grids(volume, palette.edges[0])
    sample_exe, sample_compile_s = compile_timed(cached_fn(make_sample_fn, rcfg), volume,
                                                 cams[0], palette.edges, occ)
    view_records, samples0 = [], None
    for i, cam in enumerate(cams):
        samples, sample_s = timed(sample_exe, volume, cam, palette.edges, occ)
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
                                                 cams[0], tfs[0], grids(volume, tfs[0].edges[0]))
    images = []
    for i, cam in enumerate(cams):
        for j, tf in enumerate(tfs):
            image, render_s = timed(render_exe, volume, cam, tf, grids(volume, tf.edges[0]))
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
        cached_fn(make_contributions_fn, rcfg), values, tfs[0])
    (contrib, trans, _counts), contrib_s = timed(contrib_exe, values, tfs[0])
    recolor_exe, _ = compile_timed(_RECOLOR, contrib, new_colors)
    recolored = np.asarray(recolor_exe(contrib, new_colors)).reshape(h, w, 3)
    recolor_s = median_time(recolor_exe, contrib, new_colors, repeats=RECOLOR_REPEATS)
    eq2_alpha = (1.0 - np.asarray(trans)).reshape(h, w)
    tf_new = tfs[0].with_colors(new_colors)
    fg = foreground(samples0, palette.edges)
    recomp_exe, _ = compile_timed(cached_fn(make_recomposite_fn, rcfg), fg, tf_new)
    recomp = np.asarray(recomp_exe(fg, tf_new)).reshape(h, w, 4)
    recomp_s = median_time(recomp_exe, fg, tf_new, repeats=FULL_REPEATS)
    occ_new = grids(volume, tf_new.edges[0])
    full = np.asarray(render_exe(volume, cams[0], tf_new, occ_new))
    full_s = median_time(render_exe, volume, cams[0], tf_new, occ_new, repeats=FULL_REPEATS)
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
    report["pipeline"] = _pipeline(cfg, volume, palette, model, model_info, out_dir, log)
    report["machine"] = machine_info()
    report["total_s"] = time.perf_counter() - t_start
    _write_json(out_dir / "report.json", report)
    rc = recolor_record
    log(f"  Eq. 2 recolour (view 0, tf0): max |diff| {rc['max_abs_diff_recomposite']:.1e} vs "
          f"exact recomposite, {rc['max_abs_diff']:.1e} vs full render "
          f"({rc['pixels_over_tol']} of {w * h} pixels over {RECOLOR_TOL:g})")
    log(f"  recolour {recolor_s * 1e3:.2f} ms vs full render {full_s * 1e3:.1f} ms "
          f"({full_s / recolor_s:.0f}x) and recomposite {recomp_s * 1e3:.1f} ms")
    pl = report["pipeline"]
    for name, v in pl["summary"].items():
        log(f"  {name:8s} {v['rays_cast']:6d} rays: PSNR median {v['psnr']['median']:6.2f} dB, "
            f"re-render {100 * v['time_vs_dvr']:.1f}% of exact DVR time")
    log(f"  total {report['total_s']:.1f} s; report.json, report.md, "
        f"{len(images) + len(pl['images'])} images, {len(pl['figures'])} charts, "
        f"{len(tf_files)} TFs in")
    log(str(out_dir.resolve()))
    return report




def demo_model(cfg: DemoConfig, volume, palette, out_dir: Path, log=print):
    """The PixOrNet+OpNet model of the demo: (model, info dict).

    ``cfg.model`` (a checkpoint or run folder) if given; else the shipped checkpoint when
    its scene metadata matches (volume digest, palette, samples per ray, step); else one
    trained into ``out_dir/model`` for at most ``cfg.train_seconds``.
    """
    meta = checkpoints.scene_metadata(volume, palette, cfg.step)
    if cfg.model is not None:
        path = checkpoints.checkpoint_folder(cfg.model)
        model, conf = checkpoints.load_checkpoint(path, meta)
        log(f"model: {path}")
        return model, {"source": str(path), "trained_here": False,
                       "train_seconds": _trained_s(conf)}
    if not cfg.train and (DEMO_MODEL / "config.json").is_file():
        try:
            model, conf = checkpoints.load_checkpoint(DEMO_MODEL, meta)
        except ValueError as err:
            log(f"model: the shipped one does not fit ({err}); training one")
        else:
            log(f"model: shipped checkpoint {DEMO_MODEL} "
                f"({_trained_s(conf):.0f} s of training, made by "
                f"experiments/make_demo_model.py)")
            return model, {"source": "shipped", "path": str(DEMO_MODEL), "trained_here": False,
                           "train_seconds": _trained_s(conf)}
    patterns = PatternConfig(size=min(128, cfg.eval_size), step=cfg.step,
                                distance=cfg.distance)
    tcfg = TrainConfig(num_cases=cfg.train_cases, max_time_s=cfg.train_seconds,
                          seed=cfg.seed)
    log(f"model: training for at most {cfg.train_seconds:g} s on {cfg.train_cases} test "
        f"cases into {out_dir / 'model'}")
    t0 = time.perf_counter()
    model, hist, pool, _ = runs.train_volume(volume, out_dir / "model",
                                             net=runs.NetSpec(palette=palette),
                                             patterns=patterns, cfg=tcfg)
    return model, {"source": str(out_dir / "model"), "trained_here": True,
                   "train_seconds": hist[-1]["seconds"], "epochs": len(hist),
                   "unique_patterns": int(len(pool)), "wall_s": time.perf_counter() - t0}


def _trained_s(conf: dict) -> float:
    hist = conf.get("history") or []
    return float(hist[-1]["seconds"]) if hist else 0.0


def _pipeline(cfg: DemoConfig, volume, palette, model, info: dict, out_dir: Path, log
              ) -> dict:
    """Step 3 of the module docstring: returns the JSON-ready part of the report."""
    t0 = time.perf_counter()
    ecfg = eval_config(cfg)
    log(f"ray classification: view {cfg.view}, {cfg.eval_size}x{cfg.eval_size}, "
        f"{cfg.eval_tfs} new random TFs, {100 * cfg.ratio:g}% of the rays "
        f"(and {', '.join(f'{100 * r:g}%' for r in cfg.ratios)})")
    rep = pipeline.evaluate_view(model, volume, palette, ecfg, keep_images=True,
                                 log=lambda s: log("  " + s))
    rep["volume"] = volume.name
    images = rep.pop("images")
    files = []
    for name, img in images.items():
        files.append(pj.save_png(out_dir / f"classified_{name}.png", img).name)
    figures = [p.name for p in (
        tables.plot_images({**rep, "images": images}, out_dir / "classified_comparison.png",
                             f"{volume.name}, first new TF, {100 * cfg.ratio:g}% of the rays"),
        *tables.plot_report(rep, out_dir))]
    md = tables.markdown_tables(rep)
    write_text(out_dir / "report.md", f"# pixorjax demo: {volume.name}\n\nModel: "
               f"{info['source']}. Machine: {machine_info()['cpu']}.\n\n{md}\n", what="")
    return {"model": info, "summary": tables.summary(rep),
            "targets": tables.target_checks(rep), "evaluation": rep, "images": files,
            "figures": figures, "seconds": time.perf_counter() - t0}
