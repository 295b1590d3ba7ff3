"""``pixorjax evaluate``: one view scored for every method (Tables 4-5)."""

from __future__ import annotations

import dataclasses
import functools
import sys
from pathlib import Path

import pixorjax as pj
from pixorjax.cli.codec import write_output
from pixorjax.cli.common import (
    check_paths,
    check_run_folder,
    check_view,
    volume_arg,
    volume_inputs,
)
from pixorjax.cli.training import load_models
from pixorjax.core import limits


def cmd_evaluate(args) -> int:
    import json

    from pixorjax.eval import scoring as pipeline
    from pixorjax.eval import tables
    from pixorjax.train import pixornet as train
    from pixorjax.train import runs
    from pixorjax.train.patterns import PatternConfig

    train_out = None if args.model else args.train_out
    check_paths(inputs=[*volume_inputs(args.volume), *(("--model", m) for m in args.model or ())],
                files=[("--json", args.json)],
                folders=[("--figures", args.figures), ("--train-out", train_out)])
    if args.figures and not args.ratios:
        raise ValueError("--figures needs --ratios (the ray budgets to plot)")
    from pixorjax.methods.base import get as method

    methods = args.methods
    needs = {kind for m in methods for kind in method(m).needs}
    volume = volume_arg(args.volume, args)

    def check(step, palette):  # the view's sampling pass, before any work
        check_view(volume, args.size, step, palette.num_groups, "--size",
                    alpha_bins=args.alpha_bins)

    if args.model:
        model, (palette, step, align) = load_models(args.model, volume)
        missing = sorted(needs - set(model))
        if missing:
            raise ValueError(f"--methods needs a {' and a '.join(missing)} model: give its "
                             "run folder with --model")
    elif needs - {"pixornet"}:
        raise ValueError("--methods metric needs --model DIR (a run of 'pixorjax train "
                         "--embedding metric')")
    elif not needs:  # no method needs a model: nothing to train
        model, palette, step, align = None, pj.default_palette(volume), 1.0, "first"
    else:  # trained below, once everything is checked
        patterns = PatternConfig()
        model, palette = None, pj.default_palette(volume)
        step, align = patterns.step, patterns.align
        limits.check_pattern_groups(palette.num_groups, args.refine, "--refine")
    check(step, palette)
    ecfg = pipeline.EvalConfig.of(ratio=args.ratio, tfs=args.tfs, size=args.size,
                               view=tuple(args.view), seed=args.seed, kmeans=args.kmeans,
                               kmeans_iter=args.kmeans_iter,
                               kmeans_seed_batch=args.kmeans_seed_batch,
                               candidates=args.candidates,
                               methods=methods, step=step, align=align, spread=args.spread,
                               fit_views=args.fit_views, alpha_bins=args.alpha_bins)
    ecfg = dataclasses.replace(ecfg, ratios=args.ratios, families=args.families)
    for name in methods:  # what each method cannot do here, before any training
        method(name).check(volume, palette, ecfg.cluster)
    if model is None and needs:
        out = Path(args.train_out or Path("runs") / Path(volume.name).name.replace(":", "_"))
        check_run_folder(out, False, False, "--train-out")
        check_paths(inputs=volume_inputs(args.volume),
                    files=[("--json", args.json)], folders=[("--train-out", out)])
        print(f"no --model: training one into {out} (at most {args.max_minutes:g} min)")
        cfg = train.TrainConfig(max_time_s=60.0 * args.max_minutes)
        model, _, _, palette = runs.train_volume(volume, out, patterns=patterns, cfg=cfg,
                                                 net=runs.NetSpec(refine=args.refine))
    write = None
    if args.json:  # written as results arrive ("partial": true), so a crash keeps them
        path = Path(args.json)

        def write(rep):
            write_output(path, json.dumps({**rep, "volume": volume.name}, indent=1).encode())

    report = pipeline.evaluate_view(model, volume, palette, ecfg,
                                    log=functools.partial(print, flush=True), on_result=write)
    report["volume"] = volume.name
    print(tables.markdown_tables(report))
    if write is not None:
        write(report)
        print(path)
    if args.figures:
        for p in tables.plot_report(report, args.figures):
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
