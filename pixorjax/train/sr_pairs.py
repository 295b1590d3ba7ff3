"""Training pairs and the loss of the super-resolution network (paper Sec. 3.5.3).

Pairs at almost no cost: a view is sampled once (the cached sampling pass); under a TF,
one pass over the cached samples gives Eq. 2's per-group contributions, and every
colouring of that TF is then their exact recolour (Eq. 2). So a view gives K TFs x C
colourings of exact full-resolution images for one sampling pass, K passes over cached
samples and K x C recolours, instead of K x C exact DVRs. The low-resolution partial
image is the full image at the pattern's pixels (:func:`pixorjax.renderer.partial.lowres_image`).

The loss can down-weight the empty background: most pixels of a DVR image are
background, and an unweighted L1 loss there pulls the network towards the background.

Models layer: data for the SR network and its loss (pure jnp), over the jit boundary.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from pixorjax.core.camera import Camera
from pixorjax.core.dvr import recolor
from pixorjax.core.tf import Palette
from pixorjax.core.tf_families import random_tf
from pixorjax.renderer.exact import (
    RenderConfig,
    cached_fn,
    foreground,
    make_contributions_fn,
    make_sample_fn,
)
from pixorjax.renderer.partial import view_aux


def masked_loss(pred, target, kind: str = "l1", background_weight: float = 1.0):
    """float32, the mean per-pixel error of ``pred`` against ``target`` (premultiplied
    RGBA [..., H, W, 4]), each pixel weighted 1 where the target has any opacity and
    ``background_weight`` where it is empty: sum(w * e) / sum(w) over pixels, e the mean
    over channels of |d| ("l1") or d^2 ("l2"). ``background_weight`` 1 is the plain mean
    error."""
    d = pred - target
    err = jnp.mean(jnp.abs(d) if kind == "l1" else d * d, axis=-1)
    w = jnp.where(target[..., 3] > 0, 1.0, background_weight)
    return jnp.sum(w * err) / jnp.maximum(jnp.sum(w), 1e-12)


SSIM_WINDOW = 7  # scikit-image's default window (pixorjax.core.image.ssim, the reported SSIM)


def ssim(x, y, data_range: float = 1.0):
    """float32, mean SSIM of images ``x`` and ``y`` [..., H, W, C] (H, W >= 7), exactly
    as :func:`pixorjax.core.image.ssim` scores them (scikit-image's defaults: a uniform 7 x 7
    window, sample covariances, K1 = 0.01, K2 = 0.03, the borders of half a window left
    out of the mean, so no padding enters; channels averaged), in jnp so that it can be a
    training loss."""
    w = SSIM_WINDOW
    n = w * w
    dims = (1,) * (x.ndim - 3) + (w, w, 1)

    def box(a):  # the window's mean at every pixel half a window from the borders
        return jax.lax.reduce_window(a, 0.0, jax.lax.add, dims, (1,) * a.ndim, "VALID") / n

    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    ux, uy = box(x), box(y)
    cov = n / (n - 1)  # sample covariances
    vx = cov * (box(x * x) - ux * ux)
    vy = cov * (box(y * y) - uy * uy)
    vxy = cov * (box(x * y) - ux * uy)
    s = ((2 * ux * uy + c1) * (2 * vxy + c2)) / ((ux * ux + uy * uy + c1) * (vx + vy + c2))
    return jnp.mean(s)


@jax.jit
def _colored(contrib, alpha, colors):
    """float32 premultiplied RGBA [R, 4]: Eq. 2's recolour of ``contrib`` [R, m] with
    ``colors`` [m, 3], and the ray's ``alpha`` [R, 1]."""
    return jnp.concatenate([recolor(contrib, colors), alpha], axis=-1)


def view_pair_images(volume, palette: Palette, camera: Camera, tf_keys, *,
                     colors_per_tf: int = 1, step: float = 1.0, aux: bool = False,
                     alpha_max: float = 1.0):
    """Exact images of one view from one sampling pass: for each key a random TF
    (``random_tf(key, palette, alpha_max=alpha_max)``) and ``colors_per_tf`` colourings of
    it (the first its
    own colours, the others the colours of ``random_tf(fold_in(key, c), palette)``).
    Each TF costs one pass of Eq. 2's terms over the cached samples; each colouring is
    then the exact recolour of Eq. 2 (m multiply-adds a pixel). float32 premultiplied
    RGBA, [len(tf_keys) * colors_per_tf, H, W, 4], TF-major: the exact DVR's images of
    ``tf.with_colors(...)`` up to float rounding. With ``aux``: (images, the view's
    :func:`pixorjax.renderer.partial.view_aux` maps) from the same sampling pass."""
    cfg = RenderConfig(step=step)
    samples = cached_fn(make_sample_fn, cfg)(volume, camera, palette.edges)
    fg = foreground(samples, palette.edges)  # background rays stay 0 under every TF
    index = np.asarray(fg.index)
    terms = cached_fn(make_contributions_fn, cfg)
    out = np.zeros((len(tf_keys) * colors_per_tf, fg.num_rays, 4), np.float32)
    for t, key in enumerate(tf_keys):
        tf = random_tf(key, palette, alpha_max=alpha_max)
        contrib, trans, _ = terms(fg.values, tf)
        alpha = (1.0 - trans)[:, None]
        for c in range(colors_per_tf):
            colors = tf.colors if c == 0 else random_tf(jax.random.fold_in(key, c),
                                                        palette).colors
            out[t * colors_per_tf + c, index] = np.asarray(_colored(contrib, alpha, colors))
    images = out.reshape(len(out), camera.height, camera.width, 4)
    return (images, view_aux(samples, palette.edges)) if aux else images


def pair_images(volume, palette: Palette, views, tfs_per_view: int, key: jax.Array, *,
                size: int, colors_per_tf: int = 1, distance: float = 3.5, step: float = 1.0,
                progress=None, aux: bool = False, alpha_max: float = 1.0):
    """Full-resolution exact images of ``views`` ((azimuth, elevation) in degrees, [V, 2])
    under ``tfs_per_view`` random TFs each (keys split from ``key``, view-major) and
    ``colors_per_tf`` colourings of each (:func:`view_pair_images`), one sampling pass
    per view: float32, [V * tfs_per_view * colors_per_tf, size, size, 4].
    ``progress``: optional ``progress(done, total)`` after each view. With ``aux``:
    (images, {name: the views' maps stacked, [V, size, size, c]})."""
    views = np.asarray(views, np.float64).reshape(-1, 2)
    keys = jax.random.split(key, views.shape[0] * tfs_per_view)
    out, maps = [], []
    for v, (az, el) in enumerate(views):
        cam = Camera.orbit(float(az), float(el), distance, size=(size, size))
        got = view_pair_images(volume, palette, cam,
                               keys[v * tfs_per_view:(v + 1) * tfs_per_view],
                               colors_per_tf=colors_per_tf, step=step, aux=aux,
                               alpha_max=alpha_max)
        out.append(got[0] if aux else got)
        if aux:
            maps.append(got[1])
        if progress is not None:
            progress(v + 1, views.shape[0])
    images = np.concatenate(out)
    if not aux:
        return images
    return images, {name: np.stack([m[name] for m in maps]) for name in maps[0]}
