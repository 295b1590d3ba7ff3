"""The learned ray embedding's network (:class:`MetricNet`, trained by
:mod:`pixorjax.train.metric`): a standardized probe descriptor (:func:`rgb_features` under
fixed probe TFs) -> an MLP, plus a linear path with ``skip`` -> the latent; with a decoder
objective also a TF-conditioned decoder (:class:`TFDecoder`).

Models layer: flax NNX, the renderer's contributions below it.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from pixorjax.core.buckets import geometric
from pixorjax.core.tf import TransferFunction, bin_mean_alpha
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.samples import ForegroundSamples, contributions_under

ACTIVATIONS = {"relu": jax.nn.relu, "gelu": jax.nn.gelu}


@dataclasses.dataclass(frozen=True)
class MetricNetConfig:
    """The architecture of a :class:`MetricNet`.

    Attributes:
      latent: int, embedding width (the paper's latent is 64).
      widths: tuple of int, hidden widths of the MLP.
      activation: str, "relu" or "gelu".
      skip: bool, add a linear path started at the descriptor's first ``latent`` principal
        components, and start the MLP's last layer at zero.
      probe_tfs: int, fixed random TFs of the input descriptor.
      decoder_widths: tuple of int, hidden widths of the TF-conditioned decoder.
      tf_code_bins: int, opacity bins per group of the decoder's TF code.
    """

    latent: int = 64
    widths: tuple[int, ...] = (256, 256, 256)
    activation: str = "gelu"
    skip: bool = True
    probe_tfs: int = 16
    decoder_widths: tuple[int, ...] = (128, 128)
    tf_code_bins: int = 16

    def __post_init__(self):
        for name in ("widths", "decoder_widths"):
            object.__setattr__(self, name, tuple(int(w) for w in getattr(self, name)))
            if not getattr(self, name) or min(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("latent", "probe_tfs", "tf_code_bins"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {tuple(ACTIVATIONS)}, got "
                             f"{self.activation!r}")


def rgb_features(values, tfs, cfg: RenderConfig | None = None) -> np.ndarray:
    """The weighted contributions of each ray under each TF (:mod:`pixorjax.train.metric`),
    float32 [R, len(tfs) * (m + 1)]: squared distances are the mean over the TFs of the
    expected squared RGB difference under random colours."""
    out = np.array(contributions_under(values, tfs, cfg))  # [R, T, m + 1], writable
    scale = 1.0 / math.sqrt(len(tfs))
    out[..., :-1] *= 0.5 * scale
    out[..., -1] = math.sqrt(0.75) * scale * (1.0 - out[..., -1])
    return out.reshape(out.shape[0], -1)


def tf_code(tf: TransferFunction, bins: int):
    """float32, what the TF-conditioned decoder reads of a TF: each group's mean opacity in
    ``bins`` equal value bins, [m * bins] (colours need no code: Eq. 2 recolours)."""
    return bin_mean_alpha(tf, bins)


def _mlp(sizes, rngs: nnx.Rngs, zero_last: bool = False) -> nnx.List:
    layers = [nnx.Linear(a, b, rngs=rngs) for a, b in zip(sizes[:-1], sizes[1:], strict=True)]
    if zero_last:
        layers[-1].kernel.set_value(jnp.zeros_like(layers[-1].kernel.get_value()))
    return nnx.List(layers)


def _run(layers, h, act):
    for i, layer in enumerate(layers):
        h = layer(h)
        if i < len(layers) - 1:
            h = act(h)
    return h


class TFDecoder(nnx.Module):
    """The TF-conditioned decoder: (latent [..., latent], TF code [..., C]) -> the ray's
    weighted Eq. 2 contributions and opacity under that TF, float32 [..., m + 1] (the
    layout of :func:`rgb_features` for one TF)."""

    def __init__(self, cfg: MetricNetConfig, code_dims: int, outputs: int, *,
                 rngs: nnx.Rngs):
        self.act = ACTIVATIONS[cfg.activation]
        self.layers = _mlp((cfg.latent + code_dims, *cfg.decoder_widths, outputs), rngs)

    def __call__(self, z, code):
        """float32 [B, T, m + 1] of latents ``z`` [B, latent] and TF codes ``code`` [T, C].
        The first layer is applied to each part apart and the two summed, which is the
        layer on their concatenation without forming the [B, T, latent + C] array."""
        first, rest = self.layers[0], self.layers[1:]
        k = first.kernel[...]
        n = z.shape[-1]
        h = (z @ k[:n])[:, None, :] + (code @ k[n:])[None, :, :] + first.bias[...]
        return _run(rest, self.act(h), self.act) if len(rest) else h


class MetricNet(nnx.Module):
    """The learned embedding: standardized probe descriptor -> MLP (plus a linear path with
    ``cfg.skip``) -> latent; with ``decoder``, also a :class:`TFDecoder`.

    Attributes (besides the layers): ``cfg`` (MetricNetConfig), ``probe`` (the fixed probe
    TFs, stacked), ``mean`` and ``std`` (the descriptor's standardization), all
    non-trainable.
    """

    def __init__(self, cfg: MetricNetConfig, probe: TransferFunction, mean, std, *,
                 decoder: bool = False, rngs: nnx.Rngs):
        self.cfg = cfg
        self.probe = nnx.Variable(jax.tree.map(jnp.asarray, probe))
        self.mean = nnx.Variable(jnp.asarray(mean, jnp.float32))
        self.std = nnx.Variable(jnp.asarray(std, jnp.float32))
        dims = int(self.mean.shape[-1])
        self.act = ACTIVATIONS[cfg.activation]
        self.layers = _mlp((dims, *cfg.widths, cfg.latent), rngs, zero_last=cfg.skip)
        self.linear = nnx.Linear(dims, cfg.latent, rngs=rngs) if cfg.skip else None
        m = int(probe.colors.shape[-2])
        self.decoder = TFDecoder(cfg, m * cfg.tf_code_bins, m + 1, rngs=rngs) \
            if decoder else None

    def __call__(self, descriptor):
        """float32 latent [..., latent] of float32 descriptors [..., D]."""
        h = (descriptor - self.mean[...]) / self.std[...]
        z = _run(self.layers, h, self.act)
        return z + self.linear(h) if self.linear is not None else z

    def decode(self, z, code):
        """float32, the decoder's weighted contributions of latents ``z`` [B, latent] under
        the TFs of codes ``code`` [T, C], [B, T, m + 1]."""
        return self.decoder(z, code)

    def init_linear(self, descriptor: np.ndarray) -> None:
        """Start the linear path at the principal axes of ``descriptor`` [N, D] (unscaled:
        latent distances are then the descriptor's distances in that subspace)."""
        x = descriptor - descriptor.mean(0)
        _, _, vt = np.linalg.svd(x, full_matrices=False)
        w = np.zeros((x.shape[1], self.cfg.latent), np.float32)
        d = min(self.cfg.latent, vt.shape[0])
        w[:, :d] = np.asarray(self.std[...])[:, None] * vt[:d].T
        self.linear.kernel.set_value(jnp.asarray(w))
        self.linear.bias.set_value(jnp.zeros(self.cfg.latent, jnp.float32))

    def probe_tfs(self) -> list[TransferFunction]:
        """The fixed probe TFs of the descriptor."""
        p = self.probe.get_value()
        return [jax.tree.map(lambda x, i=i: x[i], p) for i in range(self.cfg.probe_tfs)]

    def descriptor(self, values, rcfg: RenderConfig | None = None) -> np.ndarray:
        """float32, the network's input for rays' samples ``values`` [R, L], [R, D]."""
        return rgb_features(values, self.probe_tfs(), rcfg)

    def embed(self, fg: ForegroundSamples, rcfg: RenderConfig | None = None) -> np.ndarray:
        """float32, the latent of every foreground ray, [F, latent]."""
        desc = self.descriptor(fg.values, rcfg)
        f = desc.shape[0]  # rows padded to a bucket: a new view reuses the compilation
        desc = np.pad(desc, ((0, geometric(f) - f), (0, 0)))
        return np.asarray(_apply(self, jnp.asarray(desc)))[:f]


@nnx.jit
def _apply(model: MetricNet, desc):
    return model(desc)
