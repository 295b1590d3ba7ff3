"""The partial images of super-resolution (paper Sec. 3.5.3): the pixels of an evenly
spaced sampling pattern, one per s x s block,

    low-res pixel (i, j)  =  full-res pixel (i s + s // 2, j s + s // 2)

(:func:`lowres_pixels`), so that the low-resolution image *is* the full-resolution image
at those pixels (``image[s // 2::s, s // 2::s]``). It is produced two ways:

(a) :func:`make_partial_exact_fn`: exact DVR of the pattern's rays only (the rays of the
    full-resolution camera through those pixels);
(b) :func:`make_partial_cluster_fn`: the cluster renderer (Algorithm 1) restricted to the
    pattern: only the representatives of the clusters that the pattern's foreground
    pixels belong to are composited (fixed per view and scale, so found once on the host
    by :func:`partial_cluster_view`); every pattern pixel takes its cluster's RGB, its
    alpha comes from Eq. 4 with its own group counts, and background pixels stay 0.

Jit boundary: each factory jits once per (scale, settings).
Arrays are "dtype, meaning, [shape]"; images are premultiplied RGBA float32, [H, W, 4].
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from pixorjax.core.camera import Camera, generate_rays
from pixorjax.core.dvr import group_counts
from pixorjax.core.tf import TransferFunction, group_ids
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.exact import cached_fn, make_render_rays_fn
from pixorjax.renderer.samples import (
    ForegroundSamples,
    ViewSamples,
    foreground,
    make_sample_fn,
)

DEFAULT_RENDER = RenderConfig()


def is_int(x) -> bool:
    return isinstance(x, int | np.integer) and not isinstance(x, bool)


def check_scale(height: int, width: int, scale: int) -> None:
    """Raise ValueError unless ``scale`` is an integer >= 2 dividing both image sides."""
    if not is_int(scale) or scale < 2:
        raise ValueError(f"scale must be an integer >= 2, got {scale!r}")
    if height % scale or width % scale:
        raise ValueError(f"scale {scale} does not divide the image size {width}x{height} "
                         "(width x height)")


def lowres_pixels(height: int, width: int, scale: int) -> np.ndarray:
    """The sampling pattern: int64, full-res pixel (row-major) of each low-res pixel
    (i, j), ``(i s + s // 2) W + j s + s // 2``, low-res row-major, [(H / s) (W / s)]."""
    check_scale(height, width, scale)
    rows = np.arange(height // scale) * scale + scale // 2
    cols = np.arange(width // scale) * scale + scale // 2
    return (rows[:, None] * width + cols[None, :]).reshape(-1)


def lowres_image(image, scale: int) -> np.ndarray:
    """float32, the pattern's pixels of full-res images, [..., H / s, W / s, C]."""
    x = np.asarray(image, np.float32)
    check_scale(x.shape[-3], x.shape[-2], scale)
    o = scale // 2
    return x[..., o::scale, o::scale, :]


def make_partial_exact_fn(scale: int, cfg: RenderConfig = DEFAULT_RENDER):
    """Input (a): exact DVR of the sampling pattern's rays only (the full-res camera's
    rays through :func:`lowres_pixels`), jitted once per (scale, config):
    ``fn(volume, camera, tf, occ=None) -> float32 RGBA [H / s, W / s, 4]`` (``occ``: the
    volume's empty-space grid, as :func:`pixorjax.renderer.exact.make_render_fn` takes
    it). A camera whose size ``scale`` does not divide is refused (ValueError) when the
    function is traced for it."""
    render_rays = make_render_rays_fn(cfg)

    def fn(volume, camera: Camera, tf: TransferFunction, occ=None):
        check_scale(camera.height, camera.width, scale)  # static sizes: at trace time
        pix = lowres_pixels(camera.height, camera.width, scale)  # static
        rays = generate_rays(camera, volume.box_min, volume.box_max)
        rgba = render_rays(volume, jax.tree.map(lambda a: a[pix], rays), tf, occ)
        return rgba.reshape(camera.height // scale, camera.width // scale, 4)

    return jax.jit(fn)


def partial_exact(volume, camera: Camera, tf: TransferFunction, scale: int, **settings):
    """Input (a), float32 [H / s, W / s, 4]; ``settings`` are RenderConfig fields."""
    return cached_partial_exact_fn(scale, RenderConfig(**settings))(volume, camera, tf)


@functools.lru_cache(maxsize=16)
def cached_partial_exact_fn(scale: int, cfg: RenderConfig):
    return make_partial_exact_fn(scale, cfg)


def pattern_foreground(volume, camera: Camera, edges, scale: int,
                       cfg: RenderConfig = DEFAULT_RENDER, *, align: str = "first",
                       occ=None) -> ForegroundSamples:
    """The cached samples of the pattern's foreground rays (``index`` = low-res pixel), so
    that input (a) can also be recomposited without volume access (the honest time
    reference of a cached renderer, as :func:`pixorjax.renderer.samples.make_recomposite_fn`).
    ``occ``: the volume's empty-space grid at ``edges[0]``, or None."""
    check_scale(camera.height, camera.width, scale)
    samples = cached_fn(make_sample_fn, cfg)(volume, camera, edges, occ)
    pix = lowres_pixels(camera.height, camera.width, scale)
    sub = ViewSamples(values=samples.values[pix], hit=samples.hit[pix],
                      width=camera.width // scale, height=camera.height // scale)
    return foreground(sub, edges, shift=align == "first")


@functools.partial(jax.jit, static_argnums=2)
def _aux_maps(values, edges, m: int):
    ids = group_ids(values, edges)  # 0: no sample
    n = values.shape[-1]
    inside = ids > 0
    anything = jnp.any(inside, axis=-1)
    depth = jnp.where(anything, jnp.argmax(inside, axis=-1) / n, 1.0)
    return (group_counts(ids, m) / n, depth[:, None].astype(jnp.float32),
            anything[:, None].astype(jnp.float32))


def view_aux(samples: ViewSamples, edges) -> dict:
    """The auxiliary inputs of super-resolution (:data:`pixorjax.nets.sr.AUX_INPUTS`)
    at full resolution, from a view's sampling pass: TF-independent, so made once a view.

    Returns:
      {"groups": float32, fraction of each ray's n samples in each colour group (Eq. 4's
      counts over n), [H, W, m]; "depth": float32, index of its first sample in a group
      over n (1 where there is none), [H, W, 1]; "mask": float32, 1 where the ray meets a
      sample of any group, else 0, [H, W, 1]} (numpy).
    """
    edges = jnp.asarray(edges, jnp.float32)
    maps = _aux_maps(samples.values, edges, int(edges.shape[0]) - 1)
    shape = (samples.height, samples.width)
    return {name: np.asarray(a).reshape(*shape, -1)
            for name, a in zip(("groups", "depth", "mask"), maps, strict=True)}
