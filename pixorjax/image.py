"""Image helpers: premultiplied RGBA to 8-bit, PNG output, PSNR/SSIM.

Arrays are "dtype, meaning, [shape]"; images are premultiplied RGBA float32 [H, W, 4].
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def over_background(rgba, background=(0.0, 0.0, 0.0)) -> np.ndarray:
    """float32, premultiplied RGBA composited over an opaque colour, [H, W, 3]."""
    rgba = np.asarray(rgba, np.float32)
    bg = np.asarray(background, np.float32)
    return rgba[..., :3] + (1.0 - rgba[..., 3:4]) * bg


def to_uint8(x) -> np.ndarray:
    """uint8, values in [0, 1] rounded to 8 bits (clipped), same shape."""
    return np.clip(np.rint(np.asarray(x, np.float64) * 255.0), 0, 255).astype(np.uint8)


def save_png(path, rgba, background=(0.0, 0.0, 0.0)) -> Path:
    """Write a premultiplied RGBA image as an RGB PNG over ``background``, atomically
    (:func:`pixorjax.safe_io.write_atomic`: through a symlink; a device or FIFO is
    refused)."""
    from PIL import Image

    from pixorjax.safe_io import write_atomic

    pixels = Image.fromarray(to_uint8(over_background(rgba, background)))
    return write_atomic(Path(path), lambda tmp: pixels.save(tmp, format="PNG"), what="")


def psnr(reference, image, data_range: float = 1.0) -> float:
    """PSNR in dB of ``image`` against ``reference`` (scikit-image), any equal shapes."""
    from skimage.metrics import peak_signal_noise_ratio

    ref = np.asarray(reference, np.float64)
    img = np.asarray(image, np.float64)
    if np.array_equal(ref, img):
        return float("inf")
    return float(peak_signal_noise_ratio(ref, img, data_range=data_range))


def ssim(reference, image, data_range: float = 1.0) -> float:
    """SSIM of two [H, W, C] images (scikit-image, channel axis last)."""
    from skimage.metrics import structural_similarity

    return float(structural_similarity(np.asarray(reference, np.float64),
                                       np.asarray(image, np.float64),
                                       data_range=data_range, channel_axis=-1))
