"""Super-resolution from partially rendered images (paper Sec. 3.5.3, Sec. 5.5, Fig. 6-7).

A full-resolution view of H x W pixels is reconstructed by a small super-resolution network
(:class:`SRNet`, in the spirit of EnhanceNet, the paper's ref. [23]) from a low-resolution
*partial* image: the pixels of an evenly spaced sampling pattern, one per s x s block,

    low-res pixel (i, j)  =  full-res pixel (i s + s // 2, j s + s // 2)

(:func:`lowres_pixels`), so that the low-resolution image *is* the full-resolution image
at those pixels (``image[s // 2::s, s // 2::s]``). It is produced two ways:

(a) :func:`make_partial_exact_fn`: exact DVR of the pattern's rays only (the rays of the
    full-resolution camera through those pixels);
(b) :func:`make_partial_cluster_fn`: the cluster renderer (Algorithm 1) restricted to the
    pattern: only the representatives of the clusters that the pattern's foreground
    pixels belong to are composited (fixed per view and scale, so found once on the host
    by :func:`partial_cluster_view`); every pattern pixel takes its cluster's RGB, its
    alpha comes from Eq. 4 with its own group counts, and background pixels stay 0.

The network's output is the bicubic upsampling of its input (:func:`upsample`, aligned
with the pattern) plus a learned residual. It is trained (:func:`train_sr`) on pairs of
pattern images and full-resolution exact DVR images of random views and random TFs of one
scene (:func:`render_training_images`), with Adam in the functional split/merge style of
:mod:`pixorjax.train`, and checkpointed with orbax (:func:`save_sr`, :func:`load_sr`;
scene metadata, refusal of a mismatching checkpoint, atomic writes).
:func:`evaluate_superres` measures latency and quality (the experiment script only
orchestrates).

Arrays are "dtype, meaning, [shape]"; images are premultiplied RGBA float32, [H, W, 4].
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx, struct

from pixorjax.camera import Camera, generate_rays
from pixorjax.cluster import ClusterRenderConfig, ray_alpha
from pixorjax.learn.sr_pairs import masked_loss, pair_images
from pixorjax.renderer import (
    ForegroundSamples,
    RenderConfig,
    ViewSamples,
    cached_fn,
    foreground,
    make_recomposite_fn,
    make_render_fn,
    make_render_rays_fn,
    make_sample_fn,
)
from pixorjax.tf import Palette, TransferFunction, random_tf

CHECKPOINT_FORMAT = "pixorjax-superres"
CHECKPOINT_VERSION = 1
LOSSES = ("l1", "l2")
DEFAULT_RENDER = RenderConfig()
DEFAULT_CLUSTER = ClusterRenderConfig()


def _is_int(x) -> bool:
    return isinstance(x, int | np.integer) and not isinstance(x, bool)


def check_scale(height: int, width: int, scale: int) -> None:
    """Raise ValueError unless ``scale`` is an integer >= 2 dividing both image sides."""
    if not _is_int(scale) or scale < 2:
        raise ValueError(f"scale must be an integer >= 2, got {scale!r}")
    if height % scale or width % scale:
        raise ValueError(f"scale {scale} does not divide the image size {width}x{height} "
                         "(width x height)")


# --------------------------------------------------------------------------- network

@dataclasses.dataclass(frozen=True)
class SRConfig:
    """Hyper-parameters of the super-resolution network.

    EnhanceNet uses 10 residual blocks of 64 channels on photographs; DVR images of one
    scene are far more regular (smooth shading, large empty background), and this CPU
    trains in minutes, so the default is 4 blocks of 32 channels (about 0.11M parameters
    at scale 2, 0.15M at scale 4).

    Attributes:
      scale: upscaling factor s (integer >= 2); powers of two upsample in factor-2
        sub-pixel stages, other factors in one stage.
      channels: image channels in and out (4: premultiplied RGBA).
      width: feature channels.
      blocks: residual blocks (conv-ReLU-conv + skip) at the low resolution (>= 0).
    """

    scale: int = 2
    channels: int = 4
    width: int = 32
    blocks: int = 4

    def __post_init__(self):
        if not _is_int(self.scale) or self.scale < 2:
            raise ValueError(f"SRConfig.scale must be an integer >= 2, got {self.scale!r}")
        for name in ("channels", "width"):
            v = getattr(self, name)
            if not _is_int(v) or v < 1:
                raise ValueError(f"SRConfig.{name} must be a positive integer, got {v!r}")
        if not _is_int(self.blocks) or self.blocks < 0:
            raise ValueError(f"SRConfig.blocks must be an integer >= 0, got {self.blocks!r}")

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
        self.head = conv(cfg.channels, w)
        self.blocks = nnx.List([nnx.List([conv(w, w), conv(w, w)]) for _ in range(cfg.blocks)])
        self.ups = nnx.List([conv(w, w * f * f) for f in cfg.stages])
        self.tail = conv(w, cfg.channels, kernel_init=nnx.initializers.zeros_init())

    def __call__(self, x):
        """float32, partial images [B, h, w, C] -> float32, full-res images [B, h s, w s, C]."""
        h = self.head(x)
        y = h
        for c1, c2 in self.blocks:
            y = y + c2(nnx.relu(c1(y)))
        y = y + h
        for f, up in zip(self.cfg.stages, self.ups, strict=True):
            y = nnx.relu(depth_to_space(up(y), f))
        return upsample(x, self.cfg.scale) + self.tail(y)


def create_sr(cfg: SRConfig, key: jax.Array) -> SRNet:
    """An initialised :class:`SRNet` (``key``: a ``jax.random.key``)."""
    return SRNet(cfg, rngs=nnx.Rngs(params=key))


def param_count(model) -> int:
    return int(sum(np.size(x) for x in jax.tree.leaves(nnx.state(model, nnx.Param))))


def make_sr_fn(model):
    """SR inference, jitted once per model: ``fn(x) -> float32 [..., h s, w s, C]`` for
    ``x`` float32 [h, w, C] or [B, h, w, C], clipped to [0, 1]."""
    graphdef, state = nnx.split(model)

    @jax.jit
    def fn(state, x):
        return jnp.clip(nnx.merge(graphdef, state)(x), 0.0, 1.0)

    def call(x):
        x = jnp.asarray(x, jnp.float32)
        return fn(state, x[None])[0] if x.ndim == 3 else fn(state, x)

    return call


# --------------------------------------------------------------------------- partial images

def lowres_pixels(height: int, width: int, scale: int) -> np.ndarray:
    """The sampling pattern: int64, full-res pixel (row-major) of each low-res pixel
    (i, j), ``(i s + s // 2) W + j s + s // 2``, low-res row-major, [(H / s) (W / s)]."""
    check_scale(height, width, scale)
    rows = np.arange(height // scale) * scale + scale // 2
    cols = np.arange(width // scale) * scale + scale // 2
    return (rows[:, None] * width + cols[None, :]).reshape(-1)


def lowres_image(image, scale: int) -> np.ndarray:
    """float32, the pattern's pixels of full-res images, [..., H / s, W / s, C]."""
    x = np.asarray(image, np.float32)
    check_scale(x.shape[-3], x.shape[-2], scale)
    o = scale // 2
    return x[..., o::scale, o::scale, :]


def make_partial_exact_fn(scale: int, cfg: RenderConfig = DEFAULT_RENDER):
    """Input (a): exact DVR of the sampling pattern's rays only (the full-res camera's
    rays through :func:`lowres_pixels`), jitted once per (scale, config):
    ``fn(volume, camera, tf) -> float32 RGBA [H / s, W / s, 4]``."""
    render_rays = make_render_rays_fn(cfg)

    def fn(volume, camera: Camera, tf: TransferFunction):
        pix = lowres_pixels(camera.height, camera.width, scale)  # static
        rays = generate_rays(camera, volume.box_min, volume.box_max)
        rgba = render_rays(volume, jax.tree.map(lambda a: a[pix], rays), tf)
        return rgba.reshape(camera.height // scale, camera.width // scale, 4)

    jitted = jax.jit(fn)

    def call(volume, camera: Camera, tf: TransferFunction):
        check_scale(camera.height, camera.width, scale)
        return jitted(volume, camera, tf)

    return call


def partial_exact(volume, camera: Camera, tf: TransferFunction, scale: int, **settings):
    """Input (a), float32 [H / s, W / s, 4]; ``settings`` are RenderConfig fields."""
    return cached_partial_exact_fn(scale, RenderConfig(**settings))(volume, camera, tf)


@functools.lru_cache(maxsize=16)
def cached_partial_exact_fn(scale: int, cfg: RenderConfig):
    return make_partial_exact_fn(scale, cfg)


def pattern_foreground(volume, camera: Camera, edges, scale: int,
                       cfg: RenderConfig = DEFAULT_RENDER, *, align: str = "first"
                       ) -> ForegroundSamples:
    """The cached samples of the pattern's foreground rays (``index`` = low-res pixel), so
    that input (a) can also be recomposited without volume access (the honest time
    reference of a cached renderer, as :func:`pixorjax.renderer.make_recomposite_fn`)."""
    check_scale(camera.height, camera.width, scale)
    samples = cached_fn(make_sample_fn, cfg)(volume, camera, edges)
    pix = lowres_pixels(camera.height, camera.width, scale)
    sub = ViewSamples(values=samples.values[pix], hit=samples.hit[pix],
                      width=camera.width // scale, height=camera.height // scale)
    return foreground(sub, edges, shift=align == "first")


@struct.dataclass
class PartialClusterView:
    """What input (b) needs of a clustered view at one scale (fixed under TF changes).

    Attributes:
      representatives: cached samples of the representatives of the covered clusters
        only (``index`` = 0..c-1, ``num_rays`` = c), [c, L].
      labels: int32, covered cluster (0..c-1) of each foreground pattern pixel, [P].
      counts: int32, Eq. 4's counts of each foreground pattern pixel's ray (its value
        bins: ``alpha_bins`` per group), [P, m * alpha_bins].
      pixel: int32, low-res pixel (row-major) of each foreground pattern pixel, [P].
      height, width: static, low-res image size.
      max_samples: static, the scene's n (bounds Eq. 4's exponents).
    """

    representatives: ForegroundSamples
    labels: jnp.ndarray
    counts: jnp.ndarray
    pixel: jnp.ndarray
    height: int = struct.field(pytree_node=False, default=0)
    width: int = struct.field(pytree_node=False, default=0)
    max_samples: int = struct.field(pytree_node=False, default=0)
    alpha_bins: int = struct.field(pytree_node=False, default=1)

    @property
    def num_cast(self) -> int:
        """c, the rays composited per TF (covered clusters)."""
        return int(self.representatives.values.shape[0])


def partial_cluster_view(clustered, scale: int) -> PartialClusterView:
    """Restrict a :class:`~pixorjax.applications.ClusteredView` of the full-res view to the
    sampling pattern (host-side setup, once per view and scale): keep the foreground
    pattern pixels, the clusters they belong to and only those clusters' representatives."""
    height, width = clustered.height, clustered.width
    pix = lowres_pixels(height, width, scale)
    view = clustered.view
    fg_pixel = np.asarray(view.index, np.int64)
    row_of = np.full(height * width, -1, np.int64)
    row_of[fg_pixel] = np.arange(fg_pixel.size)
    rows = row_of[pix]
    low = np.flatnonzero(rows >= 0)  # low-res pixels whose ray meets a sample
    rows = rows[low]
    covered, local = np.unique(np.asarray(view.labels)[rows], return_inverse=True)
    reps = view.representatives
    at = covered if view.order is None else np.asarray(view.order)[covered]  # their rows
    length = np.asarray(reps.length)[at]
    keep_w = max(1, int(length.max())) if covered.size else 1
    sub = ForegroundSamples(values=jnp.asarray(np.asarray(reps.values)[at, :keep_w]),
                            length=jnp.asarray(length, jnp.int32),
                            index=jnp.arange(covered.size, dtype=jnp.int32),
                            num_rays=int(covered.size))
    return PartialClusterView(
        representatives=sub, labels=jnp.asarray(local.reshape(-1), jnp.int32),
        counts=jnp.asarray(np.asarray(view.counts)[rows], jnp.int32),
        pixel=jnp.asarray(low, jnp.int32), height=height // scale, width=width // scale,
        max_samples=view.max_samples, alpha_bins=view.alpha_bins)


def make_partial_cluster_fn(cfg: ClusterRenderConfig = DEFAULT_CLUSTER):
    """Input (b), jitted once per configuration:
    ``fn(pview: PartialClusterView, tf) -> float32 RGBA [H / s, W / s, 4]``.

    Composites only ``pview``'s representatives (the covered clusters), gives each
    foreground pattern pixel its cluster's RGB and its own Eq. 4 alpha; background 0.
    """
    recomposite = make_recomposite_fn(cfg.render)

    def fn(pv: PartialClusterView, tf: TransferFunction):
        out = jnp.zeros((pv.height * pv.width, 4), jnp.float32)
        if pv.labels.shape[0] == 0:  # static: no foreground pixel on the pattern
            return out.reshape(pv.height, pv.width, 4)
        rgb = recomposite(pv.representatives, tf)[pv.labels, :3]
        alpha = ray_alpha(pv.counts, tf, pv.max_samples, alpha_bins=pv.alpha_bins,
                          mode=cfg.alpha_mode, step=cfg.render.step)
        rgba = jnp.concatenate([rgb, alpha[:, None]], axis=-1)
        return out.at[pv.pixel].set(rgba).reshape(pv.height, pv.width, 4)

    return jax.jit(fn)


def partial_cluster(clustered, tf: TransferFunction, scale: int,
                    cfg: ClusterRenderConfig = DEFAULT_CLUSTER) -> jnp.ndarray:
    """Input (b) of one TF, float32 [H / s, W / s, 4] (convenience; for timing build
    :func:`partial_cluster_view` and :func:`make_partial_cluster_fn` once)."""
    return _cached_cluster_fn(cfg)(partial_cluster_view(clustered, scale), tf)


@functools.lru_cache(maxsize=8)
def _cached_cluster_fn(cfg: ClusterRenderConfig):
    return make_partial_cluster_fn(cfg)


# --------------------------------------------------------------------------- training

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
      loss: "l1" (EnhanceNet's pixel loss family; robust on large empty backgrounds) or
        "l2".
      background_weight: weight of a pixel whose target is empty in the loss (1: the
        plain mean; :func:`pixorjax.learn.sr_pairs.masked_loss`).
      views: random views of the training images.
      tfs_per_view: random TFs per view (images = views * tfs_per_view * colors_per_tf).
      colors_per_tf: colourings of each TF (1: one exact DVR per image; more: each view
        sampled once and every image made from its cached samples,
        :func:`pixorjax.learn.sr_pairs.pair_images`).
      size: image side of the full-res training images.
      distance: camera distance.
      step: sample spacing in voxel units of the exact renders.
      seed: fixes the views, the TFs, the initialisation and the crops.
      log_every: steps between history records (and progress updates).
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

    def __post_init__(self):
        for name in ("steps", "batch", "views", "tfs_per_view", "colors_per_tf", "size",
                     "log_every"):
            v = getattr(self, name)
            if not _is_int(v) or v < 1:
                raise ValueError(f"SRTrainConfig.{name} must be a positive integer, got {v!r}")
        if self.patch is not None and (not _is_int(self.patch) or self.patch < 1):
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
        if not self.distance > 0 or not self.step > 0:
            raise ValueError("SRTrainConfig.distance and step must be > 0")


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


def render_training_images(volume, palette: Palette, cfg: SRTrainConfig, *, progress=None
                           ) -> np.ndarray:
    """Full-res exact DVR images of ``cfg.views`` random views under ``cfg.tfs_per_view``
    random TFs each (the pattern images follow with :func:`lowres_image`, one set for
    every scale): float32, [views * tfs_per_view, size, size, 4].

    ``progress``: optional ``progress(done, total)`` after each image.
    """
    k_views, k_tfs, _, _ = _keys(cfg.seed)
    views = random_views(k_views, cfg.views)
    if cfg.colors_per_tf > 1:  # cached samples: one sampling pass a view
        return pair_images(volume, palette, views, cfg.tfs_per_view, k_tfs, size=cfg.size,
                           colors_per_tf=cfg.colors_per_tf, distance=cfg.distance,
                           step=cfg.step, progress=progress)
    render = cached_fn(make_render_fn, RenderConfig(step=cfg.step))
    tf_keys = jax.random.split(k_tfs, cfg.views * cfg.tfs_per_view)
    out, total = [], cfg.views * cfg.tfs_per_view
    for v, (az, el) in enumerate(views):
        cam = Camera.orbit(float(az), float(el), cfg.distance, size=(cfg.size, cfg.size))
        for t in range(cfg.tfs_per_view):
            tf = random_tf(tf_keys[v * cfg.tfs_per_view + t], palette)
            out.append(np.asarray(render(volume, cam, tf)))
            if progress is not None:
                progress(len(out), total)
    return np.stack(out)


def _split(model):
    return nnx.split(model, nnx.Param, ...)


def make_sr_train_step(graphdef, tx, scale: int, patch: int | None, batch: int, loss: str,
                       background_weight: float = 1.0):
    """The jitted step: ``step(params, rest, opt, key, low, full) -> (params, opt, loss)``
    with ``low`` float32 [N, h, w, 4] and ``full`` [N, h s, w s, 4]; the step draws
    ``batch`` aligned random crops (``patch`` low-res pixels a side) from them."""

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

    def loss_fn(params, rest, x, y):
        pred = nnx.merge(graphdef, params, rest)(x)
        if background_weight != 1.0:
            return masked_loss(pred, y, loss, background_weight)
        d = pred - y
        return jnp.mean(jnp.abs(d)) if loss == "l1" else jnp.mean(d * d)

    @jax.jit
    def step(params, rest, opt, key, low, full):
        x, y = crops(key, low, full)
        value, grads = jax.value_and_grad(loss_fn)(params, rest, x, y)
        updates, opt = tx.update(grads, opt, params)
        return optax.apply_updates(params, updates), opt, value

    return step


@functools.lru_cache(maxsize=16)
def _train_fns(sr_cfg: SRConfig, patch: int | None, batch: int, loss: str,
               background_weight: float = 1.0):
    """The jitted step of a configuration, built once (sweeps and tests reuse it); the
    learning rate is read from the optimizer state (``inject_hyperparams``)."""
    graphdef = _split(create_sr(sr_cfg, jax.random.key(0)))[0]
    tx = optax.inject_hyperparams(optax.adam)(learning_rate=1.0)
    return make_sr_train_step(graphdef, tx, sr_cfg.scale, patch, batch, loss,
                              background_weight)


def train_sr(images, sr_cfg: SRConfig, cfg: SRTrainConfig, *, metadata: dict | None = None,
             out=None, progress: bool = True, log=None):
    """Train an :class:`SRNet` on full-res exact images and their pattern images.

    Args:
      images: float32, full-res exact DVR images, [N, H, W, 4] (H, W divisible by s).
      sr_cfg, cfg: network and training settings.
      metadata: :func:`sr_metadata` of the scene (saved with the checkpoint; required
        with ``out``).
      out: optional checkpoint folder, written atomically at the end (and on
        KeyboardInterrupt, with the steps done).
      progress: show a tqdm bar with the loss.
      log: optional ``log(record)`` for each history record.

    Returns:
      (model, history): the trained model and a list of dicts (step, loss: mean training
      loss since the previous record, seconds: training wall time).
    """
    full = np.asarray(images, np.float32)
    if full.ndim != 4 or full.shape[-1] != sr_cfg.channels or full.shape[0] < 1:
        raise ValueError(f"images must have shape [N, H, W, {sr_cfg.channels}], "
                         f"got {full.shape}")
    if out is not None and metadata is None:
        raise ValueError("saving a checkpoint needs the scene metadata (sr_metadata)")
    low = lowres_image(full, sr_cfg.scale)
    _, _, k_init, k_crops = _keys(cfg.seed)
    graphdef, params, rest = _split(create_sr(sr_cfg, k_init))
    opt = optax.inject_hyperparams(optax.adam)(learning_rate=cfg.lr).init(params)
    step = _train_fns(sr_cfg, cfg.patch, cfg.batch, cfg.loss, cfg.background_weight)
    low_j, full_j = jnp.asarray(low), jnp.asarray(full)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.steps, desc=f"super-resolution x{sr_cfg.scale}", unit="step")
    history, pending, seconds, done = [], [], 0.0, 0
    t0 = time.perf_counter()
    try:
        while done < cfg.steps:
            params, opt, loss = step(params, rest, opt, jax.random.fold_in(k_crops, done),
                                     low_j, full_j)
            pending.append(loss)  # no host sync per step
            done += 1
            over = cfg.max_time_s is not None and time.perf_counter() - t0 > cfg.max_time_s
            if done % cfg.log_every == 0 or done == cfg.steps or over:
                losses = jax.device_get(pending)
                seconds = time.perf_counter() - t0
                record = {"step": done, "loss": float(np.mean(losses)), "seconds": seconds}
                history.append(record)
                if log is not None:
                    log(dict(record))
                if bar is not None:
                    bar.set_postfix(loss=f"{record['loss']:.3e}")
                    bar.update(len(pending))
                pending = []
            if over:
                break
    except KeyboardInterrupt:
        if out is not None and done:
            save_sr(out, nnx.merge(graphdef, params, rest), cfg, metadata, history)
        raise
    finally:
        if bar is not None:
            bar.close()
    model = nnx.merge(graphdef, params, rest)
    if out is not None:
        save_sr(out, model, cfg, metadata, history)
    return model, history


# --------------------------------------------------------------------------- checkpoints

def sr_metadata(volume, palette: Palette, scale: int, cfg: SRTrainConfig) -> dict:
    """What an SR checkpoint must match: the scene (:func:`pixorjax.train.scene_metadata`:
    volume digest, shape, groups, partition, step), the scale and the image size and
    camera distance of the training images."""
    from pixorjax.train import scene_metadata

    meta = scene_metadata(volume, palette, cfg.step)
    meta.pop("align")  # pattern alignment: PixOrNet's, not the SR network's
    return {**meta, "scale": int(scale), "size": int(cfg.size),
            "distance": float(cfg.distance)}


def save_sr(out, model: SRNet, cfg: SRTrainConfig, metadata: dict, history=()) -> Path:
    """Write ``out/`` atomically (a temporary folder, then renames): ``params/`` (orbax)
    and ``config.json`` (format, SRConfig, SRTrainConfig, scene metadata, history)."""
    from pixorjax.train import write_checkpoint

    conf = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
            "model": dataclasses.asdict(model.cfg), "train": dataclasses.asdict(cfg),
            "scene": metadata, "history": list(history)}
    return write_checkpoint(out, {"params": nnx.to_pure_dict(nnx.state(model, nnx.Param))},
                            conf)


_SR_FIELDS = {"model": dict, "train": dict, "scene": dict, "history": list}


def read_sr_config(path) -> dict:
    """The ``config.json`` of an SR checkpoint folder (format and fields checked; after
    a save that died, of its newest complete state), without loading."""
    from pixorjax.checkpoint import locate
    from pixorjax.train import _read_config

    return _read_config(locate(path, "super-resolution"), CHECKPOINT_FORMAT,
                        CHECKPOINT_VERSION, "super-resolution", _SR_FIELDS)


def load_sr(path, metadata: dict | None = None):
    """Load an SR checkpoint (files checked against its manifest, see
    :mod:`pixorjax.checkpoint`); refuse (ValueError naming the fields) one whose scene
    metadata differs from ``metadata`` (compared on the keys ``metadata`` holds), and
    damaged files (ValueError naming the file).

    Returns:
      (model, config dict).
    """
    from pixorjax import checkpoint as ckpt
    from pixorjax.train import _check_scene

    path = ckpt.locate(path, "super-resolution")
    ckpt.verify(path)
    conf = read_sr_config(path)
    _check_scene(path, conf, metadata)
    try:
        model = create_sr(SRConfig(**conf["model"]), jax.random.key(0))
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path / 'config.json'}: damaged 'model' settings ({err})") from None
    state = nnx.state(model, nnx.Param)
    restored = ckpt.restore_tree(path, "params", nnx.to_pure_dict(state))
    nnx.replace_by_pure_dict(state, restored)
    nnx.update(model, state)
    return model, conf


# --------------------------------------------------------------------------- evaluation

def _scores(ref, img) -> dict:
    from pixorjax.image import psnr, ssim

    return {"psnr": psnr(ref, img), "ssim": ssim(ref, img)}


def evaluate_superres(model, volume, palette: Palette, sr_models: dict, views, *,
                      tfs_per_view: int = 2, size: int = 256, distance: float = 3.5,
                      step: float = 1.0, align: str = "first", ratio: float = 0.085,
                      kmeans: str = "minibatch", seed: int = 0, repeats: int = 3,
                      features=None, log=None) -> dict:
    """Latency and quality of super-resolution from inputs (a) and (b) (paper Sec. 5.5).

    For each view, the clustering is fitted once (setup, reported apart); then for each
    of ``tfs_per_view`` random TFs and each scale of ``sr_models``: the median time of
    the full-res exact DVR (once per view), of input (a) by DVR of the pattern's rays and
    by recompositing their cached samples, of input (b), of the SR network and of the
    bicubic upsampling; and PSNR/SSIM against the full-res exact image of SR(a), SR(b),
    bicubic(a) and bicubic(b).

    Args:
      model: a trained PixOrOpNet of ``volume`` (None with ``features``).
      volume, palette: the scene and its colour groups.
      sr_models: {scale: trained SRNet}.
      views: float, (azimuth, elevation) in degrees, [V, 2].
      features: optional baseline features for the clustering (see
        :func:`pixorjax.applications.cluster_view_for`).
      log: optional ``log(str)``.

    Returns:
      dict with ``pairs`` (one per view and TF: view, per-scale timings ``time_s`` and
      ``scores``, rays cast), ``summary`` (per scale, medians), ``setup_s`` (per view)
      and ``images`` (numpy arrays of the first pair, per scale, for Fig. 7; not JSON).
    """
    from pixorjax.applications import ClusterSettings, cluster_view_for
    from pixorjax.bench import time_call

    say = log or (lambda s: None)
    if model is None and features is None:
        raise ValueError("the clustering of input (b) needs a trained PixOrNet model "
                         "(or baseline features); none was given")
    if not sr_models:
        raise ValueError("sr_models is empty: no super-resolution model to evaluate")
    scales = sorted(sr_models)
    for s in scales:
        check_scale(size, size, s)
    rcfg = RenderConfig(step=step)
    full_fn = cached_fn(make_render_fn, rcfg)
    exact_fns = {s: cached_partial_exact_fn(s, rcfg) for s in scales}
    recomposite = cached_fn(make_recomposite_fn, rcfg)
    cluster_fn = _cached_cluster_fn(ClusterRenderConfig(render=rcfg))
    sr_fns = {s: make_sr_fn(sr_models[s]) for s in scales}

    def up(x, s):
        return jnp.clip(upsample(jnp.asarray(x)[None], s)[0], 0.0, 1.0)

    up_fn = jax.jit(up, static_argnums=1)
    tf_keys = jax.random.split(jax.random.key(seed), len(views) * tfs_per_view)
    pairs, setups, images = [], [], {}
    for v, (az, el) in enumerate(np.asarray(views, np.float64)):
        settings = ClusterSettings(ratio=ratio, size=size, view=(float(az), float(el)),
                                   distance=distance, step=step, align=align, kmeans=kmeans,
                                   seed=seed)
        cam = Camera.orbit(float(az), float(el), distance, size=(size, size))
        try:
            cv = cluster_view_for(model, volume, palette, settings, features=features)
        except ValueError as err:  # an empty view
            say(f"  view ({az:.1f}, {el:.1f}) skipped: {err}")
            continue
        setup = {"view": [float(az), float(el)], **cv.setup_s,
                 "foreground_rays": int(cv.index.size), "clusters": cv.num_clusters}
        per_scale = {}
        for s in scales:
            t0 = time.perf_counter()
            pv = partial_cluster_view(cv, s)
            setup[f"partial_view_x{s}"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            fgp = pattern_foreground(volume, cam, palette.edges, s, rcfg, align=align)
            setup[f"pattern_samples_x{s}"] = time.perf_counter() - t0
            per_scale[s] = (pv, fgp)
        setups.append(setup)
        t_full = None
        for t in range(tfs_per_view):
            tf = random_tf(tf_keys[v * tfs_per_view + t], palette)
            ref = np.asarray(full_fn(volume, cam, tf))
            if t_full is None:
                t_full = time_call(full_fn, volume, cam, tf, repeats=repeats)["median_s"]
            pair = {"view": [float(az), float(el)], "tf": t, "full_dvr_s": t_full,
                    "scales": {}}
            for s in scales:
                pv, fgp = per_scale[s]
                h, w = size // s, size // s
                a = exact_fns[s](volume, cam, tf)
                a_cached = recomposite(fgp, tf).reshape(h, w, 4)
                b = cluster_fn(pv, tf)
                sr_a, sr_b = sr_fns[s](a), sr_fns[s](b)
                bic_a, bic_b = up_fn(a, s), up_fn(b, s)
                times = {
                    "partial_a_dvr": time_call(exact_fns[s], volume, cam, tf,
                                               repeats=repeats)["median_s"],
                    "partial_a_cached": time_call(recomposite, fgp, tf,
                                                  repeats=repeats)["median_s"],
                    "partial_b_cluster": time_call(cluster_fn, pv, tf,
                                                   repeats=repeats)["median_s"],
                    "sr": time_call(sr_fns[s], a, repeats=repeats)["median_s"],
                    "bicubic": time_call(up_fn, a, s, repeats=repeats)["median_s"],
                }
                for k in ("partial_a_dvr", "partial_a_cached", "partial_b_cluster"):
                    times[f"total_{k.removeprefix('partial_')}"] = times[k] + times["sr"]
                scores = {"sr_a": _scores(ref, sr_a), "sr_b": _scores(ref, sr_b),
                          "bicubic_a": _scores(ref, bic_a), "bicubic_b": _scores(ref, bic_b),
                          "input_b_vs_a": _scores(np.asarray(a), np.asarray(b))}
                # the same input (a), composited from cached samples: a check, not a score
                pair_check = float(np.max(np.abs(np.asarray(a) - np.asarray(a_cached))))
                rays = {"pattern": h * w, "pattern_foreground": int(pv.pixel.shape[0]),
                        "cast_a": h * w, "cast_a_cached": int(fgp.values.shape[0]),
                        "cast_b": pv.num_cast}
                pair["scales"][str(s)] = {"time_s": times, "scores": scores, "rays": rays,
                                          "input_a_cached_max_abs_diff": pair_check}
                ms = {k: v * 1e3 for k, v in times.items()}
                say(f"  view ({az:6.1f}, {el:5.1f}) tf {t} x{s}: (a) "
                    f"{ms['partial_a_dvr']:7.2f} ms, (b) {ms['partial_b_cluster']:7.2f} ms "
                    f"({pv.num_cast} rays), SR {ms['sr']:7.2f} ms; PSNR SR(a) "
                    f"{scores['sr_a']['psnr']:.2f}, SR(b) {scores['sr_b']['psnr']:.2f}, "
                    f"bicubic(a) {scores['bicubic_a']['psnr']:.2f} dB")
                if not pairs:  # the first pair's images, for Fig. 7
                    images[str(s)] = {
                        "exact": ref, "input_a": np.asarray(a), "input_b": np.asarray(b),
                        "bicubic_a": np.asarray(bic_a), "sr_a": np.asarray(sr_a),
                        "sr_b": np.asarray(sr_b), "scores": scores}
            pairs.append(pair)
    return {"pairs": pairs, "summary": summarize(pairs), "setup_s": setups,
            "config": {"tfs_per_view": tfs_per_view, "size": size, "distance": distance,
                       "step": step, "align": align, "ratio": ratio, "kmeans": kmeans,
                       "seed": seed, "repeats": repeats, "scales": scales},
            "images": images}


def summarize(pairs) -> dict:
    """Per scale: median of every timing and score over the pairs (and the count)."""
    out = {}
    for s in sorted({s for p in pairs for s in p["scales"]}, key=int):
        rows = [p["scales"][s] for p in pairs if s in p["scales"]]
        t = {k: float(np.median([r["time_s"][k] for r in rows])) for k in rows[0]["time_s"]}
        t["full_dvr"] = float(np.median([p["full_dvr_s"] for p in pairs]))
        sc = {m: {k: float(np.median([r["scores"][m][k] for r in rows]))
                  for k in ("psnr", "ssim")} for m in rows[0]["scores"]}
        rays = {k: float(np.median([r["rays"][k] for r in rows])) for k in rows[0]["rays"]}
        out[s] = {"pairs": len(rows), "median_time_s": t, "median_scores": sc,
                  "median_rays": rays}
    return out


# --------------------------------------------------------------------------- figures

def plot_latency(summary: dict, path, title: str = "") -> Path:
    """Fig. 6: median latency per scale, stacked partial image + SR, next to full DVR."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pixorjax.classifiers.tables import _save

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    bars = [("(a) ray-cast", "partial_a_dvr"), ("(a) cached", "partial_a_cached"),
            ("(b) cluster", "partial_b_cluster")]
    scales = list(summary)
    fig, ax = plt.subplots(figsize=(2.2 + 2.4 * len(scales), 3.6))
    width = 0.2
    for i, s in enumerate(scales):
        t = summary[s]["median_time_s"]
        ax.bar(i - 1.5 * width, t["full_dvr"] * 1e3, width, color="0.6",
               label="full-res DVR" if i == 0 else None)
        for j, (name, key) in enumerate(bars):
            x = i + (j - 0.5) * width
            ax.bar(x, t[key] * 1e3, width, color=f"C{j}", label=name if i == 0 else None)
            ax.bar(x, t["sr"] * 1e3, width, bottom=t[key] * 1e3, color=f"C{j}", alpha=0.4,
                   hatch="//", label="+ SR network" if i == 0 and j == 2 else None)
    ax.set_xticks(range(len(scales)), [f"x{s}" for s in scales])
    ax.set_ylabel("median latency (ms)")
    ax.set_title(title or "partial image + super-resolution")
    ax.legend(fontsize=7)
    fig.tight_layout()
    out = _save(fig, path)
    plt.close("all")
    return out


def plot_comparison(images: dict, path, title: str = "") -> Path:
    """Fig. 7: per scale, exact | input (a) | bicubic(a) | SR(a) | input (b) | SR(b)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pixorjax.classifiers.tables import _save
    from pixorjax.image import over_background

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cols = [("exact", "exact DVR", None), ("input_a", "input (a)", None),
            ("bicubic_a", "bicubic (a)", "bicubic_a"), ("sr_a", "SR (a)", "sr_a"),
            ("input_b", "input (b)", "input_b_vs_a"), ("sr_b", "SR (b)", "sr_b")]
    scales = list(images)
    fig, axes = plt.subplots(len(scales), len(cols), figsize=(2.0 * len(cols),
                                                               2.5 * len(scales)),
                             squeeze=False)
    for r, s in enumerate(scales):
        im = images[s]
        for c, (key, name, score) in enumerate(cols):
            ax = axes[r, c]
            ax.imshow(np.clip(over_background(im[key]), 0, 1), interpolation="nearest")
            label = f"{name} x{s}" if key != "exact" else name
            if score is not None:
                sc = im["scores"][score]
                label += f"\n{sc['psnr']:.2f} dB" + (" vs (a)" if key == "input_b" else "")
            ax.set_title(label, fontsize=7)
            ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    out = _save(fig, path)
    plt.close("all")
    return out
