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

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from pixorjax.core.camera import Camera
from pixorjax.core.dvr import recolor
from pixorjax.core.tf import Palette
from pixorjax.core.tf_families import random_tf
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.exact import cached_fn
from pixorjax.renderer.partial import view_aux
from pixorjax.renderer.samples import (
    make_contributions_fn,
    view_foreground,
)
from pixorjax.renderer.skipping import SpaceGrids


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


@dataclasses.dataclass(frozen=True)
class PairConfig:
    """What the training pairs of views are made of.

    Attributes:
      tfs_per_view: random TFs per view (:func:`pair_images`; :func:`view_pair_images`
        takes one per key).
      colors_per_tf: colourings of each TF: the first its own colours, the others the
        colours of ``random_tf(fold_in(key, c), palette)``.
      size: image side of :func:`pair_images`' views (:func:`view_pair_images`: the
        camera's).
      distance: camera distance of :func:`pair_images`' views.
      step: sample spacing in voxel units.
      alpha_max: the TFs' opacities are drawn in [0, alpha_max]
        (:func:`pixorjax.core.tf_families.random_tf`).
      aux: also return the views' :func:`pixorjax.renderer.partial.view_aux` maps.
    """

    tfs_per_view: int = 1
    colors_per_tf: int = 1
    size: int = 256
    distance: float = 3.5
    step: float = 1.0
    alpha_max: float = 1.0
    aux: bool = False

    def __post_init__(self):
        for name in ("tfs_per_view", "colors_per_tf", "size"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                raise ValueError(f"PairConfig.{name} must be a positive integer, got {v!r}")
        if not (self.distance > 0 and self.step > 0 and 0 < self.alpha_max <= 1):
            raise ValueError("PairConfig: distance and step must be > 0, alpha_max in (0, 1]")


def view_pair_images(volume, palette: Palette, camera: Camera, tf_keys,
                     cfg: PairConfig = PairConfig(), *, occ=None):
    """Exact images of one view from one sampling pass: for each key a random TF
    (``random_tf(key, palette, alpha_max=cfg.alpha_max)``) and ``cfg.colors_per_tf``
    colourings of it (:class:`PairConfig`). Each TF costs one pass of Eq. 2's terms over
    the cached samples; each colouring is then the exact recolour of Eq. 2 (m
    multiply-adds a pixel). float32 premultiplied RGBA, [len(tf_keys) * colors_per_tf,
    H, W, 4], TF-major: the exact DVR's images of ``tf.with_colors(...)`` up to float
    rounding. With ``cfg.aux``: (images, the view's
    :func:`pixorjax.renderer.partial.view_aux` maps) from the same sampling pass.
    ``occ``: the volume's empty-space grid at ``palette.edges[0]``, or None."""
    rcfg = RenderConfig(step=cfg.step)
    # background rays stay 0 under every TF
    samples, fg = view_foreground(volume, camera, palette.edges, rcfg, occ=occ)
    index = np.asarray(fg.index)
    terms = cached_fn(make_contributions_fn, rcfg)
    k = cfg.colors_per_tf
    out = np.zeros((len(tf_keys) * k, fg.num_rays, 4), np.float32)
    for t, key in enumerate(tf_keys):
        tf = random_tf(key, palette, alpha_max=cfg.alpha_max)
        contrib, trans, _ = terms(fg.values, tf)
        alpha = (1.0 - trans)[:, None]
        for c in range(k):
            colors = tf.colors if c == 0 else random_tf(jax.random.fold_in(key, c),
                                                        palette).colors
            out[t * k + c, index] = np.asarray(_colored(contrib, alpha, colors))
    images = out.reshape(len(out), camera.height, camera.width, 4)
    return (images, view_aux(samples, palette.edges)) if cfg.aux else images


def pair_images(volume, palette: Palette, views, key: jax.Array,
                cfg: PairConfig = PairConfig(), *, progress=None):
    """Full-resolution exact images of ``views`` ((azimuth, elevation) in degrees, [V, 2])
    under ``cfg.tfs_per_view`` random TFs each (keys split from ``key``, view-major) and
    ``cfg.colors_per_tf`` colourings of each (:func:`view_pair_images`), one sampling
    pass per view: float32, [V * tfs_per_view * colors_per_tf, size, size, 4].
    ``progress``: optional ``progress(done, total)`` after each view. With ``cfg.aux``:
    (images, {name: the views' maps stacked, [V, size, size, c]})."""
    views = np.asarray(views, np.float64).reshape(-1, 2)
    n = cfg.tfs_per_view
    keys = jax.random.split(key, views.shape[0] * n)
    occ = SpaceGrids(RenderConfig(step=cfg.step))(volume, palette.edges[0])  # for all views
    out, maps = [], []
    for v, (az, el) in enumerate(views):
        cam = Camera.orbit(float(az), float(el), cfg.distance, size=(cfg.size, cfg.size))
        got = view_pair_images(volume, palette, cam, keys[v * n:(v + 1) * n], cfg, occ=occ)
        out.append(got[0] if cfg.aux else got)
        if cfg.aux:
            maps.append(got[1])
        if progress is not None:
            progress(v + 1, views.shape[0])
    images = np.concatenate(out)
    if not cfg.aux:
        return images
    return images, {name: np.stack([m[name] for m in maps]) for name in maps[0]}
