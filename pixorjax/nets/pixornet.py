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
* Evaluation (exact, not an approximation): a sample's input depends on its
  (group id, index) only, so the per-sample layers run once on the (m + 1) x n grid of
  all such pairs (:meth:`PixOrNet.table`) and each ray takes its entries in the
  max-pool. The cost grows not with batch x n x width^2 but with batch x n x L
  (lookups); on the 2-core CPU a training step of the default scene is about 10x
  faster than with the literal per-sample layers (one timing, no script;
  ``experiments/train_sweep.py`` reports the step rate of every run). Inputs may be
  cut after their last non-zero column (k <= n); the missing tail counts as id-0
  samples with alpha 0, which gives the same outputs.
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
    "sinusoidal_encoding",
]


def _is_pos_int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool) and x > 0


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Hyper-parameters of PixOrNet + OpNet.

    Default widths, by measurement (``experiments/train_sweep.py widths``,
    results/train_widths.json): five sizes from 12k to 685k parameters, 3 minutes of
    training each on the default scene. Quality rose with size up to PixOrNet 64-64-64 /
    OpNet 256-256-256 (208k parameters; validation MSE 3.0e-4 against 3.8e-4 for the
    paper's 32-32-64 / 128-128-128) and fell for the next size up (685k parameters,
    2.2x fewer steps per second), so that is the smallest size at the plateau of what
    this CPU trains in minutes. The latent stays 64 (the paper's).

    Attributes:
        groups: number of colour groups m (pattern ids are 0..m, 0 = no sample).
        samples: number of samples per ray n (pattern / alpha length).
        embed: size of each group-embedding vector (paper: 8).
        pos_features: size of the sinusoidal positional encoding concatenated per sample.
        widths: output widths of PixOrNet's per-sample affine-mapping layers; the last one
            is the latent size L (paper: 32, 32, 64).
        opnet_widths: widths of OpNet's hidden fully connected layers (paper: 128 x 3).
    """

    groups: int
    samples: int
    embed: int = 8
    pos_features: int = 8
    widths: tuple[int, ...] = (64, 64, 64)
    opnet_widths: tuple[int, ...] = (256, 256, 256)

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
            pattern: int32, colour-group id per sample (0 = no sample, 1..m; other values
                are clipped into 0..m), [..., k] with k <= n: samples k..n-1 are "no
                sample", so a batch may be cut after its last non-zero column; the
                result is the same as for the zero-padded [..., n] pattern.

        Returns:
            float32, latent ray encoding in (0, 1), [..., widths[-1]].
        """
        cfg = self.cfg
        pattern = jnp.asarray(pattern)
        if pattern.ndim < 1 or not 1 <= pattern.shape[-1] <= cfg.samples:
            raise ValueError(
                f"pattern must have shape [..., k] with 1 <= k <= {cfg.samples}, "
                f"got {pattern.shape}"
            )
        n, k = cfg.samples, pattern.shape[-1]
        table = self.table()  # [m + 1, n, L]
        width = table.shape[-1]
        batch = pattern.shape[:-1]
        ids = jnp.clip(pattern.astype(jnp.int32), 0, cfg.groups).reshape(-1, k)  # [B, k]
        # Max-pool over samples in two passes. (1) Without gradient, a scan over the k
        # positions keeps each feature's running max and its position: every step gathers
        # from one position's small [m + 1, L] slice of the table, and no [B, k, L] array
        # is formed (4-5x faster than gather-then-argmax on the CPU; one timing, no script).
        # (2) The winning entries are gathered again, so gradients reach the table.
        by_pos = jnp.swapaxes(jax.lax.stop_gradient(table[:, :k]), 0, 1)  # [k, m + 1, L]

        def keep_max(carry, xs):
            best, arg = carry
            t_i, c_i, i = xs
            v = t_i[c_i]  # [B, L]
            up = v > best  # strict: the first maximum wins, as argmax
            return (jnp.where(up, v, best), jnp.where(up, i, arg)), None

        init = (jnp.full((ids.shape[0], width), -jnp.inf, jnp.float32),
                jnp.zeros((ids.shape[0], width), jnp.int32))
        (_, arg), _ = jax.lax.scan(keep_max, init, (by_pos, ids.T, jnp.arange(k)),
                                   unroll=min(k, 8))
        winner = jnp.take_along_axis(ids, arg, axis=-1)  # [B, L] group id at the winner
        pooled = table[winner, arg, jnp.arange(width)]  # [B, L], differentiable
        if k < n:  # the cut tail is all id 0: its max is one vector
            pooled = jnp.maximum(pooled, jnp.max(table[0, k:], axis=0))
        pooled = pooled.reshape(*batch, width)
        return jax.nn.sigmoid(pooled)

    def table(self) -> jax.Array:
        """float32, the per-sample layers' output for every (group id, sample index),
        [m + 1, n, L].

        The affine-mapping layers act on each sample alone, and a sample's input is a
        function of (its group id, its index) only, so PixOrNet is evaluated on this
        (m + 1) x n grid once per call and each ray gathers its n rows: the same network
        as applying the layers per sample, at a cost independent of the batch size.
        """
        cfg = self.cfg
        emb = self.embed.embedding[...].astype(jnp.float32)  # [m + 1, embed]
        pe = sinusoidal_encoding(cfg.samples, cfg.pos_features)  # [n, P]
        h = jnp.concatenate([
            jnp.broadcast_to(emb[:, None, :], (cfg.groups + 1, cfg.samples, cfg.embed)),
            jnp.broadcast_to(pe[None], (cfg.groups + 1, cfg.samples, cfg.pos_features)),
        ], axis=-1)
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            h = layer(h)
            if i < last:
                h = jax.nn.relu(h)
        return h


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
            alphas: float32, alpha value of each sample along the ray, [..., k] with
                k <= n; samples k..n-1 have alpha 0 (the same result as zero padding).
            latent: float32, PixOrNet ray encoding, [..., L].

        Returns:
            float32, alpha contribution of groups 1..m then 1 - alpha_acc, all in (0, 1),
            [..., m + 1].
        """
        cfg = self.cfg
        alphas = jnp.asarray(alphas, jnp.float32)
        latent = jnp.asarray(latent, jnp.float32)
        if alphas.ndim < 1 or not 1 <= alphas.shape[-1] <= cfg.samples:
            raise ValueError(f"alphas must have shape [..., k] with 1 <= k <= {cfg.samples}, "
                             f"got {alphas.shape}")
        if latent.ndim < 1 or latent.shape[-1] != cfg.latent:
            raise ValueError(f"latent must have shape [..., {cfg.latent}], got {latent.shape}")
        # First layer on concat(alphas zero-padded to n, latent), without building it:
        # the kernel's rows for the k given alphas and for the latent, summed.
        first, k = self.hidden[0], alphas.shape[-1]
        kernel = first.kernel[...]
        h = alphas @ kernel[:k] + latent @ kernel[cfg.samples:] + first.bias[...]
        h = jax.nn.relu(h)
        for layer in self.hidden[1:]:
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
            pattern: int32, colour-group id per sample (0 = no sample), [..., k], k <= n.

        Returns:
            float32, latent ray encoding in (0, 1), [..., L].
        """
        return self.pixornet(pattern)

    def __call__(self, pattern: jax.Array, alphas: jax.Array) -> jax.Array:
        """Predict per-group alpha contributions of rays.

        Args:
            pattern: int32, colour-group id per sample (0 = no sample), [..., k], k <= n
                (samples past k are "no sample" with alpha 0).
            alphas: float32, alpha value of each sample, [..., k].

        Returns:
            float32, alpha contributions of groups 1..m then 1 - alpha_acc, [..., m + 1].
        """
        return self.opnet(alphas, self.pixornet(pattern))


def create_model(cfg: ModelConfig, key: jax.Array) -> PixOrOpNet:
    """Build a PixOrOpNet with parameters initialised from ``key`` (a PRNG key)."""
    return PixOrOpNet(cfg, rngs=nnx.Rngs(params=key))
