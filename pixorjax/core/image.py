"""Image helpers: premultiplied RGBA to 8-bit, PNG output, PSNR/SSIM, the energy above
the Nyquist frequency of a subsampled image.

Arrays are "dtype, meaning, [shape]"; images are premultiplied RGBA float32 [H, W, 4].
"""

from __future__ import annotations

import numpy as np


def over_background(rgba, background=(0.0, 0.0, 0.0)) -> np.ndarray:
    """float32, premultiplied RGBA composited over an opaque colour, [H, W, 3]."""
    rgba = np.asarray(rgba, np.float32)
    bg = np.asarray(background, np.float32)
    return rgba[..., :3] + (1.0 - rgba[..., 3:4]) * bg


def to_uint8(x) -> np.ndarray:
    """uint8, values in [0, 1] rounded to 8 bits (clipped), same shape."""
    return np.clip(np.rint(np.asarray(x, np.float64) * 255.0), 0, 255).astype(np.uint8)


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
