"""A ray embedding trained for clustering: a small network maps a cheap
descriptor of a ray to a latent whose Euclidean distances follow how different the two
rays' pixels are under random TFs.

Why this geometry (paper Sec. 3.5.1, Algorithm 1): a cluster member takes its
representative's RGB and keeps its own Eq. 4 alpha, so clustering errs in RGB only. With
colours uniform in [0, 1]^3 per group, the expected squared RGB difference of rays i and
j under one opacity TF is ``||c_i - c_j||^2 / 4 + 3 (a_i - a_j)^2 / 4`` (c: the m Eq. 2
contributions, a = sum c = 1 - transmittance). The ideal embedding is therefore the
*weighted contributions* ``[c / 2, sqrt(3) a / 2]`` concatenated over infinitely many
opacity TFs (divided by the root of their count): k-means on it, with the member nearest
each centroid as representative, minimizes the expected RGB error of Algorithm 1 over the
TF distribution. Probe-TF features estimate it with a few TFs; :func:`rgb_features`
computes it for any set.

:class:`MetricNet` learns it. Its input is the weighted contributions of the ray under
``probe_tfs`` fixed TFs (the probe features, standardized); its target, the *teacher*, is
the same under ``teacher_tfs`` TFs of both families (:data:`pixorjax.core.tf_families.TF_FAMILIES`),
computed on the foreground rays of ``views`` training views (never the evaluated one):

with the training objective ``objective`` (:mod:`pixorjax.train.objectives`): ``distill``
(the teacher's principal components), ``pairwise`` and ``stress`` (latent distances against
the teacher's; ``stress`` on a bank of ``bank_tfs`` TFs with near-neighbour batches),
``decoder`` (a TF-conditioned decoder, :class:`TFDecoder`, reconstructs the ray's
contributions under any TF from the latent) and ``stress+decoder``. With ``skip`` the
network is a linear map started at the descriptor's principal components (k-means on it is
then ``probe`` with PCA) plus an MLP whose last layer starts at zero, so training starts at
the probe metric and only has to improve on it.

Models layer: flax NNX and optax, the renderer's contributions below it.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from pixorjax.core.buckets import geometric
from pixorjax.core.camera import Camera, sphere_views
from pixorjax.core.dvr import PAD
from pixorjax.core.tf import Palette, TransferFunction, bin_mean_alpha
from pixorjax.core.tf_families import family_tf
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.samples import (
    ForegroundSamples,
    contributions_under,
    view_foreground,
)
from pixorjax.renderer.skipping import SpaceGrids
from pixorjax.train import loop
from pixorjax.train.objectives import DECODER_OBJECTIVES, OBJECTIVES
from pixorjax.train.optim import SINGLE, adam

ACTIVATIONS = {"relu": jax.nn.relu, "gelu": jax.nn.gelu}
SCHEDULES = ("constant", "cosine")
# MetricConfig fields added after the first saved runs, with the values those runs used
LEGACY = {"skip": False, "activation": "relu", "schedule": "constant"}


@dataclasses.dataclass(frozen=True)
class MetricConfig:
    """The metric embedding and its training.

    The defaults are the best of ``embedding_eval.py sweep --sweep objective`` (tooth,
    128x128; results/embedding/metric_sweep_objective_128.json): the log-ratio ``stress``
    on a bank of 512 random TFs, random pairs, a 16-TF descriptor, a skip path and three
    GELU layers of 256, 4000 steps (about 100 s on one core).

    Attributes:
      latent: embedding width (the paper's latent is 64).
      widths: hidden widths of the MLP (with ``distill``, the size sweep of
        results/embedding/metric_sweep_128.json found one layer of 64 best, 42.2 dB,
        against 40.1 for 256-256: the distilled net must stay near a linear map; with
        ``skip`` the linear map is built in and the MLP only corrects it).
      activation: "relu" or "gelu".
      skip: add a linear path started at the descriptor's first ``latent`` principal
        components, and start the MLP's last layer at zero (module docstring).
      probe_tfs: fixed random TFs of the input descriptor.
      teacher_tfs: TFs of the teacher embedding of ``distill`` and ``pairwise``;
        ``gaussian_fraction`` of them (and of the bank) of the narrow-peak family, the rest
        of ``random_tf``'s.
      gaussian_fraction: in [0, 1].
      objective: one of :data:`pixorjax.train.objectives.OBJECTIVES`.
      bank_tfs, step_tfs: the bank of TFs of ``stress`` and ``decoder``, and the TFs of it
        drawn for each step's target.
      neighbours: near neighbours of each anchor in a ``stress`` batch (0: random pairs).
      decoder_widths, tf_code_bins, decoder_weight, decoder_tfs: the TF-conditioned
        decoder's hidden widths, the opacity bins per group of its TF code, its term's
        weight in ``stress+decoder``, and how many of a step's TFs it decodes (its cost per
        step grows with batch x TFs).
      views, size, distance: training views over the sphere, image side, camera distance.
      batch, lr, schedule: Adam steps on batches of rays, the learning rate constant or
        decayed along a cosine over ``max_steps`` (after a 5% warm-up).
      max_steps, max_time_s: bounds of the run; ``patience`` validations (every
        ``val_every`` steps) without improvement stop it earlier.
      alpha_max: opacity bound of every TF drawn.
      seed: fixes the probe, teacher and bank TFs, the initialisation and the batches.
    """

    latent: int = 64
    widths: tuple[int, ...] = (256, 256, 256)
    activation: str = "gelu"
    skip: bool = True
    probe_tfs: int = 16
    teacher_tfs: int = 128
    gaussian_fraction: float = 0.0
    objective: str = "stress"
    bank_tfs: int = 512
    step_tfs: int = 64
    neighbours: int = 0
    decoder_widths: tuple[int, ...] = (128, 128)
    tf_code_bins: int = 16
    decoder_weight: float = 1.0
    decoder_tfs: int = 16
    views: int = 12
    size: int = 64
    distance: float = 3.5
    batch: int = 512
    lr: float = 1e-3
    schedule: str = "cosine"
    max_steps: int = 4000
    max_time_s: float = 300.0
    val_every: int = 250
    patience: int = 8
    alpha_max: float = 1.0
    seed: int = 0

    def __post_init__(self):
        for name in ("widths", "decoder_widths"):
            object.__setattr__(self, name, tuple(int(w) for w in getattr(self, name)))
        for name in ("latent", "probe_tfs", "teacher_tfs", "views", "size", "batch",
                     "max_steps", "val_every", "patience", "bank_tfs", "step_tfs",
                     "tf_code_bins", "decoder_tfs"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.neighbours < 0 or self.neighbours + 1 > self.batch:
            raise ValueError(f"neighbours must be in [0, batch - 1], got {self.neighbours}")
        for name in ("widths", "decoder_widths"):
            if not getattr(self, name) or min(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name, value, known in (("objective", self.objective, tuple(OBJECTIVES)),
                                   ("activation", self.activation, tuple(ACTIVATIONS)),
                                   ("schedule", self.schedule, SCHEDULES)):
            if value not in known:
                raise ValueError(f"{name} must be one of {known}, got {value!r}")
        if not 0 <= self.gaussian_fraction <= 1:
            raise ValueError(f"gaussian_fraction must be in [0, 1], got "
                             f"{self.gaussian_fraction}")
        if not (self.lr > 0 and self.max_time_s > 0 and self.distance > 0
                and self.decoder_weight >= 0):
            raise ValueError("lr, max_time_s and distance must be > 0, decoder_weight >= 0")
        if not 0 < self.alpha_max <= 1:
            raise ValueError(f"alpha_max must be in (0, 1], got {self.alpha_max}")

    @classmethod
    def from_dict(cls, d: dict) -> MetricConfig:
        """The config saved as ``d`` (fields added since take the values older runs used,
        :data:`LEGACY`)."""
        return cls(**{**LEGACY, **d})

    @property
    def uses_bank(self) -> bool:
        return OBJECTIVES[self.objective].bank

    @property
    def has_decoder(self) -> bool:
        return self.objective in DECODER_OBJECTIVES


# --------------------------------------------------------------------------- features

def rgb_features(values, tfs, cfg: RenderConfig | None = None) -> np.ndarray:
    """The weighted contributions of each ray under each TF (module docstring), float32
    [R, len(tfs) * (m + 1)]: squared distances are the mean over the TFs of the
    expected squared RGB difference under random colours."""
    out = np.array(contributions_under(values, tfs, cfg))  # [R, T, m + 1], writable
    scale = 1.0 / math.sqrt(len(tfs))
    out[..., :-1] *= 0.5 * scale
    out[..., -1] = math.sqrt(0.75) * scale * (1.0 - out[..., -1])
    return out.reshape(out.shape[0], -1)


def draw_tfs(key: jax.Array, palette: Palette, count: int, gaussian_fraction: float,
             alpha_max: float) -> list[TransferFunction]:
    """``count`` TFs from ``key``: the first ``round(gaussian_fraction * count)`` of the
    narrow-peak family, the rest of ``random_tf``'s."""
    n_gauss = int(round(gaussian_fraction * count))
    return [family_tf("gaussian" if i < n_gauss else "random", k, palette,
                      alpha_max=alpha_max) for i, k in enumerate(jax.random.split(key, count))]


def training_rays(volume, palette: Palette, cfg: MetricConfig, rcfg: RenderConfig,
                  align: str = "first") -> np.ndarray:
    """float32, the foreground rays' samples of ``cfg.views`` views over the sphere at
    ``cfg.size`` pixels (PAD after each ray's end), [N, L]."""
    occ = SpaceGrids(rcfg)(volume, palette.edges[0])  # one grid for every view
    rows = []
    for az, el in sphere_views(cfg.views):
        cam = Camera.orbit(float(az), float(el), cfg.distance, size=(cfg.size, cfg.size))
        _, fg = view_foreground(volume, cam, palette.edges, rcfg, align=align, occ=occ)
        rows.append(np.asarray(fg.values))
    if not rows or sum(r.shape[0] for r in rows) == 0:
        raise ValueError(f"no training view of {volume.name} shows a sample of any group")
    width = max(r.shape[1] for r in rows)
    return np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1])), constant_values=PAD)
                           for r in rows])


# --------------------------------------------------------------------------- the network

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

    def __init__(self, cfg: MetricConfig, code_dims: int, outputs: int, *, rngs: nnx.Rngs):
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
    ``cfg.skip``) -> latent; with a decoder objective, also a :class:`TFDecoder`.

    Attributes (besides the layers): ``probe`` (the fixed probe TFs, stacked),
    ``mean`` and ``std`` (the descriptor's standardization), all non-trainable.
    """

    def __init__(self, cfg: MetricConfig, probe: TransferFunction, mean, std, *,
                 rngs: nnx.Rngs):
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
            if cfg.has_decoder else None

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


def _stack(tfs: list[TransferFunction]) -> TransferFunction:
    return jax.tree.map(lambda *xs: jnp.stack(xs), *tfs)


# --------------------------------------------------------------------------- training

def _pca(x: np.ndarray, dims: int, seed: int) -> np.ndarray:
    from sklearn.decomposition import PCA

    d = min(dims, x.shape[1], x.shape[0])
    z = PCA(n_components=d, random_state=seed).fit_transform(x).astype(np.float32)
    return np.pad(z, ((0, 0), (0, dims - d)))


def _arrays(values, palette, cfg: MetricConfig, rcfg, keys) -> tuple[dict, dict]:
    """What the objective's batches draw from, for the training rays' samples ``values``:
    the descriptor and either the teacher (its PCA for ``distill``) or the bank of per-TF
    contributions with the bank TFs' codes. Returns (arrays, sizes for the log)."""
    k_probe, k_teacher = keys
    probe = draw_tfs(k_probe, palette, cfg.probe_tfs, 0.0, cfg.alpha_max)
    out = {"probe": probe, "desc": rgb_features(values, probe, rcfg)}
    if cfg.uses_bank:
        tfs = draw_tfs(k_teacher, palette, cfg.bank_tfs, cfg.gaussian_fraction, cfg.alpha_max)
        out["bank"] = np.stack([rgb_features(values, [tf], rcfg) for tf in tfs], axis=1)
        out["code"] = np.stack([np.asarray(tf_code(tf, cfg.tf_code_bins)) for tf in tfs])
        return out, {"bank": tuple(out["bank"].shape)}
    teacher = rgb_features(values, draw_tfs(k_teacher, palette, cfg.teacher_tfs,
                                            cfg.gaussian_fraction, cfg.alpha_max), rcfg)
    out["target"] = _pca(teacher, cfg.latent, cfg.seed) if cfg.objective == "distill" \
        else teacher
    return out, {"teacher": teacher.shape[1]}


def _split(arrays: dict, rows) -> dict:
    return {k: (v[rows] if k in ("desc", "target", "bank") else v) for k, v in arrays.items()}


def train_metric(volume, palette: Palette, cfg: MetricConfig = MetricConfig(), *,
                 rcfg: RenderConfig | None = None, align: str = "first", progress: bool = True,
                 log=None):
    """Train a :class:`MetricNet` for ``volume`` (module docstring).

    Returns:
      (model, info): info holds the training rays, steps, seconds (data and training
      apart), the best validation loss and the loss history.
    """
    rcfg = rcfg or RenderConfig()
    say = log or (lambda s: None)
    t0 = time.perf_counter()
    k_probe, k_teacher, k_init, k_batch = jax.random.split(jax.random.key(cfg.seed), 4)
    values = training_rays(volume, palette, cfg, rcfg, align)
    arrays, sizes = _arrays(values, palette, cfg, rcfg, (k_probe, k_teacher))
    n = values.shape[0]
    order = np.random.default_rng(cfg.seed).permutation(n)
    n_val = max(2, min(n // 10, 8192))
    val, tr = np.sort(order[:n_val]), np.sort(order[n_val:])
    obj = OBJECTIVES[cfg.objective]
    data, vdata = obj.data(_split(arrays, tr), cfg), obj.data(_split(arrays, val), cfg)
    arrays.pop("bank", None)  # the device copies in data and vdata are all that is kept
    data_s = time.perf_counter() - t0
    desc = arrays["desc"]
    say(f"metric ({cfg.objective}): {n} training rays from {cfg.views} views, descriptor "
        f"{desc.shape[1]}, " + ", ".join(f"{k} {v}" for k, v in sizes.items())
        + f" ({data_s:.1f} s)")
    model = MetricNet(cfg, _stack(arrays["probe"]), desc[tr].mean(0), desc[tr].std(0) + 1e-6,
                      rngs=nnx.Rngs(params=k_init))
    if cfg.skip:
        model.init_linear(desc[tr])
    best, history, info = _fit(model, obj, data, vdata, cfg, k_batch, progress)
    nnx.update(model, best)
    info.update(train_rays=int(n), data_s=data_s, history=history)
    return model, info


def _schedule(cfg: MetricConfig):
    if cfg.schedule == "constant":
        return cfg.lr
    return optax.warmup_cosine_decay_schedule(0.0, cfg.lr, max(1, cfg.max_steps // 20),
                                              cfg.max_steps)


def loop_config(cfg: MetricConfig) -> loop.LoopConfig:
    """The loop settings of ``cfg``: a validation every ``val_every`` steps, early
    stopping on a relative improvement of 1e-3 (``patience`` validations), the time
    budget checked at each validation."""
    return loop.LoopConfig(max_steps=cfg.max_steps, period=cfg.val_every,
                           patience=cfg.patience, min_delta=1e-3, relative=True,
                           max_time_s=cfg.max_time_s, keep_best=True, desc="metric",
                           record=("step", "train_loss", "val_loss", "seconds"))


def _fit(model, obj, data, vdata, cfg: MetricConfig, key, progress):
    """Adam on batches of ``data`` (the objective's batch drawn inside the step from
    ``fold_in(key, step)``) with early stopping on ``vdata``, through
    :func:`pixorjax.train.loop.fit`; returns (best state, history, info). The
    validation loss is the mean over 4 fixed batches of ``vdata``."""

    def batch_fn(arrays, k):
        return obj.batch(arrays, k, cfg)

    def val_batches(arrays, keys):
        return [obj.batch(arrays, k, cfg) for k in keys]

    def mean_loss(model, batches):
        return jnp.mean(jnp.stack([obj.loss(model, b) for b in batches]))

    tx = adam({SINGLE: _schedule(cfg)})  # (a schedule: the step reads it from tx)
    graphdef, state = loop.init_state(model, tx)
    step = loop.make_step(graphdef, tx, obj.loss, batch_fn).step
    evaluate = loop.make_evaluate(graphdef, mean_loss, val_batches)
    k_val, key = jax.random.split(key)
    val_keys = list(jax.random.split(k_val, 4))

    def feed(_period, steps):
        return ((data, jax.random.fold_in(key, s)) for s in itertools.count(steps))

    end = loop.fit(step, loop.Snapshot(state, None, []), feed, loop_config(cfg),
                   lambda st: float(evaluate(st, vdata, val_keys)),
                   loop.Hooks(progress=progress))
    best = nnx.state(loop.merge(graphdef, end.state, end.best))
    return best, end.history, {"steps": end.progress.steps, "train_s": end.progress.seconds,
                               "best_val_loss": end.progress.best}
