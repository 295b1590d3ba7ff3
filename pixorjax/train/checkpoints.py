"""The checkpoints of PixOrNet+OpNet runs and of metric nets: what they hold, writing,
loading, the resume check, the scene they must match.

A PixOrNet checkpoint folder (format ``pixorjax-pixornet``) is written by
:func:`pixorjax.io.checkpoint.write_checkpoint`: ``params/`` (orbax, the best model's
parameters), ``config.json`` (format, version, model and training settings, scene
metadata, the loss history and, for resuming, ``run``: the loop's
:class:`~pixorjax.train.loop.Progress`) and, for resuming, ``state/``: the latest
:class:`~pixorjax.train.loop.TrainState` as a flat dict of its leaves.

Versions: v2 stores the TrainState (one partitioned optimizer state for both networks,
:func:`pixorjax.train.optim.adam`, and the step counter). v1 stored
``(p_pix, p_op, o_pix, o_op)``: the two networks' parameters and one Adam state each;
its ``params/`` are the same, and resuming it converts its state
(:func:`restore_state`), so that the run continues as it would have.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from pixorjax.core.tf import REFERENCE_STEP
from pixorjax.io import checkpoint as ckpt
from pixorjax.io.checkpoint import write_checkpoint
from pixorjax.nets.pixornet import ModelConfig, create_model
from pixorjax.train.loop import Progress, TrainState

CHECKPOINT_FORMAT = "pixorjax-pixornet"
CHECKPOINT_VERSION = 2  # v2: state/ holds a TrainState (v1: two Adam states)
READ_VERSIONS = {CHECKPOINT_FORMAT: (1, 2)}  # (others: only their current version)
METRIC_FORMAT = "pixorjax-metric"
METRIC_VERSION = 1


# --------------------------------------------------------------------------- the scene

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


SCENE_DEFAULTS = {"reference_step": 1.0}  # the value of checkpoints without the field


def check_scene(path, conf: dict, metadata: dict | None) -> None:
    """ValueError naming ``path`` when the scene of ``conf`` differs from ``metadata``
    (on its keys other than the volume's name and sketch; a digest that differs is the
    same volume when the sketches agree to SKETCH_ATOL). None: no check."""
    if metadata is None:
        return
    saved = {**SCENE_DEFAULTS, **conf["scene"]}  # fields older checkpoints lack
    diff = {k: (saved.get(k), v) for k, v in metadata.items()
            if k not in ("volume", "volume_sketch") and saved.get(k) != v}
    if "volume_sha256_16" in diff and same_sketch(saved.get("volume_sketch"),
                                                  metadata.get("volume_sketch")):
        del diff["volume_sha256_16"]  # the same volume to float rounding (another CPU)
    if diff:
        lines = ", ".join(f"{k}: checkpoint {a!r} vs scene {b!r}" for k, (a, b) in diff.items())
        raise ValueError(f"{path}: checkpoint does not match the scene ({lines})")


def same_sketch(a, b) -> bool:
    """Whether two :func:`volume_sketch` lists (None for a checkpoint older than
    sketches) agree to ``SKETCH_ATOL``."""
    if not isinstance(a, list) or not isinstance(b, list) or len(a) != len(b):
        return False
    try:
        return bool(np.all(np.abs(np.asarray(a, float) - np.asarray(b, float)) <= SKETCH_ATOL))
    except (TypeError, ValueError):
        return False


# --------------------------------------------------------------------------- config.json

# What each reader needs of a config.json (key: type), checked before it is used.
_FIELDS = {CHECKPOINT_FORMAT: {"model": dict, "train": dict, "scene": dict, "history": list,
                               "run": (dict, type(None))},
           METRIC_FORMAT: {"metric": dict, "scene": dict, "descriptor": int,
                           "probe_shapes": dict}}
_SCENE_FIELDS = {"groups": int, "step": (int, float)}
_RUN_FIELDS = {"epoch": int, "best_val": (int, float), "stale": int, "steps": int,
               "seconds": (int, float), "lr_scale": (int, float), "since_lr_change": int}


def read_config(path: Path, fmt: str = CHECKPOINT_FORMAT, version: int | None = None,
                kind: str = "pixorjax", fields: dict | None = None) -> dict:
    """The ``config.json`` of checkpoint folder ``path``, checked to be ``fmt`` of
    ``version`` (None: a version this code reads, :data:`READ_VERSIONS`) with the keys
    and types its reader needs (``fields``, default: those of ``fmt``); ``kind`` names
    the checkpoint in the errors."""
    versions = (version,) if version is not None else READ_VERSIONS.get(fmt, (1,))
    saved = _saved_version(Path(path))
    conf = ckpt.read_config(path, fmt, saved if saved in versions else versions[-1], kind,
                            _FIELDS.get(fmt, {}) if fields is None else fields)
    if isinstance(conf.get("scene"), dict):
        ckpt.check_fields(Path(path) / "config.json", conf["scene"], _SCENE_FIELDS, "scene.")
    return conf


def _saved_version(path: Path):
    try:
        return json.loads((path / "config.json").read_text()).get("version")
    except (OSError, ValueError, UnicodeDecodeError, AttributeError):
        return None  # (the reader names the damage)


def read_checkpoint_config(path) -> dict:
    """The ``config.json`` of a checkpoint folder (format and fields checked; after a
    save that died, of its newest complete state), without loading it."""
    return read_config(ckpt.locate(path))


def run_record(progress: Progress) -> dict:
    """The ``run`` entry of ``config.json``: the loop's progress under its saved names."""
    return {"epoch": progress.periods, "best_val": progress.best, "stale": progress.stale,
            "steps": progress.steps, "seconds": progress.seconds,
            "lr_scale": progress.lr_scale, "since_lr_change": progress.since_lr_change}


def run_progress(run: dict) -> Progress:
    """The inverse of :func:`run_record`."""
    return Progress(periods=run["epoch"], steps=run["steps"], seconds=float(run["seconds"]),
                    best=float(run["best_val"]), stale=run["stale"],
                    lr_scale=float(run["lr_scale"]), since_lr_change=run["since_lr_change"])


def rewrite_history(out, history) -> None:
    """Replace the history in ``out/config.json`` (swapped in like a save, with its
    manifest)."""
    conf = json.loads((Path(out) / "config.json").read_text())
    conf["history"] = list(history)
    ckpt.update_config(out, conf)


# --------------------------------------------------------------------------- PixOrNet

def save_checkpoint(out, model, model_cfg: ModelConfig, cfg, metadata: dict, history=(), *,
                    run: dict | None = None, state: TrainState | None = None) -> Path:
    """Write ``out/`` atomically (a temporary folder, then renames): ``params/`` (orbax,
    the model's parameters), ``config.json`` (format, model and training settings
    ``cfg``, scene metadata, history) and, for resuming, ``state/`` (the latest
    TrainState) with ``run`` (:func:`run_record`) in the JSON."""
    trees = {"params": nnx.to_pure_dict(nnx.state(model, nnx.Param))}
    if state is not None:
        trees["state"] = _state_tree(state)
    conf = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
            "model": dataclasses.asdict(model_cfg), "train": dataclasses.asdict(cfg),
            "scene": metadata, "run": run, "history": list(history)}
    return write_checkpoint(out, trees, conf)


def _state_tree(state) -> dict:
    """The leaves of a pytree as a dict orbax can store ({"0000": array, ...})."""
    return {f"{i:04d}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(state))}


def _restore_leaves(out: Path, template):
    leaves, treedef = jax.tree.flatten(template)
    got = ckpt.restore_tree(out, "state", _state_tree(template))
    return jax.tree.unflatten(treedef, [jnp.asarray(got[f"{i:04d}"])
                                        for i in range(len(leaves))])


def restore_state(out, conf: dict, template: TrainState):
    """(latest TrainState, best parameters) of run checkpoint ``out`` with config
    ``conf``, shaped like ``template`` (a fresh state of the run's model and optimizer).
    A v1 state is converted: its two Adam states become the optimizer state's
    "pixornet" and "opnet" parts (same moments, counts and learning rates), its step
    counter the run's steps."""
    out = Path(out).resolve()
    if conf.get("version") == 1:
        state = _from_v1(_restore_leaves(out, _v1_template(template)), template,
                         conf["run"]["steps"], out)
    else:
        state = _restore_leaves(out, template)
    model, _ = load_checkpoint(out)
    return state, nnx.state(model, nnx.Param)


def _v1_template(template: TrainState):
    """The v1 layout for the model of ``template``: (p_pix, p_op, o_pix, o_op)."""
    p_pix, p_op = nnx.split_state(template.params, nnx.PathContains("pixornet"), ...)
    adam = optax.inject_hyperparams(optax.adam)(learning_rate=0.0)
    return p_pix, p_op, adam.init(p_pix), adam.init(p_op)


def _from_v1(old, template: TrainState, steps: int, out: Path) -> TrainState:
    p_pix, p_op, o_pix, o_op = old
    found = {jax.tree_util.keystr(k): v for part in (p_pix, p_op)
             for k, v in jax.tree_util.tree_flatten_with_path(part)[0]}
    paths, treedef = jax.tree_util.tree_flatten_with_path(template.params)
    params = jax.tree.unflatten(treedef, [found[jax.tree_util.keystr(k)] for k, _ in paths])
    inner = dict(template.opt_state.inner_states)
    for label, o_old in (("pixornet", o_pix), ("opnet", o_op)):
        want, new_def = jax.tree.flatten(inner[label].inner_state)
        have = jax.tree.leaves(o_old)
        if [np.shape(x) for x in want] != [np.shape(x) for x in have]:
            raise ValueError(f"{out}: its v1 optimizer state does not fit the model; resume "
                             "is not possible, train again or load the model with "
                             "load_checkpoint")
        inner[label] = inner[label]._replace(inner_state=jax.tree.unflatten(new_def, have))
    return template.replace(params=params, step=jnp.asarray(steps, jnp.int32),
                            opt_state=template.opt_state._replace(inner_states=inner))


RUN_BOUNDS = ("epochs", "max_time_s")  # fields that only bound a run: resume may change them


def check_resumable(out, model_cfg: ModelConfig, cfg, metadata: dict) -> dict:
    """The checkpoint's config if ``out`` can be resumed with these settings (``cfg``: a
    TrainConfig), else raise (ValueError: nothing to resume, damaged files, other
    settings)."""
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
    _restore_params(model, path, "params", nnx.Param)
    return model, conf


def _restore_params(model, path: Path, tree: str, *filters) -> None:
    state = nnx.state(model, *filters)
    nnx.replace_by_pure_dict(state, ckpt.restore_tree(path, tree, nnx.to_pure_dict(state)))
    nnx.update(model, state)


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


# --------------------------------------------------------------------------- metric nets

def save_metric(out, model, cfg, info: dict, metadata: dict) -> Path:
    """Write a :class:`~pixorjax.nets.metric.MetricNet` trained under ``cfg`` (a
    MetricConfig) to folder ``out`` atomically: ``state/`` (orbax: parameters, probe TFs,
    standardization) and ``config.json`` (format, the flat ``cfg.record()``, scene
    metadata, training info)."""
    conf = {"format": METRIC_FORMAT, "version": METRIC_VERSION,
            "metric": cfg.record(), "scene": metadata,
            "descriptor": int(model.mean.shape[-1]),
            "probe_shapes": {k: list(np.shape(v)) for k, v in
                             dataclasses.asdict(model.probe.get_value()).items()},
            "info": {k: v for k, v in info.items() if k != "history"},
            "history": info.get("history", [])}
    return write_checkpoint(out, {"state": nnx.to_pure_dict(nnx.state(model))}, conf)


def load_metric(path, metadata: dict | None = None):
    """A MetricNet saved by :func:`save_metric` (files checked like
    :func:`load_checkpoint`); refuses one of another scene.

    Returns:
      (model, config dict).
    """
    from pixorjax.core.tf import TransferFunction
    from pixorjax.nets.metric import MetricNet
    from pixorjax.train.metric import MetricConfig

    path = ckpt.locate(path, "metric")
    ckpt.verify(path)
    conf = read_config(path, METRIC_FORMAT, METRIC_VERSION, "metric")
    check_scene(path, conf, metadata)
    try:
        mcfg = MetricConfig.from_dict(conf["metric"])
        probe = TransferFunction(**{k: jnp.zeros(v, jnp.float32)
                                    for k, v in conf["probe_shapes"].items()})
        d = conf["descriptor"]
        model = MetricNet(mcfg.net, probe, np.zeros(d), np.ones(d),
                          decoder=mcfg.objective.has_decoder, rngs=nnx.Rngs(params=0))
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path / 'config.json'}: damaged metric settings ({err})") from None
    _restore_params(model, path, "state")
    return model, conf


def read_metric_config(path) -> dict:
    """The ``config.json`` of a metric run or checkpoint folder (format checked)."""
    return read_config(ckpt.locate(checkpoint_folder(path), "metric"), METRIC_FORMAT,
                       METRIC_VERSION, "metric")


def load_metric_run(path, volume):
    """The MetricNet of a run folder, checked against ``volume``: (model, palette, step,
    align)."""
    from pixorjax.core.tf import default_palette

    folder = ckpt.locate(checkpoint_folder(path), "metric")
    scene = read_config(folder, METRIC_FORMAT, METRIC_VERSION, "metric")["scene"]
    palette = default_palette(volume, scene["groups"])
    align = scene.get("align", "first")
    model, _ = load_metric(folder, scene_metadata(volume, palette, scene["step"], align))
    return model, palette, scene["step"], align
