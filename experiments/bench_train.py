"""Training steps per second of the three networks (PixOrNet+OpNet, paper Sec. 4.3; the
metric embedding; the super-resolution net) on the procedural tooth
(``pj.make_scene("tooth")``), for the checkout it is run in.

Two rates per network, warm-up and compilation apart:

* ``step``: the jitted training step alone, ``--steps`` calls back to back after two
  warm-up calls (the first one's time is reported as ``compile_s``); PixOrNet and SR.
* ``loop``: the training function as a user calls it (PixOrNet's ``train`` after
  ``precompile``, ``train_metric``, ``train_sr``): steps over training seconds between
  the first and the last history record, so the first period (with the compilation) is
  left out; ``first_period_s`` is that period's time, ``compile_s`` its excess over the
  steady rate (PixOrNet: ``precompile``'s seconds). It includes the loop's periodic
  validation.

The script runs unchanged against the package in layers (``pixorjax.train.loop``,
``pixorjax.train.pixornet``, ``pixorjax.train.sr``) and the flat layout
(``pixorjax.train`` a module, ``pixorjax.learn.metric``, ``pixorjax.learn.sr_train``):
:func:`api` finds which one the working directory holds and adapts the step calls.
Run it from the checkout to measure (its pixorjax is imported first); the JSON names the
package file it imported::

  cd /work/main && .venv/bin/python /work/wt/experiments/bench_train.py --out /tmp/old.json
  cd /work/wt && /work/main/.venv/bin/python experiments/bench_train.py \\
      --out experiments/results/bench_train_layers.json

``--quick``: tiny sizes, a few seconds a model (a smoke test of the script).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, os.getcwd())  # the checkout to measure, before an installed pixorjax

import jax  # noqa: E402

import pixorjax as pj  # noqa: E402

FULL = {  # about 20-40 s of training each on a 2-core CPU
    "pixornet": {"views": 8, "size": 64, "num_cases": 120_000, "epochs": 4, "steps": 60},
    "metric": {"views": 8, "size": 48, "max_steps": 1200, "val_every": 100},
    "sr": {"views": 4, "size": 128, "steps": 800, "log_every": 100, "bench_steps": 200},
}
QUICK = {
    "pixornet": {"views": 2, "size": 24, "num_cases": 6_000, "epochs": 3, "steps": 10,
                 "widths": (8, 8, 16), "opnet_widths": (32, 32)},
    "metric": {"views": 2, "size": 16, "max_steps": 60, "val_every": 20},
    "sr": {"views": 1, "size": 32, "steps": 40, "log_every": 10, "bench_steps": 10},
}


# --------------------------------------------------------------------------- the two APIs

@dataclasses.dataclass
class Api:
    """What the benchmark calls, from either package layout."""

    layout: str  # "layers" or "flat"
    T: object  # PixOrNet training module
    data: object  # patterns and test cases
    ModelConfig: type
    create_model: object
    metric: object  # the metric net's training module
    sr: object  # the SR net's training module
    SRConfig: type
    machine_info: object
    RunOptions: type | None  # (layers)


def api() -> Api:
    """The training API of the imported pixorjax."""
    try:
        from pixorjax.train import pixornet  # the layers
    except ImportError:
        pixornet = None
    if pixornet is not None:
        from pixorjax.eval.timing import machine_info
        from pixorjax.nets.pixornet import ModelConfig, create_model
        from pixorjax.nets.sr import SRConfig
        from pixorjax.train import metric, sr
        from pixorjax.train import patterns as data
        from pixorjax.train.loop import RunOptions

        return Api("layers", pixornet, data, ModelConfig, create_model, metric, sr, SRConfig,
                   machine_info, RunOptions)
    from pixorjax.learn import metric
    from pixorjax.learn import sr_train as sr
    from pixorjax.learn.sr_net import SRConfig
    from pixorjax.models import ModelConfig, create_model

    from pixorjax import data
    from pixorjax import train as flat
    from pixorjax.bench import machine_info

    return Api("flat", flat, data, ModelConfig, create_model, metric, sr, SRConfig,
               machine_info, None)


def _quiet(a: Api) -> dict:
    return {"options": a.RunOptions(progress=False)} if a.layout == "layers" else {
        "progress": False}


def pixornet_step(a: Api, mcfg, cfg, pool, ids):
    """(init() -> carry, step(carry) -> carry, ready(carry)) of PixOrNet's jitted step."""
    k_init, k_data, _ = a.T._keys(cfg.seed)
    pool = jax.numpy.asarray(pool)
    if a.layout == "layers":
        fns = a.T._train_fns(mcfg)
        return (lambda: a.T._fresh(mcfg, cfg, k_init)[1],
                lambda s: fns.step(s, k_data, ids, pool)[0], jax.block_until_ready)
    import optax

    step, _ = a.T._train_fns(mcfg)
    adam = optax.inject_hyperparams(optax.adam)

    def init():
        _, p_pix, p_op, rest = a.T._split(a.create_model(mcfg, k_init))
        return (p_pix, p_op, rest, adam(learning_rate=cfg.lr_pixornet).init(p_pix),
                adam(learning_rate=cfg.lr_opnet).init(p_op))

    def one(c):
        p_pix, p_op, o_pix, o_op, _ = step(c[0], c[1], c[2], c[3], c[4], k_data, ids, pool)
        return p_pix, p_op, c[2], o_pix, o_op

    return init, one, jax.block_until_ready


def sr_step(a: Api, net, tcfg, low, full):
    """(init, step, ready) of the SR net's jitted step on crops of ``low`` / ``full``."""
    _, _, k_init, k_crops = a.sr._keys(tcfg.seed)
    fns = a.sr._train_fns(net, tcfg.patch, tcfg.batch, tcfg.loss, tcfg.background_weight)
    low, full = jax.numpy.asarray(low), jax.numpy.asarray(full)
    if a.layout == "layers":
        from pixorjax.train import loop
        from pixorjax.train.optim import SINGLE, adam

        return (lambda: loop.init_state(a.sr.create_sr(net, k_init), adam({SINGLE: tcfg.lr}))[1],
                lambda s: fns.step(s, k_crops, low, full)[0], jax.block_until_ready)
    import optax

    def init():
        _, params, rest = a.sr._split(a.sr.create_sr(net, k_init))
        return params, rest, optax.inject_hyperparams(optax.adam)(learning_rate=tcfg.lr).init(
            params)

    def one(c):
        params, opt, _ = fns(c[0], c[1], c[2], k_crops, low, full)
        return params, c[1], opt

    return init, one, jax.block_until_ready


# --------------------------------------------------------------------------- measuring

def time_steps(init, step, ready, n: int) -> dict:
    """The first call (compile + one step), then ``n`` steps after a second warm-up."""
    carry = init()
    t0 = time.perf_counter()
    carry = ready(step(carry))
    compile_s = time.perf_counter() - t0
    carry = ready(step(carry))  # (a step's outputs may have other types than a fresh state)
    t0 = time.perf_counter()
    for _ in range(n):
        carry = step(carry)
    ready(carry)
    seconds = time.perf_counter() - t0
    return {"compile_s": compile_s, "steps": n, "seconds": seconds, "steps_per_s": n / seconds}


def loop_rate(history: list, steps_key: str, compile_s: float | None = None) -> dict:
    """Steps per training second between the first and the last record."""
    first, last = history[0], history[-1]
    steps = last[steps_key] - first[steps_key]
    seconds = last["seconds"] - first["seconds"]
    rate = steps / seconds if seconds > 0 else float("nan")
    out = {"records": len(history), "steps": steps, "seconds": seconds, "steps_per_s": rate,
           "first_period_s": first["seconds"]}
    out["compile_s"] = compile_s if compile_s is not None else max(
        0.0, first["seconds"] - first[steps_key] / rate)
    return out


def bench_pixornet(a: Api, vol, pal, p: dict) -> dict:
    pool = a.data.collect_patterns(vol, pal, a.data.PatternConfig(views=p["views"],
                                                                  size=p["size"]))
    widths = {k: p[k] for k in ("widths", "opnet_widths") if k in p}
    mcfg = a.ModelConfig(groups=pal.num_groups, samples=pool.shape[1], **widths)
    cfg = a.T.TrainConfig(num_cases=p["num_cases"], epochs=p["epochs"], patience=100)
    ids = next(iter(a.data.batch_ids(cfg.num_cases, "train", cfg.batch)))
    a.T._train_fns.cache_clear()  # (each measure compiles its own programs)
    step = time_steps(*pixornet_step(a, mcfg, cfg, a.data.trim(pool), ids), p["steps"])
    a.T._train_fns.cache_clear()
    compile_s = a.T.precompile(pool, mcfg, cfg)
    _, hist = a.T.train(pool, mcfg, cfg, metadata=a.T.scene_metadata(vol, pal, 1.0),
                        **_quiet(a))
    return {"config": {"model": dataclasses.asdict(mcfg), "train": dataclasses.asdict(cfg),
                       "unique_patterns": int(len(pool))},
            "step": step, "loop": loop_rate(hist, "steps", compile_s)}


def bench_metric(a: Api, vol, pal, p: dict) -> dict:
    cfg = a.metric.MetricConfig.of(views=p["views"], size=p["size"], max_steps=p["max_steps"],
                                   val_every=p["val_every"], patience=10_000,
                                   max_time_s=3600.0)
    _, info = a.metric.train_metric(vol, pal, cfg, progress=False)
    return {"config": cfg.record(), "train_rays": info["train_rays"],
            "loop": loop_rate(info["history"], "step")}


def bench_sr(a: Api, vol, pal, p: dict) -> dict:
    tcfg = a.sr.SRTrainConfig(views=p["views"], size=p["size"], steps=p["steps"],
                              log_every=p["log_every"])
    net = a.SRConfig(scale=2)
    images = a.sr.render_training_images(vol, pal, tcfg)
    low = a.sr.lowres_image(images, net.scale)
    a.sr._train_fns.cache_clear()  # (each measure compiles its own programs)
    step = time_steps(*sr_step(a, net, tcfg, low, images), p["bench_steps"])
    a.sr._train_fns.cache_clear()
    _, hist = a.sr.train_sr(images, net, tcfg, **_quiet(a))
    return {"config": {"net": dataclasses.asdict(net), "train": dataclasses.asdict(tcfg)},
            "step": step, "loop": loop_rate(hist, "step")}


BENCHES = {"pixornet": bench_pixornet, "metric": bench_metric, "sr": bench_sr}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="the JSON to write")
    ap.add_argument("--quick", action="store_true", help="tiny sizes (a smoke test)")
    ap.add_argument("--models", default=",".join(BENCHES),
                    help=f"comma-separated, of {','.join(BENCHES)}")
    args = ap.parse_args(argv)
    models = [m for m in args.models.split(",") if m]
    bad = [m for m in models if m not in BENCHES]
    if bad:
        ap.error(f"--models: unknown {bad}; choose from {list(BENCHES)}")
    a = api()
    sizes = QUICK if args.quick else FULL
    vol = pj.make_scene("tooth", resolution=32 if args.quick else None)
    pal = pj.default_palette(vol)
    out = {"machine": a.machine_info(), "layout": a.layout, "pixorjax": pj.__file__,
           "checkout": os.getcwd(), "quick": args.quick, "scene": vol.name,
           "resolution": list(vol.shape_xyz), "models": {}}
    for name in models:
        print(f"{name} ({a.layout}: {pj.__file__})", flush=True)
        t0 = time.perf_counter()
        out["models"][name] = dict(BENCHES[name](a, vol, pal, sizes[name]),
                                   wall_s=time.perf_counter() - t0)
        res = out["models"][name]
        print("  " + ", ".join(f"{k} {res[k]['steps_per_s']:.1f} steps/s (compile "
                               f"{res[k]['compile_s']:.1f} s)" for k in ("step", "loop")
                               if k in res), flush=True)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=1, default=str))  # after each model
    print(args.out)


if __name__ == "__main__":
    main()
