"""What several commands share: loading a volume with the value options, the up-front
checks of a view's memory and of output paths, the default TF."""

from __future__ import annotations

from pathlib import Path

import pixorjax as pj
from pixorjax.cli.options import DEFAULT_ALPHA_RANGE
from pixorjax.core import limits


def volume_arg(source: str, args=None):
    """``load_volume`` with ``--value-range`` / ``--clip-percentile`` from ``args``; errors
    that do not name the source get it as a prefix."""
    kwargs = {k: getattr(args, k) for k in ("value_range", "clip_percentile")
              if getattr(args, k, None) is not None}
    try:
        return pj.load_volume(source, **kwargs)
    except FileNotFoundError:
        raise
    except ValueError as exc:
        if source in str(exc):
            raise
        raise ValueError(f"{source}: {exc}") from exc


def check_view(volume, side: int, step: float, groups: int, option: str, *,
                alpha_bins: int = 1, views: int = 1) -> int:
    """Samples per ray at ``step``; refuses (ValueError) a sampling pass of ``side`` x
    ``side`` rays (``views`` of them, pooled as int8 patterns) that cannot fit."""
    n = limits.samples_per_ray(volume, step, "--step")
    rays = side * side
    need = limits.sampling_bytes(rays, n) + rays * groups * alpha_bins * 8
    if views > 1:
        need += views * rays * n
    limits.check_memory(need, f"{option} {side} ({rays} rays x {n} samples per ray"
                        + (f", {views} views" if views > 1 else "") + ")", device=True)
    return n


def default_tf(volume, groups):
    palette = pj.default_palette(volume, groups)
    return pj.make_tf(palette, alpha_range=[list(DEFAULT_ALPHA_RANGE)] * palette.num_groups)


def check_out_file(path: Path, option: str) -> None:
    """Refuse, before any work, an output that cannot be written as a file: a directory,
    a device node or FIFO, a path under a file (:func:`pixorjax.io.safe_io.check_output`)."""
    from pixorjax.io.safe_io import check_output

    check_output(path, option)


def check_run_folder(out: Path, resume: bool, overwrite: bool) -> None:
    """``train --out``: a folder (or one to make), and not a run with a checkpoint to
    replace unless ``--overwrite`` (``--resume`` continues it)."""
    from pixorjax.io.safe_io import check_folder

    check_folder(out, "--out")
    if resume or overwrite:
        return
    held = [n for n in ("checkpoint", "checkpoint.tmp", "checkpoint.old") if (out / n).exists()]
    if held:
        raise ValueError(f"--out {out}: holds a run ({', '.join(held)}); give --resume to "
                         "continue it or --overwrite to replace it")


def fmt(values, digits: int = 4) -> str:
    return "(" + ", ".join(f"{float(v):.{digits}g}" for v in values) + ")"
