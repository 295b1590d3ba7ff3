"""PNG files: premultiplied RGBA written over a background (:func:`save_png`), 8-bit
RGBA read back with its size checked first (:func:`read_rgba8`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pixorjax.core.image import over_background, to_uint8


def save_png(path, rgba, background=(0.0, 0.0, 0.0)) -> Path:
    """Write a premultiplied RGBA image as an RGB PNG over ``background``, atomically
    (:func:`pixorjax.io.safe_io.write_atomic`: through a symlink; a device or FIFO is
    refused)."""
    from PIL import Image

    from pixorjax.io.safe_io import write_atomic

    pixels = Image.fromarray(to_uint8(over_background(rgba, background)))
    return write_atomic(Path(path), lambda tmp: pixels.save(tmp, format="PNG"), what="")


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
