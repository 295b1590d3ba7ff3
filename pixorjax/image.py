"""Image helpers: premultiplied RGBA to 8-bit, PNG output, PSNR/SSIM, the energy above
the Nyquist frequency of a subsampled image.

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


def _low_band(shape, scale: int) -> np.ndarray:
    """bool, the frequencies (np.fft order) a grid of every ``scale``-th pixel represents:
    |f| <= 1 / (2 scale) cycles per pixel on both axes, [H, W]."""
    fy = np.abs(np.fft.fftfreq(shape[0]))[:, None]
    fx = np.abs(np.fft.fftfreq(shape[1]))[None, :]
    lim = 0.5 / scale + 1e-12
    return (fy <= lim) & (fx <= lim)


def energy_above_nyquist(image, scale: int) -> float:
    """float, the mean square of the part of ``image`` (float [H, W, C], periodic)
    above the Nyquist frequency of its 1-in-``scale`` subsampling: the MSE of its best
    band-limited approximation (its spectrum zeroed outside :func:`_low_band`), which no
    linear shift-invariant upsampler of the low-resolution image can beat. By Parseval,
    sum over the high band of |FFT|^2 / (H W)^2, averaged over channels."""
    x = np.asarray(image, np.float64)
    spec = np.fft.fft2(x, axes=(0, 1))
    high = ~_low_band(x.shape[:2], scale)
    h, w = x.shape[:2]
    return float(np.sum(np.abs(spec[high]) ** 2) / (h * w) ** 2 / x.shape[2])


def psnr_of_mse(mse: float, data_range: float = 1.0) -> float:
    """float, dB: 10 log10(range^2 / mse) (inf for 0)."""
    return float("inf") if mse <= 0 else float(10.0 * np.log10(data_range ** 2 / mse))


def read_rgba8(path, *, per_pixel: int = 0) -> np.ndarray:
    """uint8, the image file at ``path`` as 8-bit RGBA, [H, W, 4].

    Checked before decoding: at most ``limits.MAX_RAYS`` pixels, and ``4 + per_pixel``
    bytes per pixel (the caller's work on it) must fit in memory; this replaces PIL's
    decompression-bomb limit. Images with more than 8 bits per sample (16-bit PNGs,
    32-bit or float modes) are refused: converting them to 8 bits would lose data.
    Raises FileNotFoundError, or ValueError naming the file.
    """
    from PIL import Image, UnidentifiedImageError

    from pixorjax import limits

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
