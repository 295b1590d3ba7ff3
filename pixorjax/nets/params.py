"""What every network of :mod:`pixorjax.nets` is counted by: its trainable parameters."""

from __future__ import annotations

import jax
import numpy as np
from flax import nnx


def param_count(model: nnx.Module) -> int:
    """int, the number of scalar entries in the ``nnx.Param`` variables of ``model`` (its
    trainable parameters: PixOrNet+OpNet, the metric net, the SR net; constants such as
    the metric net's probe TFs and standardization are not counted)."""
    return int(sum(np.size(x) for x in jax.tree.leaves(nnx.state(model, nnx.Param))))
