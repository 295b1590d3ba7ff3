"""Training PixOrNet+OpNet (paper Sec. 4.3): MSE, Adam with one learning rate per network,
early stopping on the validation loss, orbax checkpoints of the best model.

The loop is the functional split/merge style for small models: the NNX model is split
into (graphdef, PixOrNet params, OpNet params, rest) once, and one ``jax.jit``-ed step
merges, differentiates and updates. Test cases come from :mod:`pixorjax.data`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import shutil
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from pixorjax import data
from pixorjax.models import ModelConfig, create_model

CHECKPOINT_FORMAT = "pixorjax-pixornet"
CHECKPOINT_VERSION = 1


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Training settings (paper defaults where the paper gives one).

    Attributes:
      num_cases: test cases over the three splits (4:1:1).
      batch: cases per step (paper 2048).
      epochs: upper bound on epochs (paper 1000).
      patience: epochs without an improvement of at least ``min_delta`` before stopping
        (paper 10 and 3e-6).
      lr_pixornet, lr_opnet: Adam learning rates (paper 4e-4 and 8e-5).
      seed: fixes the model initialisation, the test cases and the shuffles.
      max_time_s: optional wall-time budget; training stops after the epoch that passes it.
    """

    num_cases: int = 60_000
    batch: int = 2048
    epochs: int = 1000
    patience: int = 10
    min_delta: float = 3e-6
    lr_pixornet: float = 4e-4
    lr_opnet: float = 8e-5
    seed: int = 0
    max_time_s: float | None = None

    def __post_init__(self):
        for name in ("num_cases", "batch", "epochs", "patience"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("lr_pixornet", "lr_opnet"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")


def scene_metadata(volume, palette, step: float) -> dict:
    """What a checkpoint must match: groups, samples per ray, step, partition, volume."""
    digest = hashlib.sha256(np.asarray(volume.data).tobytes()).hexdigest()[:16]
    return {
        "volume": volume.name,
        "volume_sha256_16": digest,
        "shape_xyz": list(volume.shape_xyz),
        "groups": palette.num_groups,
        "samples": volume.max_samples(step),
        "step": float(step),
        "edges": [round(float(e), 7) for e in np.asarray(palette.edges)],
    }


def _split(model):
    return nnx.split(model, nnx.All(nnx.Param, nnx.PathContains("pixornet")), nnx.Param, ...)


def make_train_step(graphdef, tx_pix, tx_op):
    """The jitted step ``(p_pix, p_op, rest, o_pix, o_op, batch) -> (..., loss)``."""

    def loss_fn(p_pix, p_op, rest, batch):
        pattern, alphas, target = batch
        pred = nnx.merge(graphdef, p_pix, p_op, rest)(pattern, alphas)
        return jnp.mean((pred - target) ** 2)

    @jax.jit
    def step(p_pix, p_op, rest, o_pix, o_op, batch):
        loss, (g_pix, g_op) = jax.value_and_grad(loss_fn, argnums=(0, 1))(p_pix, p_op, rest,
                                                                          batch)
        u_pix, o_pix = tx_pix.update(g_pix, o_pix, p_pix)
        u_op, o_op = tx_op.update(g_op, o_op, p_op)
        return (optax.apply_updates(p_pix, u_pix), optax.apply_updates(p_op, u_op), o_pix,
                o_op, loss)

    @jax.jit
    def evaluate(p_pix, p_op, rest, batch):
        return loss_fn(p_pix, p_op, rest, batch) * batch[0].shape[0]

    return step, evaluate


def mean_loss(evaluate, params, pool, m, key, num_cases, split, batch) -> float:
    total, count = 0.0, 0
    for b in data.batches(key, pool, m, num_cases, split, batch):
        total += float(evaluate(*params, b))
        count += b[0].shape[0]
    return total / max(count, 1)


def train(pool, model_cfg: ModelConfig, cfg: TrainConfig, *, metadata: dict,
          out: str | os.PathLike | None = None, progress: bool = True):
    """Train a PixOrOpNet on test cases drawn from ``pool``; keep the best model.

    Args:
      pool: int8, unique ray patterns, [P, n] with n == model_cfg.samples.
      model_cfg, cfg: model and training settings.
      metadata: :func:`scene_metadata` of the scene (saved with the checkpoint).
      out: folder for the best checkpoint, its config and the loss history (optional).
      progress: show a tqdm bar with train and validation loss.

    Returns:
      (model, history): the best model and a list of per-epoch dicts
      (epoch, train_loss, val_loss, seconds).
    """
    pool = np.asarray(pool)
    if pool.ndim != 2 or pool.shape[1] != model_cfg.samples:
        raise ValueError(f"pattern pool has shape {pool.shape}, the model expects "
                         f"[P, {model_cfg.samples}]")
    m = model_cfg.groups
    key = jax.random.key(cfg.seed)
    k_init, k_data, k_shuffle = jax.random.split(key, 3)
    model = create_model(model_cfg, k_init)
    graphdef, p_pix, p_op, rest = _split(model)
    tx_pix, tx_op = optax.adam(cfg.lr_pixornet), optax.adam(cfg.lr_opnet)
    o_pix, o_op = tx_pix.init(p_pix), tx_op.init(p_op)
    step, evaluate = make_train_step(graphdef, tx_pix, tx_op)
    best, best_val, stale, history = (p_pix, p_op), math.inf, 0, []
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.epochs, desc="training", unit="epoch")
    for epoch in range(cfg.epochs):
        losses = []
        for b in data.batches(k_data, pool, m, cfg.num_cases, "train", cfg.batch,
                              shuffle_key=jax.random.fold_in(k_shuffle, epoch)):
            p_pix, p_op, o_pix, o_op, loss = step(p_pix, p_op, rest, o_pix, o_op, b)
            losses.append(float(loss))
        val = mean_loss(evaluate, (p_pix, p_op, rest), pool, m, k_data, cfg.num_cases,
                        "validation", cfg.batch)
        history.append({"epoch": epoch, "train_loss": float(np.mean(losses)), "val_loss": val,
                        "seconds": time.perf_counter() - t0})
        if val < best_val - cfg.min_delta:
            best, best_val, stale = (p_pix, p_op), val, 0
        else:
            stale += 1
        if bar is not None:
            bar.set_postfix(train=f"{history[-1]['train_loss']:.2e}", val=f"{val:.2e}")
            bar.update(1)
        if stale >= cfg.patience or (cfg.max_time_s is not None
                                     and time.perf_counter() - t0 > cfg.max_time_s):
            break
    if bar is not None:
        bar.close()
    model = nnx.merge(graphdef, best[0], best[1], rest)
    if out is not None:
        save_checkpoint(out, model, model_cfg, cfg, metadata, history)
    return model, history


# --------------------------------------------------------------------------- checkpoints

def save_checkpoint(out, model, model_cfg: ModelConfig, cfg: TrainConfig, metadata: dict,
                    history=()) -> Path:
    """Write ``out/`` = orbax params + ``config.json`` atomically (temp folder + rename)."""
    import orbax.checkpoint as ocp

    out = Path(out).resolve()
    tmp = out.with_name(out.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    state = nnx.state(model, nnx.Param)
    ckptr = ocp.StandardCheckpointer()
    ckptr.save(tmp / "params", nnx.to_pure_dict(state))
    ckptr.wait_until_finished()
    (tmp / "config.json").write_text(json.dumps({
        "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
        "model": dataclasses.asdict(model_cfg), "train": dataclasses.asdict(cfg),
        "scene": metadata, "history": list(history)}, indent=1))
    if out.exists():
        old = out.with_name(out.name + ".old")
        if old.exists():
            shutil.rmtree(old)
        os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old)
    else:
        os.replace(tmp, out)
    return out


def load_checkpoint(path, metadata: dict | None = None):
    """Load a checkpoint; refuse one whose scene metadata differs from ``metadata``.

    Returns:
      (model, config dict).
    """
    import orbax.checkpoint as ocp

    path = Path(path).resolve()
    cfg_file = path / "config.json"
    if not cfg_file.is_file():
        raise FileNotFoundError(f"{path}: not a pixorjax checkpoint (no config.json)")
    try:
        conf = json.loads(cfg_file.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{cfg_file}: not valid JSON ({err})") from err
    if conf.get("format") != CHECKPOINT_FORMAT or conf.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"{path}: not a {CHECKPOINT_FORMAT} v{CHECKPOINT_VERSION} checkpoint")
    if metadata is not None:
        diff = {k: (conf["scene"].get(k), v) for k, v in metadata.items()
                if k != "volume" and conf["scene"].get(k) != v}
        if diff:
            lines = ", ".join(f"{k}: checkpoint {a!r} vs scene {b!r}"
                              for k, (a, b) in diff.items())
            raise ValueError(f"{path}: checkpoint does not match the scene ({lines})")
    t = conf["model"]
    model_cfg = ModelConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in t.items()})
    model = create_model(model_cfg, jax.random.key(0))
    state = nnx.state(model, nnx.Param)
    restored = ocp.StandardCheckpointer().restore(path / "params", nnx.to_pure_dict(state))
    nnx.replace_by_pure_dict(state, restored)
    nnx.update(model, state)
    return model, conf
