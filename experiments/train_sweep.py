"""PixOrNet+OpNet on the CPU: learning-rate and width sweeps, time-to-quality, Tables 2-3,
Fig. 5 (test cases, unique patterns) and model size.

Six parts, each writing JSON into experiments/results/ or --results (and printing it):

  lr      learning rates (paper's and larger, with and without reduce-on-plateau),
          the same time budget each, on the default scene;
  widths  model widths from small to paper-size, the same time budget each: validation
          loss, Table 2 mean error and network-renderer PSNR per size;
  scenes  one run per scene (two procedural scenes, one real volume) with the default
          settings, through ``train_volume`` (run folders in experiments/runs/):
          validation loss and network-renderer PSNR against wall time (time-to-quality,
          also plotted to results/time_to_quality.png), then Table 2 on the test split
          and Table 3 (network as the renderer against exact DVR, 20 random TFs x 2
          views, premultiplied RGBA).

  cases     the paper's Fig. 5a: PSNR after ray classification and training time against
            the number of test cases (TrainConfig.num_cases), on the default scene with
            all its unique patterns;
  patterns  Fig. 5b: the same against the number of unique patterns (seeded, nested
            subsets of the default scene's pool, data.subsample_patterns), at a fixed
            number of test cases;
  models    model size: PixOrNet widths, OpNet widths and latent size, the same way.

            Each point trains with early stopping under a --minutes cap (seed fixed) and
            scores "PSNR after ray classification": Algorithm 1 with PixOrNet latents
            (pipeline.evaluate_view, MiniBatchKMeans, 8.5% of the foreground rays) on a
            view that is not a training view, --tfs random TFs at --size^2; median and
            5th percentile over the TFs. The plateau is evaluate.plateau: the smallest
            value whose median PSNR is within --tol dB of the sweep's best. Results:
            results/train_cases.json, train_patterns.json, train_models.json, figures
            results/fig5_cases_patterns.png and results/train_models.png.

  tables  Tables 2-3 of the trained run folders of cluster_eval.py's volumes (--volumes,
          --runs): results/tables23.json.

  report  the README's markdown tables from the JSON files (and the figures again).

  .venv/bin/python experiments/train_sweep.py lr|widths|scenes|report [--minutes M]
  .venv/bin/python experiments/train_sweep.py cases|patterns|models [--minutes M]
      [--size S] [--tfs T] [--points a,b,c] [--cases N] [--quick] [--results DIR]

Every number is measured in this run on this machine (described in the JSON). Logic lives
in pixorjax (data, train, evaluate); this file only orchestrates and writes results.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import sys
import time
from pathlib import Path

import jax

import pixorjax as pj
from pixorjax.eval import networks as evaluate
from pixorjax.eval import scoring as pipeline
from pixorjax.eval import tables
from pixorjax.eval.timing import machine_info, peak_rss_mb
from pixorjax.nets.params import param_count
from pixorjax.nets.pixornet import ModelConfig
from pixorjax.train import checkpoints, loop
from pixorjax.train import patterns as data
from pixorjax.train import pixornet as train
from pixorjax.train import runs as train_runs

ROOT = Path(__file__).resolve().parent
RESULTS = ROOT / "results"
VOLUMES = ROOT.parent.parent / "shared" / "volumes"
REAL = "volpack_brainsmall_128x128x84_uint8.raw"  # MRI head, n = 198 at step 1
RUNS = ROOT / "runs"  # run folders (checkpoints, patterns); not committed

# The quick score used along training (time-to-quality) and in the sweeps: one view that
# is not a training view, 5 random TFs, 128 x 128.
QUICK = evaluate.QualityConfig(views=((17.0, 23.0),), size=128, tfs=5)

LR_CANDIDATES = [  # (lr_pixornet, lr_opnet, lr_patience)
    (4e-4, 8e-5, 0),  # the paper
    (2e-3, 1e-3, 0),
    (5e-3, 2.5e-3, 0),
    (5e-3, 2.5e-3, 2),
    (1e-2, 5e-3, 2),
]
WIDTHS = [  # (PixOrNet widths, OpNet widths); the latent stays 64 (the paper's)
    ((16, 16, 64), (32, 32, 32)),
    ((32, 32, 64), (64, 64, 64)),
    ((32, 32, 64), (128, 128, 128)),  # the paper's
    ((64, 64, 64), (256, 256, 256)),
    ((128, 128, 64), (512, 512, 512)),
]

# Fig. 5 and model-size sweeps (the paper: 800k-6.3M test cases, 1k-60k unique patterns
# on its GPU; scaled to this CPU). None in PATTERN_POINTS: the whole pool.
CASE_POINTS = [20_000, 50_000, 150_000, 400_000, 1_000_000]
PATTERN_POINTS = [1_000, 3_000, 10_000, 30_000, None]
MODEL_POINTS = [  # (PixOrNet widths, the last being the latent size; OpNet widths)
    ((16, 16, 16), (64, 64, 64)),
    ((32, 32, 32), (128, 128, 128)),
    ((32, 32, 64), (128, 128, 128)),  # the paper's
    ((64, 64, 16), (256, 256, 256)),
    ((64, 64, 32), (256, 256, 256)),
    ((64, 64, 64), (256, 256, 256)),  # the default
    ((128, 128, 64), (512, 512, 512)),
]
QUICK_POINTS = {  # --quick: a smoke run of a few minutes
    "cases": [6_000, 12_000, 24_000],
    "patterns": [300, 3_000, None],
    "models": [((8, 8, 8), (16, 16)), ((16, 16, 16), (32, 32)), ((16, 16, 32), (64, 64))],
}
QUICK_CASES = 12_000  # test cases of the quick patterns and models sweeps
EVAL_VIEW = (30.0, 20.0)  # the EvalConfig default; 14 degrees from every training view


def _write(name: str, obj: dict, show: bool = True) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / name
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)
    if show:
        print(json.dumps(obj, indent=1, default=str)[:4000])
    print(path, file=sys.stderr)
    return path


def _quick_callback(volume, palette, every_s: float, step: float):
    """Score the network renderer at most every ``every_s`` training seconds."""
    last = {"t": -1e9}

    def cb(record, model):
        if record["seconds"] - last["t"] < every_s:
            return None
        last["t"] = record["seconds"]
        q = evaluate.network_quality(model, volume, palette, QUICK, step=step)
        print(f"  {record['seconds']:7.1f} s  epoch {record['epoch']:4d}  "
              f"val {record['val_loss']:.3e}  PSNR {q['psnr_median']:.2f} dB", flush=True)
        return {"psnr_median": q["psnr_median"], "psnr_min": q["psnr_min"]}

    return cb


def _summary(model, hist, wall) -> dict:
    best = min(hist, key=lambda h: h["val_loss"])
    return {
        "history": hist, "epochs": len(hist), "steps": hist[-1]["steps"],
        "training_seconds": hist[-1]["seconds"], "wall_seconds_with_scoring": wall,
        "steps_per_second": hist[-1]["steps"] / hist[-1]["seconds"],
        "best_val_loss": best["val_loss"], "best_epoch": best["epoch"],
        "params": param_count(model),
    }


def _run(volume, palette, pool, model_cfg, cfg, *, every_s, step=1.0):
    meta = checkpoints.scene_metadata(volume, palette, step)
    t0 = time.perf_counter()
    model, hist = train.train(pool, model_cfg, cfg, metadata=meta, options=loop.RunOptions(
        progress=False, callback=_quick_callback(volume, palette, every_s, step)))
    return model, _summary(model, hist, time.perf_counter() - t0)


def _default_scene(pattern_cfg):
    vol = pj.make_scene("tooth")
    pal = pj.default_palette(vol)
    t0 = time.perf_counter()
    pool = data.collect_patterns(vol, pal, pattern_cfg)
    return vol, pal, pool, time.perf_counter() - t0


def cmd_lr(args):
    pcfg = data.PatternConfig()
    vol, pal, pool, _ = _default_scene(pcfg)
    runs = []
    for lp, lo, pat in LR_CANDIDATES:
        cfg = dataclasses.replace(train.TrainConfig(), lr_pixornet=lp, lr_opnet=lo,
                                  lr_patience=pat, max_time_s=60 * args.minutes)
        print(f"lr {lp:g} / {lo:g}, lr_patience {pat}", flush=True)
        mcfg = ModelConfig(groups=pal.num_groups, samples=pool.shape[1])
        _, res = _run(vol, pal, pool, mcfg, cfg, every_s=60 * args.minutes / 3)
        runs.append({"lr_pixornet": lp, "lr_opnet": lo, "lr_patience": pat, **res})
    _write("train_lr.json", {"machine": machine_info(), "scene": vol.name,
                             "unique_patterns": len(pool), "minutes_each": args.minutes,
                             "patterns": dataclasses.asdict(pcfg), "runs": runs,
                             "peak_rss_mb": peak_rss_mb()})


def cmd_widths(args):
    pcfg = data.PatternConfig()
    vol, pal, pool, _ = _default_scene(pcfg)
    cfg = dataclasses.replace(train.TrainConfig(), max_time_s=60 * args.minutes)
    runs = []
    for w, ow in WIDTHS:
        print(f"widths {w}, OpNet {ow}", flush=True)
        mcfg = ModelConfig(groups=pal.num_groups, samples=pool.shape[1], widths=w,
                           opnet_widths=ow)
        model, res = _run(vol, pal, pool, mcfg, cfg, every_s=60 * args.minutes / 3)
        err = evaluate.contribution_errors(model, pool, train.data_key(cfg.seed),
                                           cfg.num_cases)
        q = evaluate.network_quality(model, vol, pal, QUICK)
        runs.append({"widths": w, "opnet_widths": ow, **res, "table2_mean": err["mean"],
                     "psnr_median": q["psnr_median"], "psnr_min": q["psnr_min"]})
    _write("train_widths.json", {"machine": machine_info(), "scene": vol.name,
                                 "unique_patterns": len(pool), "minutes_each": args.minutes,
                                 "train": dataclasses.asdict(cfg), "runs": runs,
                                 "peak_rss_mb": peak_rss_mb()})


def cmd_scenes(args):
    sources = ["scene:tooth", "scene:vertebra"]
    if (VOLUMES / REAL).is_file():
        sources.append(str(VOLUMES / REAL))
    else:
        print(f"note: {VOLUMES / REAL} not found, procedural scenes only", file=sys.stderr)
    pcfg = data.PatternConfig()
    cfg = dataclasses.replace(train.TrainConfig(), max_time_s=60 * args.minutes)
    out = {"machine": machine_info(), "minutes_each": args.minutes,
           "patterns": dataclasses.asdict(pcfg), "train": dataclasses.asdict(cfg),
           "quick_quality": dataclasses.asdict(QUICK), "quality": dataclasses.asdict(
               evaluate.QualityConfig()), "scenes": []}
    for src in sources:
        vol = pj.load_volume(src)
        pal = pj.default_palette(vol)
        run_dir = RUNS / re.sub(r"[^A-Za-z0-9_.-]", "_", Path(vol.name).name)
        print(f"{vol.name}: training into {run_dir}", flush=True)
        t0 = time.perf_counter()
        model, hist, pool, pal = train_runs.train_volume(
            vol, run_dir, net=train_runs.NetSpec(palette=pal), patterns=pcfg, cfg=cfg,
            options=loop.RunOptions(progress=False, callback=_quick_callback(
                vol, pal, 60 * args.minutes / 8, pcfg.step)))
        res = _summary(model, hist, time.perf_counter() - t0)
        print(f"{vol.name}: {len(pool)} unique patterns, n = {pool.shape[1]}", flush=True)
        err = evaluate.contribution_errors(model, pool, train.data_key(cfg.seed),
                                           cfg.num_cases)
        quality = evaluate.network_quality(model, vol, pal, evaluate.QualityConfig())
        out["scenes"].append({"volume": vol.name, "shape_zyx": list(vol.data.shape),
                              "samples": pool.shape[1], "unique_patterns": len(pool),
                              "run_folder": str(run_dir.relative_to(ROOT.parent)), **res,
                              "table2": err,
                              "table3": quality})
        _write("train_scenes.json", dict(out, peak_rss_mb=peak_rss_mb()))  # after each scene
    _plot(out)


def _plot(out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    for s in out["scenes"]:
        h = s["history"]
        name = Path(s["volume"]).name.split(".")[0]
        a.semilogy([r["seconds"] for r in h], [r["val_loss"] for r in h], label=name)
        q = [r for r in h if "psnr_median" in r]
        b.plot([r["seconds"] for r in q], [r["psnr_median"] for r in q], "o-", label=name)
    a.set(xlabel="training wall time (s)", ylabel="validation MSE")
    b.set(xlabel="training wall time (s)",
          ylabel="network-renderer PSNR, median (dB)\n(1 view, 5 TFs, 128x128)")
    a.legend(fontsize=8)
    b.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    path = RESULTS / "time_to_quality.png"
    fig.savefig(path.with_name(path.name + ".tmp.png"), dpi=110)
    os.replace(path.with_name(path.name + ".tmp.png"), path)
    print(path, file=sys.stderr)


# --------------------------------------------------------------------------- Fig. 5 and sizes

def _parse_count(text: str):
    """'150000', '150k', '1.5M' -> int; 'all' -> None (the whole pool)."""
    t = text.strip().lower().replace("_", "")
    if t == "all":
        return None
    scale = {"k": 1_000, "m": 1_000_000}.get(t[-1:], 1)
    value = float(t[:-1] if scale > 1 else t) * scale
    if value != int(value) or value < 1:
        raise ValueError(f"not a positive count: {text!r}")
    return int(value)


def _parse_model(text: str):
    """'64-64-32/256-256-256' -> ((64, 64, 32), (256, 256, 256))."""
    try:
        pix, op = text.strip().split("/")
        return (tuple(int(x) for x in pix.split("-")), tuple(int(x) for x in op.split("-")))
    except ValueError:
        raise ValueError(f"a model is PIXORNET/OPNET widths like 64-64-32/256-256-256, "
                         f"got {text!r}") from None


def _points(args):
    if args.points:
        parse = _parse_model if args.part == "models" else _parse_count
        pts = [parse(x) for x in args.points.split(",") if x.strip()]
        if args.part == "cases" and None in pts:
            raise SystemExit("--points: 'all' is for the patterns sweep")
        return pts
    return QUICK_POINTS[args.part] if args.quick else {
        "cases": CASE_POINTS, "patterns": PATTERN_POINTS, "models": MODEL_POINTS}[args.part]


def _eval_config(args) -> pipeline.EvalConfig:
    return pipeline.EvalConfig.of(methods=("pixornet",), size=args.size, tfs=args.tfs,
                               kmeans="minibatch", repeats=1, view=EVAL_VIEW, seed=args.seed)


def _progress(every_s: float):
    """Print an epoch line at most every ``every_s`` training seconds."""
    last = {"t": -1e9}

    def cb(record, model):
        if record["seconds"] - last["t"] >= every_s:
            last["t"] = record["seconds"]
            print(f"    {record['seconds']:7.1f} s  epoch {record['epoch']:4d}  steps "
                  f"{record['steps']:6d}  train {record['train_loss']:.3e}  "
                  f"val {record['val_loss']:.3e}", flush=True)

    return cb


def _untrained(vol, pal, mcfg, ecfg, seed) -> dict:
    """The reference of zero training: PSNR after ray classification with the latents of
    the freshly initialised model (what training adds is measured against this)."""
    from pixorjax.nets.pixornet import create_model

    print("untrained model (initialisation only)", flush=True)
    model = create_model(mcfg, train._keys(seed)[0])  # the init of every trained point
    rep = pipeline.evaluate_view(model, vol, pal, ecfg,
                                 log=lambda line: print("   ", line, flush=True))
    s = tables.summary(rep)["pixornet"]
    print(f"  untrained: PSNR median {s['psnr']['median']:.2f} dB", flush=True)
    return {"psnr_median": s["psnr"]["median"], "psnr_p5": s["psnr"]["p5"],
            "psnr_min": s["psnr"]["min"], "ssim_median": s["ssim"]["median"],
            "psnr": rep["methods"]["pixornet"]["psnr"]}


def _point(vol, pal, pool, mcfg, cfg, ecfg, step) -> dict:
    """Train one point of a sweep and score it after ray classification. XLA compiles
    first (train.precompile, timed apart), so the training seconds and the --minutes cap
    hold training only."""
    meta = checkpoints.scene_metadata(vol, pal, step)
    compile_s = train.precompile(pool, mcfg, cfg)
    print(f"  compiled the training step in {compile_s:.1f} s", flush=True)
    t0 = time.perf_counter()
    model, hist = train.train(pool, mcfg, cfg, metadata=meta, options=loop.RunOptions(
        progress=False, callback=_progress(max(5.0, (cfg.max_time_s or 600) / 10))))
    res = _summary(model, hist, time.perf_counter() - t0)
    res["train_wall_seconds"] = res.pop("wall_seconds_with_scoring")  # no scoring here
    res["stop"] = train.stop_reason(hist, cfg)
    res["compile_seconds"] = compile_s
    print(f"  trained: {res['epochs']} epochs, {res['steps']} steps in "
          f"{res['training_seconds']:.1f} s ({res['steps_per_second']:.1f} steps/s, "
          f"{res['stop']}), best val {res['best_val_loss']:.3e}", flush=True)
    t0 = time.perf_counter()
    rep = pipeline.evaluate_view(model, vol, pal, ecfg,
                                 log=lambda line: print("   ", line, flush=True))
    s = tables.summary(rep)["pixornet"]
    res.update({
        "psnr_median": s["psnr"]["median"], "psnr_p5": s["psnr"]["p5"],
        "psnr_min": s["psnr"]["min"], "ssim_median": s["ssim"]["median"],
        "ssim_p5": s["ssim"]["p5"], "evaluation_seconds": time.perf_counter() - t0,
        "evaluation": {"psnr": rep["methods"]["pixornet"]["psnr"],
                       "ssim": rep["methods"]["pixornet"]["ssim"], "rays": rep["rays"],
                       "timing_s": rep["timing_s"], "setup_s": rep["setup_s"]}})
    print(f"  PSNR after ray classification: median {res['psnr_median']:.2f} dB, "
          f"5th percentile {res['psnr_p5']:.2f} dB", flush=True)
    return res


def _sweep_header(args, pcfg, pool, pattern_s, cfg, ecfg) -> dict:
    return {
        "machine": machine_info(), "part": args.part, "quick": args.quick,
        "minutes_each": args.minutes, "seed": args.seed, "scene": "scene:tooth",
        "unique_patterns": int(len(pool)), "samples": int(pool.shape[1]),
        "pattern_seconds": pattern_s, "patterns": dataclasses.asdict(pcfg),
        "train": dataclasses.asdict(cfg), "eval": ecfg.record(),
        "eval_view_angle_to_training_views_deg": data.angle_to_views(ecfg.cluster.view, pcfg),
        "plateau_rule": f"smallest value whose median PSNR is within {args.tol:g} dB of the "
                        "best (evaluate.plateau)",
        "points": []}


_SAME = ("minutes_each", "seed", "scene", "patterns", "eval", "model")  # for --append


def _start_points(args, out, name, free=()):
    """--append: the points of the existing ``name`` (measured with the same settings;
    ``free`` lists the train settings the sweep varies), else none."""
    old = _load(name) if args.append else None
    if not old:
        return
    diff = [k for k in _SAME if old.get(k) != json.loads(json.dumps(out.get(k)))]
    diff += [f"train.{k}" for k, v in json.loads(json.dumps(out["train"])).items()
             if k not in free and old["train"].get(k) != v]
    if diff:
        raise SystemExit(f"--append: {RESULTS / name} was measured with other settings "
                         f"({', '.join(diff)})")
    out["points"] = old["points"]
    print(f"  --append: {len(old['points'])} points of {RESULTS / name} kept", flush=True)


def _have(out, **values) -> bool:
    """Whether a point with these values is measured already (--append skips it)."""
    found = any(all(p.get(k) == v for k, v in values.items()) for p in out["points"])
    if found:
        print(f"  {values}: measured already, skipped", flush=True)
    return found


def _finish_point(out, name, key):
    """Plateau over the points so far (values ``key``), peak memory, then the JSON."""
    out["points"].sort(key=lambda p: p[key])
    pts = out["points"]
    out["plateau"] = evaluate.plateau([p[key] for p in pts], [p["psnr_median"] for p in pts],
                                      out["tol_db"])
    out["peak_rss_mb"] = peak_rss_mb()
    pl = out["plateau"]
    print(f"  plateau so far: {pl['value']:,} ({pl['score']:.2f} dB; best {pl['best_score']:.2f}"
          f" dB at {pl['best_value']:,})", flush=True)
    _write(name, out, show=False)  # the progress lines say it all


def cmd_cases(args):
    pcfg = data.PatternConfig()
    vol, pal, pool, pattern_s = _default_scene(pcfg)
    cfg0 = dataclasses.replace(train.TrainConfig(), seed=args.seed,
                               max_time_s=60 * args.minutes)
    ecfg = _eval_config(args)
    mcfg = ModelConfig(groups=pal.num_groups, samples=pool.shape[1])
    out = dict(_sweep_header(args, pcfg, pool, pattern_s, cfg0, ecfg),
               model=dataclasses.asdict(mcfg), tol_db=args.tol)
    out["train"]["num_cases"] = None  # per point
    pts = _points(args)
    print(f"{vol.name}: {len(pool)} unique patterns, n = {pool.shape[1]}; "
          f"test cases {pts}", flush=True)
    _start_points(args, out, "train_cases.json", free=("num_cases",))
    if args.untrained:
        out["untrained"] = _untrained(vol, pal, mcfg, ecfg, args.seed)
        if out["points"]:  # the plateau too (--append with every point measured)
            _finish_point(out, "train_cases.json", "num_cases")
        else:
            _write("train_cases.json", out, show=False)
    for i, num in enumerate(pts):
        if _have(out, num_cases=num):
            continue
        print(f"[{i + 1}/{len(pts)}] {num} test cases", flush=True)
        cfg = dataclasses.replace(cfg0, num_cases=num)
        res = _point(vol, pal, pool, mcfg, cfg, ecfg, pcfg.step)
        out["points"].append({"num_cases": num, "train_cases": int(
            data.split_ids(num, "train").size), **res})
        _finish_point(out, "train_cases.json", "num_cases")
    _plot_fig5()


def cmd_patterns(args):
    pcfg = data.PatternConfig()
    vol, pal, full, pattern_s = _default_scene(pcfg)
    num = args.cases or (QUICK_CASES if args.quick else train.TrainConfig().num_cases)
    cfg = dataclasses.replace(train.TrainConfig(), seed=args.seed, num_cases=num,
                              max_time_s=60 * args.minutes)
    ecfg = _eval_config(args)
    mcfg = ModelConfig(groups=pal.num_groups, samples=full.shape[1])
    key = jax.random.key(args.seed)
    out = dict(_sweep_header(args, pcfg, full, pattern_s, cfg, ecfg),
               model=dataclasses.asdict(mcfg), tol_db=args.tol,
               subsample="data.subsample_patterns(pool, k, jax.random.key(seed)): nested")
    pts = _points(args)
    print(f"{vol.name}: {len(full)} unique patterns, n = {full.shape[1]}; {num} test "
          f"cases; patterns {pts}", flush=True)
    _start_points(args, out, "train_patterns.json")
    for i, k in enumerate(pts):
        if _have(out, requested=k or "all"):
            continue
        pool = data.subsample_patterns(full, k or len(full), key)
        print(f"[{i + 1}/{len(pts)}] {len(pool)} unique patterns", flush=True)
        res = _point(vol, pal, pool, mcfg, cfg, ecfg, pcfg.step)
        out["points"].append({"requested": k or "all", "unique_patterns": int(len(pool)),
                              **res})
        _finish_point(out, "train_patterns.json", "unique_patterns")
    _plot_fig5()


def cmd_models(args):
    pcfg = data.PatternConfig()
    vol, pal, pool, pattern_s = _default_scene(pcfg)
    num = args.cases or (QUICK_CASES if args.quick else train.TrainConfig().num_cases)
    cfg = dataclasses.replace(train.TrainConfig(), seed=args.seed, num_cases=num,
                              max_time_s=60 * args.minutes)
    ecfg = _eval_config(args)
    out = dict(_sweep_header(args, pcfg, pool, pattern_s, cfg, ecfg), tol_db=args.tol)
    pts = _points(args)
    print(f"{vol.name}: {len(pool)} unique patterns, n = {pool.shape[1]}; {num} test "
          f"cases; {len(pts)} models", flush=True)
    _start_points(args, out, "train_models.json")
    for i, (w, ow) in enumerate(pts):
        if _have(out, widths=list(w), opnet_widths=list(ow)):
            continue
        mcfg = ModelConfig(groups=pal.num_groups, samples=pool.shape[1], widths=w,
                           opnet_widths=ow)
        print(f"[{i + 1}/{len(pts)}] PixOrNet {w} (latent {w[-1]}), OpNet {ow}", flush=True)
        res = _point(vol, pal, pool, mcfg, cfg, ecfg, pcfg.step)
        out["points"].append({"widths": list(w), "opnet_widths": list(ow), "latent": w[-1],
                              "model": dataclasses.asdict(mcfg), **res})
        _finish_point(out, "train_models.json", "params")
    _plot_models()


def _load(name):
    path = RESULTS / name
    return json.loads(path.read_text()) if path.is_file() else None


def _save_fig(fig, name):
    path = RESULTS / name
    fig.savefig(path.with_name(path.name + ".tmp.png"), dpi=110)
    os.replace(path.with_name(path.name + ".tmp.png"), path)
    print(path, file=sys.stderr)


def _plot_fig5():
    """Fig. 5a/5b: PSNR after ray classification (median, 5th percentile) and training
    time against test cases and unique patterns, from whichever JSON files exist."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    parts = [(d, key, label) for d, key, label in (
        (_load("train_cases.json"), "num_cases", "test cases (train + val + test)"),
        (_load("train_patterns.json"), "unique_patterns", "unique ray patterns"))
        if d and d["points"]]
    if not parts:
        return
    fig, axes = plt.subplots(1, len(parts), figsize=(5.5 * len(parts), 4.8), squeeze=False)
    for ax, (d, key, label), tag in zip(axes[0], parts, "ab", strict=False):
        pts = sorted(d["points"], key=lambda p: p[key])
        x = [p[key] for p in pts]
        ax.semilogx(x, [p["psnr_median"] for p in pts], "o-", color="tab:blue",
                    label="PSNR median")
        ax.semilogx(x, [p["psnr_p5"] for p in pts], "o--", color="tab:blue", alpha=0.5,
                    label="PSNR 5th percentile")
        ax.axvline(d["plateau"]["value"], color="gray", lw=0.8, ls=":",
                   label=f"plateau (within {d['tol_db']:g} dB)")
        ax.set(xlabel=label, ylabel="PSNR after ray classification (dB)")
        ax.tick_params(axis="y", colors="tab:blue")
        tw = ax.twinx()
        minutes = [p["training_seconds"] / 60 for p in pts]
        tw.semilogx(x, minutes, "s-", color="tab:red", label="training time")
        capped = [(a, m) for a, m, p in zip(x, minutes, pts, strict=True)
                  if p["stop"] == "max_time"]
        if capped:
            tw.plot(*zip(*capped, strict=True), "s", mfc="white", color="tab:red",
                    label="stopped by the time cap")
        tw.set_ylabel("training time (min)", color="tab:red")
        tw.tick_params(axis="y", colors="tab:red")
        tw.set_ylim(bottom=0)
        from matplotlib.ticker import NullFormatter

        for a_ in (ax, tw):  # decades only: the minor labels of 2e4, 3e4, ... overlap
            a_.xaxis.set_minor_formatter(NullFormatter())
        fixed = (f"all {d['unique_patterns']:,} patterns" if key == "num_cases"
                 else f"{d['train']['num_cases']:,} test cases")
        ax.set_title(f"({tag}) {d['scene']}, {fixed}; {d['eval']['tfs']} TFs, "
                     f"{d['eval']['size']}$^2$", fontsize=9)
        h1, l1 = ax.get_legend_handles_labels()
        h2, l2 = tw.get_legend_handles_labels()
        ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="upper center", ncol=3,
                  bbox_to_anchor=(0.5, -0.16))
    fig.tight_layout()
    _save_fig(fig, "fig5_cases_patterns.png")
    plt.close(fig)


def _model_label(p) -> str:
    return f"{'-'.join(map(str, p['widths']))} / {'-'.join(map(str, p['opnet_widths']))}"


def _plot_models():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = _load("train_models.json")
    if not d or not d["points"]:
        return
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for lat in sorted({p["latent"] for p in d["points"]}):
        pts = sorted((p for p in d["points"] if p["latent"] == lat), key=lambda p: p["params"])
        x = [p["params"] for p in pts]
        line, = ax.semilogx(x, [p["psnr_median"] for p in pts], "o-", label=f"latent {lat}")
        ax.semilogx(x, [p["psnr_p5"] for p in pts], "v", color=line.get_color(), alpha=0.5)
        for p in pts:
            ax.annotate(_model_label(p), (p["params"], p["psnr_median"]), fontsize=6,
                        xytext=(3, 3), textcoords="offset points")
    ax.axvline(d["plateau"]["value"], color="gray", lw=0.8, ls=":",
               label=f"plateau (within {d['tol_db']:g} dB)")
    ax.set(xlabel="parameters (PixOrNet + OpNet)",
           ylabel="PSNR after ray classification (dB)\nmedian (o), 5th percentile (v)",
           title=f"{d['scene']}, {d['train']['num_cases']:,} test cases, "
                 f"{d['minutes_each']:g} min cap each", )
    ax.title.set_fontsize(9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    _save_fig(fig, "train_models.png")
    plt.close(fig)


def _sweep_rows(d, first_cols):
    """Rows of the common columns of a Fig. 5 / model sweep table."""
    for p in d["points"]:
        yield first_cols(p) + [
            f"{p['epochs']}", f"{p['steps']:,}", f"{p['steps_per_second']:.1f}",
            f"{p['training_seconds']:.0f} s", p["stop"].replace("_", " "),
            f"{p['best_val_loss']:.2e}", f"{p['psnr_median']:.2f}", f"{p['psnr_p5']:.2f}"]


COMMON = ["epochs", "steps", "steps/s", "training", "stopped by", "best val MSE",
          "PSNR median (dB)", "PSNR p5 (dB)"]


def _table(head, rows):
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        print("| " + " | ".join(r) + " |")


def _plateau_line(d, what, fmt, key):
    pl = d["plateau"]
    edge = (" This is the largest value swept: the sweep does not show a plateau."
            if pl["value"] == max(p[key] for p in d["points"]) and len(d["points"]) > 1
            else "")
    print(f"\nPlateau ({d['plateau_rule']}): {what} {fmt(pl['value'])}, "
          f"{pl['score']:.2f} dB (best {pl['best_score']:.2f} dB at {fmt(pl['best_value'])})."
          f"{edge}\n")


def _report_sweeps():
    cs = _load("train_cases.json")
    if cs and cs["points"]:
        print(f"Fig. 5a, test cases ({cs['scene']}, all {cs['unique_patterns']:,} unique "
              f"patterns, cap {cs['minutes_each']:g} min per point; PSNR after ray "
              f"classification, {cs['eval']['tfs']} TFs, {cs['eval']['size']}^2, view "
              f"{tuple(cs['eval']['view'])}):\n")
        _table(["test cases", "train cases"] + COMMON, _sweep_rows(
            cs, lambda p: [f"{p['num_cases']:,}", f"{p['train_cases']:,}"]))
        _plateau_line(cs, "test cases", lambda v: f"{v:,}", "num_cases")
        if "untrained" in cs:
            u = cs["untrained"]
            print(f"Zero training (the initialised model's latents): PSNR median "
                  f"{u['psnr_median']:.2f} dB, 5th percentile {u['psnr_p5']:.2f} dB.\n")
    ps = _load("train_patterns.json")
    if ps and ps["points"]:
        print(f"Fig. 5b, unique patterns ({ps['scene']}, of {ps['unique_patterns']:,}; "
              f"{ps['train']['num_cases']:,} test cases, cap {ps['minutes_each']:g} min per "
              f"point; {ps['eval']['tfs']} TFs, {ps['eval']['size']}^2):\n")
        _table(["unique patterns"] + COMMON, _sweep_rows(
            ps, lambda p: [f"{p['unique_patterns']:,}"]))
        _plateau_line(ps, "unique patterns", lambda v: f"{v:,}", "unique_patterns")
    ms = _load("train_models.json")
    if ms and ms["points"]:
        print(f"Model size ({ms['scene']}, {ms['train']['num_cases']:,} test cases, cap "
              f"{ms['minutes_each']:g} min per model; {ms['eval']['tfs']} TFs, "
              f"{ms['eval']['size']}^2):\n")
        _table(["PixOrNet", "latent", "OpNet", "parameters"] + COMMON, _sweep_rows(
            ms, lambda p: ['-'.join(map(str, p['widths'])), str(p['latent']),
                           '-'.join(map(str, p['opnet_widths'])), f"{p['params']:,}"]))
        pl = ms["plateau"]
        small = next(p for p in ms["points"] if p["params"] == pl["value"])
        _plateau_line(ms, "parameters", lambda v: f"{v:,}", "params")
        print(f"Smallest model at the plateau: PixOrNet {'-'.join(map(str, small['widths']))}"
              f" (latent {small['latent']}), OpNet {'-'.join(map(str, small['opnet_widths']))}"
              f", {small['params']:,} parameters.\n")
    if (cs and cs["points"]) or (ps and ps["points"]):
        _plot_fig5()
    if ms and ms["points"]:
        _plot_models()


def cmd_report(args):
    """Markdown tables of the three JSON files (what the README shows)."""
    def load(name):
        path = RESULTS / name
        return json.loads(path.read_text()) if path.is_file() else None

    lr = load("train_lr.json")
    if lr:
        print(f"Learning rates, {lr['minutes_each']:g} min each on {lr['scene']} "
              f"({lr['unique_patterns']} patterns):\n")
        print("| lr PixOrNet / OpNet | plateau patience | steps | best val MSE | PSNR (quick) |")
        print("|---|---|---|---|---|")
        for r in lr["runs"]:
            q = [h for h in r["history"] if "psnr_median" in h][-1]
            print(f"| {r['lr_pixornet']:g} / {r['lr_opnet']:g} | {r['lr_patience'] or '-'} | "
                  f"{r['steps']} | {r['best_val_loss']:.2e} | {q['psnr_median']:.2f} dB |")
        print()
    w = load("train_widths.json")
    if w:
        print(f"Widths, {w['minutes_each']:g} min each on {w['scene']}:\n")
        print("| PixOrNet | OpNet | parameters | steps/s | best val MSE | Table 2 mean "
              "| PSNR (quick) |")
        print("|---|---|---|---|---|---|---|")
        for r in w["runs"]:
            print(f"| {'-'.join(map(str, r['widths']))} | {'-'.join(map(str, r['opnet_widths']))}"
                  f" | {r['params']:,} | {r['steps_per_second']:.1f} | {r['best_val_loss']:.2e}"
                  f" | {r['table2_mean']:.2e} | {r['psnr_median']:.2f} dB |")
        print()
    sc = load("train_scenes.json")
    if sc:
        print(f"Table 2 (test split) and Table 3 ({sc['quality']['tfs']} random TFs x "
              f"{len(sc['quality']['views'])} views, {sc['quality']['size']}^2, RGBA), "
              f"{sc['minutes_each']:g} min of training each:\n")
        print("| volume | n | patterns | epochs | training | abs. error mean | variance | "
              "1-sd | 2-sd | 3-sd | 99.7% quantile | PSNR median (min) | SSIM median (min) |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        for r in sc["scenes"]:
            t2, t3 = r["table2"], r["table3"]
            rng = " | ".join("({:.3f}, {:.3f})".format(*t2["sd_ranges"][f"{k}sd"])
                             for k in (1, 2, 3))
            print(f"| {Path(r['volume']).name} | {r['samples']} | {r['unique_patterns']:,} | "
                  f"{r['epochs']} | {r['training_seconds'] / 60:.1f} min | {t2['mean']:.2e} | "
                  f"{t2['variance']:.1e} | {rng} | {t2['quantiles']['0.997']:.3f} | "
                  f"{t3['psnr_median']:.2f} ({t3['psnr_min']:.2f}) | "
                  f"{t3['ssim_median']:.4f} ({t3['ssim_min']:.4f}) |")
        print("\nTime to quality (training seconds: validation MSE, quick PSNR):\n")
        for r in sc["scenes"]:
            pts = [f"{h['seconds']:.0f} s: {h['val_loss']:.1e}, {h['psnr_median']:.1f} dB"
                   for h in r["history"] if "psnr_median" in h]
            print(f"- {Path(r['volume']).name}: " + "; ".join(pts))
        _plot(sc)  # the figure again, from the JSON
        print()
    _report_tables23()
    _report_sweeps()


SWEEPS = ("cases", "patterns", "models")


def cmd_tables(args):
    """Tables 2 and 3 of the trained run folders (cluster_eval's volumes and runs): the
    contribution errors on the run's own test split and the network as the renderer
    against exact DVR (evaluate.QualityConfig); results/tables23.json, after each volume."""
    import cluster_eval as ce
    import numpy as np

    ce.apply_root_options(args)
    names = [v for v in (args.volumes or ",".join(ce.DEFAULT)).split(",") if v]
    qcfg = evaluate.QualityConfig()
    if args.quick:  # the smoke run: small images, few TFs
        qcfg = dataclasses.replace(qcfg, size=args.size, tfs=args.tfs)
    out = {"machine": machine_info(), "quality": dataclasses.asdict(qcfg), "volumes": []}
    for name in names:
        volume, model, palette, step, align = ce._load(name)
        folder = ce._run_folder(name)
        conf = checkpoints.read_checkpoint_config(folder / "checkpoint")
        tcfg = train.TrainConfig(**conf["train"])
        pool = np.load(folder / "patterns.npy")
        hist = conf["history"]
        print(f"== {name}: {len(pool)} patterns, n = {pool.shape[1]}, {len(hist)} epochs",
              flush=True)
        t0 = time.perf_counter()
        err = evaluate.contribution_errors(model, pool, train.data_key(tcfg.seed),
                                           tcfg.num_cases)
        quality = evaluate.network_quality(model, volume, palette, qcfg, step=step, align=align)
        print(f"   Table 2 mean |error| {err['mean']:.3e}; Table 3 PSNR median "
              f"{quality['psnr_median']:.2f} dB (min {quality['psnr_min']:.2f})", flush=True)
        out["volumes"].append({
            "volume": volume.name, "run_folder": str(folder), "samples": int(pool.shape[1]),
            "unique_patterns": int(len(pool)), "epochs": len(hist),
            "training_seconds": hist[-1]["seconds"] if hist else 0.0,
            "model": conf["model"], "train": conf["train"], "table2": err, "table3": quality,
            "seconds": time.perf_counter() - t0})
        _write("tables23.json", dict(out, peak_rss_mb=peak_rss_mb()), show=False)


def _report_tables23():
    t = _load("tables23.json")
    if not t:
        return
    q = t["quality"]
    print(f"Table 2 (each run's test split) and Table 3 ({q['tfs']} random TFs x "
          f"{len(q['views'])} views, {q['size']}^2, RGBA) of every run folder:\n")
    print("| volume | n | patterns | epochs | training | abs. error mean | variance | "
          "3-sd | PSNR median (min) | SSIM median (min) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in t["volumes"]:
        t2, t3 = r["table2"], r["table3"]
        print(f"| {Path(r['volume']).name} | {r['samples']} | {r['unique_patterns']:,} | "
              f"{r['epochs']} | {r['training_seconds'] / 60:.1f} min | {t2['mean']:.2e} | "
              f"{t2['variance']:.1e} | ({t2['sd_ranges']['3sd'][0]:.3f}, "
              f"{t2['sd_ranges']['3sd'][1]:.3f}) | {t3['psnr_median']:.2f} "
              f"({t3['psnr_min']:.2f}) | {t3['ssim_median']:.4f} ({t3['ssim_min']:.4f}) |")
    print()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("part", choices=("lr", "widths", "scenes", "tables", *SWEEPS, "report"))
    p.add_argument("--minutes", type=float, default=None,
                   help="training budget per run (default: 3 for lr and widths, 10 for "
                        "scenes, cases, patterns and models; 0.3 with --quick)")
    p.add_argument("--results", type=Path, default=None,
                   help=f"folder of the JSON files and figures (default {RESULTS})")
    g = p.add_argument_group("cases, patterns and models")
    g.add_argument("--points", default=None,
                   help="the sweep's values, comma-separated: test cases (cases: 20k,1M), "
                        "unique patterns (patterns: 1000,30k,all) or models (models: "
                        "PIXORNET/OPNET widths, 64-64-32/256-256-256)")
    g.add_argument("--cases", type=int, default=None,
                   help="test cases of the patterns and models sweeps (default "
                        f"TrainConfig's {train.TrainConfig().num_cases:,}; {QUICK_CASES:,} "
                        "with --quick)")
    g.add_argument("--size", type=int, default=None,
                   help="image side of the PSNR evaluation (default 128; 64 with --quick)")
    g.add_argument("--tfs", type=int, default=None,
                   help="random TFs of the PSNR evaluation (default 10; 3 with --quick)")
    g.add_argument("--tol", type=float, default=0.5,
                   help="plateau: the smallest value within this many dB of the best median "
                        "PSNR (default 0.5)")
    g.add_argument("--seed", type=int, default=0,
                   help="training seed, pattern subsample and evaluation TFs (default 0)")
    g.add_argument("--quick", action="store_true",
                   help="a smoke run: three tiny points, small caps, small evaluation")
    g.add_argument("--untrained", action="store_true",
                   help="cases: also score the untrained model (zero training)")
    g.add_argument("--append", action="store_true",
                   help="keep the points of the existing JSON (same settings) and measure "
                        "only the new ones")
    g = p.add_argument_group("tables (Tables 2-3 of trained run folders)")
    g.add_argument("--volumes", default=None,
                   help="comma-separated volumes (default: cluster_eval.py's seven)")
    g.add_argument("--runs", type=Path, default=None, help="folder of the run folders")
    g.add_argument("--volumes-dir", type=Path, default=None,
                   help="folder of the real volumes")
    return p


def main(argv=None):
    global RESULTS
    p = build_parser()
    args = p.parse_args(argv)
    if args.results is not None:
        RESULTS = args.results.resolve()
    if args.minutes is None:
        args.minutes = ((0.3 if args.quick else 10.0) if args.part in SWEEPS
                        else 10.0 if args.part == "scenes" else 3.0)
    if args.size is None:
        args.size = 64 if args.quick else 128
    if args.tfs is None:
        args.tfs = 3 if args.quick else 10
    if args.part in SWEEPS:
        try:
            _points(args)  # fail on bad --points before any work
        except ValueError as err:
            p.error(str(err))
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}", file=sys.stderr)
    {"lr": cmd_lr, "widths": cmd_widths, "scenes": cmd_scenes, "tables": cmd_tables,
     "cases": cmd_cases,
     "patterns": cmd_patterns, "models": cmd_models, "report": cmd_report}[args.part](args)


if __name__ == "__main__":
    main()
