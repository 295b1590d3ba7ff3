"""PNG files: premultiplied RGBA written over a background (:func:`save_png`), 8-bit
RGBA read back with its size checked first (:func:`read_rgba8`).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from pixorjax.core.image import over_background, to_uint8


def check_png_path(path, what: str = "path") -> Path:
    """``path`` as a Path, checked to name a PNG file: a str or os.PathLike whose suffix
    is ``.png`` (any case). Nothing is opened; the CLI calls it on an image output before
    any work. ``what`` names the argument or option in the errors.

    Raises:
      TypeError: ``path`` is not a str or os.PathLike (e.g. None).
      ValueError: its suffix is not ``.png`` (PNG bytes in a ``.jpg`` would mislead).
    """
    if not isinstance(path, str | os.PathLike):
        raise TypeError(f"{what}: expected a file path (str or os.PathLike), got {path!r}")
    p = Path(os.fspath(path))
    if p.suffix.lower() != ".png":
        raise ValueError(f"{what} {p}: a PNG image is written, so the name must end in .png "
                         f"(got {p.suffix or 'no suffix'!r})")
    return p


def save_png(path, rgba, background=(0.0, 0.0, 0.0)) -> Path:
    """Write a premultiplied RGBA image as an RGB PNG over ``background``, atomically
    (:func:`pixorjax.io.safe_io.write_atomic`: through a symlink; a device or FIFO is
    refused).

    Args:
      path: str or os.PathLike ending in ``.png`` (:func:`check_png_path`).
      rgba: real, premultiplied RGBA in [0, 1] (clipped), [H, W, 4]; every value finite.
      background: three finite floats, the opaque RGB colour under it.

    Returns:
      The path written. TypeError (``path`` or ``rgba`` None) or ValueError (a suffix
    other than .png, a wrong shape, NaN or infinite values) is raised before writing.
    """
    from PIL import Image

    from pixorjax.io.safe_io import write_atomic

    path = check_png_path(path, "save_png: path")
    pixels = Image.fromarray(to_uint8(over_background(_checked_rgba(rgba), _checked_rgb(
        background))))
    return write_atomic(path, lambda tmp: pixels.save(tmp, format="PNG"), what="")


def _checked_rgba(rgba) -> np.ndarray:
    """float32 ``rgba`` [H, W, 4], refused (naming ``rgba``) when missing, of another
    shape or kind, or with NaN or infinite values (the count of such pixels)."""
    if rgba is None:
        raise TypeError("save_png: rgba must be an image array [H, W, 4], got None")
    img = np.asarray(rgba)
    if img.ndim != 3 or img.shape[-1] != 4 or img.dtype.kind not in "biuf":
        raise ValueError(f"save_png: rgba must be a real RGBA image [H, W, 4], got shape "
                         f"{img.shape} of {img.dtype}")
    img = img.astype(np.float32)
    bad = int(np.count_nonzero(~np.isfinite(img).all(axis=-1)))
    if bad:
        h, w = img.shape[:2]
        raise ValueError(f"save_png: rgba has {bad} of {h * w} pixels ({w}x{h}) with NaN or "
                         "infinite values, which have no colour")
    return img


def _checked_rgb(background) -> tuple[float, float, float]:
    """``background`` as three finite floats, else ValueError naming it."""
    try:
        rgb = tuple(float(c) for c in background)
    except (TypeError, ValueError):
        rgb = ()
    if len(rgb) != 3 or not all(math.isfinite(c) for c in rgb):
        raise ValueError(f"save_png: background must be three finite numbers (RGB), got "
                         f"{background!r}")
    return rgb


def read_rgba8(path, *, per_pixel: int = 0) -> np.ndarray:
    """uint8, the image file at ``path`` as 8-bit RGBA, [H, W, 4].

    Checked before decoding: at most ``limits.MAX_RAYS`` pixels, and ``4 + per_pixel``
    bytes per pixel (the caller's work on it) must fit in memory; this replaces PIL's
    decompression-bomb limit. Images with more than 8 bits per sample (16-bit PNGs,
    32-bit or float modes) are refused: converting them to 8 bits would lose data.
    Raises FileNotFoundError, or ValueError naming the file.
    """
    from PIL import Image, UnidentifiedImageError

    from pixorjax.core import limits

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    bomb = Image.MAX_IMAGE_PIXELS
    try:
        Image.MAX_IMAGE_PIXELS = None  # the checks below bound the size instead
        with Image.open(path) as im:
            w, h = im.size
            limits.image_rays(w, h, f"{path}: an image of")
            limits.check_memory(w * h * (4 + per_pixel), f"{path} ({w}x{h} pixels)")
            _check_8bit(im, path)
            return np.asarray(im.convert("RGBA"))
    except (UnidentifiedImageError, OSError) as exc:
        raise ValueError(f"{path}: not a readable image ({exc})") from None
    finally:
        Image.MAX_IMAGE_PIXELS = bomb


def _check_8bit(im, path) -> None:
    """Refuse an image whose samples have more than 8 bits (PIL would truncate them)."""
    raw = [t.args if isinstance(t.args, str) else (t.args or ("",))[0] for t in im.tile]
    deep = im.mode.startswith(("I", "F")) or any(
        ";16" in str(r) or ";32" in str(r) for r in raw)
    if deep:
        raise ValueError(f"{path}: more than 8 bits per sample (mode {im.mode}, "
                         f"{', '.join(map(str, raw)) or 'raw'}); only 8-bit images can "
                         "be stored losslessly: convert it to 8 bits first")
