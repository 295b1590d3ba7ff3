"""Jitted entry points of the exact renderer, built once per static configuration.

The maths lives undecorated in :mod:`pixorjax.core.dvr`; the factories here close over a
:class:`RenderConfig` and return functions jitted once (multinerf ``create_train_step``
style). All images are premultiplied RGBA, float32 [H, W, 4], rays in row-major order.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import weakref

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from pixorjax.core import dvr as R
from pixorjax.core import space as S
from pixorjax.core.buckets import geometric
from pixorjax.core.camera import Camera, Rays, generate_rays
from pixorjax.core.tf import TransferFunction, check_tf, classify, group_ids
from pixorjax.core.volume import Volume


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """Static settings of the exact renderer.

    Attributes:
      step: distance between samples in voxel units (of the finest axis); with the scene
        it fixes n, the maximum samples per ray (:meth:`Volume.max_samples`).
      early_stop: transmittance below which a ray stops (early ray termination); 0 keeps
        the render exact. The error it adds to any channel is below this value.
      chunk: rays per chunk; peak memory scales with it, not with the image.
      block: samples per ray per loop iteration of the marcher.
      tile: image rays are ordered in tiles of ``tile`` x ``tile`` pixels, and tiles
        (not single rays) are sorted by length into chunks: a cheaper sort, and
        neighbouring rays march together (1: every ray sorted on its own).
      skip_empty: skip leading and trailing empty space (exact: only "no sample" is skipped).
      space: how (:data:`SPACE_SKIPPING`): ``"leap"`` (Chebyshev leaps,
        :func:`pixorjax.core.space.leap_ranges`) or ``"probe"`` (fixed-stride probes,
        :func:`pixorjax.core.space.probe_ranges`).
      brick: voxels per side of the empty-space bricks.
      probe: ``"probe"``: spacing of the probes along a ray, in bricks.
      leap_cap: ``"leap"``: the largest distance the grid stores, in bricks.
      leap_iters: ``"leap"``: leaps per ray end at most.
      differentiable: fixed-length scan (reverse-mode AD) instead of the early-exit loop.

    The defaults come from the sweep of ``experiments/render_sweep.py`` (two real
    volumes at 256x256 and 512x512, results/render_sweep.json).
    """

    step: float = 1.0
    early_stop: float = 0.0
    chunk: int = 2048
    block: int = 16
    tile: int = 4
    skip_empty: bool = True
    space: str = "leap"
    brick: int = 2
    probe: int = 2
    leap_cap: int = 8
    leap_iters: int = 12
    differentiable: bool = False

    def __post_init__(self):
        if not self.step > 0:
            raise ValueError(f"step must be > 0 voxel units, got {self.step}")
        if not 0 <= self.early_stop < 1:
            raise ValueError(f"early_stop must be in [0, 1), got {self.early_stop}")
        for name in ("chunk", "block", "tile", "brick", "probe", "leap_cap", "leap_iters"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if self.leap_cap > 255:
            raise ValueError(f"leap_cap must be at most 255 bricks, got {self.leap_cap}")
        if self.space not in SPACE_SKIPPING:
            raise ValueError(f"space must be one of {sorted(SPACE_SKIPPING)}, got {self.space!r}")


@dataclasses.dataclass(frozen=True)
class SpaceSkipping:
    """One way to find each ray's range of samples that may matter (:mod:`pixorjax.core.space`).

    Attributes:
      grid: ``(data, threshold, cfg, scale) -> grid``, built once per volume and
        threshold (cached by the factories).
      ranges: ``(grid, geom, n_max, cfg) -> (first, last)``, int32 [R] each.
    """

    grid: object
    ranges: object


SPACE_SKIPPING = {
    "leap": SpaceSkipping(
        grid=lambda data, t, cfg, scale: S.leap_grid(data, t, cfg.brick, cfg.leap_cap, scale),
        ranges=lambda grid, geom, n_max, cfg: S.leap_ranges(grid, geom, cfg.brick,
                                                            cfg.leap_iters)),
    "probe": SpaceSkipping(
        grid=lambda data, t, cfg, scale: S.probe_grid(data, t, cfg.brick, cfg.step, cfg.probe,
                                                      scale),
        ranges=lambda grid, geom, n_max, cfg: S.probe_ranges(grid, geom, cfg.brick, cfg.step,
                                                             n_max, cfg.probe)),
}


@struct.dataclass
class ViewSamples:
    """One sampling pass of a view: everything later stages read (DESIGN.md).

    Attributes:
      values: float32, sample values along each ray, ``dvr.PAD`` past the chord and in
        skipped empty space, [R, n].
      hit: bool, the ray meets the box, [R].
      width, height: static image size (R = width * height).
    """

    values: jnp.ndarray
    hit: jnp.ndarray
    width: int = struct.field(pytree_node=False, default=0)
    height: int = struct.field(pytree_node=False, default=0)

    def pattern(self, tf_or_edges) -> jnp.ndarray:
        """int32, colour-group id of every sample (the ray pattern), [R, n]."""
        return group_ids(self.values, getattr(tf_or_edges, "edges", tf_or_edges))

    def background(self, tf_or_edges) -> jnp.ndarray:
        """bool, rays that miss the box or meet no sample of any group, [R]."""
        edges = getattr(tf_or_edges, "edges", tf_or_edges)
        return ~jnp.any(self.values >= edges[0], axis=-1)


# --------------------------------------------------------------------------- helpers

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


def space_grid(data, threshold, cfg: RenderConfig, scale: float = 1.0):
    """The empty-space grid of ``data`` (a volume's values, or a compact volume's codes
    with ``scale`` the value of code 1) at ``threshold``, for ``cfg.space``."""
    return SPACE_SKIPPING[cfg.space].grid(data, threshold, cfg, scale)


def space_ranges(data, threshold, geom: R.RayGeometry, n_max: int, cfg: RenderConfig,
                 grid=None, scale: float = 1.0):
    """Per-ray [first, last) sample range, int32 [R] each: exact empty-space skipping
    (``grid``: :func:`space_grid`, built here when None), or the chord."""
    if not cfg.skip_empty:
        return jnp.zeros_like(geom.n_valid), geom.n_valid
    grid = space_grid(data, threshold, cfg, scale) if grid is None else grid
    return SPACE_SKIPPING[cfg.space].ranges(grid, geom, n_max, cfg)


def ranges_of(volume: Volume, threshold, geom: R.RayGeometry, n_max: int, cfg: RenderConfig,
              occ=None):
    """:func:`space_ranges` of a volume's rays (``occ``: its cached grid, or None)."""
    return space_ranges(volume.data, threshold, geom, n_max, cfg, occ, volume.code_scale)


def sampler_of(volume: Volume):
    """``idx [..., 3] -> float32 [...]``: trilinear samples of the normalized values (a
    compact volume's codes interpolated, then scaled, which commutes with the
    interpolation; a sample on a plateau of code c is exactly ``lut[c]``)."""
    if volume.lut is None:
        return functools.partial(R.trilinear, volume.data)
    scale = volume.code_scale
    return lambda idx: R.trilinear(volume.data, idx) * scale


SPACE_CACHE = 4  # empty-space grids kept per render function (volumes x thresholds)


def _occupancy_cache(cfg: RenderConfig):
    """``get(volume, threshold) -> grid or None``: :func:`space_grid` of a volume at a
    threshold, memoised for the last ``SPACE_CACHE`` (volume, threshold)
    pairs. The grid depends only on them (and the static settings of ``cfg``), not on
    the camera, yet building it reads the whole volume (about 80 ms of a 256^3 frame
    here). Only immutable concrete inputs are cached (a jax.Array volume, held by weak
    reference so the cache keeps no volume alive); numpy volumes (mutable) and traced
    values get None, and the jitted function builds the grid itself."""
    build = jax.jit(space_grid, static_argnames=("cfg", "scale"))
    entries: collections.OrderedDict = collections.OrderedDict()

    def get(volume: Volume, threshold):
        data = volume.data
        if not cfg.skip_empty or not isinstance(data, jax.Array) or any(
                isinstance(x, jax.core.Tracer) for x in (data, threshold)):
            return None
        key = (id(data), float(threshold), volume.code_scale)
        hit = entries.get(key)
        if hit is not None and hit[0]() is data:  # the same array, still alive
            entries.move_to_end(key)
            return hit[1]
        grid = build(data, key[1], cfg=cfg, scale=volume.code_scale)
        entries[key] = (weakref.ref(data), grid)
        while len(entries) > SPACE_CACHE:
            entries.popitem(last=False)
        return grid

    return get


class _Compiled:
    """The executable of ``jitted(volume, x, y, occ)``, called as ``(volume, x, y)``
    (the grid looked up as by :func:`_with_occupancy`); other attributes are the
    executable's (``memory_analysis``, ...)."""

    def __init__(self, exe, grid):
        self._exe, self._grid = exe, grid

    def __call__(self, volume, x, y):
        return self._exe(volume, x, y, self._grid(volume, y))

    def __getattr__(self, name):
        return getattr(self._exe, name)


class _Lowered:
    """``jitted.lower(volume, x, y, occ)``, compiling to a :class:`_Compiled`."""

    def __init__(self, lowered, grid):
        self._lowered, self._grid = lowered, grid

    def compile(self):
        return _Compiled(self._lowered.compile(), self._grid)

    def __getattr__(self, name):
        return getattr(self._lowered, name)


def _with_occupancy(jitted, cfg: RenderConfig, threshold_of):
    """``fn(volume, x, y)`` calling ``jitted(volume, x, y, occ)`` with the cached grid of
    ``volume`` at ``threshold_of(y)`` (None: built inside); ``fn.lower(volume, x, y)``
    lowers that call (``.compile()`` gives an executable called as ``fn`` is),
    ``fn.occupancy(volume, y)`` is the grid it passes, ``fn.jitted`` is ``jitted``."""
    occupancy_of = _occupancy_cache(cfg)

    def grid(volume, y):
        return occupancy_of(volume, threshold_of(y))

    def fn(volume, x, y):
        return jitted(volume, x, y, grid(volume, y))

    fn.lower = lambda volume, x, y: _Lowered(jitted.lower(volume, x, y, grid(volume, y)),
                                             grid)
    fn.occupancy = grid
    fn.jitted = jitted
    return fn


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
        return R.march(sampler, tf, g, n_max, block=cfg.block, early_stop=cfg.early_stop,
                       differentiable=cfg.differentiable, first=f, last=la, step=cfg.step)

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


# --------------------------------------------------------------------------- factories

def make_render_fn(cfg: RenderConfig = RenderConfig()):
    """Exact DVR (Eq. 1): ``fn(volume, camera, tf) -> float32 RGBA [H, W, 4]``, jitted
    (the empty-space grid of a volume and TF threshold cached between calls)."""

    def fn(volume: Volume, camera: Camera, tf: TransferFunction, occ):
        return _render_image(volume, camera, tf, cfg, occ)

    return _with_occupancy(jax.jit(fn), cfg, lambda tf: tf.edges[0])


def make_render_rays_fn(cfg: RenderConfig = RenderConfig()):
    """Exact DVR of given rays: ``fn(volume, rays, tf) -> float32 RGBA [R, 4]``, jitted."""

    def fn(volume: Volume, rays: Rays, tf: TransferFunction, occ):
        n_max = volume.max_samples(cfg.step)
        geom = R.ray_geometry(rays, volume.data.shape, volume.box_min, volume.box_max,
                              cfg.step * volume.voxel_size, n_max)
        return _render_rays(volume, geom, tf, n_max, cfg, occ)

    return _with_occupancy(jax.jit(fn), cfg, lambda tf: tf.edges[0])


def make_sample_fn(cfg: RenderConfig = RenderConfig()):
    """The one sampling pass: ``fn(volume, camera, edges) -> ViewSamples``, jitted.

    ``edges`` (the palette partition, [m + 1]) is only used to skip empty space; values
    in skipped space are stored as ``dvr.PAD`` (below ``edges[0]``, so no sample).
    """

    def fn(volume: Volume, camera: Camera, edges, occ):
        rays, geom, n_max = view_geometry(volume, camera, cfg)
        first, last = ranges_of(volume, edges[0], geom, n_max, cfg, occ)
        sampler = sampler_of(volume)

        def one(xs):
            start, delta, n_valid, f, la = xs
            g = R.RayGeometry(start=start, delta=delta, n_valid=n_valid)
            return R.collect_samples(sampler, g, n_max, block=cfg.block, first=f, last=la)

        values = map_chunks(one, (geom.start, geom.delta, geom.n_valid, first, last),
                            max(1, cfg.chunk // 4), (0.0, 0.0, 0, 0, 0))
        return ViewSamples(values=values, hit=rays.hit, width=camera.width,
                           height=camera.height)

    return _with_occupancy(jax.jit(fn), cfg, lambda edges: edges[0])


@struct.dataclass
class ForegroundSamples:
    """The cached samples of a view's non-background rays, packed for re-rendering.

    Background rays are memoized (they stay transparent under every TF of the same
    partition). Each kept ray's samples are shifted (unless ``shift=False``) to start at
    its first sample of any group (what precedes it has alpha 0 under every TF, so
    compositing is unchanged) and rays are ordered by their number of samples, so chunks
    of rays end together.

    Attributes:
      values: float32, shifted sample values (``dvr.PAD`` after each ray's end), [F, L].
      length: int32, samples from the first to the last sample of any group, [F].
      index: int32, the ray (pixel) index of each row in the view, [F].
      num_rays: static, R, rays of the whole view.
    """

    values: jnp.ndarray
    length: jnp.ndarray
    index: jnp.ndarray
    num_rays: int = struct.field(pytree_node=False, default=0)


def foreground(samples: ViewSamples, edges, *, shift: bool = True) -> ForegroundSamples:
    """Pack the rays of ``samples`` that meet at least one sample (host-side, numpy).

    ``shift=False`` keeps each ray's samples indexed from the box entry (the paper's
    pattern alignment); ``length`` is then the index of the last sample plus one.
    """
    values = np.asarray(samples.values)
    is_sample = values >= float(np.asarray(edges)[0])
    keep = np.flatnonzero(is_sample.any(axis=1))
    is_sample = is_sample[keep]
    n = values.shape[1]
    first = is_sample.argmax(axis=1) if shift else np.zeros(keep.size, np.int64)
    length = n - is_sample[:, ::-1].argmax(axis=1) - first
    order = np.argsort(length, kind="stable")
    keep, first, length = keep[order], first[order], length[order]
    width = int(length.max()) if keep.size else 0
    cols = first[:, None] + np.arange(width)[None, :]
    shifted = np.take_along_axis(values[keep], np.minimum(cols, n - 1), axis=1)
    shifted = np.where(np.arange(width)[None, :] < length[:, None], shifted, R.PAD)
    return ForegroundSamples(values=jnp.asarray(shifted, jnp.float32),
                             length=jnp.asarray(length, jnp.int32),
                             index=jnp.asarray(keep, jnp.int32), num_rays=int(values.shape[0]))


def pad_foreground(fg: ForegroundSamples) -> ForegroundSamples:
    """``fg`` with rays and samples padded to geometric buckets
    (:func:`pixorjax.core.buckets.geometric`: at most 25% more), so that a jitted per-view
    function compiles once for views of similar sizes (a camera move costs no compile).
    Padded rows hold no sample (length 0, values ``dvr.PAD``) and index ``num_rays``
    (past the view: they write no pixel); the first F rows are ``fg``'s."""
    f, width = (int(d) for d in fg.values.shape)
    fp, wp = geometric(f), geometric(width)
    if (fp, wp) == (f, width):
        return fg
    # padded on the host: an eager device op would compile for every new shape
    return ForegroundSamples(
        values=np.pad(np.asarray(fg.values), ((0, fp - f), (0, wp - width)),
                      constant_values=R.PAD),
        length=np.pad(np.asarray(fg.length), (0, fp - f)),
        index=np.pad(np.asarray(fg.index), (0, fp - f), constant_values=fg.num_rays),
        num_rays=fg.num_rays)


def make_recomposite_fn(cfg: RenderConfig = RenderConfig()):
    """Exact re-render from cached samples (no volume access), jitted:
    ``fn(fg: ForegroundSamples, tf) -> float32 RGBA [R, 4]`` (background rays stay 0).

    The honest time reference for every later speed claim: the same Eq. 1 result as a
    full render, at the cost of classifying and compositing the foreground rays' samples
    (each chunk stops at its longest ray, or once every ray terminated with early_stop).
    """

    def fn(fg: ForegroundSamples, tf: TransferFunction):
        rgba = recomposite_rows(fg.values, fg.length, tf, cfg)
        return jnp.zeros((fg.num_rays, 4), jnp.float32).at[fg.index].set(rgba)

    return jax.jit(fn)


def recomposite_rows(values, length, tf: TransferFunction, cfg: RenderConfig):
    """float32, premultiplied RGBA of each row of cached samples (``values`` [F, L],
    ``length`` int32 [F], rows sorted by length), [F, 4]: Eq. 1 in chunks, each chunk
    stopping at its longest ray (or once every ray terminated with early_stop)."""
    width = values.shape[-1]
    pad = (-width) % cfg.block + cfg.block  # room for a last dynamic slice
    vals = jnp.pad(values, ((0, 0), (0, pad)), constant_values=R.PAD)

    def one(xs):
        v, length = xs
        c = v.shape[0]
        init = (jnp.int32(0), jnp.zeros((c, 3), jnp.float32), jnp.ones((c,), jnp.float32))
        end = jnp.max(length)

        def cond(state):
            j0, _, trans = state
            go = j0 < end
            if cfg.early_stop > 0:
                go = go & jnp.any((trans >= cfg.early_stop) & (j0 < length))
            return go

        def body(state):
            j0, rgb, trans = state
            vb = jax.lax.dynamic_slice_in_dim(v, j0, cfg.block, axis=1)
            ids, alpha = classify(vb, tf, cfg.step)
            rgb, trans = R.composite_block(rgb, trans, ids, alpha, tf.colors, cfg.early_stop)
            return j0 + cfg.block, rgb, trans

        _, rgb, trans = jax.lax.while_loop(cond, body, init)
        return jnp.concatenate([rgb, (1.0 - trans)[:, None]], axis=-1)

    return map_chunks(one, (vals, length), cfg.chunk, (R.PAD, 0))


def make_contributions_fn(cfg: RenderConfig = RenderConfig()):
    """Eq. 2 terms from cached samples: ``fn(values, tf) -> (contrib [R, m], trans [R],
    counts [R, m])``, jitted. ``recolor(contrib, colors)`` then re-renders any palette."""

    def fn(values, tf: TransferFunction):
        m = tf.num_groups

        def one(v):
            ids, alpha = classify(v, tf, cfg.step)
            contrib, trans = R.group_contributions(ids, alpha, m, cfg.early_stop)
            return contrib, trans, R.group_counts(ids, m)

        return map_chunks(one, values, max(1, cfg.chunk // 4), R.PAD)

    return jax.jit(fn)


def make_multi_contributions_fn(cfg: RenderConfig = RenderConfig()):
    """Eq. 2 terms under many TFs at once: ``fn(values [R, L], tfs) -> float32
    [R, T, m + 1]`` (each TF's group contributions, then the transmittance), jitted;
    ``tfs`` is one TransferFunction whose arrays carry a leading axis T."""
    contributions = make_contributions_fn(cfg)

    def fn(values, tfs: TransferFunction):
        def one(tf):
            contrib, trans, _ = contributions(values, tf)
            return jnp.concatenate([contrib, trans[:, None]], axis=1)

        return jnp.moveaxis(jax.lax.map(one, tfs), 0, 1)

    return jax.jit(fn)


def contributions_under(values, tfs, cfg: RenderConfig | None = None) -> np.ndarray:
    """float32, every ray's Eq. 2 contributions and transmittance under each TF of the
    list ``tfs``, [R, T, m + 1], from samples ``values`` [R, L]: one jitted call on rows
    and samples padded to geometric buckets (on the host), so that new views reuse the
    compilation."""
    v = np.asarray(values, np.float32)
    r, width = v.shape
    v = np.pad(v, ((0, geometric(r) - r), (0, geometric(width) - width)),
               constant_values=R.PAD)
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *tfs)
    return np.asarray(cached_fn(make_multi_contributions_fn, cfg or RenderConfig())(
        v, stacked))[:r]


# --------------------------------------------------------------------------- convenience

@functools.lru_cache(maxsize=32)
def cached_fn(factory, cfg: RenderConfig):
    """``factory(cfg)`` built once per (factory, config), so that repeated calls (CLI,
    notebooks, tests) reuse the compiled function."""
    return factory(cfg)


def render(volume: Volume, camera: Camera, tf: TransferFunction, **settings) -> jnp.ndarray:
    """Exact DVR image, float32 premultiplied RGBA [H, W, 4].

    ``settings`` are :class:`RenderConfig` fields; the jitted function is built once per
    distinct configuration. Pass ``differentiable=True`` to take gradients through it.
    """
    if not any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(tf)):
        check_tf(tf)
    return cached_fn(make_render_fn, RenderConfig(**settings))(volume, camera, tf)
