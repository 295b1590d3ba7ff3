"""One training loop for the three networks: PixOrNet+OpNet (paper Sec. 4.3,
:mod:`pixorjax.train.pixornet`), the metric embedding (:mod:`pixorjax.train.metric`) and
the super-resolution network (:mod:`pixorjax.train.sr`).

A model supplies two functions, in the style of the Flax NNX examples:

* ``batch_fn(*args) -> batch``: a step's batch, built inside the jitted step from the
  step's arguments (data keys, case ids, arrays on the device);
* ``loss_fn(model, batch) -> float32 []``: the loss of the merged NNX model on it.

:func:`make_step` turns them into two plain ``jax.jit`` functions on a
:class:`TrainState` (the step donates the state it is given); :func:`fit` runs the
step: step counting, evaluation periods, early stopping, reduce-on-plateau, a time
budget, a progress bar and :class:`Hooks` (fields added to the history records, the
checkpoint writer and its period, the save of the last finished period on
KeyboardInterrupt). Its settings are a :class:`LoopConfig`; where it starts and what it
returns is a :class:`Snapshot` (state, best parameters, history, :class:`Progress`), so
that a resumed run starts from the snapshot a checkpoint holds.

The optimizer with one learning rate per network is :func:`pixorjax.train.optim.adam`;
reduce-on-plateau sets its rates (:func:`pixorjax.train.optim.set_rates`).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import time
from collections.abc import Callable, Iterable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx, struct

from pixorjax.io import checkpoint as ckpt
from pixorjax.train.optim import set_rates


class TrainState(struct.PyTreeNode):
    """All that a training step reads and changes, one pytree.

    Attributes:
      params: nnx.State, the model's trainable ``nnx.Param`` variables.
      rest: nnx.State, its other variables (constants of training: probe TFs,
        standardization).
      opt_state: the optimizer state of ``params`` (:func:`adam`).
      step: int32, steps taken, [].
    """

    params: Any
    rest: Any
    opt_state: Any
    step: jax.Array


def init_state(model: nnx.Module, tx: optax.GradientTransformation):
    """(graphdef, TrainState at step 0) of an NNX ``model`` trained by ``tx``."""
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    return graphdef, TrainState(params=params, rest=rest, opt_state=tx.init(params),
                                step=jnp.zeros((), jnp.int32))


def merge(graphdef, state: TrainState, params=None) -> nnx.Module:
    """The NNX model of ``state`` (with ``params`` in place of its own when given)."""
    return nnx.merge(graphdef, state.params if params is None else params, state.rest)


def copy(tree):
    """A copy of every array of ``tree`` on the devices (and with the sharding) of the
    original: what the next, donating step leaves intact."""
    return jax.tree.map(jnp.copy, tree)


# --------------------------------------------------------------------------- the step

class StepFns(NamedTuple):
    """``step(state, *args) -> (state, loss)``: one update, the state donated;
    ``evaluate(state, *args) -> loss``: the loss alone (float32 [])."""

    step: Callable
    evaluate: Callable


def make_step(graphdef, tx: optax.GradientTransformation, loss_fn: Callable,
              batch_fn: Callable) -> StepFns:
    """The jitted training step and evaluation of a model (module docstring): the batch
    ``batch_fn(*args)`` is built inside, the loss is ``loss_fn(model, batch)`` with
    ``model`` merged from ``graphdef`` and the state. The step's input state is donated
    (``donate_argnums=0``): its buffers are reused for the result and must not be read
    after the call (keep a :func:`copy`)."""

    def loss_of(params, rest, args):
        return loss_fn(nnx.merge(graphdef, params, rest), batch_fn(*args))

    @functools.partial(jax.jit, donate_argnums=0)
    def step(state: TrainState, *args):
        loss, grads = jax.value_and_grad(loss_of)(state.params, state.rest, args)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        return state.replace(params=optax.apply_updates(state.params, updates),
                             opt_state=opt_state, step=state.step + 1), loss

    return StepFns(step, make_evaluate(graphdef, loss_fn, batch_fn))


def make_evaluate(graphdef, loss_fn: Callable, batch_fn: Callable) -> Callable:
    """The jitted ``evaluate(state, *args) -> loss_fn(model, batch_fn(*args))``, no
    gradient, nothing donated (a validation loss of its own, e.g. over several
    batches)."""

    @jax.jit
    def evaluate(state: TrainState, *args):
        return loss_fn(nnx.merge(graphdef, state.params, state.rest), batch_fn(*args))

    return evaluate


# --------------------------------------------------------------------------- settings

# What a history record may hold (LoopConfig.record): its value after a period.
RECORD_FIELDS = ("epoch", "step", "steps", "train_loss", "loss", "val_loss", "seconds",
                 "lr_scale")
TIME_CHECKS = ("period", "step")


def _positive(name: str, value, allow_none: bool = True) -> None:
    if value is None and allow_none:
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"LoopConfig.{name} must be a positive integer"
                         f"{' or None' if allow_none else ''}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Settings of :func:`fit`.

    Attributes:
      max_steps, max_periods: bounds on the steps and the evaluation periods (at least
        one of them).
      period: steps per evaluation period; None: a period is one pass over what the
        feed gives for it (PixOrNet's epoch, a shuffled pass of the training case ids).
      patience: periods in a row without an improvement that stop the run; None: no
        early stopping.
      min_delta, relative: a validation loss v improves on the best b when
        ``v < b - min_delta`` (PixOrNet, absolute), or ``v < b * (1 - min_delta)`` with
        ``relative`` (the metric net's rule with 1e-3).
      lr_patience, lr_decay, rates: reduce on plateau: after ``lr_patience`` periods
        without an improvement every learning rate is set to its base rate in ``rates``
        (label, float) times ``lr_decay`` to the number of reductions so far; 0: the
        rates stay.
      max_time_s: optional budget of training seconds of one call; the run stops after
        the period (``time_check`` "period") or the step ("step") that passes it.
      save_every_s: with a save hook, the least seconds between two saves after an
        improved period (after any period without evaluation); None: saves after the
        last period only. The last period is always saved.
      record: the fields of a history record, in this order (names of
        :data:`RECORD_FIELDS`: "epoch" the period's index, "step" and "steps" the steps
        done, "loss" and "train_loss" the period's mean training loss, "seconds" the
        training seconds so far).
      keep_best: keep a copy of the parameters of the best validation loss.
      desc: the progress bar's label.
    """

    max_steps: int | None = None
    max_periods: int | None = None
    period: int | None = None
    patience: int | None = None
    min_delta: float = 0.0
    relative: bool = False
    lr_patience: int = 0
    lr_decay: float = 0.5
    rates: tuple[tuple[str, float], ...] = ()
    max_time_s: float | None = None
    time_check: str = "period"
    save_every_s: float | None = None
    record: tuple[str, ...] = ("step", "train_loss", "val_loss", "seconds")
    keep_best: bool = False
    desc: str = "training"

    def __post_init__(self):
        for name in ("max_steps", "max_periods", "period", "patience"):
            _positive(name, getattr(self, name))
        if self.max_steps is None and self.max_periods is None:
            raise ValueError("LoopConfig needs max_steps or max_periods")
        object.__setattr__(self, "rates", tuple((str(k), float(v)) for k, v in self.rates))
        object.__setattr__(self, "record", tuple(self.record))
        if isinstance(self.lr_patience, bool) or not isinstance(self.lr_patience, int) \
                or self.lr_patience < 0:
            raise ValueError(f"LoopConfig.lr_patience must be >= 0, got {self.lr_patience!r}")
        if self.lr_patience and not self.rates:
            raise ValueError("LoopConfig.lr_patience needs the base rates (rates)")
        if not 0 < self.lr_decay <= 1 or not self.min_delta >= 0:
            raise ValueError("LoopConfig.lr_decay must be in (0, 1] and min_delta >= 0")
        for name in ("max_time_s", "save_every_s"):
            value = getattr(self, name)
            if value is not None and not value >= 0:
                raise ValueError(f"LoopConfig.{name} must be >= 0 or None, got {value!r}")
        if self.time_check not in TIME_CHECKS:
            raise ValueError(f"LoopConfig.time_check must be one of {TIME_CHECKS}")
        bad = [f for f in self.record if f not in RECORD_FIELDS]
        if bad or not self.record:
            raise ValueError(f"LoopConfig.record: fields of {RECORD_FIELDS}, got {bad}")

    def improves(self, value: float, best: float) -> bool:
        """Whether validation loss ``value`` improves on ``best`` (the rule above)."""
        if self.relative:
            return value < best * (1 - self.min_delta)
        return value < best - self.min_delta


@dataclasses.dataclass(frozen=True)
class Progress:
    """The loop's bookkeeping, all a resumed run needs besides the arrays.

    Attributes: periods and steps done, training seconds over all calls, the best
    validation loss, the periods since it (``stale``), the learning-rate scale and the
    periods since its last change.
    """

    periods: int = 0
    steps: int = 0
    seconds: float = 0.0
    best: float = math.inf
    stale: int = 0
    lr_scale: float = 1.0
    since_lr_change: int = 0

    def replace(self, **changes) -> Progress:
        return dataclasses.replace(self, **changes)


@dataclasses.dataclass(frozen=True)
class Snapshot:
    """A run at the end of a period: the state, a copy of the best parameters (None
    without ``keep_best``), the history records and the progress."""

    state: TrainState
    best: Any
    history: list
    progress: Progress = Progress()


@dataclasses.dataclass(frozen=True)
class Hooks:
    """What :func:`fit` calls besides the step.

    Attributes:
      progress: show a tqdm bar (periods when LoopConfig.period is None, else steps).
      on_record: ``on_record(record, state) -> dict | None`` after each period; a dict
        is merged into the record. ``state`` is a copy (safe to keep). Its time is not
        counted in the training seconds.
      save: ``save(snapshot)``: writes a checkpoint (when: LoopConfig.save_every_s;
        also, under :func:`pixorjax.io.checkpoint.no_interrupts`, the last finished
        period on KeyboardInterrupt).
    """

    progress: bool = False
    on_record: Callable[[dict, TrainState], dict | None] | None = None
    save: Callable[[Snapshot], None] | None = None


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """How a training run is carried out and reported; none of it changes what the run
    computes (PixOrNet's :func:`~pixorjax.train.pixornet.train`, the metric net's and
    the SR net's runs).

    Attributes:
      progress: show a tqdm bar.
      callback: optional ``callback(record, model) -> dict | None`` after each
        evaluation period (PixOrNet: epoch; SR: history record); a returned dict is
        merged into the history record. ``model`` is a copy; its time is not counted.
      log: optional ``log(line)`` for lines of text (the metric net's data summary).
      checkpoint_every_s: PixOrNet: the least seconds between two checkpoints after an
        improvement (the last epoch and KeyboardInterrupt always save).
      mesh: PixOrNet: optional 1-D device mesh
        (:func:`pixorjax.renderer.mesh.device_mesh`) for data-parallel training.
    """

    progress: bool = True
    callback: Callable | None = None
    log: Callable[[str], None] | None = None
    checkpoint_every_s: float = 60.0
    mesh: Any = None

    def __post_init__(self):
        for name in ("callback", "log"):
            if getattr(self, name) is not None and not callable(getattr(self, name)):
                raise ValueError(f"RunOptions.{name} must be callable or None")
        if not self.checkpoint_every_s >= 0:
            raise ValueError("RunOptions.checkpoint_every_s must be >= 0, got "
                             f"{self.checkpoint_every_s!r}")


# --------------------------------------------------------------------------- the loop

def fit(step: Callable, start: Snapshot, feed: Callable[[int, int], Iterable[tuple]],
        cfg: LoopConfig, evaluate: Callable[[TrainState], float] | None = None,
        hooks: Hooks = Hooks()) -> Snapshot:
    """Run ``step`` (:func:`make_step`) from ``start`` until a bound, early stopping or
    the time budget of ``cfg`` ends it.

    Args:
      step: ``step(state, *args) -> (state, loss)``, donating its state.
      start: where to start: a fresh state with an empty history and Progress(), or
        the snapshot of a checkpoint (resume: the result equals an uninterrupted run).
      feed: ``feed(period, steps) -> iterable of argument tuples``, the step arguments
        of period ``period`` (0, 1, ...) whose first step is number ``steps``; the loop
        takes at most ``cfg.period`` of them.
      cfg: the settings.
      evaluate: ``evaluate(state) -> float``, the validation loss after each period;
        needed by early stopping, reduce-on-plateau and ``keep_best``.
      hooks: progress bar, record fields, checkpoints.

    Returns:
      the snapshot after the last period (``best``: the kept copy, or None).
    """
    if evaluate is None and (cfg.patience or cfg.lr_patience or cfg.keep_best):
        raise ValueError("early stopping, reduce-on-plateau and keep_best need evaluate")
    run = _Run(step, feed, cfg, evaluate, hooks, start)
    try:
        while not run.bounded():
            if run.period():
                break
    except KeyboardInterrupt:
        if hooks.save is not None and run.done is not None:
            with ckpt.no_interrupts():  # a second Ctrl-C waits for the save
                hooks.save(run.done)
        raise
    finally:
        if run.bar is not None:
            run.bar.close()
    return Snapshot(run.state, run.best, run.history, run.prog)


class _Run:
    """The mutable state of one :func:`fit` call."""

    def __init__(self, step, feed, cfg: LoopConfig, evaluate, hooks: Hooks, start: Snapshot):
        self.step, self.feed, self.cfg, self.evaluate, self.hooks = (step, feed, cfg,
                                                                     evaluate, hooks)
        self.state, self.prog, self.history = start.state, start.progress, list(start.history)
        self.best = start.best
        if cfg.keep_best and self.best is None:
            self.best = copy(self.state.params)  # (the next step donates these)
        self.spent, self.last_save = 0.0, -math.inf  # this call's training seconds
        self.done = None  # the snapshot of the last finished period, for KeyboardInterrupt
        self.bar = _bar(cfg, self.prog) if hooks.progress else None

    def bounded(self) -> bool:
        cfg, p = self.cfg, self.prog
        return (cfg.max_steps is not None and p.steps >= cfg.max_steps) or (
            cfg.max_periods is not None and p.periods >= cfg.max_periods)

    def steps(self, t0: float) -> tuple[list, bool]:
        """Run one period's steps: (their losses on the device, whether the time budget
        ran out on a step)."""
        cfg, n = self.cfg, self.cfg.period
        if cfg.max_steps is not None:
            n = min(n or math.inf, cfg.max_steps - self.prog.steps)
        per_step = cfg.max_time_s if cfg.time_check == "step" else None
        losses = []
        for args in itertools.islice(self.feed(self.prog.periods, self.prog.steps), n):
            self.state, loss = self.step(self.state, *args)
            losses.append(loss)  # no host sync per step
            if per_step is not None and self.spent + time.perf_counter() - t0 > per_step:
                return losses, True
        return losses, False

    def period(self) -> bool:
        """One period, its evaluation, bookkeeping, save and record; True to stop."""
        cfg, t0 = self.cfg, time.perf_counter()
        losses, over = self.steps(t0)
        losses = [float(x) for x in jax.device_get(losses)]
        val = None if self.evaluate is None else float(self.evaluate(self.state))
        improved = self._account(len(losses), val)
        dt = time.perf_counter() - t0
        stale = cfg.patience is not None and self.prog.stale >= cfg.patience
        over = over or (cfg.max_time_s is not None and self.spent + dt > cfg.max_time_s)
        stop = stale or over or (not losses and cfg.max_periods is None)  # (fed nothing)
        if self.hooks.save is not None and (stop or self.bounded() or (
                cfg.save_every_s is not None and (improved or val is None)
                and self.spent + dt - self.last_save >= cfg.save_every_s)):
            at = self.prog.replace(seconds=self.prog.seconds + dt)
            self.hooks.save(Snapshot(self.state, self.best,
                                     self.history + [_record(cfg, at, losses, val)], at))
            dt = time.perf_counter() - t0
            self.last_save = self.spent + dt
        self.spent += dt
        self.prog = self.prog.replace(seconds=self.prog.seconds + dt)
        self._finish(_record(cfg, self.prog, losses, val))
        return stop

    def _account(self, n_steps: int, val: float | None) -> bool:
        """Count the period; early-stopping and plateau bookkeeping; whether it improved."""
        cfg, p = self.cfg, self.prog
        p = p.replace(steps=p.steps + n_steps, periods=p.periods + 1)
        improved = val is not None and cfg.improves(val, p.best)
        if val is not None:
            p = p.replace(best=val, stale=0) if improved else p.replace(stale=p.stale + 1)
            if improved and cfg.keep_best:
                self.best = copy(self.state.params)
        p = p.replace(since_lr_change=0 if improved else p.since_lr_change + 1)
        if cfg.lr_patience and p.since_lr_change >= cfg.lr_patience:
            p = p.replace(lr_scale=p.lr_scale * cfg.lr_decay, since_lr_change=0)
            self.state = self.state.replace(opt_state=set_rates(
                self.state.opt_state, {k: r * p.lr_scale for k, r in cfg.rates}))
        self.prog = p
        return improved

    def _finish(self, record: dict) -> None:
        """The record's hook fields, the history, the bar, the interrupt snapshot."""
        kept = None
        if self.hooks.on_record is not None or self.hooks.save is not None:
            kept = copy(self.state)  # (the next step donates the state)
        if self.hooks.on_record is not None:  # (after the seconds are counted)
            record.update(self.hooks.on_record(dict(record), kept) or {})
        self.history.append(record)
        if self.bar is not None:
            self.bar.set_postfix({short: f"{record[k]:.3g}" for k, short in _SHOWN.items()
                                  if k in record})
            self.bar.update(1 if self.cfg.period is None else self.prog.steps - self.bar.n)
        if self.hooks.save is not None:
            self.done = Snapshot(kept, self.best, list(self.history), self.prog)


_SHOWN = {"train_loss": "train", "loss": "loss", "val_loss": "val"}  # on the bar


def _bar(cfg: LoopConfig, prog: Progress):
    from tqdm.auto import tqdm

    if cfg.period is None:
        return tqdm(total=cfg.max_periods, initial=prog.periods, desc=cfg.desc, unit="epoch")
    return tqdm(total=cfg.max_steps, initial=prog.steps, desc=cfg.desc, unit="step")


def _record(cfg: LoopConfig, prog: Progress, losses: list, val: float | None) -> dict:
    """The history record of a period (the fields of ``cfg.record``)."""
    train = float(np.mean(losses)) if losses else math.nan
    values = {"epoch": prog.periods - 1, "step": prog.steps, "steps": prog.steps,
              "train_loss": train, "loss": train, "seconds": float(prog.seconds),
              "val_loss": math.nan if val is None else float(val),
              "lr_scale": prog.lr_scale}
    return {k: values[k] for k in cfg.record}


def stop_reason(history: list, cfg: LoopConfig) -> str:
    """Why a run of :func:`fit` with ``cfg`` ended after ``history`` (records with
    "val_loss"), replaying its early-stopping rule: "early_stopping", "max_steps" /
    "epochs" (a bound reached: ``max_periods`` records, or the last record's "step(s)"
    at ``max_steps``) or "max_time" ("interrupted" without a time budget)."""
    best, stale = math.inf, 0
    for rec in history:
        if cfg.improves(rec["val_loss"], best):
            best, stale = rec["val_loss"], 0
        else:
            stale += 1
    if history and cfg.patience is not None and stale >= cfg.patience:
        return "early_stopping"
    if cfg.max_periods is not None and len(history) >= cfg.max_periods:
        return "epochs"
    steps = history[-1].get("steps", history[-1].get("step")) if history else None
    if cfg.max_steps is not None and steps is not None and steps >= cfg.max_steps:
        return "max_steps"
    return "max_time" if cfg.max_time_s is not None else "interrupted"
