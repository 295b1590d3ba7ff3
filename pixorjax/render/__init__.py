"""Rendering beyond one device (issue 17): the exact renderer with its rays sharded over
a mesh, or with the volume split into slabs across it (:mod:`pixorjax.render.sharded`)."""

from pixorjax.render.mesh import device_mesh, replicate, shard_rows
from pixorjax.render.sharded import (
    BrickedVolume,
    make_bricked_render_fn,
    make_sharded_contributions_fn,
    make_sharded_recomposite_fn,
    make_sharded_render_fn,
    make_sharded_sample_fn,
    shard_volume,
)

__all__ = ["BrickedVolume", "device_mesh", "make_bricked_render_fn",
           "make_sharded_contributions_fn", "make_sharded_recomposite_fn",
           "make_sharded_render_fn", "make_sharded_sample_fn",
           "replicate", "shard_rows", "shard_volume"]
