"""``pixorjax train``: PixOrNet+OpNet or the learned metric embedding, resumable."""

from __future__ import annotations

import functools
from pathlib import Path

from pixorjax.cli.codec import write_output
from pixorjax.cli.common import (
    check_paths,
    check_run_folder,
    check_view,
    volume_arg,
    volume_inputs,
)
from pixorjax.core import limits
from pixorjax.eval import networks as evaluate
from pixorjax.train import metric, runs
from pixorjax.train.loop import RunOptions


def cmd_train(args) -> int:
    import dataclasses
    import json

    from pixorjax.train import pixornet as train
    from pixorjax.train.patterns import PatternConfig

    check_run_folder(Path(args.out), args.resume, args.overwrite)
    check_paths(inputs=volume_inputs(args.volume), folders=[("--out", args.out)])
    if args.embedding == "metric" and args.resume:
        raise ValueError("--resume: a metric embedding run cannot be resumed (give "
                         "--overwrite to train it again)")
    volume = volume_arg(args.volume, args)
    if args.embedding == "metric":
        check_view(volume, metric.MetricConfig().data.size, args.step, args.groups or 9, "size",
                    views=args.views or metric.MetricConfig().data.views)
        return _train_metric(args, volume)
    patterns = PatternConfig(views=args.views or PatternConfig().views, size=args.size,
                             step=args.step, align=args.align)
    _check_training(args, volume, patterns.views)
    try:
        cfg = train.TrainConfig(num_cases=args.num_cases, batch=args.batch, epochs=args.epochs,
                                patience=args.patience, lr_pixornet=args.lr_pixornet,
                                lr_opnet=args.lr_opnet, seed=args.seed,
                                max_time_s=None if args.max_minutes is None
                                else 60.0 * args.max_minutes)
    except ValueError as err:  # the settings by their option names
        raise ValueError(str(err).replace("num_cases", "--num-cases")) from None
    net = runs.NetSpec(groups=args.groups, refine=args.refine,
                       model={"widths": args.widths, "opnet_widths": args.opnet_widths})
    model, history, pool, palette = runs.train_volume(volume, args.out, net=net,
                                                      patterns=patterns, cfg=cfg,
                                                      resume=args.resume)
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
    write_output(out / "report.json", json.dumps(report, indent=1).encode())
    print(f"Table 2: |error| mean {errors['mean']:.3g}, variance {errors['variance']:.3g}; "
          f"Table 3: PSNR median {quality['psnr_median']:.2f} dB (min "
          f"{quality['psnr_min']:.2f}), SSIM median {quality['ssim_median']:.4f}")
    print(out / "report.json")
    return 0


def _check_training(args, volume, views: int) -> None:
    """Refuse, before anything is written, a run whose pattern collection, training
    step or scoring cannot fit in memory."""
    from pixorjax.core.tf import default_palette

    groups = default_palette(volume, args.groups).num_groups
    limits.check_pattern_groups(groups, args.refine, "--refine")
    m = groups * args.refine
    n = check_view(volume, args.size, args.step, m, "--size", views=views)
    from pixorjax.nets.pixornet import ModelConfig

    mc = ModelConfig(groups=m, samples=n)
    latent = args.widths[-1]
    limits.check_widths(args.widths, "--widths", inputs=mc.embed + mc.pos_features)
    limits.check_widths(args.opnet_widths, "--opnet-widths", inputs=n + latent, outputs=m + 1)
    step_bytes = args.batch * n * (sum(args.widths) + m) * limits.ACTIVATION_BYTES
    limits.check_memory(step_bytes + args.num_cases * 8,
                        f"--batch {args.batch} with --widths "
                        f"{','.join(map(str, args.widths))} ({n} samples per pattern)",
                        device=True)
    if not args.no_eval:
        check_view(volume, args.eval_size, args.step, m, "--eval-size")


def _train_metric(args, volume) -> int:
    from pixorjax.core.tf import default_palette
    from pixorjax.train.metric import MetricConfig

    minutes = 5.0 if args.max_minutes is None else args.max_minutes
    cfg = MetricConfig.of(views=args.views or MetricConfig().record()["views"],
                          seed=args.seed, max_time_s=60.0 * minutes)
    model, info, _ = runs.metric_volume(
        volume, args.out, palette=default_palette(volume, args.groups), cfg=cfg,
        step=args.step, align=args.align,
        options=RunOptions(log=functools.partial(print, flush=True)))
    print(f"metric embedding: {info['parameters']} parameters, {info['steps']} steps in "
          f"{info['train_s']:.0f} s on {info['train_rays']} rays; best validation loss "
          f"{info['best_val_loss']:.3g}")
    print(Path(args.out) / "checkpoint")
    return 0


def load_models(dirs, volume):
    """The models of run folders (``--model``, repeatable): {kind: model}, with the
    palette, step and alignment they agree on."""
    from pixorjax.train import checkpoints

    models, found = {}, None
    for d in dirs:
        if checkpoints.checkpoint_kind(Path(d)) == "metric":
            model, palette, step, align = checkpoints.load_metric_run(Path(d), volume)
            kind = "metric"
        else:
            model, palette, step, align = checkpoints.load_run(Path(d), volume)
            kind = "pixornet"
        if kind in models:
            raise ValueError(f"--model {d}: a second {kind} model")
        if found is not None and (found[0].num_groups, found[1], found[2]) != (
                palette.num_groups, step, align):
            raise ValueError(f"--model {d}: its groups, step or alignment differ from the "
                             "other model's")
        models[kind], found = model, (palette, step, align)
    return models, found
