"""Training PixOrNet+OpNet (paper Sec. 4.3): MSE, Adam with one learning rate per network,
early stopping on the validation loss, orbax checkpoints of the best model.

The loop is the functional split/merge style for small models: the NNX model is split
into (graphdef, PixOrNet params, OpNet params, rest) once, and one ``jax.jit``-ed step
merges, differentiates and updates. Test cases come from :mod:`pixorjax.train.patterns`.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from pixorjax.core import limits
from pixorjax.core.tf import REFERENCE_STEP
from pixorjax.io import checkpoint as ckpt
from pixorjax.io import safe_io
from pixorjax.io.checkpoint import replace_dir, write_checkpoint  # noqa: F401  (the writer)
from pixorjax.nets.pixornet import ModelConfig, create_model
from pixorjax.renderer.mesh import replicate, shard_rows
from pixorjax.train import patterns as data

CHECKPOINT_FORMAT = "pixorjax-pixornet"
CHECKPOINT_VERSION = 1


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
      num_cases: test cases over the three splits (4:1:1).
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
        for name in ("num_cases", "batch", "epochs", "patience"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("lr_pixornet", "lr_opnet"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.lr_patience < 0:
            raise ValueError(f"lr_patience must be >= 0, got {self.lr_patience}")
        if not 0 < self.lr_decay <= 1:
            raise ValueError(f"lr_decay must be in (0, 1], got {self.lr_decay}")


def scene_metadata(volume, palette, step: float, align: str = "first", refine: int = 1
                   ) -> dict:
    """What a checkpoint must match: groups, samples per ray, step, partition, volume and
    the pattern alignment (:class:`pixorjax.train.patterns.PatternConfig`); ``palette`` is the
    model's (a refinement by ``refine`` of the scene's colour groups when refine > 1)."""
    values = np.asarray(volume.values)
    digest = hashlib.sha256(values.tobytes()).hexdigest()[:16]
    extra = {"refine": int(refine)} if refine != 1 else {}
    return {**extra,
        "volume": volume.name,
        "volume_sha256_16": digest,
        "volume_sketch": volume_sketch(values),
        "shape_xyz": list(volume.shape_xyz),
        "groups": palette.num_groups,
        "samples": volume.max_samples(step),
        "step": float(step),
        "edges": [round(float(e), 7) for e in np.asarray(palette.edges)],
        "align": align,
        "reference_step": REFERENCE_STEP,  # the TFs' opacities are per this step
    }


SKETCH_BLOCKS = 4  # per axis: the sketch is the mean of each of 4^3 blocks
SKETCH_ATOL = 1e-6  # block means of the same scene built on two CPUs (see check_scene)


def volume_sketch(values, blocks: int = SKETCH_BLOCKS) -> list[float]:
    """float, the mean value of each of ``blocks``^3 blocks of ``values`` [Z, Y, X] (the
    blocks of ``np.array_split``), in float64, z-major, rounded to 1e-9: a fingerprint
    that float rounding cannot move (a procedural scene built on another CPU, whose
    numpy vector maths rounds differently, changes voxels by a few ulps and its
    digest completely) but any other volume does."""
    v = np.asarray(values)
    sizes = []
    for axis, n in enumerate(np.shape(values)):
        b = min(blocks, n)  # (an axis shorter than the blocks: one voxel each)
        size = np.full(b, n // b) + (np.arange(b) < n % b)  # np.array_split's
        v = np.add.reduceat(v, np.cumsum(size) - size, axis=axis, dtype=np.float64)
        sizes.append(size)
    means = v / np.multiply.outer(np.multiply.outer(sizes[0], sizes[1]), sizes[2])
    return [round(float(x), 9) for x in means.reshape(-1)]


def _split(model):
    return nnx.split(model, nnx.All(nnx.Param, nnx.PathContains("pixornet")), nnx.Param, ...)


def make_train_step(graphdef, tx, m: int):
    """The jitted training step and validation sum, test cases generated inside; ``tx``
    updates both networks, each with its own state (and so its own learning rate, with
    ``optax.inject_hyperparams``):

    ``step(p_pix, p_op, rest, o_pix, o_op, key, ids, pool) -> (p_pix, p_op, o_pix, o_op,
    loss)`` and ``evaluate(p_pix, p_op, rest, key, ids, pool) -> sum of per-case MSE``,
    with ``key`` the data key, ``ids`` int32 case ids [B] and ``pool`` the patterns.
    """

    def loss_fn(p_pix, p_op, rest, key, ids, pool):
        pattern, alphas, target, _ = data.cases(key, ids, pool, m)
        pred = nnx.merge(graphdef, p_pix, p_op, rest)(pattern, alphas)
        return jnp.mean((pred - target) ** 2)

    @jax.jit
    def step(p_pix, p_op, rest, o_pix, o_op, key, ids, pool):
        loss, (g_pix, g_op) = jax.value_and_grad(loss_fn, argnums=(0, 1))(
            p_pix, p_op, rest, key, ids, pool)
        u_pix, o_pix = tx.update(g_pix, o_pix, p_pix)
        u_op, o_op = tx.update(g_op, o_op, p_op)
        return (optax.apply_updates(p_pix, u_pix), optax.apply_updates(p_op, u_op), o_pix,
                o_op, loss)

    @jax.jit
    def evaluate(p_pix, p_op, rest, key, ids, pool):
        return loss_fn(p_pix, p_op, rest, key, ids, pool) * ids.shape[0]

    return step, evaluate


@functools.lru_cache(maxsize=16)
def _train_fns(model_cfg: ModelConfig):
    """The jitted step and evaluation of a model configuration, built once per config so
    that repeated runs (sweeps, resumes, tests) reuse the compiled programs. The Adam
    learning rates are read from the optimizer states (``inject_hyperparams``), so one
    step serves every rate."""
    graphdef = _split(create_model(model_cfg, jax.random.key(0)))[0]
    tx = optax.inject_hyperparams(optax.adam)(learning_rate=1.0)  # rate from the state
    return make_train_step(graphdef, tx, model_cfg.groups)


def mean_loss(evaluate, params, pool, key, num_cases, split, batch) -> float:
    """Mean per-case MSE over a split."""
    total, count = [], 0
    for ids in data.batch_ids(num_cases, split, batch):
        total.append(evaluate(*params, key, ids, pool))
        count += ids.shape[0]
    return float(np.sum(jax.device_get(total))) / max(count, 1)


def _keys(seed: int):
    """(init, data, shuffle) keys of a run: the same seed gives the same run."""
    return jax.random.split(jax.random.key(seed), 3)


def data_key(seed: int) -> jax.Array:
    """The key that fixes every test case of a run with this seed (for evaluation)."""
    return _keys(seed)[1]


# Fields that only bound a run; a resumed run may change them.
RUN_BOUNDS = ("epochs", "max_time_s")


def train(pool, model_cfg: ModelConfig, cfg: TrainConfig, *, metadata: dict,
          out: str | os.PathLike | None = None, resume: bool = False, progress: bool = True,
          callback=None, checkpoint_every_s: float = 60.0, mesh=None):
    """Train a PixOrOpNet on test cases drawn from ``pool``; keep the best model.

    Args:
      pool: int8, unique ray patterns, [P, n] with n == model_cfg.samples.
      model_cfg, cfg: model and training settings.
      metadata: :func:`scene_metadata` of the scene (saved with the checkpoint).
      out: checkpoint folder: the best model, the latest training state, the config and
        the loss history; written atomically after an improvement once every
        ``checkpoint_every_s`` seconds, at the end, and on KeyboardInterrupt (the state
        after the last finished epoch, so ``resume`` continues exactly).
      resume: continue the run saved in ``out`` (same scene, model and training
        settings except ``epochs`` and ``max_time_s``; after a save that died, from its
        newest complete state); the result equals an uninterrupted run. Without a
        checkpoint in ``out`` it raises ValueError (it never restarts silently).
      progress: show a tqdm bar with train and validation loss.
      callback: optional ``callback(record, model) -> dict | None`` after each epoch; a
        returned dict is merged into the epoch's history record. Its time is not counted
        in the record's ``seconds`` (training wall time).
      mesh: optional 1-D device mesh (:func:`pixorjax.renderer.mesh.device_mesh`): data-parallel
        training, the parameters, optimizer states and patterns replicated on every
        device and each batch's cases split over them (the same steps and loss as on one
        device, up to float rounding; a batch the devices do not divide is replicated).

    Returns:
      (model, history): the best model and a list of per-epoch dicts
      (epoch, train_loss, val_loss, seconds, steps).
    """
    pool = np.asarray(pool)
    if pool.ndim != 2 or pool.shape[1] != model_cfg.samples:
        raise ValueError(f"pattern pool has shape {pool.shape}, the model expects "
                         f"[P, {model_cfg.samples}]")
    if pool.shape[0] == 0:
        raise ValueError("the pattern pool is empty: no view met a sample of any group")
    pool = data.trim(pool)  # same cases and outputs, less work (see data.trim)
    k_init, k_data, k_shuffle = _keys(cfg.seed)
    graphdef, p_pix, p_op, rest = _split(create_model(model_cfg, k_init))
    adam = optax.inject_hyperparams(optax.adam)  # the rate lives in the optimizer state
    o_pix = adam(learning_rate=cfg.lr_pixornet).init(p_pix)
    o_op = adam(learning_rate=cfg.lr_opnet).init(p_op)
    run = {"epoch": 0, "best_val": math.inf, "stale": 0, "steps": 0, "seconds": 0.0,
           "lr_scale": 1.0, "since_lr_change": 0}
    best, history = (p_pix, p_op), []
    if resume and out is None:
        raise ValueError("resume needs the checkpoint folder (out) of the run to continue")
    if resume:
        conf = _check_resumable(out, model_cfg, cfg, metadata)
        latest, best = _restore_state(out, (p_pix, p_op, o_pix, o_op))
        p_pix, p_op, o_pix, o_op = latest
        run, history = conf["run"], conf["history"]
    step, evaluate = _train_fns(model_cfg)
    pool_j = jnp.asarray(pool)
    place = (lambda ids: ids) if mesh is None else (lambda ids: shard_rows(ids, mesh))
    if mesh is not None:  # the step then computes where its inputs lie
        p_pix, p_op, rest, o_pix, o_op, pool_j = replicate(
            (p_pix, p_op, rest, o_pix, o_op, pool_j), mesh)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.epochs, initial=run["epoch"], desc="training", unit="epoch")
    spent, last_save, stop = 0.0, -math.inf, False  # this call's training seconds
    done = None  # the state at the end of the last finished epoch
    try:
        while run["epoch"] < cfg.epochs and not stop:
            t_epoch = time.perf_counter()
            epoch, losses = run["epoch"], []
            for ids in data.batch_ids(cfg.num_cases, "train", cfg.batch,
                                      shuffle_key=jax.random.fold_in(k_shuffle, epoch)):
                p_pix, p_op, o_pix, o_op, loss = step(p_pix, p_op, rest, o_pix, o_op, k_data,
                                                      place(ids), pool_j)
                losses.append(loss)  # no host sync per step
            losses = [float(x) for x in jax.device_get(losses)]
            val = mean_loss(evaluate, (p_pix, p_op, rest), pool_j, k_data, cfg.num_cases,
                            "validation", cfg.batch)
            run["steps"] += len(losses)
            run["epoch"] = epoch + 1
            if val < run["best_val"] - cfg.min_delta:
                best, run["best_val"], run["stale"], improved = (p_pix, p_op), val, 0, True
            else:
                run["stale"], improved = run["stale"] + 1, False
            run["since_lr_change"] = 0 if improved else run["since_lr_change"] + 1
            if cfg.lr_patience and run["since_lr_change"] >= cfg.lr_patience:
                run["lr_scale"] *= cfg.lr_decay
                run["since_lr_change"] = 0
                o_pix = _set_lr(o_pix, cfg.lr_pixornet * run["lr_scale"])
                o_op = _set_lr(o_op, cfg.lr_opnet * run["lr_scale"])
            dt = time.perf_counter() - t_epoch
            stop = run["stale"] >= cfg.patience or (cfg.max_time_s is not None
                                                    and spent + dt > cfg.max_time_s)
            last = stop or run["epoch"] >= cfg.epochs
            if out is not None and (last or (improved and spent + dt - last_save
                                             >= checkpoint_every_s)):
                record = _record(epoch, losses, val, run, run["seconds"] + dt)
                save_checkpoint(out, nnx.merge(graphdef, best[0], best[1], rest), model_cfg, cfg,
                                metadata, history + [record], run=dict(run, seconds=record[
                                    "seconds"]), state=(p_pix, p_op, o_pix, o_op))
                dt = time.perf_counter() - t_epoch
                last_save = spent + dt
            spent += dt
            run["seconds"] += dt
            record = _record(epoch, losses, val, run, run["seconds"])
            if callback is not None:
                record.update(callback(dict(record), nnx.merge(graphdef, p_pix, p_op, rest))
                              or {})
            history.append(record)
            if bar is not None:
                bar.set_postfix(train=f"{record['train_loss']:.2e}", val=f"{val:.2e}")
                bar.update(1)
            done = (p_pix, p_op, o_pix, o_op, dict(run), list(history), best)
    except KeyboardInterrupt:
        if out is not None and done is not None:  # keep the finished epochs, then stop
            d_pix, d_op, d_opix, d_oop, d_run, d_hist, d_best = done
            with ckpt.no_interrupts():  # a second Ctrl-C waits for the save
                save_checkpoint(out, nnx.merge(graphdef, d_best[0], d_best[1], rest),
                                model_cfg, cfg, metadata, d_hist, run=d_run,
                                state=(d_pix, d_op, d_opix, d_oop))
        raise
    if bar is not None:
        bar.close()
    if out is not None and history and callback is not None:
        # the history with the callback's fields, next to the final state
        _rewrite_history(out, history)
    return nnx.merge(graphdef, best[0], best[1], rest), history


def precompile(pool, model_cfg: ModelConfig, cfg: TrainConfig) -> float:
    """Compile what :func:`train` will run for ``(pool, model_cfg, cfg)`` — the training
    step and the validation sum for every batch shape of the run, and the epoch
    shuffle — so that the run's training seconds hold no compilation (XLA compiles once
    per shape, and the last batch of a split usually has its own). :func:`train` reuses
    the compiled programs (:func:`_train_fns` is cached per model configuration).
    Nothing of the run changes.

    Returns:
      the seconds it took (mostly compilation; about zero when all is compiled already).
    """
    t0 = time.perf_counter()
    pool_j = jnp.asarray(data.trim(np.asarray(pool)))
    k_init, k_data, k_shuffle = _keys(cfg.seed)
    _, p_pix, p_op, rest = _split(create_model(model_cfg, k_init))
    adam = optax.inject_hyperparams(optax.adam)
    o_pix = adam(learning_rate=cfg.lr_pixornet).init(p_pix)
    o_op = adam(learning_rate=cfg.lr_opnet).init(p_op)
    step, evaluate = _train_fns(model_cfg)

    def one_per_shape(split, shuffle_key=None):  # the run's own id batches, one per shape
        shapes = {}
        for ids in data.batch_ids(cfg.num_cases, split, cfg.batch, shuffle_key=shuffle_key):
            shapes.setdefault(ids.shape, ids)
        return shapes.values()

    for ids in one_per_shape("train", jax.random.fold_in(k_shuffle, 0)):
        state = (p_pix, p_op, o_pix, o_op)
        for _ in range(2):  # fresh state, then a step's outputs (their types may differ)
            out = step(state[0], state[1], rest, state[2], state[3], k_data, ids, pool_j)
            state = jax.block_until_ready(out[:4])
    for ids in one_per_shape("validation"):
        for params in ((p_pix, p_op), state[:2]):
            jax.block_until_ready(evaluate(*params, rest, k_data, ids, pool_j))
    return time.perf_counter() - t0


def stop_reason(history, cfg: TrainConfig) -> str:
    """Why a run of :func:`train` with ``cfg`` ended after ``history``, replaying its
    early-stopping rule on the validation losses: "early_stopping" (``patience`` epochs
    without an improvement of at least ``min_delta``), "epochs" (``cfg.epochs`` reached)
    or "max_time" (the ``max_time_s`` budget; "interrupted" when there is none)."""
    best, stale = math.inf, 0
    for rec in history:
        if rec["val_loss"] < best - cfg.min_delta:
            best, stale = rec["val_loss"], 0
        else:
            stale += 1
    if history and stale >= cfg.patience:
        return "early_stopping"
    if len(history) >= cfg.epochs:
        return "epochs"
    return "max_time" if cfg.max_time_s is not None else "interrupted"


def _set_lr(opt_state, lr: float):
    hp = dict(opt_state.hyperparams)
    hp["learning_rate"] = jnp.asarray(lr, jnp.asarray(hp["learning_rate"]).dtype)
    return opt_state._replace(hyperparams=hp)


def _record(epoch, losses, val, run, seconds) -> dict:
    return {"epoch": epoch, "train_loss": float(np.mean(losses)) if losses else math.nan,
            "val_loss": float(val), "seconds": float(seconds), "steps": run["steps"],
            "lr_scale": run["lr_scale"]}


# --------------------------------------------------------------------------- checkpoints

def save_checkpoint(out, model, model_cfg: ModelConfig, cfg: TrainConfig, metadata: dict,
                    history=(), *, run: dict | None = None, state=None) -> Path:
    """Write ``out/`` atomically (a temporary folder, then renames): ``params/`` (orbax,
    the model's parameters), ``config.json`` (format, model and training settings, scene
    metadata, history) and, for resuming, ``state/`` (the latest parameters and optimizer
    states) with ``run`` (epoch, best validation loss, patience counter) in the JSON."""
    trees = {"params": nnx.to_pure_dict(nnx.state(model, nnx.Param))}
    if state is not None:
        trees["state"] = _state_tree(state)
    conf = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
            "model": dataclasses.asdict(model_cfg), "train": dataclasses.asdict(cfg),
            "scene": metadata, "run": run, "history": list(history)}
    return write_checkpoint(out, trees, conf)


def _state_tree(state) -> dict:
    """(p_pix, p_op, o_pix, o_op) as a dict of leaves orbax can store."""
    return {f"{i:04d}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(state))}


def _restore_state(out, template):
    """(latest (p_pix, p_op, o_pix, o_op), best (p_pix, p_op)) from ``out``."""
    out = Path(out).resolve()
    leaves, treedef = jax.tree.flatten(template)
    got = ckpt.restore_tree(out, "state", _state_tree(template))
    latest = jax.tree.unflatten(treedef, [jnp.asarray(got[f"{i:04d}"])
                                          for i in range(len(leaves))])
    model, _ = load_checkpoint(out)
    _, b_pix, b_op, _ = _split(model)
    return latest, (b_pix, b_op)


def _check_resumable(out, model_cfg: ModelConfig, cfg: TrainConfig, metadata: dict) -> dict:
    """The checkpoint's config if ``out`` can be resumed with these settings, else raise
    (ValueError: nothing to resume, damaged files, other settings)."""
    out = Path(out)
    if ckpt.recover(out) is None or not (out / "config.json").is_file():
        raise ValueError(f"{out}: nothing to resume (no config.json there, nor a "
                         f"{out.name}.tmp or {out.name}.old left by a save that died); "
                         "start a new run without resume")
    ckpt.verify(out.resolve())
    conf = read_config(out.resolve())
    check_scene(out, conf, metadata)
    if conf.get("run") is None or not (out / "state").is_dir():
        raise ValueError(f"{out}: the checkpoint holds no training state to resume from")
    ckpt.check_fields(out / "config.json", conf["run"], _RUN_FIELDS, "run.")
    diff = []
    want = json.loads(json.dumps(dataclasses.asdict(model_cfg)))
    diff += [f"model.{k}: checkpoint {conf['model'].get(k)!r} vs {v!r}" for k, v in want.items()
             if conf["model"].get(k) != v]
    want = json.loads(json.dumps(dataclasses.asdict(cfg)))
    diff += [f"train.{k}: checkpoint {conf['train'].get(k)!r} vs {v!r}" for k, v in want.items()
             if k not in RUN_BOUNDS and conf["train"].get(k) != v]
    if diff:
        raise ValueError(f"{out}: cannot resume, the settings differ ({', '.join(diff)}); "
                         f"only {' and '.join(RUN_BOUNDS)} may change")
    return conf


def _rewrite_history(out, history) -> None:
    """Replace the history in ``out/config.json`` (swapped in like a save, with its
    manifest)."""
    conf = json.loads((Path(out) / "config.json").read_text())
    conf["history"] = list(history)
    ckpt.update_config(out, conf)


# What each reader needs of a config.json (key: type), checked before it is used.
_FIELDS = {CHECKPOINT_FORMAT: {"model": dict, "train": dict, "scene": dict, "history": list,
                               "run": (dict, type(None))}}
_SCENE_FIELDS = {"groups": int, "step": (int, float)}
_RUN_FIELDS = {"epoch": int, "best_val": (int, float), "stale": int, "steps": int,
               "seconds": (int, float), "lr_scale": (int, float), "since_lr_change": int}


def read_checkpoint_config(path) -> dict:
    """The ``config.json`` of a checkpoint folder (format and fields checked; after a
    save that died, of its newest complete state), without loading it."""
    return read_config(ckpt.locate(path))


def read_config(path: Path, fmt: str = CHECKPOINT_FORMAT, version: int = CHECKPOINT_VERSION,
                 kind: str = "pixorjax", fields: dict | None = None) -> dict:
    """The ``config.json`` of checkpoint folder ``path``, checked to be ``fmt`` v``version``
    with the keys and types its reader needs (``fields``, default: those of ``fmt``);
    ``kind`` names the checkpoint in the errors."""
    conf = ckpt.read_config(path, fmt, version, kind,
                            _FIELDS.get(fmt, {}) if fields is None else fields)
    if isinstance(conf.get("scene"), dict):
        ckpt.check_fields(Path(path) / "config.json", conf["scene"], _SCENE_FIELDS, "scene.")
    return conf


SCENE_DEFAULTS = {"reference_step": 1.0}  # written before the opacity correction


def check_scene(path, conf: dict, metadata: dict | None) -> None:
    if metadata is None:
        return
    saved = {**SCENE_DEFAULTS, **conf["scene"]}  # fields older checkpoints lack
    diff = {k: (saved.get(k), v) for k, v in metadata.items()
            if k not in ("volume", "volume_sketch") and saved.get(k) != v}
    if "volume_sha256_16" in diff and _same_sketch(saved.get("volume_sketch"),
                                                   metadata.get("volume_sketch")):
        del diff["volume_sha256_16"]  # the same volume to float rounding (another CPU)
    if diff:
        lines = ", ".join(f"{k}: checkpoint {a!r} vs scene {b!r}" for k, (a, b) in diff.items())
        raise ValueError(f"{path}: checkpoint does not match the scene ({lines})")


def _same_sketch(a, b) -> bool:
    """Whether two :func:`volume_sketch` lists (None for a checkpoint older than
    sketches) agree to ``SKETCH_ATOL``."""
    if not isinstance(a, list) or not isinstance(b, list) or len(a) != len(b):
        return False
    try:
        return bool(np.all(np.abs(np.asarray(a, float) - np.asarray(b, float)) <= SKETCH_ATOL))
    except (TypeError, ValueError):
        return False


def load_checkpoint(path, metadata: dict | None = None):
    """Load a checkpoint (after a save that died, its newest complete state; the files
    checked against the manifest); refuse one whose scene metadata differs from
    ``metadata``, and damaged files, with a ValueError naming the file.

    Returns:
      (model, config dict).
    """
    path = ckpt.locate(path)
    ckpt.verify(path)
    conf = read_config(path)
    check_scene(path, conf, metadata)
    try:
        model_cfg = ModelConfig(**{k: tuple(v) if isinstance(v, list) else v
                                   for k, v in conf["model"].items()})
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path / 'config.json'}: damaged 'model' settings ({err})") from None
    model = create_model(model_cfg, jax.random.key(0))
    state = nnx.state(model, nnx.Param)
    restored = ckpt.restore_tree(path, "params", nnx.to_pure_dict(state))
    nnx.replace_by_pure_dict(state, restored)
    nnx.update(model, state)
    return model, conf


def checkpoint_folder(path) -> Path:
    """The checkpoint of a run folder (its ``checkpoint/``, also when only the
    ``checkpoint.tmp`` or ``checkpoint.old`` of a save that died are left) or ``path``
    itself."""
    path = Path(path)
    sub = path / "checkpoint"
    if (sub / "config.json").is_file():
        return sub
    if not (path / "config.json").is_file() and any(
            p.is_dir() for p in (sub, path / "checkpoint.tmp", path / "checkpoint.old")):
        return sub
    return path


def load_run(path, volume):
    """The model of a run folder (or of its ``checkpoint/`` folder), checked against
    ``volume``: refuses a checkpoint of another scene, palette, step or alignment.

    Returns:
      (model, palette, step, align): the palette is the volume's default one with the
      run's number of colour groups, as training built it; for a run trained on value-
      aware patterns (``refine`` > 1) it is the unrefined palette, the one TFs are
      drawn on, and ``model.cfg.groups`` is ``refine`` times its groups.
    """
    from pixorjax.core.tf import default_palette, refine_palette

    folder = ckpt.locate(checkpoint_folder(path))
    scene = read_config(folder)["scene"]
    refine = scene.get("refine", 1)
    if not isinstance(refine, int) or refine < 1 or scene["groups"] % refine:
        raise ValueError(f"{folder / 'config.json'}: damaged, scene.refine is {refine!r}")
    palette = default_palette(volume, scene["groups"] // refine)
    align = scene.get("align", "first")
    model, _ = load_checkpoint(folder, scene_metadata(volume, refine_palette(palette, refine),
                                                      scene["step"], align, refine))
    return model, palette, scene["step"], align


# --------------------------------------------------------------------------- metric nets

METRIC_FORMAT = "pixorjax-metric"


def save_metric(out, model, info: dict, metadata: dict) -> Path:
    """Write a :class:`~pixorjax.train.metric.MetricNet` to folder ``out`` atomically:
    ``state/`` (orbax: parameters, probe TFs, standardization) and ``config.json``
    (format, MetricConfig, scene metadata, training info)."""
    conf = {"format": METRIC_FORMAT, "version": CHECKPOINT_VERSION,
            "metric": dataclasses.asdict(model.cfg), "scene": metadata,
            "descriptor": int(model.mean.shape[-1]),
            "probe_shapes": {k: list(np.shape(v)) for k, v in
                             dataclasses.asdict(model.probe.get_value()).items()},
            "info": {k: v for k, v in info.items() if k != "history"},
            "history": info.get("history", [])}
    return write_checkpoint(out, {"state": nnx.to_pure_dict(nnx.state(model))}, conf)


_FIELDS[METRIC_FORMAT] = {"metric": dict, "scene": dict, "descriptor": int,
                          "probe_shapes": dict}


def load_metric(path, metadata: dict | None = None):
    """A MetricNet saved by :func:`save_metric` (files checked like
    :func:`load_checkpoint`); refuses one of another scene.

    Returns:
      (model, config dict).
    """
    from pixorjax.core.tf import TransferFunction
    from pixorjax.train.metric import MetricConfig, MetricNet

    path = ckpt.locate(path, "metric")
    ckpt.verify(path)
    conf = read_config(path, METRIC_FORMAT, CHECKPOINT_VERSION, "metric")
    check_scene(path, conf, metadata)
    try:
        mcfg = MetricConfig.from_dict(conf["metric"])
        probe = TransferFunction(**{k: jnp.zeros(v, jnp.float32)
                                    for k, v in conf["probe_shapes"].items()})
        d = conf["descriptor"]
        model = MetricNet(mcfg, probe, np.zeros(d), np.ones(d), rngs=nnx.Rngs(params=0))
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path / 'config.json'}: damaged metric settings ({err})") from None
    state = nnx.state(model)
    restored = ckpt.restore_tree(path, "state", nnx.to_pure_dict(state))
    nnx.replace_by_pure_dict(state, restored)
    nnx.update(model, state)
    return model, conf


def checkpoint_kind(path) -> str:
    """"pixornet" or "metric": the kind of model in a run or checkpoint folder."""
    found = ckpt.newest_complete(checkpoint_folder(path))
    conf = {}
    if found is not None and (found / "config.json").is_file():
        try:
            conf = json.loads((found / "config.json").read_text())
        except (ValueError, UnicodeDecodeError):
            conf = {}  # the loader names the damage
    return "metric" if isinstance(conf, dict) and conf.get("format") == METRIC_FORMAT \
        else "pixornet"


def metric_volume(volume, out, *, palette=None, groups: int | None = None, cfg=None,
                  step: float = 1.0, align: str = "first", progress: bool = True, log=None):
    """Train a MetricNet for ``volume`` into run folder ``out`` (``checkpoint/``, with
    ``run.json``); returns (model, info, palette)."""
    from pixorjax.core.tf import default_palette
    from pixorjax.renderer.exact import RenderConfig
    from pixorjax.train.metric import MetricConfig, param_count, train_metric

    cfg = cfg or MetricConfig()
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a folder")
    palette = palette if palette is not None else default_palette(volume, groups)
    metadata = scene_metadata(volume, palette, step, align)
    model, info = train_metric(volume, palette, cfg, rcfg=RenderConfig(step=step), align=align,
                               progress=progress, log=log)
    info["parameters"] = param_count(model)
    out.mkdir(parents=True, exist_ok=True)
    save_metric(out / "checkpoint", model, info, metadata)
    _atomic_json(out / "run.json", {"metric": dataclasses.asdict(cfg), "scene": metadata,
                                    **{k: v for k, v in info.items() if k != "history"}})
    return model, info, palette


def read_metric_config(path) -> dict:
    """The ``config.json`` of a metric run or checkpoint folder (format checked)."""
    return read_config(ckpt.locate(checkpoint_folder(path), "metric"), METRIC_FORMAT,
                        CHECKPOINT_VERSION, "metric")


def load_metric_run(path, volume):
    """The MetricNet of a run folder, checked against ``volume``: (model, palette, step,
    align)."""
    from pixorjax.core.tf import default_palette

    folder = ckpt.locate(checkpoint_folder(path), "metric")
    scene = read_config(folder, METRIC_FORMAT, CHECKPOINT_VERSION, "metric")["scene"]
    palette = default_palette(volume, scene["groups"])
    align = scene.get("align", "first")
    model, _ = load_metric(folder, scene_metadata(volume, palette, scene["step"], align))
    return model, palette, scene["step"], align


# --------------------------------------------------------------------------- whole runs

def train_volume(volume, out, *, palette=None, groups: int | None = None, refine: int = 1,
                 patterns: data.PatternConfig | None = None, model: dict | None = None,
                 cfg: TrainConfig = TrainConfig(), resume: bool = False, progress: bool = True,
                 callback=None):
    """Collect the patterns of ``volume``, train, and keep everything in the run folder.

    ``out/`` receives ``run.json`` (pattern, model and training settings, scene metadata,
    pool size), ``patterns.npy`` (the unique patterns) and ``checkpoint/`` (see
    :func:`train`). ``model`` overrides :class:`ModelConfig` fields other than groups and
    samples, which follow from the palette and the scene (n = ``volume.max_samples``).
    ``refine`` > 1 trains on value-aware patterns: the palette's groups split into
    ``refine`` equal parts each (:func:`pixorjax.core.tf.refine_palette`), so that the latent
    tells apart rays whose samples lie in different parts of their colour groups.

    Returns:
      (model, history, pool, palette): the palette is the unrefined one.
    """
    from pixorjax.core.tf import default_palette, refine_palette

    patterns = patterns if patterns is not None else data.PatternConfig()
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a folder")
    palette = palette if palette is not None else default_palette(volume, groups)
    base, palette = palette, refine_palette(palette, refine)
    overrides = dict(model or {})
    for k in ("groups", "samples"):
        if k in overrides:
            raise ValueError(f"model setting {k!r} follows from the scene and cannot be set")
    model_cfg = ModelConfig(groups=palette.num_groups, samples=volume.max_samples(patterns.step),
                            **overrides)
    metadata = scene_metadata(volume, palette, patterns.step, patterns.align, refine)
    if resume:  # fail before the work: nothing to resume, damage, other settings
        _check_resumable(out / "checkpoint", model_cfg, cfg, metadata)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=patterns.views, desc="ray patterns", unit="view")
    pool = data.collect_patterns(volume, palette, patterns,
                                 progress=(lambda d, t: bar.update(1)) if bar else None)
    if bar is not None:
        bar.close()
    out.mkdir(parents=True, exist_ok=True)
    _atomic_npy(out / "patterns.npy", pool)
    _atomic_json(out / "run.json", {
        "patterns": dataclasses.asdict(patterns), "model": dataclasses.asdict(model_cfg),
        "train": dataclasses.asdict(cfg), "scene": metadata, "unique_patterns": int(len(pool))})
    trained, history = train(pool, model_cfg, cfg, metadata=metadata, out=out / "checkpoint",
                             resume=resume, progress=progress, callback=callback)
    return trained, history, pool, base


def _atomic_json(path: Path, obj) -> None:
    safe_io.write_text(path, json.dumps(obj, indent=1), what="")


def _atomic_npy(path: Path, arr) -> None:
    safe_io.write_atomic(path, lambda tmp: np.save(tmp, arr), what="", suffix=".tmp.npy")
