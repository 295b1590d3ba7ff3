"""PixOrNet+OpNet as the renderer (paper Sec. 3.4): every foreground ray goes
through the network (:func:`make_network_render_fn`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from pixorjax.core.dvr import recolor
from pixorjax.core.tf import TransferFunction, classify, group_ids, refine_edges
from pixorjax.renderer.exact import map_chunks
from pixorjax.renderer.samples import ForegroundSamples


def make_network_render_fn(model, *, chunk: int = 8192, step: float = 1.0):
    """PixOrNet+OpNet as the renderer (paper Sec. 3.4): every foreground ray goes
    through the network. A plain ``jax.jit`` function of the model's weights (closed
    over): ``fn(fg: ForegroundSamples, tf) -> float32 premultiplied RGBA [R, 4]``.

    The samples' group ids form the pattern and their TF opacities the alphas; the
    predicted group contributions are recoloured with the TF's colours (Eq. 2) and the
    predicted 1 - alpha_acc gives the pixel's alpha. ``fg`` must be aligned the way the
    model was trained (``foreground(samples, edges, shift=align == "first")``). A model
    of value-aware patterns (``refine`` s: its groups are the TF's split in s parts)
    reads the refined ids, and its refined contributions are summed per colour group.
    ``step`` (static, voxels): the sample spacing, to which the TF's opacities are
    corrected (:func:`pixorjax.core.tf.opacity_correction`). Rays of more samples than
    the model's n, or a TF whose groups do not divide the model's, are refused
    (ValueError) when the function is traced for them.
    """
    graphdef, state = nnx.split(model)
    m, n = model.cfg.groups, model.cfg.samples

    def fn(fg: ForegroundSamples, tf: TransferFunction):
        if fg.values.shape[-1] > n:  # static shapes: checked at trace time
            raise ValueError(f"rays hold {fg.values.shape[-1]} samples but the model was "
                             f"trained for n = {n}: other step or scene?")
        refine = refine_factor(model, tf.num_groups)
        net = nnx.merge(graphdef, state)
        ids, alpha = classify(fg.values, tf, step)  # PAD: id 0, alpha 0
        if refine > 1:
            ids = group_ids(fg.values, refine_edges(tf.edges, refine))
        pred = map_chunks(lambda xs: net(*xs), (ids, alpha), chunk, (0, 0.0))
        contrib = pred[:, :m].reshape(-1, m // refine, refine).sum(-1)
        rgb = recolor(contrib, tf.colors)
        rgba = jnp.concatenate([rgb, 1.0 - pred[:, m:]], axis=-1)
        return jnp.zeros((fg.num_rays, 4), jnp.float32).at[fg.index].set(rgba)

    return jax.jit(fn)


def refine_factor(model, groups: int) -> int:
    """How many model groups split each of ``groups`` colour groups (1: the paper's
    patterns); raises ValueError unless the model's groups are a multiple of it."""
    mg = model.cfg.groups
    if groups < 1 or mg % groups:
        raise ValueError(f"the TF has {groups} groups, the model {mg} (not a multiple)")
    return mg // groups
