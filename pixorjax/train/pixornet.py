"""Training PixOrNet+OpNet (paper Sec. 4.3): MSE on test cases, Adam with one learning
rate per network, early stopping on the validation loss, orbax checkpoints of the best
model.

The model supplies its batch function (test cases built inside the jitted step from a
data key, case ids and the pattern pool, :mod:`pixorjax.train.patterns`) and its loss
(the MSE of the per-group contributions); the loop is :func:`pixorjax.train.loop.fit`,
one epoch an evaluation period over a shuffled pass of the training case ids. The
checkpoint functions (:mod:`pixorjax.train.checkpoints`) are importable from here too,
so that this module is the one to import for PixOrNet's training and its runs.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from pixorjax.core import limits
from pixorjax.nets.pixornet import ModelConfig, create_model
from pixorjax.renderer.mesh import replicate, shard_rows
from pixorjax.train import loop
from pixorjax.train import patterns as data
from pixorjax.train.checkpoints import (
    check_resumable,
    restore_state,
    rewrite_history,
    run_progress,
    run_record,
    save_checkpoint,
)
from pixorjax.train.loop import RunOptions, Snapshot
from pixorjax.train.optim import adam, submodule_labels

__all__ = [
    "RECORD",
    "TrainConfig",
    "data_key",
    "loop_config",
    "make_train_step",
    "mean_loss",
    "precompile",
    "stop_reason",
    "train",
]


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Training settings.

    The paper's values are kept for batch (2048), patience (10), min_delta (3e-6) and
    epochs (1000). The learning rates were measured by ``experiments/train_sweep.py lr``
    (results/train_lr.json): with the same 3 minutes on the default scene, 5e-3 / 2.5e-3
    reached a validation MSE of 3.8e-4 and the paper's 4e-4 / 8e-5 reached 3.0e-3;
    reduce-on-plateau did not help at that budget. 600k test cases (the paper used 3M)
    make an epoch 196 steps, a few seconds here, so early stopping checks often.

    Attributes:
      num_cases: test cases over the three splits (4:1:1), at least
        ``limits.MIN_CASES`` (one validation and one test case) and at most
        ``limits.MAX_CASES`` (int32 case ids).
      batch: cases per step (paper 2048).
      epochs: upper bound on epochs (paper 1000).
      patience: epochs without an improvement of at least ``min_delta`` before stopping
        (paper 10 and 3e-6).
      lr_pixornet, lr_opnet: Adam learning rates (paper 4e-4 and 8e-5, which are slow
        for a run of minutes).
      lr_patience: after this many epochs without improvement both learning rates are
        multiplied by ``lr_decay`` (reduce on plateau); 0 keeps them constant (the paper).
      lr_decay: the factor of each reduction, in (0, 1].
      seed: fixes the model initialisation, the test cases and the shuffles.
      max_time_s: optional wall-time budget; training stops after the epoch that passes it.
    """

    num_cases: int = 600_000
    batch: int = 2048
    epochs: int = 1000
    patience: int = 10
    min_delta: float = 3e-6
    lr_pixornet: float = 5e-3
    lr_opnet: float = 2.5e-3
    lr_patience: int = 0
    lr_decay: float = 0.5
    seed: int = 0
    max_time_s: float | None = None

    def __post_init__(self):
        limits.check_seed(self.seed)
        limits.check_cases(self.num_cases, "num_cases")  # before any pattern is collected
        for name in ("batch", "epochs", "patience"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("lr_pixornet", "lr_opnet"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.lr_patience < 0:
            raise ValueError(f"lr_patience must be >= 0, got {self.lr_patience}")
        if not 0 < self.lr_decay <= 1:
            raise ValueError(f"lr_decay must be in (0, 1], got {self.lr_decay}")

    @property
    def rates(self) -> dict[str, float]:
        """The learning rate of each network (the labels of :func:`submodule_labels`)."""
        return {"pixornet": self.lr_pixornet, "opnet": self.lr_opnet}


RECORD = ("epoch", "train_loss", "val_loss", "seconds", "steps", "lr_scale")


def loop_config(cfg: TrainConfig, checkpoint_every_s: float | None = None) -> loop.LoopConfig:
    """The loop settings of a run with ``cfg``: one period an epoch, early stopping on an
    absolute improvement of ``min_delta``, both rates scaled on a plateau."""
    return loop.LoopConfig(max_periods=cfg.epochs, patience=cfg.patience,
                           min_delta=cfg.min_delta, lr_patience=cfg.lr_patience,
                           lr_decay=cfg.lr_decay, rates=tuple(cfg.rates.items()),
                           max_time_s=cfg.max_time_s, save_every_s=checkpoint_every_s,
                           record=RECORD, keep_best=True, desc="training")


def make_train_step(graphdef, tx, m: int) -> loop.StepFns:
    """The jitted training step and validation sum (:func:`pixorjax.train.loop.make_step`)
    with the test cases built inside: ``step(state, key, ids, pool) -> (state, loss)``,
    the loss the mean per-case MSE, and ``evaluate(state, key, ids, pool) -> the sum of
    per-case MSE`` (float32), with ``key`` the data key, ``ids`` int32 case ids [B] and
    ``pool`` int8 patterns [P, n]; ``tx`` updates both networks at their own rates
    (:func:`pixorjax.train.optim.adam`)."""

    def batch_fn(key, ids, pool):
        pattern, alphas, target, _ = data.cases(key, ids, pool, m)
        return pattern, alphas, target

    def loss_fn(model, batch):
        pattern, alphas, target = batch
        return jnp.mean((model(pattern, alphas) - target) ** 2)

    def sum_fn(model, batch):
        return loss_fn(model, batch) * batch[0].shape[0]

    step = loop.make_step(graphdef, tx, loss_fn, batch_fn).step
    return loop.StepFns(step, loop.make_evaluate(graphdef, sum_fn, batch_fn))


@functools.lru_cache(maxsize=16)
def _train_fns(model_cfg: ModelConfig) -> loop.StepFns:
    """The jitted step and evaluation of a model configuration, built once per config so
    that repeated runs (sweeps, resumes, tests) reuse the compiled programs. The Adam
    learning rates are read from the optimizer state (``inject_hyperparams``), so one
    step serves every rate."""
    graphdef = nnx.split(create_model(model_cfg, jax.random.key(0)), nnx.Param, ...)[0]
    tx = adam({"pixornet": 1.0, "opnet": 1.0}, submodule_labels)  # rates from the state
    return make_train_step(graphdef, tx, model_cfg.groups)


def _fresh(model_cfg: ModelConfig, cfg: TrainConfig, key):
    """(graphdef, the run's TrainState at step 0)."""
    return loop.init_state(create_model(model_cfg, key), adam(cfg.rates, submodule_labels))


def mean_loss(evaluate, state, pool, key, cfg: TrainConfig, split: str = "validation"
              ) -> float:
    """Mean per-case MSE of ``state`` over a split (``evaluate``: the sum over a batch,
    :func:`make_train_step`; the batches' sums added in float32)."""
    total, count = [], 0
    for ids in data.batch_ids(cfg.num_cases, split, cfg.batch):
        total.append(evaluate(state, key, ids, pool))
        count += ids.shape[0]
    return float(np.sum(jax.device_get(total))) / max(count, 1)


def _keys(seed: int):
    """(init, data, shuffle) keys of a run: the same seed gives the same run."""
    return jax.random.split(jax.random.key(seed), 3)


def data_key(seed: int) -> jax.Array:
    """The key that fixes every test case of a run with this seed (for evaluation)."""
    return _keys(seed)[1]


def _check_pool(pool, model_cfg: ModelConfig) -> np.ndarray:
    pool = np.asarray(pool)
    if pool.ndim != 2 or pool.shape[1] != model_cfg.samples:
        raise ValueError(f"pattern pool has shape {pool.shape}, the model expects "
                         f"[P, {model_cfg.samples}]")
    if pool.shape[0] == 0:
        raise ValueError("the pattern pool is empty: no view met a sample of any group")
    return data.trim(pool)  # same cases and outputs, less work (see data.trim)


def train(pool, model_cfg: ModelConfig, cfg: TrainConfig, *, metadata: dict,
          out=None, resume: bool = False, options: RunOptions | None = None):
    """Train a PixOrOpNet on test cases drawn from ``pool`` (paper Sec. 4.3); keep the
    best model.

    Args:
      pool: int8, unique ray patterns, [P, n] with n == model_cfg.samples.
      model_cfg, cfg: model and training settings.
      metadata: :func:`scene_metadata` of the scene (saved with the checkpoint).
      out: checkpoint folder: the best model, the latest training state, the config and
        the loss history; written atomically after an improvement once every
        ``options.checkpoint_every_s`` seconds, at the end, and on KeyboardInterrupt
        (the state after the last finished epoch, so ``resume`` continues exactly).
      resume: continue the run saved in ``out`` (same scene, model and training
        settings except ``epochs`` and ``max_time_s``; after a save that died, from its
        newest complete state; a v1 checkpoint too); the result equals an uninterrupted
        run. Without a checkpoint in ``out`` it raises ValueError (never a silent restart).
      options: RunOptions (default RunOptions()): progress bar; ``callback(record,
        model) -> dict | None`` after each epoch (a returned dict is merged into the
        epoch's history record; its time is not counted in the record's training
        ``seconds``); the checkpoint period; ``mesh``:
        data-parallel training on a 1-D device mesh
        (:func:`pixorjax.renderer.mesh.device_mesh`), the state and patterns replicated
        and each batch's cases split over the devices (the same steps and loss as on one
        device, up to float rounding; a batch the devices do not divide is replicated).

    Returns:
      (model, history): the best model and a list of per-epoch dicts (:data:`RECORD`:
      epoch, train_loss, val_loss, seconds, steps, lr_scale).
    """
    options = options if options is not None else RunOptions()
    pool = _check_pool(pool, model_cfg)
    k_init, k_data, k_shuffle = _keys(cfg.seed)
    graphdef, state = _fresh(model_cfg, cfg, k_init)
    start = Snapshot(state, None, [])
    if resume and out is None:
        raise ValueError("resume needs the checkpoint folder (out) of the run to continue")
    if resume:
        conf = check_resumable(out, model_cfg, cfg, metadata)
        latest, best = restore_state(out, conf, state)
        start = Snapshot(latest, best, conf["history"], run_progress(conf["run"]))
    fns, pool_j, place = _train_fns(model_cfg), jnp.asarray(pool), (lambda ids: ids)
    if options.mesh is not None:  # the step then computes where its inputs lie
        mesh = options.mesh
        start = dataclasses.replace(start, state=replicate(start.state, mesh),
                                    best=None if start.best is None else replicate(
                                        start.best, mesh))
        pool_j, place = replicate(pool_j, mesh), (lambda ids: shard_rows(ids, mesh))

    def feed(epoch, _steps):
        return ((k_data, place(ids), pool_j) for ids in data.batch_ids(
            cfg.num_cases, "train", cfg.batch, shuffle_key=jax.random.fold_in(k_shuffle, epoch)))

    end = loop.fit(fns.step, start, feed, loop_config(cfg, options.checkpoint_every_s),
                   lambda st: mean_loss(fns.evaluate, st, pool_j, k_data, cfg),
                   _hooks(graphdef, out, (model_cfg, cfg, metadata), options))
    if out is not None and end.history and options.callback is not None:
        rewrite_history(out, end.history)  # with the callback's fields, by the final state
    return loop.merge(graphdef, end.state, end.best), end.history


def _hooks(graphdef, out, settings: tuple, options: RunOptions) -> loop.Hooks:
    """The loop hooks of a run: the bar, the callback on the model, the checkpoints."""
    callback = options.callback

    def on_record(record, state):
        return callback(record, loop.merge(graphdef, state))

    def save(snap: Snapshot):
        model_cfg, cfg, metadata = settings
        save_checkpoint(out, loop.merge(graphdef, snap.state, snap.best), model_cfg, cfg,
                        metadata, snap.history, run=run_record(snap.progress),
                        state=snap.state)

    return loop.Hooks(progress=options.progress,
                      on_record=None if callback is None else on_record,
                      save=None if out is None else save)


def precompile(pool, model_cfg: ModelConfig, cfg: TrainConfig) -> float:
    """Compile what :func:`train` will run for ``(pool, model_cfg, cfg)`` — the training
    step and the validation loss for every batch shape of the run, and the epoch
    shuffle — so that the run's training seconds hold no compilation (XLA compiles once
    per shape, and the last batch of a split usually has its own). :func:`train` reuses
    the compiled programs (the step functions are cached per model configuration).
    Nothing of the run changes.

    Returns:
      the seconds it took (mostly compilation; about zero when all is compiled already).
    """
    t0 = time.perf_counter()
    pool_j = jnp.asarray(data.trim(np.asarray(pool)))
    k_init, k_data, k_shuffle = _keys(cfg.seed)
    fns = _train_fns(model_cfg)

    def one_per_shape(split, shuffle_key=None):  # the run's own id batches, one per shape
        shapes = {}
        for ids in data.batch_ids(cfg.num_cases, split, cfg.batch, shuffle_key=shuffle_key):
            shapes.setdefault(ids.shape, ids)
        return shapes.values()

    stepped = None
    for ids in one_per_shape("train", jax.random.fold_in(k_shuffle, 0)):
        state = _fresh(model_cfg, cfg, k_init)[1]
        for _ in range(2):  # fresh state, then a step's outputs (their types may differ)
            state = jax.block_until_ready(fns.step(state, k_data, ids, pool_j)[0])
        stepped = state
    for ids in one_per_shape("validation"):
        for state in (_fresh(model_cfg, cfg, k_init)[1], stepped):
            if state is not None:
                jax.block_until_ready(fns.evaluate(state, k_data, ids, pool_j))
    return time.perf_counter() - t0


def stop_reason(history, cfg: TrainConfig) -> str:
    """Why a run of :func:`train` with ``cfg`` ended after ``history``, replaying its
    early-stopping rule on the validation losses: "early_stopping" (``patience`` epochs
    without an improvement of at least ``min_delta``), "epochs" (``cfg.epochs`` reached)
    or "max_time" (the ``max_time_s`` budget; "interrupted" when there is none)."""
    return loop.stop_reason(history, loop_config(cfg))
