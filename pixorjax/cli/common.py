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


def volume_inputs(source, option: str = "VOLUME") -> list:
    """(option, path) pairs of the files reading the volume ``source`` reads: the file,
    and a detached NRRD header's data file (none for a scene)."""
    from pixorjax.io.volume_formats import nrrd_data_files

    if not isinstance(source, str) or source.startswith("scene:"):
        return []
    pairs = [(option, source)]
    if source.lower().endswith(".nhdr") and Path(source).is_file():
        pairs += [(f"{option}'s data file", f) for f in nrrd_data_files(source)]
    return pairs


def check_paths(*, inputs=(), files=(), folders=()) -> None:
    """Every output of a command checked before any work, each error naming its option
    (:mod:`pixorjax.io.safe_io`): ``files`` (option, path) pairs are written as files,
    ``folders`` as folders (made if missing); each must be writable, and none may be
    one of ``inputs`` (option, path) pairs (also through a symlink or a hard link), a
    file inside an input folder, or another output. None paths are skipped."""
    from pixorjax.io.safe_io import check_distinct, check_folder, check_output

    files = [(w, p) for w, p in files if p is not None]
    folders = [(w, p) for w, p in folders if p is not None]
    for what, path in files:
        check_output(path, what)
    for what, path in folders:
        check_folder(path, what)
    check_distinct(inputs, [*files, *folders])


def check_run_folder(out: Path, resume: bool, overwrite: bool, option: str = "--out") -> None:
    """A run folder to write (``train --out``, ``evaluate --train-out``): a folder (or
    one to make), and not a run with a checkpoint to replace unless ``overwrite``
    (``resume`` continues it)."""
    from pixorjax.io.safe_io import check_folder

    check_folder(out, option)
    if resume or overwrite:
        return
    held = [n for n in ("checkpoint", "checkpoint.tmp", "checkpoint.old") if (out / n).exists()]
    if held and option == "--out":
        raise ValueError(f"--out {out}: holds a run ({', '.join(held)}); give --resume to "
                         "continue it or --overwrite to replace it")
    if held:
        raise ValueError(f"{option} {out}: holds a run ({', '.join(held)}); give it with "
                         "--model to use it, or another folder to train a new one")


def fmt(values, digits: int = 4) -> str:
    return "(" + ", ".join(f"{float(v):.{digits}g}" for v in values) + ")"
