"""Transfer-function files: the project's JSON (:func:`save_tf`, :func:`load_tf`) and
ParaView colormap colours (:func:`load_paraview_colors`); errors name the file and the field.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from pixorjax.core.tf import REFERENCE_STEP, Palette, TransferFunction, check_tf

TF_FORMAT = "pixorjax-tf"


TF_VERSION = 1


def tf_to_dict(tf: TransferFunction) -> dict:
    return {
        "format": TF_FORMAT,
        "version": TF_VERSION,
        "edges": np.asarray(tf.edges, np.float64).tolist(),
        "colors": np.asarray(tf.colors, np.float64).tolist(),
        "alpha_range": np.asarray(tf.alpha_range, np.float64).tolist(),
        "control": np.asarray(tf.control, np.float64).tolist(),
        "reference_step": REFERENCE_STEP,  # the opacities are per this step (voxels)
    }


def tf_from_dict(d: dict, *, what: str = "transfer function") -> TransferFunction:
    if not isinstance(d, dict) or d.get("format") != TF_FORMAT:
        raise ValueError(f"{what}: not a pixorjax TF (expected \"format\": \"{TF_FORMAT}\")")
    if d.get("version") != TF_VERSION:
        raise ValueError(f"{what}: unsupported TF version {d.get('version')!r} "
                         f"(this pixorjax reads version {TF_VERSION})")
    missing = [k for k in ("edges", "colors", "alpha_range", "control") if k not in d]
    if missing:
        raise ValueError(f"{what}: missing fields {missing}")
    if d.get("reference_step", REFERENCE_STEP) != REFERENCE_STEP:  # older files: none
        raise ValueError(f"{what}: opacities per {d['reference_step']!r} voxels; this "
                         f"pixorjax's reference step is {REFERENCE_STEP:g}")
    try:
        tf = TransferFunction(**{k: jnp.asarray(np.asarray(d[k], np.float64), jnp.float32)
                                 for k in ("edges", "colors", "alpha_range", "control")})
    except (TypeError, ValueError) as err:
        raise ValueError(f"{what}: malformed arrays ({err})") from err
    check_tf(tf, what=what)
    return tf


def save_tf(tf: TransferFunction, path) -> Path:
    """Write ``tf`` as JSON atomically (:func:`pixorjax.io.safe_io.write_atomic`: temp file
    + rename, through a symlink; a device or FIFO is refused). TypeError when ``tf`` is
    not a TransferFunction or ``path`` not a path."""
    from pixorjax.io.safe_io import write_text

    if not isinstance(tf, TransferFunction):
        raise TypeError(f"save_tf: tf must be a TransferFunction, got {type(tf).__name__}")
    return write_text(_as_path(path, "save_tf: path"), json.dumps(tf_to_dict(tf), indent=1),
                      what="")


def _as_path(path, what: str) -> Path:
    if not isinstance(path, str | os.PathLike):
        raise TypeError(f"{what} must be a file path (str or os.PathLike), got {path!r}")
    return Path(path)


def _read_json(path: Path, what: str):
    from pixorjax.io.safe_io import check_input

    check_input(path, "", noun=f"{what} file")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from err


def load_tf(path) -> TransferFunction:
    """Read a TF written by :func:`save_tf`; errors name the file."""
    path = _as_path(path, "load_tf: path")
    return tf_from_dict(_read_json(path, "TF"), what=str(path))


def load_paraview_colors(path, palette: Palette) -> Palette:
    """Group colours from a ParaView colormap JSON (its ``RGBPoints``).

    The colormap's x range is stretched over the palette's value range [edges[0], edges[m]]
    and sampled (linear interpolation in RGB) at each group's interval centre.
    """
    path = _as_path(path, "load_paraview_colors: path")
    doc = _read_json(path, "colormap")
    entry = doc[0] if isinstance(doc, list) and doc else doc
    if not isinstance(entry, dict) or "RGBPoints" not in entry:
        raise ValueError(f"{path}: no 'RGBPoints' in the ParaView colormap")
    try:
        pts = np.asarray(entry["RGBPoints"], np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: RGBPoints must be a list of numbers ({err})") from err
    if pts.ndim != 1 or pts.size < 8 or pts.size % 4:
        raise ValueError(f"{path}: RGBPoints must hold x,r,g,b quadruples (>= 2 points)")
    pts = pts.reshape(-1, 4)
    order = np.argsort(pts[:, 0], kind="stable")
    pts = pts[order]
    if not np.all(np.isfinite(pts)):
        raise ValueError(f"{path}: RGBPoints has non-finite values")
    e = np.asarray(palette.edges, np.float64)
    centers = 0.5 * (e[:-1] + e[1:])
    t = (centers - e[0]) / (e[-1] - e[0])
    x0, x1 = pts[0, 0], pts[-1, 0]
    x = x0 + t * (x1 - x0) if x1 > x0 else np.full_like(t, x0)
    rgb = np.stack([np.interp(x, pts[:, 0], pts[:, c]) for c in (1, 2, 3)], -1)
    return Palette(edges=palette.edges, colors=jnp.asarray(np.clip(rgb, 0, 1), jnp.float32))
