"""A 1-D device mesh and the two placements every multi-device path here uses: a pytree
replicated on every device, or rows (the leading axis) split over the devices.

Jit boundary helpers: a jitted function called on arrays placed so computes where they
lie (XLA's partitioner inserts the collectives), so the single-device code runs
unchanged on a mesh.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

AXIS = "d"  # the mesh axis every multi-device function here shards over


def device_mesh(devices=None, axis: str = AXIS) -> Mesh:
    """A 1-D mesh over ``devices`` (default every device of every process), one axis
    named ``axis``."""
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("devices: give at least one device")
    return Mesh(np.array(devices), (axis,))


def mesh_size(mesh: Mesh) -> int:
    """Devices of a mesh made by :func:`device_mesh`; ValueError for any other mesh."""
    if mesh.axis_names != (AXIS,):
        raise ValueError(f"mesh must be 1-D with axis {AXIS!r} (device_mesh()), got axes "
                         f"{mesh.axis_names}")
    return int(mesh.devices.size)


def replicate(tree, mesh: Mesh):
    """``tree`` with every array leaf on every device of ``mesh``."""
    mesh_size(mesh)
    return jax.device_put(tree, NamedSharding(mesh, P()))


def shard_rows(x, mesh: Mesh):
    """``x`` split along its leading axis over ``mesh`` (equal parts, in device order);
    replicated instead when the devices do not divide its length."""
    d = mesh_size(mesh)
    spec = P(AXIS) if x.shape[0] % d == 0 else P()
    return jax.device_put(x, NamedSharding(mesh, spec))
