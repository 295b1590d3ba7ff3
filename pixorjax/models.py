"""PixOrNet + OpNet neural networks in flax NNX (paper Sec. 3.2-3.4, Fig. 1).

PixOrNet encodes a *ray pattern* (the colour-group id of each of the n samples along a
ray, 0 meaning "no sample") into a latent vector; OpNet decodes that latent together with
the samples' alpha values into the alpha contribution of each of the m colour groups plus
1 - alpha_acc of the ray.

PixOrNet (per sample i = 0..n-1):

    x_i = concat(Embed(c_i), PE(i))                      # [embed + pos_features]
    h_i = AM_k(... ReLU(AM_1(x_i)) ...)                  # per-sample affine maps
    latent = sigmoid(max_i h_i)                          # [widths[-1]]

Design choices:

* Positional encoding: a *fixed* (non-learned) sinusoidal encoding of the sample index of
  size ``pos_features`` (Transformer style: the first ceil(d/2) features are
  ``sin(i * w_k)``, the remaining floor(d/2) are ``cos(i * w_k)``, with
  ``w_k = 10000 ** (-k / ceil(d/2))``). It is concatenated to the group embedding; it
  holds no parameters and is recomputed (and constant-folded under jit) in ``__call__``.
* Padding: id-0 ("no sample") entries are ordinary tokens (embedding row 0) and stay in
  the max-pool, as the paper pads patterns with 0 and feeds them through the network;
  no masking is applied.
* The last affine layer has no ReLU: its output is max-pooled over the sample axis and
  then passed through the final sigmoid, so the latent lies in (0, 1).

Arrays are documented as "dtype, meaning, [shape]"; leading batch dimensions ``...``
broadcast. This module imports nothing from the rest of ``pixorjax``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import nnx

__all__ = [
    "ModelConfig",
    "OpNet",
    "PixOrNet",
    "PixOrOpNet",
    "create_model",
    "param_count",
    "sinusoidal_encoding",
]


def _is_pos_int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool) and x > 0


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Hyper-parameters of PixOrNet + OpNet.

    Attributes:
        groups: number of colour groups m (pattern ids are 0..m, 0 = no sample).
        samples: number of samples per ray n (pattern / alpha length).
        embed: size of each group-embedding vector (paper: 8).
        pos_features: size of the sinusoidal positional encoding concatenated per sample.
        widths: output widths of PixOrNet's per-sample affine-mapping layers; the last one
            is the latent size L (paper: 64).
        opnet_widths: widths of OpNet's hidden fully connected layers.
    """

    groups: int
    samples: int
    embed: int = 8
    pos_features: int = 8
    widths: tuple[int, ...] = (32, 32, 64)
    opnet_widths: tuple[int, ...] = (128, 128, 128)

    def __post_init__(self) -> None:
        for name in ("groups", "samples", "embed", "pos_features"):
            value = getattr(self, name)
            if not _is_pos_int(value):
                raise ValueError(f"ModelConfig.{name} must be a positive int, got {value!r}")
        for name in ("widths", "opnet_widths"):
            value = getattr(self, name)
            if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
                raise ValueError(
                    f"ModelConfig.{name} must be a non-empty sequence of positive ints, "
                    f"got {value!r}"
                )
            value = tuple(value)
            if not value or not all(_is_pos_int(w) for w in value):
                raise ValueError(
                    f"ModelConfig.{name} must be a non-empty sequence of positive ints, "
                    f"got {value!r}"
                )
            object.__setattr__(self, name, value)

    @property
    def latent(self) -> int:
        """Latent size L = widths[-1]."""
        return self.widths[-1]


def sinusoidal_encoding(n: int, d: int) -> jax.Array:
    """Fixed sinusoidal positional encoding.

    Args:
        n: number of positions (samples per ray).
        d: number of features.

    Returns:
        float32, encoding of sample index i, [n, d]: ``sin(i * w_k)`` for k < ceil(d/2),
        then ``cos(i * w_k)`` for k < floor(d/2), ``w_k = 10000 ** (-k / ceil(d/2))``.
    """
    half = (d + 1) // 2
    pos = jnp.arange(n, dtype=jnp.float32)[:, None]
    freq = 10000.0 ** (-jnp.arange(half, dtype=jnp.float32) / half)
    ang = pos * freq[None, :]
    return jnp.concatenate([jnp.sin(ang), jnp.cos(ang[:, : d // 2])], axis=-1)


class PixOrNet(nnx.Module):
    """Ray-pattern encoder (paper Sec. 3.2).

    Embedding (m + 1 entries of size ``embed``) + fixed sinusoidal positional encoding,
    ``len(widths)`` per-sample affine maps (ReLU between), max-pool over samples, sigmoid.
    """

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.embed = nnx.Embed(cfg.groups + 1, cfg.embed, rngs=rngs)
        sizes = (cfg.embed + cfg.pos_features, *cfg.widths)
        self.layers = nnx.List(
            [nnx.Linear(a, b, rngs=rngs) for a, b in zip(sizes[:-1], sizes[1:], strict=True)]
        )

    def __call__(self, pattern: jax.Array) -> jax.Array:
        """Encode ray patterns.

        Args:
            pattern: int32, colour-group id per sample (0 = no sample, 1..m), [..., n].

        Returns:
            float32, latent ray encoding in (0, 1), [..., widths[-1]].
        """
        cfg = self.cfg
        pattern = jnp.asarray(pattern)
        if pattern.ndim < 1 or pattern.shape[-1] != cfg.samples:
            raise ValueError(
                f"pattern must have shape [..., {cfg.samples}], got {pattern.shape}"
            )
        x = self.embed(pattern.astype(jnp.int32)).astype(jnp.float32)  # [..., n, embed]
        pe = sinusoidal_encoding(cfg.samples, cfg.pos_features)  # [n, P]
        pe = jnp.broadcast_to(pe, (*x.shape[:-1], cfg.pos_features))
        h = jnp.concatenate([x, pe], axis=-1)  # [..., n, embed + P]
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            h = layer(h)
            if i < last:
                h = jax.nn.relu(h)
        return jax.nn.sigmoid(jnp.max(h, axis=-2))  # max-pool over samples


class OpNet(nnx.Module):
    """Opacity decoder (paper Sec. 3.3).

    concat(alphas, latent) -> ``len(opnet_widths)`` hidden Linear + ReLU -> Linear to
    m + 1 outputs -> sigmoid.
    """

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        sizes = (cfg.samples + cfg.latent, *cfg.opnet_widths)
        self.hidden = nnx.List(
            [nnx.Linear(a, b, rngs=rngs) for a, b in zip(sizes[:-1], sizes[1:], strict=True)]
        )
        self.out = nnx.Linear(sizes[-1], cfg.groups + 1, rngs=rngs)

    def __call__(self, alphas: jax.Array, latent: jax.Array) -> jax.Array:
        """Predict per-group alpha contributions.

        Args:
            alphas: float32, alpha value of each sample along the ray, [..., n].
            latent: float32, PixOrNet ray encoding, [..., L].

        Returns:
            float32, alpha contribution of groups 1..m then 1 - alpha_acc, all in (0, 1),
            [..., m + 1].
        """
        cfg = self.cfg
        alphas = jnp.asarray(alphas, jnp.float32)
        latent = jnp.asarray(latent, jnp.float32)
        if alphas.ndim < 1 or alphas.shape[-1] != cfg.samples:
            raise ValueError(f"alphas must have shape [..., {cfg.samples}], got {alphas.shape}")
        if latent.ndim < 1 or latent.shape[-1] != cfg.latent:
            raise ValueError(f"latent must have shape [..., {cfg.latent}], got {latent.shape}")
        batch = jnp.broadcast_shapes(alphas.shape[:-1], latent.shape[:-1])
        h = jnp.concatenate(
            [
                jnp.broadcast_to(alphas, (*batch, cfg.samples)),
                jnp.broadcast_to(latent, (*batch, cfg.latent)),
            ],
            axis=-1,
        )
        for layer in self.hidden:
            h = jax.nn.relu(layer(h))
        return jax.nn.sigmoid(self.out(h))


class PixOrOpNet(nnx.Module):
    """PixOrNet + OpNet renderer (paper Sec. 3.4)."""

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.pixornet = PixOrNet(cfg, rngs=rngs)
        self.opnet = OpNet(cfg, rngs=rngs)

    def encode(self, pattern: jax.Array) -> jax.Array:
        """Latent encoding of ray patterns.

        Args:
            pattern: int32, colour-group id per sample (0 = no sample), [..., n].

        Returns:
            float32, latent ray encoding in (0, 1), [..., L].
        """
        return self.pixornet(pattern)

    def __call__(self, pattern: jax.Array, alphas: jax.Array) -> jax.Array:
        """Predict per-group alpha contributions of rays.

        Args:
            pattern: int32, colour-group id per sample (0 = no sample), [..., n].
            alphas: float32, alpha value of each sample, [..., n].

        Returns:
            float32, alpha contributions of groups 1..m then 1 - alpha_acc, [..., m + 1].
        """
        return self.opnet(alphas, self.pixornet(pattern))


def create_model(cfg: ModelConfig, key: jax.Array) -> PixOrOpNet:
    """Build a PixOrOpNet with parameters initialised from ``key`` (a PRNG key)."""
    return PixOrOpNet(cfg, rngs=nnx.Rngs(params=key))


def param_count(model: nnx.Module) -> int:
    """Total number of scalar entries in the model's ``nnx.Param`` variables."""
    state = nnx.state(model, nnx.Param)
    return int(sum(x.size for x in jax.tree_util.tree_leaves(state)))
