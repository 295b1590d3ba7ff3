"""Whole runs into a run folder: a volume's ray patterns, PixOrNet+OpNet's training
(paper Sec. 4.3) and its checkpoint (:func:`train_volume`), or a metric net
(:func:`metric_volume`).

A PixOrNet run folder holds ``run.json`` (pattern, model and training settings, scene
metadata, pool size), ``patterns.npy`` (the unique patterns) and ``checkpoint/``
(:mod:`pixorjax.train.checkpoints`); :func:`pixorjax.train.checkpoints.load_run` loads
it back.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from pixorjax.io import safe_io
from pixorjax.nets.params import param_count
from pixorjax.nets.pixornet import ModelConfig
from pixorjax.train import patterns as data
from pixorjax.train.checkpoints import check_resumable, save_metric, scene_metadata
from pixorjax.train.loop import RunOptions
from pixorjax.train.pixornet import TrainConfig, train

_SET_BY_THE_SCENE = ("groups", "samples")  # ModelConfig fields the run sets


@dataclasses.dataclass(frozen=True)
class NetSpec:
    """The network of a volume's run: its colour groups and its sizes.

    Attributes:
      palette: the colour groups (default: the volume's default palette).
      groups: the default palette's number of groups (None: its default); only
        without ``palette``.
      refine: > 1 trains on value-aware patterns: the palette's groups split into
        ``refine`` equal parts each (:func:`pixorjax.core.tf.refine_palette`), so that
        the latent tells apart rays whose samples lie in different parts of their colour
        groups; the model has ``refine`` times the groups.
      model: :class:`~pixorjax.nets.pixornet.ModelConfig` fields other than groups and
        samples (which follow from the palette and the scene, n =
        ``volume.max_samples``), e.g. ``{"widths": (32, 32, 64)}``.
    """

    palette: Any = None
    groups: int | None = None
    refine: int = 1
    model: Mapping | None = None

    def __post_init__(self):
        if isinstance(self.refine, bool) or not isinstance(self.refine, int) or self.refine < 1:
            raise ValueError(f"NetSpec.refine must be a positive integer, got {self.refine!r}")
        if self.palette is not None and self.groups is not None:
            raise ValueError("NetSpec: give the palette or its number of groups, not both")
        model = dict(self.model or {})
        fields = {f.name for f in dataclasses.fields(ModelConfig)}
        for k in model:
            if k in _SET_BY_THE_SCENE:
                raise ValueError(f"model setting {k!r} follows from the scene and cannot be set")
            if k not in fields:
                raise ValueError(f"model setting {k!r}: not a ModelConfig field")
        object.__setattr__(self, "model", model)

    def palettes(self, volume):
        """(the palette TFs are drawn on, the model's: its refinement)."""
        from pixorjax.core.tf import default_palette, refine_palette

        base = self.palette if self.palette is not None else default_palette(volume,
                                                                             self.groups)
        return base, refine_palette(base, self.refine)


def train_volume(volume, out, *, net: NetSpec | None = None,
                 patterns: data.PatternConfig | None = None, cfg: TrainConfig | None = None,
                 resume: bool = False, options: RunOptions | None = None):
    """Collect the patterns of ``volume``, train (:func:`pixorjax.train.pixornet.train`),
    and keep everything in the run folder ``out`` (module docstring).

    Args:
      volume: the scene.
      out: the run folder.
      net: the colour groups and the network's sizes (default NetSpec()).
      patterns: how the ray patterns are collected (default PatternConfig()).
      cfg: training settings (default TrainConfig()).
      resume: continue the run in ``out`` (checked before any work).
      options: progress bars, the per-epoch callback, the checkpoint period (default
        RunOptions()).

    Returns:
      (model, history, pool, palette): the palette is the unrefined one.
    """
    net, cfg = net or NetSpec(), cfg or TrainConfig()
    patterns = patterns if patterns is not None else data.PatternConfig()
    options = options if options is not None else RunOptions()
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a folder")
    base, palette = net.palettes(volume)
    model_cfg = ModelConfig(groups=palette.num_groups, samples=volume.max_samples(patterns.step),
                            **net.model)
    metadata = scene_metadata(volume, palette, patterns.step, patterns.align, net.refine)
    if resume:  # fail before the work: nothing to resume, damage, other settings
        check_resumable(out / "checkpoint", model_cfg, cfg, metadata)
    bar = None
    if options.progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=patterns.views, desc="ray patterns", unit="view")
    pool = data.collect_patterns(volume, palette, patterns,
                                 progress=(lambda d, t: bar.update(1)) if bar else None)
    if bar is not None:
        bar.close()
    out.mkdir(parents=True, exist_ok=True)
    if not resume:  # the new run's files never sit beside the old run's checkpoint
        _retire_checkpoint(out)
    _atomic_npy(out / "patterns.npy", pool)
    _atomic_json(out / "run.json", {
        "patterns": dataclasses.asdict(patterns), "model": dataclasses.asdict(model_cfg),
        "train": dataclasses.asdict(cfg), "scene": metadata, "unique_patterns": int(len(pool))})
    trained, history = train(pool, model_cfg, cfg, metadata=metadata, out=out / "checkpoint",
                             resume=resume, options=options)
    return trained, history, pool, base


def metric_volume(volume, out, *, palette=None, cfg=None, step: float = 1.0,
                  align: str = "first", options: RunOptions | None = None):
    """Train a MetricNet for ``volume`` (:func:`pixorjax.train.metric.train_metric`) into
    run folder ``out`` (``checkpoint/``, with ``run.json``).

    Args:
      volume: the scene.
      out: the run folder.
      palette: the colour groups (default: the volume's default palette).
      cfg: a MetricConfig (default MetricConfig()).
      step, align: the sample step and the pattern alignment of the training rays.
      options: the progress bar and ``log`` (default RunOptions(); a callback or a mesh
        is refused).

    Returns:
      (model, info, palette).
    """
    from pixorjax.core.tf import default_palette
    from pixorjax.renderer.config import RenderConfig
    from pixorjax.train.metric import MetricConfig, train_metric

    options = options if options is not None else RunOptions()
    if options.callback is not None or options.mesh is not None:
        raise ValueError("metric training takes no callback and no mesh")
    cfg = cfg or MetricConfig()
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a folder")
    palette = palette if palette is not None else default_palette(volume)
    metadata = scene_metadata(volume, palette, step, align)
    model, info = train_metric(volume, palette, cfg, rcfg=RenderConfig(step=step), align=align,
                               progress=options.progress, log=options.log)
    info["parameters"] = param_count(model)
    out.mkdir(parents=True, exist_ok=True)
    _retire_checkpoint(out)
    save_metric(out / "checkpoint", model, cfg, info, metadata)
    _atomic_json(out / "run.json", {"metric": cfg.record(), "scene": metadata,
                                    **{k: v for k, v in info.items() if k != "history"}})
    return model, info, palette


def _retire_checkpoint(out: Path) -> None:
    """Remove the checkpoint a new run replaces (``checkpoint`` and the ``.tmp`` and
    ``.old`` folders of a save that died) and its ``run.json``, before the new run
    writes its own: each is first renamed into one hidden folder, so a crash part-way
    leaves no half-removed checkpoint under its own name."""
    held = [out / n for n in ("checkpoint", "checkpoint.tmp", "checkpoint.old", "run.json")
            if (out / n).exists() or (out / n).is_symlink()]
    if not held:
        return
    trash = Path(tempfile.mkdtemp(prefix=".replaced-run.", dir=out))
    for path in held:
        os.replace(path, trash / path.name)
    shutil.rmtree(trash, ignore_errors=True)


def _atomic_json(path: Path, obj) -> None:
    safe_io.write_text(path, json.dumps(obj, indent=1), what="")


def _atomic_npy(path: Path, arr) -> None:
    safe_io.write_atomic(path, lambda tmp: np.save(tmp, arr), what="", suffix=".tmp.npy")
