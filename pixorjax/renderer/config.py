"""The exact renderer's static settings (:class:`RenderConfig`) and the ways to skip empty
space (:data:`SPACE_SKIPPING`).
"""

from __future__ import annotations

import dataclasses

from pixorjax.core import space as S
from pixorjax.core.dvr import MarchConfig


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

    @property
    def march(self) -> MarchConfig:
        """The marcher's settings (:func:`pixorjax.core.dvr.march`)."""
        return MarchConfig(block=self.block, early_stop=self.early_stop,
                           differentiable=self.differentiable, step=self.step)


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
