"""Fitting a transfer function to a target image by gradient descent through the exact DVR.

The exact renderer is differentiable in every TF field (``RenderConfig(differentiable=
True)``: a fixed-length scan instead of the early-exit loop). :func:`fit_tf` optimises
some of the TF's fields (by default the group colours and opacity ranges; the partition
``edges`` is never fitted: the image is piecewise constant in it) with optax Adam on the
mean squared error between the rendered and the target image. Each fitted field lives in
logit space, ``field = sigmoid(logit)``, so that every iterate is a valid TF (values in
(0, 1)) without clipping.

Pipeline layer: the step is built and jitted once per (fields, render settings, rays per
step) by :func:`make_fit_fns`; the loop runs on the host and records the loss.

Arrays are "dtype, meaning, [shape]"; R rays (pixels), C target channels (3: RGB, 4:
premultiplied RGBA).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from pixorjax.core.camera import Camera, generate_rays
from pixorjax.core.tf import TransferFunction, check_tf
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.exact import cached_fn, make_render_fn, make_render_rays_fn

FIT_FIELDS = ("colors", "alpha_range", "control")
"""The TF fields :func:`fit_tf` can optimise (``edges`` is not differentiable usefully)."""

LOGIT_EPS = 1e-3
"""Values are clipped to [eps, 1 - eps] before the logit, so that 0 and 1 start finite."""


def to_logits(tf: TransferFunction, fields) -> dict:
    """The fitted parameters of ``tf``: {field: float32 logit(value), [shape of field]}."""
    return {f: jax.scipy.special.logit(jnp.clip(jnp.asarray(getattr(tf, f), jnp.float32),
                                                LOGIT_EPS, 1.0 - LOGIT_EPS))
            for f in fields}


def from_logits(base: TransferFunction, logits: dict) -> TransferFunction:
    """``base`` with each field of ``logits`` replaced by ``sigmoid(logit)`` (in (0, 1))."""
    return base.replace(**{f: jax.nn.sigmoid(v) for f, v in logits.items()})


def image_loss(rendered, target):
    """float32 scalar, mean squared error over the target's channels.

    Args:
      rendered: float32, premultiplied RGBA, [..., 4].
      target: float32, RGB or premultiplied RGBA, [..., C] with C in (3, 4).
    """
    c = target.shape[-1]
    return jnp.mean((rendered[..., :c] - target) ** 2)


@dataclasses.dataclass(frozen=True)
class FitFns:
    """The jitted pieces of a fit (see :func:`make_fit_fns`); every array operation of
    :func:`fit_tf` happens inside one of them (no op-by-op dispatch, so no compilation of
    one small program per operation).

    Attributes:
      tx: the optax optimizer (Adam; its learning rate is a hyper-parameter in the state,
        so one compiled step serves every rate).
      init: ``init(base, volume, camera, target, lr) -> (logits, opt_state, rays,
        target_rays)``: the starting logits of ``base``, the optimizer state with
        learning rate ``lr``, the camera's rays and the target as float32 [R, C].
      step: ``step(logits, opt_state, key, i, base, volume, rays, target) -> (logits,
        opt_state, loss)``: Adam update ``i`` on the loss of ``rays`` (all of them, or a
        random subset drawn from ``fold_in(key, i)``), the loss before the update.
      tf: ``tf(base, logits) -> TransferFunction`` (:func:`from_logits`).
      value_and_grad: ``value_and_grad(logits, base, volume, rays, target) -> (loss,
        grads)`` over all the rays given (no update).
    """

    tx: optax.GradientTransformation
    init: object
    step: object
    tf: object
    value_and_grad: object


@functools.lru_cache(maxsize=16)
def make_fit_fns(fields: tuple[str, ...], cfg: RenderConfig, rays_per_step: int | None = None
                 ) -> FitFns:
    """Build the fit's optimizer and jitted functions once per configuration.

    Args:
      fields: static, the TF fields fitted (a subset of :data:`FIT_FIELDS`).
      cfg: static, the exact renderer's settings (must be differentiable).
      rays_per_step: static, rays of each step's random subset; None uses every ray.
    """
    if not cfg.differentiable:
        raise ValueError("cfg: the fit renders through the scan path; "
                         "use RenderConfig(differentiable=True, ...)")
    render = make_render_rays_fn(cfg)
    tx = optax.inject_hyperparams(optax.adam)(learning_rate=1.0)

    def init(base, volume, camera, target, lr):
        logits = to_logits(base, fields)
        opt_state = tx.init(logits)
        hp = dict(opt_state.hyperparams, learning_rate=jnp.asarray(lr, jnp.float32))
        rays = generate_rays(camera, volume.box_min, volume.box_max)
        target = jnp.asarray(target, jnp.float32)
        return (logits, opt_state._replace(hyperparams=hp), rays,
                target.reshape(-1, target.shape[-1]))

    def loss_fn(logits, base, volume, rays, target):
        return image_loss(render(volume, rays, from_logits(base, logits)), target)

    grad_fn = jax.value_and_grad(loss_fn)

    def step(logits, opt_state, key, i, base, volume, rays, target):
        if rays_per_step is not None:
            idx = jax.random.choice(jax.random.fold_in(key, i), target.shape[0],
                                    (rays_per_step,), replace=False)
            rays = jax.tree.map(lambda x: x[idx], rays)
            target = target[idx]
        loss, grads = grad_fn(logits, base, volume, rays, target)
        updates, opt_state = tx.update(grads, opt_state, logits)
        return optax.apply_updates(logits, updates), opt_state, loss

    return FitFns(tx=tx, init=jax.jit(init), step=jax.jit(step),
                  tf=jax.jit(lambda base, logits: from_logits(base, logits)),
                  value_and_grad=jax.jit(grad_fn))


def _check_fields(params) -> tuple[str, ...]:
    if isinstance(params, str):
        params = (params,)
    try:
        fields = tuple(params)
    except TypeError:
        raise ValueError(f"params must be a sequence of TF field names, got {params!r}") from None
    bad = [f for f in fields if f not in FIT_FIELDS]
    if not fields or bad or len(set(fields)) != len(fields):
        raise ValueError(f"params must name distinct fields among {', '.join(FIT_FIELDS)}, "
                         f"got {list(fields)}")
    return fields


def _check_target(target, camera: Camera) -> np.ndarray:
    t = np.asarray(target, np.float32)
    want = (camera.height, camera.width)
    if t.ndim != 3 or t.shape[:2] != want or t.shape[2] not in (3, 4):
        raise ValueError(f"target must be an RGB or RGBA image of the camera's size, shape "
                         f"[{want[0]}, {want[1]}, 3 or 4], got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("target has non-finite values")
    return t


@dataclasses.dataclass(frozen=True)
class FitConfig:
    """Settings of :func:`fit_tf`, validated once.

    Attributes:
      steps: Adam steps (>= 1).
      lr: Adam's learning rate in logit space (> 0).
      params: the fitted fields, among :data:`FIT_FIELDS`.
      rays_per_step: optional, each step's loss on this many random pixels (a stochastic
        fit, cheaper per step on large images); None uses every pixel.
      render: the renderer's settings (``differentiable`` is set to True).
    """

    steps: int = 200
    lr: float = 0.05
    params: tuple[str, ...] = ("colors", "alpha_range")
    rays_per_step: int | None = None
    render: RenderConfig = RenderConfig(differentiable=True)

    def __post_init__(self):
        steps, lr, r = self.steps, self.lr, self.rays_per_step
        if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
            raise ValueError(f"steps must be an integer >= 1, got {steps!r}")
        if not (isinstance(lr, (int, float, np.floating)) and math.isfinite(lr) and lr > 0):
            raise ValueError(f"lr must be a finite number > 0, got {lr!r}")
        object.__setattr__(self, "params", _check_fields(self.params))
        if r is not None and (isinstance(r, bool) or not isinstance(r, (int, np.integer))
                              or r < 1):
            raise ValueError(f"rays_per_step must be None or an integer >= 1, got {r!r}")
        object.__setattr__(self, "steps", int(steps))
        object.__setattr__(self, "lr", float(lr))
        object.__setattr__(self, "rays_per_step", None if r is None else int(r))
        object.__setattr__(self, "render",
                           dataclasses.replace(self.render, differentiable=True))


def fit_tf(volume, camera: Camera, target, init_tf: TransferFunction,
           cfg: FitConfig | None = None, *, key: jax.Array | None = None, callback=None,
           **settings):
    """Fit a TF so that the exact DVR of ``volume`` from ``camera`` matches ``target``.

    Args:
      volume: the scene.
      camera: the view of the target image.
      target: float, the image to match, RGB [H, W, 3] (compared with the rendered
        premultiplied RGB, i.e. over black) or premultiplied RGBA [H, W, 4].
      init_tf: the starting TF; its ``edges`` and the fields not in ``params`` are kept.
      cfg: the fit's settings (:class:`FitConfig`); or give its fields as ``settings``
        (``steps=``, ``lr=``, ``params=``, ``rays_per_step=``, ``render=``).
      key: a ``jax.random.key``; required with ``rays_per_step`` (the same key gives the
        same fit).
      callback: optional ``callback(step, loss)`` after each step (progress output).

    Returns:
      (tf, history): the fitted TransferFunction (the last iterate) and a dict with
      ``loss`` (float, the loss before each step, [steps]), ``final_loss`` (float, the
      fitted TF's loss over every pixel, rendered by the forward renderer), ``params``,
      ``lr``, ``steps`` and ``seconds``.

    Raises ValueError naming the argument for a bad value.
    """
    if cfg is not None and settings:
        raise ValueError(f"give cfg or its fields, not both (got {sorted(settings)})")
    cfg = cfg if cfg is not None else FitConfig(**settings)
    if not isinstance(camera, Camera):
        raise ValueError(f"camera must be a pixorjax Camera, got {type(camera).__name__}")
    if not isinstance(init_tf, TransferFunction):
        raise ValueError(f"init_tf must be a TransferFunction, got {type(init_tf).__name__}")
    check_tf(init_tf, what="init_tf")
    t = _check_target(target, camera)
    num_rays = camera.height * camera.width
    if cfg.rays_per_step is not None:
        if cfg.rays_per_step > num_rays:
            raise ValueError(f"rays_per_step must be None or an integer in [1, {num_rays}] "
                             f"(the image's pixels), got {cfg.rays_per_step!r}")
        if key is None:
            raise ValueError("key: a jax.random.key is needed to draw each step's pixels "
                             "(rays_per_step is set)")
    return _fit(volume, camera, t, init_tf, cfg, key, callback)


def _fit(volume, camera, t, init_tf, cfg: FitConfig, key, callback):
    """The optimisation of :func:`fit_tf` (arguments checked)."""
    fields, steps, lr, rays_per_step = cfg.params, cfg.steps, cfg.lr, cfg.rays_per_step
    rcfg = cfg.render
    fns = make_fit_fns(fields, rcfg, rays_per_step)
    base = init_tf.replace(**{f: jnp.asarray(getattr(init_tf, f), jnp.float32) for f in fields})
    t0 = time.perf_counter()
    logits, opt_state, rays, target_rays = fns.init(base, volume, camera, t, float(lr))
    key = key if key is not None else jax.random.key(0)  # unused without rays_per_step
    losses = []
    for i in range(int(steps)):
        logits, opt_state, loss = fns.step(logits, opt_state, key, i, base, volume, rays,
                                           target_rays)
        losses.append(float(loss))
        if callback is not None:
            callback(i, losses[-1])
    fitted = fns.tf(base, logits)
    # the whole image through the forward renderer (the compiled function pj.render uses
    # with these settings)
    image = cached_fn(make_render_fn, dataclasses.replace(rcfg, differentiable=False))(
        volume, camera, fitted)
    c = t.shape[-1]
    final = float(np.mean((np.asarray(image, np.float64)[..., :c] - t) ** 2))
    seconds = time.perf_counter() - t0
    history = {"loss": losses, "final_loss": final, "params": list(fields),
               "lr": float(lr), "steps": int(steps), "seconds": seconds}
    return fitted, history
