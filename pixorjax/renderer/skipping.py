"""Empty-space skipping: each ray's range of samples that may matter, from a grid of the
volume at the TF's lowest edge (:mod:`pixorjax.core.space`). The grid depends on the volume
and the threshold only, so the caller that owns their lifetime builds it once
(:func:`make_space_grid_fn`, cached in a :class:`SpaceGrids`) and passes it to every render
function as ``occ``.
"""

from __future__ import annotations

import collections
import weakref

import jax
import jax.numpy as jnp

from pixorjax.core import dvr as R
from pixorjax.core.volume import Volume
from pixorjax.renderer.config import SPACE_SKIPPING, RenderConfig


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


SPACE_CACHE = 4  # grids a SpaceGrids keeps by default (volumes x thresholds)


def make_space_grid_fn(cfg: RenderConfig = RenderConfig()):
    """The empty-space grid of a volume: ``fn(volume, threshold) -> grid``, jitted.

    ``threshold`` (float32, normalized value) is the lowest TF edge, ``tf.edges[0]``;
    the grid is None when ``cfg.skip_empty`` is False. It depends on the volume and the
    threshold only, not on the camera or the colours, yet building it reads the whole
    volume (about 80 ms of a 256^3 frame on 2 CPU cores): build it once per (volume,
    threshold) and pass it to the render functions as ``occ`` (:class:`SpaceGrids`
    keeps them for a caller).
    """

    def fn(volume: Volume, threshold):
        if not cfg.skip_empty:
            return None
        return space_grid(volume.data, threshold, cfg, volume.code_scale)

    return jax.jit(fn)


class SpaceGrids:
    """The empty-space grids of the volumes one caller renders, built on first use.

    ``grids(volume, threshold)`` gives the grid of :func:`make_space_grid_fn` for the pair,
    the same object while it is kept: the last ``size`` pairs, least recently used
    dropped. The owner of the volumes' lifetime holds one (a Viewer, a scoring loop) and
    passes its grids to the render functions as ``occ``. Only immutable concrete volumes
    are kept, by their array (a weak reference: no volume is kept alive, and a reused
    ``id`` never returns another array's grid); a numpy volume (mutable) or a traced one
    gives None, and the render function then builds the grid itself.
    """

    def __init__(self, cfg: RenderConfig = RenderConfig(), size: int = SPACE_CACHE):
        if not (isinstance(size, int) and size >= 1):
            raise ValueError(f"size must be a positive integer, got {size!r}")
        self.cfg, self.size = cfg, size
        self._build = make_space_grid_fn(cfg)
        self._entries: collections.OrderedDict = collections.OrderedDict()

    def __call__(self, volume: Volume, threshold):
        data = volume.data
        if not self.cfg.skip_empty or not isinstance(data, jax.Array) or any(
                isinstance(x, jax.core.Tracer) for x in (data, threshold)):
            return None
        key = (id(data), float(threshold), volume.code_scale)
        hit = self._entries.get(key)
        if hit is not None and hit[0]() is data:  # the same array, still alive
            self._entries.move_to_end(key)
            return hit[1]
        grid = self._build(volume, key[1])
        self._entries[key] = (weakref.ref(data), grid)
        while len(self._entries) > self.size:
            self._entries.popitem(last=False)
        return grid

    def __len__(self) -> int:
        return len(self._entries)
