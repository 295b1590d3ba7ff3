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
TF distribution. Probe-TF features estimate it with a few TFs;
:func:`~pixorjax.nets.metric.rgb_features` computes it for any set.

:class:`~pixorjax.nets.metric.MetricNet` learns it. Its input is the weighted contributions
of the ray under
``probe_tfs`` fixed TFs (the probe features, standardized); its target, the *teacher*, is
the same under ``teacher_tfs`` TFs of both families (:data:`pixorjax.core.tf_families.TF_FAMILIES`),
computed on the foreground rays of ``views`` training views (never the evaluated one):

with the training objective ``objective`` (:mod:`pixorjax.train.objectives`): ``distill``
(the teacher's principal components), ``pairwise`` and ``stress`` (latent distances against
the teacher's; ``stress`` on a bank of ``bank_tfs`` TFs with near-neighbour batches),
``decoder`` (a TF-conditioned decoder, :class:`~pixorjax.nets.metric.TFDecoder`,
reconstructs the ray's contributions under any TF from the latent) and ``stress+decoder``.
With ``skip`` the network is a linear map started at the descriptor's principal components
(k-means on it is then ``probe`` with PCA) plus an MLP whose last layer starts at zero, so
training starts at the probe metric and only has to improve on it.

Models layer: flax NNX and optax, the renderer's contributions below it.
"""

from __future__ import annotations

import dataclasses
import itertools
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from pixorjax.core.camera import Camera, sphere_views
from pixorjax.core.dvr import PAD
from pixorjax.core.tf import Palette, TransferFunction
from pixorjax.core.tf_families import family_tf
from pixorjax.nets.metric import MetricNet, MetricNetConfig, rgb_features, tf_code
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.samples import (
    view_foreground,
)
from pixorjax.renderer.skipping import SpaceGrids
from pixorjax.train import loop
from pixorjax.train.objectives import DECODER_OBJECTIVES, OBJECTIVES
from pixorjax.train.optim import SINGLE, adam

SCHEDULES = ("constant", "cosine")
# flat fields added after the first saved runs, with the values those runs used
LEGACY = {"skip": False, "activation": "relu", "schedule": "constant"}


def _at_least_one(part, names) -> None:
    for name in names:
        if int(getattr(part, name)) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(part, name)}")


@dataclasses.dataclass(frozen=True)
class MetricObjective:
    """The training objective of the metric embedding.

    Attributes:
      name: str, one of :data:`pixorjax.train.objectives.OBJECTIVES` (flat field
        ``objective``).
      teacher_tfs: int, TFs of the teacher embedding of ``distill`` and ``pairwise``;
        ``gaussian_fraction`` of them (and of the bank) of the narrow-peak family, the rest
        of ``random_tf``'s.
      gaussian_fraction: float in [0, 1].
      bank_tfs, step_tfs: int, the bank of TFs of ``stress`` and ``decoder``, and the TFs of
        it drawn for each step's target.
      neighbours: int, near neighbours of each anchor in a ``stress`` batch (0: random
        pairs).
      decoder_weight, decoder_tfs: float and int, the decoder term's weight in
        ``stress+decoder`` and how many of a step's TFs it decodes (its cost per step grows
        with batch x TFs).
    """

    name: str = "stress"
    teacher_tfs: int = 128
    gaussian_fraction: float = 0.0
    bank_tfs: int = 512
    step_tfs: int = 64
    neighbours: int = 0
    decoder_weight: float = 1.0
    decoder_tfs: int = 16

    def __post_init__(self):
        if self.name not in OBJECTIVES:
            raise ValueError(f"objective must be one of {tuple(OBJECTIVES)}, got {self.name!r}")
        _at_least_one(self, ("teacher_tfs", "bank_tfs", "step_tfs", "decoder_tfs"))
        if self.neighbours < 0:
            raise ValueError(f"neighbours must be >= 0, got {self.neighbours}")
        if not 0 <= self.gaussian_fraction <= 1:
            raise ValueError(f"gaussian_fraction must be in [0, 1], got "
                             f"{self.gaussian_fraction}")
        if not self.decoder_weight >= 0:
            raise ValueError(f"decoder_weight must be >= 0, got {self.decoder_weight}")

    @property
    def uses_bank(self) -> bool:
        """bool, whether the objective draws from the bank of per-TF contributions."""
        return OBJECTIVES[self.name].bank

    @property
    def has_decoder(self) -> bool:
        """bool, whether the objective trains a TF-conditioned decoder."""
        return self.name in DECODER_OBJECTIVES


@dataclasses.dataclass(frozen=True)
class MetricData:
    """The training rays of the metric embedding.

    Attributes:
      views: int, training views over the sphere.
      size: int, image side in pixels.
      distance: float, camera distance.
      alpha_max: float in (0, 1], opacity bound of every TF drawn.
    """

    views: int = 12
    size: int = 64
    distance: float = 3.5
    alpha_max: float = 1.0

    def __post_init__(self):
        _at_least_one(self, ("views", "size"))
        if not self.distance > 0:
            raise ValueError(f"distance must be > 0, got {self.distance}")
        if not 0 < self.alpha_max <= 1:
            raise ValueError(f"alpha_max must be in (0, 1], got {self.alpha_max}")


@dataclasses.dataclass(frozen=True)
class MetricOptim:
    """The optimizer and loop of the metric embedding.

    Attributes:
      batch, lr, schedule: int, float and str, Adam steps on batches of rays, the learning
        rate constant or decayed along a cosine over ``max_steps`` (after a 5% warm-up).
      max_steps, max_time_s: int and float, bounds of the run; ``patience`` validations
        (int, every ``val_every`` steps) without improvement stop it earlier.
      seed: int, fixes the probe, teacher and bank TFs, the initialisation and the batches.
    """

    batch: int = 512
    lr: float = 1e-3
    schedule: str = "cosine"
    max_steps: int = 4000
    max_time_s: float = 300.0
    val_every: int = 250
    patience: int = 8
    seed: int = 0

    def __post_init__(self):
        _at_least_one(self, ("batch", "max_steps", "val_every", "patience"))
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        for name in ("lr", "max_time_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")


# flat field name -> (part, field) for the fields whose names differ
_RENAMED = {"objective": ("objective", "name")}


@dataclasses.dataclass(frozen=True)
class MetricConfig:
    """The metric embedding and its training: ``net`` (MetricNetConfig), ``objective``
    (MetricObjective), ``data`` (MetricData), ``optim`` (MetricOptim).

    The defaults are the best of ``embedding_eval.py sweep --sweep objective`` (tooth,
    128x128; results/embedding/metric_sweep_objective_128.json): the log-ratio ``stress``
    on a bank of 512 random TFs, random pairs, a 16-TF descriptor, a skip path and three
    GELU layers of 256, 4000 steps (about 100 s on one core). With ``distill``, the size
    sweep of results/embedding/metric_sweep_128.json found one layer of 64 best, 42.2 dB,
    against 40.1 for 256-256: the distilled net must stay near a linear map; with ``skip``
    the linear map is built in and the MLP only corrects it.

    :meth:`of` and :meth:`record` read and write the flat field names of saved runs.
    """

    net: MetricNetConfig = dataclasses.field(default_factory=MetricNetConfig)
    objective: MetricObjective = dataclasses.field(default_factory=MetricObjective)
    data: MetricData = dataclasses.field(default_factory=MetricData)
    optim: MetricOptim = dataclasses.field(default_factory=MetricOptim)

    def __post_init__(self):
        if self.objective.neighbours + 1 > self.optim.batch:
            raise ValueError(f"neighbours must be in [0, batch - 1], got "
                             f"{self.objective.neighbours}")

    @staticmethod
    def _fields() -> dict:
        """dict, flat field name -> (part, field) of every field of the parts."""
        out = {}
        for part, kind in (("net", MetricNetConfig), ("objective", MetricObjective),
                           ("data", MetricData), ("optim", MetricOptim)):
            for f in dataclasses.fields(kind):
                out[f.name] = (part, f.name)
        out = {k: v for k, v in out.items() if v not in _RENAMED.values()}
        return {**out, **_RENAMED}

    @classmethod
    def of(cls, **flat) -> MetricConfig:
        """The config of flat field names (those of :meth:`record`), the rest defaults."""
        where = cls._fields()
        unknown = sorted(set(flat) - set(where))
        if unknown:
            raise TypeError(f"unknown MetricConfig field(s): {', '.join(unknown)}")
        parts = {"net": {}, "objective": {}, "data": {}, "optim": {}}
        for key, value in flat.items():
            part, name = where[key]
            parts[part][name] = value
        return cls(net=MetricNetConfig(**parts["net"]),
                   objective=MetricObjective(**parts["objective"]),
                   data=MetricData(**parts["data"]), optim=MetricOptim(**parts["optim"]))

    def record(self) -> dict:
        """dict, the flat field name -> value of every field (what checkpoints save)."""
        return {key: getattr(getattr(self, part), name)
                for key, (part, name) in self._fields().items()}

    @classmethod
    def from_dict(cls, d: dict) -> MetricConfig:
        """The config saved as the flat dict ``d`` (fields added since take the values
        older runs used, :data:`LEGACY`)."""
        return cls.of(**{**LEGACY, **d})


# --------------------------------------------------------------------------- features

def draw_tfs(key: jax.Array, palette: Palette, count: int, gaussian_fraction: float,
             alpha_max: float) -> list[TransferFunction]:
    """``count`` TFs from ``key``: the first ``round(gaussian_fraction * count)`` of the
    narrow-peak family, the rest of ``random_tf``'s."""
    n_gauss = int(round(gaussian_fraction * count))
    return [family_tf("gaussian" if i < n_gauss else "random", k, palette,
                      alpha_max=alpha_max) for i, k in enumerate(jax.random.split(key, count))]


def training_rays(volume, palette: Palette, cfg: MetricData, rcfg: RenderConfig,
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
    net, ob, alpha_max = cfg.net, cfg.objective, cfg.data.alpha_max
    probe = draw_tfs(k_probe, palette, net.probe_tfs, 0.0, alpha_max)
    out = {"probe": probe, "desc": rgb_features(values, probe, rcfg)}
    if ob.uses_bank:
        tfs = draw_tfs(k_teacher, palette, ob.bank_tfs, ob.gaussian_fraction, alpha_max)
        out["bank"] = np.stack([rgb_features(values, [tf], rcfg) for tf in tfs], axis=1)
        out["code"] = np.stack([np.asarray(tf_code(tf, net.tf_code_bins)) for tf in tfs])
        return out, {"bank": tuple(out["bank"].shape)}
    teacher = rgb_features(values, draw_tfs(k_teacher, palette, ob.teacher_tfs,
                                            ob.gaussian_fraction, alpha_max), rcfg)
    out["target"] = _pca(teacher, net.latent, cfg.optim.seed) if ob.name == "distill" \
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
    k_probe, k_teacher, k_init, k_batch = jax.random.split(jax.random.key(cfg.optim.seed), 4)
    values = training_rays(volume, palette, cfg.data, rcfg, align)
    arrays, sizes = _arrays(values, palette, cfg, rcfg, (k_probe, k_teacher))
    n = values.shape[0]
    order = np.random.default_rng(cfg.optim.seed).permutation(n)
    n_val = max(2, min(n // 10, 8192))
    val, tr = np.sort(order[:n_val]), np.sort(order[n_val:])
    obj = OBJECTIVES[cfg.objective.name]
    data, vdata = obj.data(_split(arrays, tr), cfg), obj.data(_split(arrays, val), cfg)
    arrays.pop("bank", None)  # the device copies in data and vdata are all that is kept
    data_s = time.perf_counter() - t0
    desc = arrays["desc"]
    say(f"metric ({cfg.objective.name}): {n} training rays from {cfg.data.views} views, descriptor "
        f"{desc.shape[1]}, " + ", ".join(f"{k} {v}" for k, v in sizes.items())
        + f" ({data_s:.1f} s)")
    model = MetricNet(cfg.net, _stack(arrays["probe"]), desc[tr].mean(0),
                      desc[tr].std(0) + 1e-6, decoder=cfg.objective.has_decoder,
                      rngs=nnx.Rngs(params=k_init))
    if cfg.net.skip:
        model.init_linear(desc[tr])
    best, history, info = _fit(model, obj, data, vdata, cfg, k_batch, progress)
    nnx.update(model, best)
    info.update(train_rays=int(n), data_s=data_s, history=history)
    return model, info


def _schedule(cfg: MetricOptim):
    if cfg.schedule == "constant":
        return cfg.lr
    return optax.warmup_cosine_decay_schedule(0.0, cfg.lr, max(1, cfg.max_steps // 20),
                                              cfg.max_steps)


def loop_config(cfg: MetricOptim) -> loop.LoopConfig:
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
        return jnp.mean(jnp.stack([obj.loss(model, b, cfg) for b in batches]))

    def loss(model, batch):
        return obj.loss(model, batch, cfg)

    tx = adam({SINGLE: _schedule(cfg.optim)})  # (a schedule: the step reads it from tx)
    graphdef, state = loop.init_state(model, tx)
    step = loop.make_step(graphdef, tx, loss, batch_fn).step
    evaluate = loop.make_evaluate(graphdef, mean_loss, val_batches)
    k_val, key = jax.random.split(key)
    val_keys = list(jax.random.split(k_val, 4))

    def feed(_period, steps):
        return ((data, jax.random.fold_in(key, s)) for s in itertools.count(steps))

    end = loop.fit(step, loop.Snapshot(state, None, []), feed, loop_config(cfg.optim),
                   lambda st: float(evaluate(st, vdata, val_keys)),
                   loop.Hooks(progress=progress))
    best = nnx.state(loop.merge(graphdef, end.state, end.best))
    return best, end.history, {"steps": end.progress.steps, "train_s": end.progress.seconds,
                               "best_val_loss": end.progress.best}
