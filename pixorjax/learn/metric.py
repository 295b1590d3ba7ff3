"""A ray embedding trained for clustering (issue 14): a small network maps a cheap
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
the same under ``teacher_tfs`` TFs of both families (:data:`pixorjax.tf.TF_FAMILIES`),
computed on the foreground rays of ``views`` training views (never the evaluated one):

* ``objective="distill"``: the latent regresses the teacher's first ``latent`` principal
  components (PCA fitted on the training rays);
* ``objective="pairwise"``: squared latent distances regress the teacher's squared
  distances over the pairs of a batch (stress on their square roots, which weighs near
  neighbours, what k-means at a small budget separates).

Models layer: flax NNX and optax, the renderer's contributions below it.
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from pixorjax.camera import Camera, sphere_views
from pixorjax.dvr import PAD
from pixorjax.renderer import (
    ForegroundSamples,
    RenderConfig,
    cached_fn,
    foreground,
    make_contributions_fn,
    make_sample_fn,
)
from pixorjax.tf import Palette, TransferFunction, family_tf

OBJECTIVES = ("distill", "pairwise")


@dataclasses.dataclass(frozen=True)
class MetricConfig:
    """The metric embedding and its training.

    Attributes:
      latent: embedding width (the paper's latent is 64).
      widths: hidden widths of the MLP (ReLU). From ``embedding_eval.py sweep`` (tooth,
        128x128, 90 s each; results/embedding/metric_sweep_128.json): one layer of 64
        (9k parameters) scored 42.2 dB, 256-256 40.1 and 512-512-512 40.2: the smallest
        net, nearest to a linear map of its descriptor, keeps most of what the descriptor
        tells apart.
      probe_tfs: fixed random TFs of the input descriptor.
      teacher_tfs: TFs of the teacher embedding; ``gaussian_fraction`` of them of the
        narrow-peak family, the rest of ``random_tf``'s.
      gaussian_fraction: in [0, 1].
      objective: "distill" or "pairwise" (module docstring).
      views, size, distance: training views over the sphere, image side, camera distance.
      batch, lr: Adam steps on batches of rays.
      max_steps, max_time_s: bounds of the run; ``patience`` validations (every
        ``val_every`` steps) without improvement stop it earlier.
      alpha_max: opacity bound of every TF drawn.
      seed: fixes the probe and teacher TFs, the initialisation and the batches.
    """

    latent: int = 64
    widths: tuple[int, ...] = (64,)
    probe_tfs: int = 8
    teacher_tfs: int = 128
    gaussian_fraction: float = 0.25
    objective: str = "distill"
    views: int = 24
    size: int = 64
    distance: float = 3.5
    batch: int = 1024
    lr: float = 1e-3
    max_steps: int = 20000
    max_time_s: float = 300.0
    val_every: int = 250
    patience: int = 8
    alpha_max: float = 1.0
    seed: int = 0

    def __post_init__(self):
        object.__setattr__(self, "widths", tuple(int(w) for w in self.widths))
        for name in ("latent", "probe_tfs", "teacher_tfs", "views", "size", "batch",
                     "max_steps", "val_every", "patience"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.widths or min(self.widths) < 1:
            raise ValueError(f"widths must be positive, got {self.widths}")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        if not 0 <= self.gaussian_fraction <= 1:
            raise ValueError(f"gaussian_fraction must be in [0, 1], got "
                             f"{self.gaussian_fraction}")
        if not (self.lr > 0 and self.max_time_s > 0 and self.distance > 0):
            raise ValueError("lr, max_time_s and distance must be > 0")
        if not 0 < self.alpha_max <= 1:
            raise ValueError(f"alpha_max must be in (0, 1], got {self.alpha_max}")


# --------------------------------------------------------------------------- features

def rgb_features(values, tfs, cfg: RenderConfig | None = None) -> np.ndarray:
    """The weighted contributions of each ray under each TF (module docstring), float32
    [R, len(tfs) * (m + 1)]: squared distances are the mean over the TFs of the
    expected squared RGB difference under random colours."""
    fn = cached_fn(make_contributions_fn, cfg or RenderConfig())
    scale = 1.0 / math.sqrt(len(tfs))
    parts = []
    for tf in tfs:
        contrib, trans, _ = fn(values, tf)
        c = np.asarray(contrib, np.float32)
        a = 1.0 - np.asarray(trans, np.float32)
        parts += [0.5 * scale * c, (math.sqrt(0.75) * scale * a)[:, None]]
    return np.concatenate(parts, axis=1)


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
    sample = cached_fn(make_sample_fn, rcfg)
    rows = []
    for az, el in sphere_views(cfg.views):
        cam = Camera.orbit(float(az), float(el), cfg.distance, size=(cfg.size, cfg.size))
        fg = foreground(sample(volume, cam, palette.edges), palette.edges,
                        shift=align == "first")
        rows.append(np.asarray(fg.values))
    if not rows or sum(r.shape[0] for r in rows) == 0:
        raise ValueError(f"no training view of {volume.name} shows a sample of any group")
    width = max(r.shape[1] for r in rows)
    return np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1])), constant_values=PAD)
                           for r in rows])


# --------------------------------------------------------------------------- the network

class MetricNet(nnx.Module):
    """The learned embedding: standardized probe descriptor -> MLP (ReLU) -> latent.

    Attributes (besides the layers): ``probe`` (the fixed probe TFs, stacked),
    ``mean`` and ``std`` (the descriptor's standardization), all non-trainable.
    """

    def __init__(self, cfg: MetricConfig, probe: TransferFunction, mean, std, *,
                 rngs: nnx.Rngs):
        self.cfg = cfg
        self.probe = nnx.Variable(jax.tree.map(jnp.asarray, probe))
        self.mean = nnx.Variable(jnp.asarray(mean, jnp.float32))
        self.std = nnx.Variable(jnp.asarray(std, jnp.float32))
        sizes = (int(self.mean.shape[-1]), *cfg.widths, cfg.latent)
        self.layers = nnx.List([nnx.Linear(a, b, rngs=rngs)
                                for a, b in zip(sizes[:-1], sizes[1:], strict=True)])

    def __call__(self, descriptor):
        """float32 latent [..., latent] of float32 descriptors [..., D]."""
        h = (descriptor - self.mean[...]) / self.std[...]
        for i, layer in enumerate(self.layers):
            h = layer(h)
            if i < len(self.layers) - 1:
                h = jax.nn.relu(h)
        return h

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
        return np.asarray(_apply(self, jnp.asarray(desc)))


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


def _loss_fn(objective: str):
    def distill(model, x, y):
        return jnp.mean(jnp.sum((model(x) - y) ** 2, axis=-1))

    def sqdist(a):  # pairwise squared distances through the Gram matrix: [B, B]
        sq = jnp.sum(a * a, axis=-1)
        return jnp.maximum(sq[:, None] + sq[None, :] - 2.0 * a @ a.T, 0.0)

    def pairwise(model, x, y):
        dz, dy = sqdist(model(x)), sqdist(y)
        eps = 1e-6
        off = 1.0 - jnp.eye(x.shape[0])
        return jnp.sum(off * (jnp.sqrt(dz + eps) - jnp.sqrt(dy + eps)) ** 2) / jnp.sum(off)

    return {"distill": distill, "pairwise": pairwise}[objective]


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
    # the fourth key is unused (batches come from numpy, seeded by cfg.seed); the split
    # stays 4-way so that the probe, teacher and init keys of existing runs are unchanged
    k_probe, k_teacher, k_init, _ = jax.random.split(jax.random.key(cfg.seed), 4)
    values = training_rays(volume, palette, cfg, rcfg, align)
    probe = draw_tfs(k_probe, palette, cfg.probe_tfs, 0.0, cfg.alpha_max)
    desc = rgb_features(values, probe, rcfg)
    teacher = rgb_features(values, draw_tfs(k_teacher, palette, cfg.teacher_tfs,
                                            cfg.gaussian_fraction, cfg.alpha_max), rcfg)
    target = _pca(teacher, cfg.latent, cfg.seed) if cfg.objective == "distill" else teacher
    data_s = time.perf_counter() - t0
    n = desc.shape[0]
    order = np.random.default_rng(cfg.seed).permutation(n)
    n_val = max(1, min(n // 10, 8192))
    val, tr = order[:n_val], order[n_val:]
    say(f"metric: {n} training rays from {cfg.views} views, descriptor {desc.shape[1]}, "
        f"teacher {teacher.shape[1]} dims ({data_s:.1f} s)")
    model = MetricNet(cfg, _stack(probe), desc[tr].mean(0), desc[tr].std(0) + 1e-6,
                      rngs=nnx.Rngs(params=k_init))
    best, history, info = _fit(model, desc, target, tr, val, cfg, progress)
    nnx.update(model, best)
    info.update(train_rays=int(n), data_s=data_s, history=history)
    return model, info


def _fit(model, desc, target, tr, val, cfg: MetricConfig, progress):
    """Adam on batches of ``tr`` with early stopping on ``val``; returns the best state."""
    loss_fn = _loss_fn(cfg.objective)
    opt = nnx.Optimizer(model, optax.adam(cfg.lr), wrt=nnx.Param)

    @nnx.jit
    def step(model, opt, x, y):
        loss, grads = nnx.value_and_grad(loss_fn)(model, x, y)
        opt.update(model, grads)
        return loss

    @nnx.jit
    def evaluate(model, x, y):
        return loss_fn(model, x, y)

    xv, yv = jnp.asarray(desc[val][:2048]), jnp.asarray(target[val][:2048])
    best_val, best, stale, history = math.inf, nnx.state(model), 0, []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.max_steps, desc="metric", unit="step")
    t0, steps, losses, rng = time.perf_counter(), 0, [], np.random.default_rng(cfg.seed + 1)
    while steps < cfg.max_steps:
        idx = rng.choice(tr, size=min(cfg.batch, tr.size), replace=False)
        losses.append(step(model, opt, jnp.asarray(desc[idx]), jnp.asarray(target[idx])))
        steps += 1
        if steps % cfg.val_every == 0 or steps == cfg.max_steps:
            v = float(evaluate(model, xv, yv))
            rec = {"step": steps, "train_loss": float(np.mean(jax.device_get(losses))),
                   "val_loss": v, "seconds": time.perf_counter() - t0}
            history.append(rec)
            losses = []
            if bar is not None:
                bar.set_postfix(train=f"{rec['train_loss']:.3g}", val=f"{v:.3g}")
                bar.update(cfg.val_every)
            if v < best_val * (1 - 1e-3):
                best_val, best, stale = v, jax.tree.map(jnp.copy, nnx.state(model)), 0
            else:
                stale += 1
            if stale >= cfg.patience or rec["seconds"] > cfg.max_time_s:
                break
    if bar is not None:
        bar.close()
    return best, history, {"steps": steps, "train_s": time.perf_counter() - t0,
                           "best_val_loss": best_val}


def param_count(model: MetricNet) -> int:
    """Trainable parameters of the network."""
    return int(sum(x.size for x in jax.tree.leaves(nnx.state(model, nnx.Param))))
