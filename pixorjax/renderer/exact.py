"""Jitted entry points of the exact renderer, built once per static configuration.

The maths lives undecorated in :mod:`pixorjax.core.dvr`; the factories here close over a
:class:`RenderConfig` and return functions jitted once (multinerf ``create_train_step``
style). All images are premultiplied RGBA, float32 [H, W, 4], rays in row-major order.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from pixorjax.core import dvr as R
from pixorjax.core.camera import Camera, Rays, generate_rays
from pixorjax.core.tf import TransferFunction, check_tf
from pixorjax.core.volume import Volume
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.skipping import ranges_of


def view_geometry(volume: Volume, camera: Camera, cfg: RenderConfig):
    """(rays, their :class:`~pixorjax.core.dvr.RayGeometry`, n_max) of a view: the camera's
    rays through the volume's box and the samples per ray at ``cfg.step``."""
    n_max = volume.max_samples(cfg.step)
    rays = generate_rays(camera, volume.box_min, volume.box_max)
    geom = R.ray_geometry(rays, volume.data.shape, volume.box_min, volume.box_max,
                          cfg.step * volume.voxel_size, n_max)
    return rays, geom, n_max


def map_chunks(fn, trees, chunk: int, fill):
    """Apply ``fn`` to ``trees`` (leading axis R) in chunks of ``chunk`` rays with
    ``lax.map``, padding the last chunk with ``fill`` (one fill per tree leaf); peak memory
    follows the chunk, not R. For use inside a jitted function."""
    r = jax.tree.leaves(trees)[0].shape[0]
    c = min(chunk, r)
    n = -(-r // c)
    pad = n * c - r

    def prep(x, f):
        x = jnp.concatenate([x, jnp.full((pad,) + x.shape[1:], f, x.dtype)]) if pad else x
        return x.reshape((n, c) + x.shape[1:])

    xs = jax.tree.map(prep, trees, fill)
    out = jax.lax.map(fn, xs)
    return jax.tree.map(lambda y: y.reshape((n * c,) + y.shape[2:])[:r], out)


def sampler_of(volume: Volume):
    """``idx [..., 3] -> float32 [...]``: trilinear samples of the normalized values (a
    compact volume's codes interpolated, then scaled, which commutes with the
    interpolation; a sample on a plateau of code c is exactly ``lut[c]``)."""
    if volume.lut is None:
        return functools.partial(R.trilinear, volume.data)
    scale = volume.code_scale
    return lambda idx: R.trilinear(volume.data, idx) * scale


def _render_rays(volume: Volume, geom: R.RayGeometry, tf: TransferFunction, n_max: int,
                 cfg: RenderConfig, occ=None, group: int = 1):
    """float32, premultiplied RGBA of every ray, [R, 4] (``group``: :func:`march_rays`)."""
    first, last = ranges_of(volume, tf.edges[0], geom, n_max, cfg, occ)
    return march_rays(sampler_of(volume), geom, first, last, tf, n_max, cfg, group)


def march_rays(sampler, geom: R.RayGeometry, first, last, tf: TransferFunction, n_max: int,
               cfg: RenderConfig, group: int = 1):
    """float32, premultiplied RGBA of every ray marched over its samples [first, last)
    (int32 [R]; ``sampler`` maps index coordinates [..., 3] to values), [R, 4]: the rays
    sorted by length into chunks of ``cfg.chunk``, each marched by :func:`dvr.march`.

    ``group`` (static, dividing R): consecutive runs of that many rays (an image's tiles,
    :func:`to_tiles`) are sorted as one, by their longest ray."""
    r = geom.n_valid.shape[0]
    if r % group:
        raise ValueError(f"group must divide the {r} rays, got {group}")
    # Chunks of rays with similar lengths (in blocks) finish their loops together.
    n_blocks = -(-n_max // cfg.block)
    blocks = (-(-(last - first) // cfg.block)).reshape(-1, group).max(axis=1)
    pos = R.bucket_positions(blocks, n_blocks + 1)  # of each group

    # One int32 scatter for the inverse permutation, then cheap gathers (XLA's CPU scatter
    # is slow; gathers are not).
    order = jnp.zeros_like(pos).at[pos].set(jnp.arange(pos.shape[0], dtype=pos.dtype),
                                            unique_indices=True)
    within = jnp.arange(group, dtype=pos.dtype)
    order = (order[:, None] * group + within).reshape(-1)
    per_ray = tuple(x[order] for x in (geom.start, geom.delta, geom.n_valid, first, last))

    def one(xs):
        start, delta, n_valid, f, la = xs
        g = R.RayGeometry(start=start, delta=delta, n_valid=n_valid)
        return R.march(sampler, tf, g, n_max, cfg.march, first=f, last=la)

    rgba = map_chunks(one, per_ray, cfg.chunk, (0.0, 0.0, 0, 0, 0))
    return rgba[(pos[:, None] * group + within).reshape(-1)]


def to_tiles(x, height: int, width: int, tile: int, fill):
    """Per-pixel rows (row-major, leading axis H * W) reordered into ``tile`` x ``tile``
    tiles (row-major tiles, each row-major), the image padded with ``fill`` to whole
    tiles: leading axis ceil(H / t) t * ceil(W / t) t. A reshape and a transpose."""
    t = tile
    hp, wp = -(-height // t) * t, -(-width // t) * t
    x = x.reshape((height, width) + x.shape[1:])
    x = jnp.pad(x, [(0, hp - height), (0, wp - width)] + [(0, 0)] * (x.ndim - 2),
                constant_values=fill)
    x = x.reshape((hp // t, t, wp // t, t) + x.shape[2:]).swapaxes(1, 2)
    return x.reshape((hp * wp,) + x.shape[4:])


def from_tiles(x, height: int, width: int, tile: int):
    """The inverse of :func:`to_tiles`: [H, W, ...] (the padding dropped)."""
    t = tile
    hp, wp = -(-height // t) * t, -(-width // t) * t
    x = x.reshape((hp // t, wp // t, t, t) + x.shape[1:]).swapaxes(1, 2)
    return x.reshape((hp, wp) + x.shape[4:])[:height, :width]


def _render_image(volume: Volume, camera: Camera, tf: TransferFunction, cfg: RenderConfig,
                  occ=None):
    """float32, premultiplied RGBA of a view, [H, W, 4]: its rays marched in tiles."""
    _, geom, n_max = view_geometry(volume, camera, cfg)
    h, w, t = camera.height, camera.width, cfg.tile
    tiled = R.RayGeometry(start=to_tiles(geom.start, h, w, t, 0.0),
                          delta=to_tiles(geom.delta, h, w, t, 0.0),
                          n_valid=to_tiles(geom.n_valid, h, w, t, 0))  # padding: no samples
    rgba = _render_rays(volume, tiled, tf, n_max, cfg, occ, group=t * t)
    return from_tiles(rgba, h, w, t)


def make_render_fn(cfg: RenderConfig = RenderConfig()):
    """Exact DVR (Eq. 1): ``fn(volume, camera, tf, occ=None) -> float32 RGBA [H, W, 4]``,
    jitted. ``occ``: the volume's empty-space grid at ``tf.edges[0]``
    (:class:`~pixorjax.renderer.skipping.SpaceGrids`), built inside when None."""

    def fn(volume: Volume, camera: Camera, tf: TransferFunction, occ=None):
        return _render_image(volume, camera, tf, cfg, occ)

    return jax.jit(fn)


def make_render_rays_fn(cfg: RenderConfig = RenderConfig()):
    """Exact DVR of given rays: ``fn(volume, rays, tf, occ=None) -> float32 RGBA [R, 4]``,
    jitted (``occ`` as in :func:`make_render_fn`)."""

    def fn(volume: Volume, rays: Rays, tf: TransferFunction, occ=None):
        n_max = volume.max_samples(cfg.step)
        geom = R.ray_geometry(rays, volume.data.shape, volume.box_min, volume.box_max,
                              cfg.step * volume.voxel_size, n_max)
        return _render_rays(volume, geom, tf, n_max, cfg, occ)

    return jax.jit(fn)


ARGUMENT_TYPES = {"volume": Volume, "camera": Camera, "tf": TransferFunction}


def check_types(**args) -> None:
    """Refuse (TypeError, one line naming it) an argument of :data:`ARGUMENT_TYPES`'s names
    that is not an instance of its type."""
    for name, value in args.items():
        kind = ARGUMENT_TYPES[name]
        if not isinstance(value, kind):
            raise TypeError(f"{name} must be a pixorjax {kind.__name__}, got "
                            f"{type(value).__name__}")


@functools.lru_cache(maxsize=32)
def cached_fn(factory, cfg: RenderConfig):
    """``factory(cfg)`` built once per (factory, config), so that repeated calls (CLI,
    notebooks, tests) reuse the compiled function."""
    return factory(cfg)


def render(volume: Volume, camera: Camera, tf: TransferFunction, **settings) -> jnp.ndarray:
    """Exact DVR image, float32 premultiplied RGBA [H, W, 4].

    ``settings`` are :class:`RenderConfig` fields; the jitted function is built once per
    distinct configuration. Pass ``differentiable=True`` to take gradients through it.
    TypeError, naming the argument, for one of another type (None, say).
    """
    check_types(volume=volume, camera=camera, tf=tf)
    if not any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(tf)):
        check_tf(tf)
    return cached_fn(make_render_fn, RenderConfig(**settings))(volume, camera, tf)
