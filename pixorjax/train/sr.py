"""Training and checkpoints of the super-resolution network (:mod:`pixorjax.nets.sr`).

It is trained (:func:`train_sr`) on pairs of pattern images and full-resolution exact DVR
images of random views and random TFs of one scene (:func:`render_training_images`, or
many pairs from one sampling pass a view: :mod:`pixorjax.train.sr_pairs`), with Adam
through the loop of :mod:`pixorjax.train.loop` (the model gives its batch of random crops
and its loss; one jitted step per configuration), and checkpointed with orbax
(:func:`save_sr`, :func:`load_sr`; scene metadata, refusal of a mismatching checkpoint,
atomic writes, a checksum manifest).

Arrays are "dtype, meaning, [shape]"; images are premultiplied RGBA float32, [H, W, 4].
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from pixorjax.core.camera import Camera
from pixorjax.core.tf import Palette
from pixorjax.core.tf_families import random_tf
from pixorjax.io import checkpoint as ckpt
from pixorjax.nets.sr import SRConfig, SRNet, create_sr, sr_input
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.exact import cached_fn, make_render_fn
from pixorjax.renderer.partial import is_int, lowres_image, view_aux
from pixorjax.renderer.samples import make_sample_fn
from pixorjax.renderer.skipping import SpaceGrids
from pixorjax.train import loop
from pixorjax.train.checkpoints import check_scene, read_config, scene_metadata
from pixorjax.train.loop import RunOptions
from pixorjax.train.optim import SINGLE, adam
from pixorjax.train.sr_pairs import PairConfig, masked_loss, pair_images, ssim

CHECKPOINT_FORMAT = "pixorjax-superres"
CHECKPOINT_VERSION = 1
LOSSES = ("l1", "l2", "l1+ssim")
SSIM_WEIGHT = 0.84  # of "l1+ssim": the mix of Zhao et al. 2017 (Loss functions for image
# restoration with neural networks), there with MS-SSIM


@dataclasses.dataclass(frozen=True)
class SRTrainConfig:
    """Training settings of the super-resolution network.

    Attributes:
      steps: Adam steps (upper bound).
      max_time_s: optional wall-time budget; training stops after the step that passes it.
      batch: crops per step.
      patch: side of the low-res crops (full-res crops are ``patch * scale``); None or a
        value >= the low-res size trains on whole images.
      lr: Adam learning rate.
      loss: "l1" (EnhanceNet's pixel loss family; robust on large empty backgrounds),
        "l2", or "l1+ssim": ``(1 - w) L1 + w (1 - SSIM)`` with w = :data:`SSIM_WEIGHT`
        and the SSIM the tables report (:func:`pixorjax.train.sr_pairs.ssim`).
      background_weight: weight of a pixel whose target is empty in the loss (1: the
        plain mean; :func:`pixorjax.train.sr_pairs.masked_loss`).
      views: random views of the training images.
      tfs_per_view: random TFs per view (images = views * tfs_per_view * colors_per_tf).
      colors_per_tf: colourings of each TF (1: one exact DVR per image; more: each view
        sampled once and every image made from its cached samples,
        :func:`pixorjax.train.sr_pairs.pair_images`).
      size: image side of the full-res training images.
      distance: camera distance.
      step: sample spacing in voxel units of the exact renders.
      seed: fixes the views, the TFs, the initialisation and the crops.
      log_every: steps between history records (and progress updates).
      alpha_max: the training TFs' opacities are drawn in [0, alpha_max]
        (:func:`pixorjax.core.tf_families.random_tf`): train for the TFs the network will see.
    """

    steps: int = 2000
    max_time_s: float | None = None
    batch: int = 8
    patch: int | None = 32
    lr: float = 1e-3
    loss: str = "l1"
    background_weight: float = 1.0
    views: int = 16
    tfs_per_view: int = 2
    colors_per_tf: int = 1
    size: int = 256
    distance: float = 3.5
    step: float = 1.0
    seed: int = 0
    log_every: int = 50
    alpha_max: float = 1.0

    def __post_init__(self):
        for name in ("steps", "batch", "views", "tfs_per_view", "colors_per_tf", "size",
                     "log_every"):
            v = getattr(self, name)
            if not is_int(v) or v < 1:
                raise ValueError(f"SRTrainConfig.{name} must be a positive integer, got {v!r}")
        if self.patch is not None and (not is_int(self.patch) or self.patch < 1):
            raise ValueError(f"SRTrainConfig.patch must be None or >= 1, got {self.patch!r}")
        if not self.lr > 0:
            raise ValueError(f"SRTrainConfig.lr must be > 0, got {self.lr}")
        if not 0 <= self.background_weight <= 1:
            raise ValueError("SRTrainConfig.background_weight must be in [0, 1], got "
                             f"{self.background_weight!r}")
        if self.loss not in LOSSES:
            raise ValueError(f"SRTrainConfig.loss must be one of {LOSSES}, got {self.loss!r}")
        if self.max_time_s is not None and not self.max_time_s > 0:
            raise ValueError(f"SRTrainConfig.max_time_s must be > 0, got {self.max_time_s}")
        if not 0 < self.alpha_max <= 1:
            raise ValueError(f"SRTrainConfig.alpha_max must be in (0, 1], got {self.alpha_max!r}")
        if not self.distance > 0 or not self.step > 0:
            raise ValueError("SRTrainConfig.distance and step must be > 0")

    @property
    def pairs(self) -> PairConfig:
        """The settings of the training pairs (:func:`pixorjax.train.sr_pairs.pair_images`)."""
        return PairConfig(tfs_per_view=self.tfs_per_view, colors_per_tf=self.colors_per_tf,
                          size=self.size, distance=self.distance, step=self.step,
                          alpha_max=self.alpha_max)


def random_views(key: jax.Array, n: int, *, max_elevation: float = 80.0) -> np.ndarray:
    """``n`` random view directions, uniform on the sphere band |elevation| <=
    ``max_elevation``: float64, (azimuth, elevation) in degrees, [n, 2]."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    ka, ke = jax.random.split(key)
    az = np.asarray(jax.random.uniform(ka, (n,), minval=0.0, maxval=360.0), np.float64)
    zmax = math.sin(math.radians(max_elevation))
    z = np.asarray(jax.random.uniform(ke, (n,), minval=-zmax, maxval=zmax), np.float64)
    return np.stack([az, np.degrees(np.arcsin(z))], axis=-1)


def _keys(seed: int):
    """(views, TFs, init, crops) keys of a run."""
    return jax.random.split(jax.random.key(seed), 4)


def render_training_images(volume, palette: Palette, cfg: SRTrainConfig, *, progress=None,
                           aux: bool = False):
    """Full-res exact DVR images of ``cfg.views`` random views under ``cfg.tfs_per_view``
    random TFs each (``cfg.colors_per_tf`` colourings of each), view-major (the pattern
    images follow with :func:`lowres_image`, one set for every scale): float32, [views *
    tfs_per_view * colors_per_tf, size, size, 4].

    ``progress``: optional ``progress(done, total)``. With ``aux``: (images, the views'
    :func:`pixorjax.renderer.partial.view_aux` maps {name: [views, size, size, c]}), image i
    of view ``i // (tfs_per_view * colors_per_tf)`` (:func:`aux_index`).
    """
    k_views, k_tfs, _, _ = _keys(cfg.seed)
    views = random_views(k_views, cfg.views)
    if cfg.colors_per_tf > 1:  # cached samples: one sampling pass a view
        return pair_images(volume, palette, views, k_tfs, dataclasses.replace(cfg.pairs, aux=aux),
                           progress=progress)
    rcfg = RenderConfig(step=cfg.step)
    render = cached_fn(make_render_fn, rcfg)
    grids = SpaceGrids(rcfg)  # the volume's empty-space grids, for every view
    tf_keys = jax.random.split(k_tfs, cfg.views * cfg.tfs_per_view)
    out, maps, total = [], [], cfg.views * cfg.tfs_per_view
    for v, (az, el) in enumerate(views):
        cam = Camera.orbit(float(az), float(el), cfg.distance, size=(cfg.size, cfg.size))
        if aux:
            maps.append(view_aux(cached_fn(make_sample_fn, rcfg)(
                volume, cam, palette.edges, grids(volume, palette.edges[0])), palette.edges))
        for t in range(cfg.tfs_per_view):
            tf = random_tf(tf_keys[v * cfg.tfs_per_view + t], palette,
                           alpha_max=cfg.alpha_max)
            out.append(np.asarray(render(volume, cam, tf, grids(volume, tf.edges[0]))))
            if progress is not None:
                progress(len(out), total)
    if not aux:
        return np.stack(out)
    return np.stack(out), {name: np.stack([m[name] for m in maps]) for name in maps[0]}


def aux_index(cfg: SRTrainConfig) -> np.ndarray:
    """int64, the view (its aux maps) of each image of :func:`render_training_images`, [N]."""
    return np.repeat(np.arange(cfg.views), cfg.tfs_per_view * cfg.colors_per_tf)


def make_sr_train_step(graphdef, tx, scale: int, patch: int | None, batch: int, loss: str,
                       background_weight: float = 1.0) -> loop.StepFns:
    """The jitted step (:func:`pixorjax.train.loop.make_step`): ``step(state, key, low,
    full) -> (state, loss)`` with ``low`` float32 [N, h, w, in_channels]
    (:func:`sr_input`) and ``full`` [N, h s, w s, 4]; the batch is ``batch`` aligned
    random crops (``patch`` low-res pixels a side) of them drawn from ``key``."""

    def crops(key, low, full):
        n, h, w, _ = low.shape
        p = h if patch is None else min(patch, h)
        q = w if patch is None else min(patch, w)
        ki, ky, kx = jax.random.split(key, 3)
        img = jax.random.randint(ki, (batch,), 0, n)
        oy = jax.random.randint(ky, (batch,), 0, h - p + 1)
        ox = jax.random.randint(kx, (batch,), 0, w - q + 1)

        def one(i, y, x):
            lo = jax.lax.dynamic_slice(low[i], (y, x, 0), (p, q, low.shape[-1]))
            hi = jax.lax.dynamic_slice(full[i], (y * scale, x * scale, 0),
                                       (p * scale, q * scale, full.shape[-1]))
            return lo, hi

        return jax.vmap(one)(img, oy, ox)

    pixel = "l2" if loss == "l2" else "l1"

    def loss_fn(model, batch):
        x, y = batch
        pred = model(x)
        if background_weight != 1.0:
            value = masked_loss(pred, y, pixel, background_weight)
        else:
            d = pred - y
            value = jnp.mean(jnp.abs(d)) if pixel == "l1" else jnp.mean(d * d)
        if loss == "l1+ssim":
            value = (1.0 - SSIM_WEIGHT) * value + SSIM_WEIGHT * (1.0 - ssim(pred, y))
        return value

    return loop.make_step(graphdef, tx, loss_fn, crops)


@functools.lru_cache(maxsize=16)
def _train_fns(sr_cfg: SRConfig, patch: int | None, batch: int, loss: str,
               background_weight: float = 1.0) -> loop.StepFns:
    """The jitted step of a configuration, built once (sweeps and tests reuse it); the
    learning rate is read from the optimizer state (``inject_hyperparams``)."""
    graphdef = nnx.split(create_sr(sr_cfg, jax.random.key(0)), nnx.Param, ...)[0]
    return make_sr_train_step(graphdef, adam({SINGLE: 1.0}), sr_cfg.scale, patch, batch,
                              loss, background_weight)


def loop_config(cfg: SRTrainConfig, scale: int) -> loop.LoopConfig:
    """The loop settings of ``cfg``: ``steps`` steps, a record every ``log_every``, the
    time budget checked after every step, no evaluation."""
    return loop.LoopConfig(max_steps=cfg.steps, period=cfg.log_every,
                           max_time_s=cfg.max_time_s, time_check="step",
                           record=("step", "loss", "seconds"),
                           desc=f"super-resolution x{scale}")


def _network_input(full: np.ndarray, sr_cfg: SRConfig, aux: dict | None) -> np.ndarray:
    """float32, the network input of each image [N, h, w, in_channels]: its partial
    image and the auxiliary maps of its view (maps of V views for N images, image i
    of view i // (N / V): view-major, as :func:`render_training_images` makes them)."""
    low = lowres_image(full, sr_cfg.scale)
    if not (sr_cfg.aux or aux):
        return low
    rows = None
    if aux:
        views = {int(np.shape(v)[0]) for v in aux.values()}
        if len(views) != 1 or len(full) % next(iter(views)):
            raise ValueError(f"the auxiliary maps must be of V views for the {len(full)} "
                             f"images (V dividing it), got {sorted(views)} views")
        per_view = len(full) // views.pop()
        rows = {k: np.repeat(np.asarray(v), per_view, axis=0) for k, v in aux.items()}
    return sr_input(low, rows, sr_cfg)


def train_sr(images, sr_cfg: SRConfig, cfg: SRTrainConfig, *, aux: dict | None = None,
             metadata: dict | None = None, out=None, options: RunOptions | None = None):
    """Train an :class:`SRNet` on full-res exact images and their pattern images, through
    :func:`pixorjax.train.loop.fit`.

    Args:
      images: float32, full-res exact DVR images, [N, H, W, 4] (H, W divisible by s).
      sr_cfg, cfg: network and training settings.
      aux: the full-res maps of ``sr_cfg.aux`` of V views ({name: float32 [V, H, W, c]},
        :func:`render_training_images` with ``aux=True``: image i of view
        i // (N / V), :func:`aux_index`); required with them.
      metadata: :func:`sr_metadata` of the scene (saved with the checkpoint; required
        with ``out``).
      out: optional checkpoint folder, written atomically at the end (and on
        KeyboardInterrupt, with the last record's steps).
      options: RunOptions (default RunOptions()): the progress bar and an optional
        ``callback(record, model)`` after each history record (a mesh is refused).

    Returns:
      (model, history): the trained model and a list of dicts (step, loss: mean training
      loss since the previous record, seconds: training wall time).
    """
    options = options if options is not None else RunOptions()
    full = np.asarray(images, np.float32)
    if full.ndim != 4 or full.shape[-1] != sr_cfg.channels or full.shape[0] < 1:
        raise ValueError(f"images must have shape [N, H, W, {sr_cfg.channels}], "
                         f"got {full.shape}")
    if out is not None and metadata is None:
        raise ValueError("saving a checkpoint needs the scene metadata (sr_metadata)")
    if options.mesh is not None:
        raise ValueError("super-resolution training runs on one device (no mesh)")
    low_j, full_j = jnp.asarray(_network_input(full, sr_cfg, aux)), jnp.asarray(full)
    _, _, k_init, k_crops = _keys(cfg.seed)
    graphdef, state = loop.init_state(create_sr(sr_cfg, k_init), adam({SINGLE: cfg.lr}))
    fns = _train_fns(sr_cfg, cfg.patch, cfg.batch, cfg.loss, cfg.background_weight)

    def feed(_period, steps):
        return ((jax.random.fold_in(k_crops, s), low_j, full_j) for s in itertools.count(steps))

    def save(snap: loop.Snapshot):
        save_sr(out, loop.merge(graphdef, snap.state), cfg, metadata, snap.history)

    callback = options.callback
    hooks = loop.Hooks(progress=options.progress, save=None if out is None else save,
                       on_record=None if callback is None else (
                           lambda record, st: callback(record, loop.merge(graphdef, st))))
    end = loop.fit(fns.step, loop.Snapshot(state, None, []), feed,
                   loop_config(cfg, sr_cfg.scale), hooks=hooks)
    return loop.merge(graphdef, end.state), end.history


def sr_metadata(volume, palette: Palette, scale: int, cfg: SRTrainConfig) -> dict:
    """What an SR checkpoint must match: the scene
    (:func:`pixorjax.train.checkpoints.scene_metadata`: volume digest, shape, groups,
    partition, step), the scale and the image size and camera distance of the training
    images."""
    meta = scene_metadata(volume, palette, cfg.step)
    meta.pop("align")  # pattern alignment: PixOrNet's, not the SR network's
    return {**meta, "scale": int(scale), "size": int(cfg.size),
            "distance": float(cfg.distance)}


def save_sr(out, model: SRNet, cfg: SRTrainConfig, metadata: dict, history=()) -> Path:
    """Write ``out/`` atomically (a temporary folder, then renames): ``params/`` (orbax)
    and ``config.json`` (format, SRConfig, SRTrainConfig, scene metadata, history)."""
    conf = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
            "model": dataclasses.asdict(model.cfg), "train": dataclasses.asdict(cfg),
            "scene": metadata, "history": list(history)}
    return ckpt.write_checkpoint(
        out, {"params": nnx.to_pure_dict(nnx.state(model, nnx.Param))}, conf)


_SR_FIELDS = {"model": dict, "train": dict, "scene": dict, "history": list}


def read_sr_config(path) -> dict:
    """The ``config.json`` of an SR checkpoint folder (format and fields checked; after
    a save that died, of its newest complete state), without loading."""
    return read_config(ckpt.locate(path, "super-resolution"), CHECKPOINT_FORMAT,
                       CHECKPOINT_VERSION, "super-resolution", _SR_FIELDS)


def load_sr(path, metadata: dict | None = None):
    """Load an SR checkpoint (files checked against its manifest, see
    :mod:`pixorjax.io.checkpoint`); refuse (ValueError naming the fields) one whose scene
    metadata differs from ``metadata`` (compared on the keys ``metadata`` holds), and
    damaged files (ValueError naming the file).

    Returns:
      (model, config dict).
    """
    path = ckpt.locate(path, "super-resolution")
    ckpt.verify(path)
    conf = read_sr_config(path)
    check_scene(path, conf, metadata)
    try:
        model = create_sr(SRConfig(**conf["model"]), jax.random.key(0))
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path / 'config.json'}: damaged 'model' settings ({err})") from None
    state = nnx.state(model, nnx.Param)
    restored = ckpt.restore_tree(path, "params", nnx.to_pure_dict(state))
    nnx.replace_by_pure_dict(state, restored)
    nnx.update(model, state)
    return model, conf
