"""The super-resolution network (paper Sec. 3.5.3; in the spirit of EnhanceNet, the
paper's ref. [23]): :class:`SRNet` maps a partial image (:mod:`pixorjax.renderer.partial`)
to the full-resolution image, as the bicubic upsampling of its input (:func:`upsample`,
aligned with the pattern) plus a learned residual. Flax NNX; :func:`make_sr_fn` jits its
inference once per model.

Arrays are "dtype, meaning, [shape]"; images are premultiplied RGBA float32, [H, W, 4].
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from pixorjax.renderer.partial import is_int

AUX_INPUTS = ("groups", "depth", "mask")


@dataclasses.dataclass(frozen=True)
class SRConfig:
    """Hyper-parameters of the super-resolution network.

    EnhanceNet uses 10 residual blocks of 64 channels on photographs; DVR images of one
    scene are far more regular (smooth shading, large empty background). The default,
    2 blocks of 16 channels (22k parameters at scale 2 with the auxiliary inputs), is
    the size sweep's choice (``experiments/sr_size_sweep.py``, README): the fewest FLOPs
    within 0.2 dB of the best of 9 widths x depths on two scenes, at a fifth of the
    FLOPs of 4 blocks of 32 channels, which on the CPU took longer than the full-res DVR.

    Attributes:
      scale: upscaling factor s (integer >= 2); powers of two upsample in factor-2
        sub-pixel stages, other factors in one stage.
      channels: image channels in and out (4: premultiplied RGBA).
      width: feature channels.
      blocks: residual blocks (conv-ReLU-conv + skip) at the low resolution (>= 0).
      aux: auxiliary inputs the partial render has for free, in this order (names of
        :data:`AUX_INPUTS`; :func:`pixorjax.renderer.partial.view_aux` makes them):
        "groups", the fraction of each pattern ray's samples in each colour group (Eq. 4's
        counts over n); "depth", its first sample's index over n; "mask", the full-res
        foreground mask (space-to-depth into s^2 low-res channels; the output is
        multiplied by it, so empty pixels are exactly 0).
      groups: colour groups m of the scene (needed with "groups").
    """

    scale: int = 2
    channels: int = 4
    width: int = 16
    blocks: int = 2
    aux: tuple[str, ...] = ()
    groups: int = 0

    def __post_init__(self):
        if not is_int(self.scale) or self.scale < 2:
            raise ValueError(f"SRConfig.scale must be an integer >= 2, got {self.scale!r}")
        for name in ("channels", "width"):
            v = getattr(self, name)
            if not is_int(v) or v < 1:
                raise ValueError(f"SRConfig.{name} must be a positive integer, got {v!r}")
        if not is_int(self.blocks) or self.blocks < 0:
            raise ValueError(f"SRConfig.blocks must be an integer >= 0, got {self.blocks!r}")
        object.__setattr__(self, "aux", tuple(self.aux))  # (a list from a config.json)
        bad = [a for a in self.aux if a not in AUX_INPUTS]
        if bad or len(set(self.aux)) != len(self.aux):
            raise ValueError(f"SRConfig.aux must be distinct names of {AUX_INPUTS}, "
                             f"got {self.aux!r}")
        if not is_int(self.groups) or self.groups < ("groups" in self.aux):
            raise ValueError("SRConfig.groups must be the scene's colour groups (>= 1) with "
                             f"the 'groups' input, got {self.groups!r}")

    def aux_width(self, name: str) -> int:
        """Low-res channels of one auxiliary input."""
        return {"groups": self.groups, "depth": 1, "mask": self.scale ** 2}[name]

    @property
    def in_channels(self) -> int:
        """Channels of the network's input: the image's and every auxiliary input's."""
        return self.channels + sum(self.aux_width(a) for a in self.aux)

    @property
    def stages(self) -> tuple[int, ...]:
        """Factors of the sub-pixel upsampling stages (their product is ``scale``)."""
        s = self.scale
        if s & (s - 1) == 0:
            return (2,) * (s.bit_length() - 1)
        return (s,)


def upsample(x, scale: int):
    """Bicubic upsampling (Keys) aligned with the sampling pattern: low-res pixel (i, j)
    lands on full-res pixel (i s + s // 2, j s + s // 2), so the result equals ``x`` there.

    Args:
      x: float32, images, [B, h, w, C].
      scale: s.

    Returns:
      float32, [B, h s, w s, C] (not clipped).
    """
    b, h, w, c = x.shape
    t = scale // 2 + 0.5 - scale / 2  # pattern pixel centre minus the block centre
    return jax.image.scale_and_translate(
        x, (b, h * scale, w * scale, c), (1, 2), jnp.full((2,), scale, jnp.float32),
        jnp.full((2,), t, jnp.float32), method="cubic", antialias=False)


def space_to_depth(x, factor: int):
    """The inverse of :func:`depth_to_space`: [..., h f, w f, C] -> [..., h, w, f f C]
    (numpy or jax arrays)."""
    *lead, hf, wf, c = x.shape
    h, w = hf // factor, wf // factor
    x = x.reshape(*lead, h, factor, w, factor, c)
    x = x.transpose(*range(len(lead)), len(lead), len(lead) + 2, len(lead) + 1,
                    len(lead) + 3, len(lead) + 4)
    return x.reshape(*lead, h, w, factor * factor * c)


def sr_input(low, aux, cfg: SRConfig) -> np.ndarray:
    """float32, the network's input: the partial image and ``cfg.aux``'s channels,
    [..., h, w, cfg.in_channels].

    Args:
      low: float32, partial images, [..., h, w, channels].
      aux: None without auxiliary inputs, else {name: float32 full-res map [..., h s,
        w s, c]} holding every name of ``cfg.aux`` (:func:`pixorjax.renderer.partial.view_aux`).
    """
    low = np.asarray(low, np.float32)
    if not cfg.aux:
        if aux:
            raise ValueError("this super-resolution network was trained without auxiliary "
                             f"inputs; got {sorted(aux)}")
        return low
    missing = [a for a in cfg.aux if not aux or a not in aux]
    if missing:
        raise ValueError(f"this super-resolution network was trained with the auxiliary "
                         f"inputs {cfg.aux}; missing: {missing} (make them with "
                         "pixorjax.renderer.partial.view_aux)")
    s, o = cfg.scale, cfg.scale // 2
    parts = [low]
    for a in cfg.aux:
        full = np.asarray(aux[a], np.float32)
        want = (low.shape[-3] * s, low.shape[-2] * s, 1 if a == "mask" else cfg.aux_width(a))
        if full.shape[-3:] != want:
            raise ValueError(f"auxiliary input {a!r} has shape {full.shape}; expected "
                             f"[..., {want[0]}, {want[1]}, {want[2]}]")
        part = space_to_depth(full, s) if a == "mask" else full[..., o::s, o::s, :]
        parts.append(np.broadcast_to(part, (*low.shape[:-1], part.shape[-1])))
    return np.concatenate(parts, axis=-1)


def depth_to_space(x, factor: int):
    """Sub-pixel shuffle: float32 [B, h, w, f f C] -> [B, h f, w f, C]."""
    b, h, w, c = x.shape
    c_out = c // (factor * factor)
    x = x.reshape(b, h, w, factor, factor, c_out).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, h * factor, w * factor, c_out)


class SRNet(nnx.Module):
    """EnhanceNet-style super-resolution network.

    ``head`` conv -> ``blocks`` x (conv-ReLU-conv + skip) -> per stage (conv to
    width f^2, depth-to-space, ReLU) -> ``tail`` conv, added to the bicubic upsampling of
    the input (global skip). The tail starts at zero, so an untrained network is the
    bicubic upsampling.
    """

    def __init__(self, cfg: SRConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        conv = functools.partial(nnx.Conv, kernel_size=(3, 3), padding="SAME", rngs=rngs)
        w = cfg.width
        self.head = conv(cfg.in_channels, w)
        self.blocks = nnx.List([nnx.List([conv(w, w), conv(w, w)]) for _ in range(cfg.blocks)])
        self.ups = nnx.List([conv(w, w * f * f) for f in cfg.stages])
        self.tail = conv(w, cfg.channels, kernel_init=nnx.initializers.zeros_init())

    def __call__(self, x):
        """float32, network inputs [B, h, w, in_channels] (:func:`sr_input`) -> float32,
        full-res images [B, h s, w s, channels]."""
        cfg = self.cfg
        h = self.head(x)
        y = h
        for c1, c2 in self.blocks:
            y = y + c2(nnx.relu(c1(y)))
        y = y + h
        for f, up in zip(cfg.stages, self.ups, strict=True):
            y = nnx.relu(depth_to_space(up(y), f))
        out = upsample(x[..., :cfg.channels], cfg.scale) + self.tail(y)
        if "mask" in cfg.aux:  # the known background is exactly empty
            at = cfg.channels + sum(cfg.aux_width(a) for a in cfg.aux[:cfg.aux.index("mask")])
            out = out * depth_to_space(x[..., at:at + cfg.scale ** 2], cfg.scale)
        return out


def create_sr(cfg: SRConfig, key: jax.Array) -> SRNet:
    """An initialised :class:`SRNet` (``key``: a ``jax.random.key``)."""
    return SRNet(cfg, rngs=nnx.Rngs(params=key))


def conv_flops(cfg: SRConfig, h: int, w: int) -> int:
    """Floating-point operations of the convolutions of one :class:`SRNet` call on an
    ``h`` x ``w`` partial image (2 per multiply-add of each 3x3 kernel tap, biases
    left out): what sets its inference time on a CPU, where they are nearly all of it."""
    taps = 2 * 9
    c, wd, px = cfg.in_channels, cfg.width, h * w
    flops = taps * c * wd * px + cfg.blocks * 2 * taps * wd * wd * px  # head, blocks
    for f in cfg.stages:  # each stage's conv runs at the resolution before its shuffle
        flops += taps * wd * wd * f * f * px
        px *= f * f
    return int(flops + taps * wd * cfg.channels * px)  # the tail, at full resolution


def make_sr_fn(model):
    """SR inference, jitted once per model: ``fn(x, aux=None) -> float32 [..., h s, w s,
    C]`` for partial images ``x`` float32 [h, w, C] or [B, h, w, C], clipped to [0, 1];
    ``aux``: the full-res maps of the model's auxiliary inputs (:func:`sr_input`;
    ValueError when the model needs them and they are missing, or the other way round)."""
    graphdef, state = nnx.split(model)
    cfg = model.cfg

    @jax.jit
    def fn(state, x):
        return jnp.clip(nnx.merge(graphdef, state)(x), 0.0, 1.0)

    def call(x, aux=None):
        x = jnp.asarray(sr_input(x, aux, cfg)) if cfg.aux or aux else jnp.asarray(
            x, jnp.float32)
        return fn(state, x[None])[0] if x.ndim == 3 else fn(state, x)

    return call
