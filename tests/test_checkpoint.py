"""Checkpoint folders (pixorjax.io.checkpoint): a crash at any step of a save, checksums,
damaged files and the refusal to resume from nothing."""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import jax
import numpy as np
import pytest

from pixorjax.io import checkpoint as ckpt
from pixorjax.nets.pixornet import ModelConfig, create_model
from pixorjax.train import checkpoints, loop
from pixorjax.train import pixornet as train

MCFG = ModelConfig(groups=3, samples=8, widths=(4, 4), opnet_widths=(4,))
META = {"volume": "test", "groups": 3, "samples": 8, "step": 1.0, "align": "first"}


def _save(out, seed: int):
    """Save model ``seed`` with a history of ``seed`` + 1 epochs (to tell states apart)."""
    model = create_model(MCFG, jax.random.key(seed))
    hist = [{"epoch": e, "val_loss": 1.0 / (e + 1)} for e in range(seed + 1)]
    checkpoints.save_checkpoint(out, model, MCFG, train.TrainConfig(), META, hist)
    return model


def _weights(model):
    from flax import nnx

    return [np.asarray(x) for x in jax.tree.leaves(nnx.state(model, nnx.Param))]


def _load_quietly(out):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return checkpoints.load_checkpoint(out, META)


def _listing(root):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


class _Crash(Exception):
    pass


STEPS = ("_rename", "_remove", "_save_trees", "_write_file")


def _count_steps(tmp_path, monkeypatch) -> int:
    """The number of file steps of a save over an existing checkpoint."""
    out = tmp_path / "count" / "checkpoint"
    _save(out, 0)
    calls = []
    for name in STEPS:
        real = getattr(ckpt, name)
        monkeypatch.setattr(ckpt, name, lambda *a, _r=real, _n=name: calls.append(_n) or _r(*a))
    _save(out, 1)
    monkeypatch.undo()
    assert {"_rename", "_remove", "_save_trees", "_write_file"} <= set(calls)
    return len(calls)


def _new_state_complete(out) -> bool:
    """Is the state of ``_save(out, 1)`` complete on disk (in place, or in .tmp with its
    manifest)?"""
    return any((p / ckpt.MANIFEST).is_file() and len(json.loads(
        (p / "config.json").read_text())["history"]) == 2
        for p in (out, out.with_name("checkpoint.tmp")))


def _crashing_save(out, k: int, after: bool, monkeypatch) -> bool:
    """``_save(out, 1)`` dying at its k-th file step, before it acts or just after;
    returns whether the new state was complete on disk when it died."""
    calls, state = [], {}

    def step(*args, _name, _real):
        calls.append(_name)
        i = len(calls)  # this step's number (a step may call others)
        if i == k and not after:
            state["new"] = _new_state_complete(out)
            raise _Crash(_name)
        result = _real(*args)
        if i == k:
            state["new"] = _new_state_complete(out)
            raise _Crash(_name)
        return result

    for name in STEPS:
        real = getattr(ckpt, name)
        monkeypatch.setattr(ckpt, name, lambda *a, _n=name, _r=real: step(*a, _name=_n,
                                                                          _real=_r))
    with pytest.raises(_Crash):
        _save(out, 1)
    monkeypatch.undo()
    return state["new"]


def test_a_crash_at_any_step_of_a_save_leaves_the_newest_complete_state(tmp_path, monkeypatch):
    n = _count_steps(tmp_path, monkeypatch)
    seen = {True: set(), False: set()}
    for k in range(1, n + 1):
        for after in (False, True):  # the k-th step dies before it acts, or just after
            out = tmp_path / f"crash{k}{'a' if after else 'b'}" / "checkpoint"
            old_model = _save(out, 0)
            new = _crashing_save(out, k, after, monkeypatch)
            seen[new].add((k, after))
            before = _listing(out.parent)
            model, conf = _load_quietly(out)
            assert _listing(out.parent) == before  # loading leaves the files alone
            assert len(conf["history"]) == (2 if new else 1), (k, after)
            want = create_model(MCFG, jax.random.key(1)) if new else old_model
            for a, b in zip(_weights(model), _weights(want), strict=True):
                np.testing.assert_array_equal(a, b)  # the weights are the config's state
            if after:  # recovery puts that state in place
                assert ckpt.recover(out) == out
                assert sorted(p.name for p in out.parent.iterdir()) == ["checkpoint"]
                assert ckpt.verify(out)
                assert json.loads((out / "config.json").read_text()) == conf
            _save(out, 2)  # the next save (which recovers first) and load work
            assert sorted(p.name for p in out.parent.iterdir()) == ["checkpoint"]
            assert len(checkpoints.load_checkpoint(out, META)[1]["history"]) == 3
    assert seen[True] and seen[False]  # crashes came before and after the new state was done


def test_the_state_between_the_two_renames_loads_the_new_one(tmp_path):
    """A kill -9 between the two renames: no checkpoint/, only checkpoint.old and a complete
    .tmp."""
    out = tmp_path / "run" / "checkpoint"
    _save(out, 0)
    tmp = out.with_name("checkpoint.tmp")
    new = _save(tmp_path / "other" / "checkpoint", 1)
    shutil.copytree(tmp_path / "other" / "checkpoint", tmp)
    out.rename(out.with_name("checkpoint.old"))
    assert checkpoints.checkpoint_folder(out.parent) == out
    with pytest.warns(UserWarning, match="a save was interrupted"):
        model, conf = checkpoints.load_checkpoint(out, META)
    assert len(conf["history"]) == 2
    for a, b in zip(_weights(model), _weights(new), strict=True):
        np.testing.assert_array_equal(a, b)
    assert checkpoints.checkpoint_kind(out.parent) == "pixornet"
    # without its manifest (a writer without checksums), a .tmp with no checkpoint/ is
    # still the finished one; with checkpoint/ in place it is a save that did not finish
    (tmp / ckpt.MANIFEST).unlink()
    assert ckpt.newest_complete(out) == tmp
    shutil.copytree(out.with_name("checkpoint.old"), out)
    assert ckpt.newest_complete(out) == out
    assert ckpt.recover(out) == out and not tmp.exists()
    assert len(_load_quietly(out)[1]["history"]) == 1
    shutil.rmtree(out)
    assert ckpt.recover(out) is None
    with pytest.raises(FileNotFoundError, match="no config.json"):
        checkpoints.load_checkpoint(out, META)


@pytest.fixture
def saved(tmp_path):
    out = tmp_path / "checkpoint"
    _save(out, 0)
    return out


def _a_params_file(out):
    files = sorted(p for p in (out / "params").rglob("*") if p.is_file() and p.stat().st_size)
    return max(files, key=lambda p: p.stat().st_size)  # the largest: array data


def test_a_flipped_byte_is_refused_naming_the_file(saved):
    f = _a_params_file(saved)
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0x10
    f.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=f"{f.name}: damaged, its sha256 differs"):
        checkpoints.load_checkpoint(saved, META)


@pytest.mark.parametrize("damage", ["delete", "empty"])
def test_a_deleted_or_emptied_file_is_refused_naming_it(saved, damage):
    f = _a_params_file(saved)
    if damage == "delete":
        f.unlink()
        match = f"{f.name}: missing"
    else:
        f.write_bytes(b"")
        match = f"{f.name}: damaged, 0 bytes"
    with pytest.raises(ValueError, match=match):
        checkpoints.load_checkpoint(saved, META)


def test_config_json_edited_is_refused_by_its_checksum(saved):
    conf = json.loads((saved / "config.json").read_text())
    del conf["model"]
    (saved / "config.json").write_text(json.dumps(conf))
    with pytest.raises(ValueError, match="config.json: damaged"):
        checkpoints.load_checkpoint(saved, META)


@pytest.mark.parametrize(("edit", "match"), [
    (lambda c: c.pop("model"), "damaged, no 'model'"),
    (lambda c: c.update(history="x"), "'history' is 'x', expected list"),
    (lambda c: c["scene"].update(groups="3"), "'scene.groups' is '3', expected int"),
    (lambda c: c["model"].update(widths="4,4"), "damaged 'model' settings"),
    (lambda c: c["model"].pop("groups"), "damaged 'model' settings"),
])
def test_a_legacy_checkpoint_with_a_damaged_config_is_refused(saved, edit, match):
    (saved / ckpt.MANIFEST).unlink()  # as written before checksums: no manifest
    conf = json.loads((saved / "config.json").read_text())
    edit(conf)
    (saved / "config.json").write_text(json.dumps(conf))
    with pytest.raises(ValueError, match=match) as err, pytest.warns(UserWarning,
                                                                     match="no checksums"):
        checkpoints.load_checkpoint(saved, None)
    assert "config.json" in str(err.value)


@pytest.mark.parametrize("damage", ["delete", "empty"])
def test_a_legacy_checkpoint_with_damaged_params_is_refused(saved, damage):
    (saved / ckpt.MANIFEST).unlink()
    f = _a_params_file(saved)
    f.unlink() if damage == "delete" else f.write_bytes(b"")
    with pytest.raises(ValueError, match="params: damaged, orbax cannot read it") as err, \
            pytest.warns(UserWarning):
        checkpoints.load_checkpoint(saved, META)
    assert len(str(err.value)) < 500 and "\n" not in str(err.value)


def test_a_legacy_checkpoint_loads_with_a_warning(saved):
    want = _weights(_load_quietly(saved)[0])
    (saved / ckpt.MANIFEST).unlink()
    with pytest.warns(UserWarning, match="no checksums.json"):
        model, _ = checkpoints.load_checkpoint(saved, META)
    for a, b in zip(_weights(model), want, strict=True):
        np.testing.assert_array_equal(a, b)


def test_the_shipped_demo_model_is_verified():
    from pixorjax.cli.demo import DEMO_MODEL

    assert ckpt.verify(DEMO_MODEL)  # its manifest is shipped with it: no legacy warning


def test_a_bad_manifest_is_refused(saved):
    (saved / ckpt.MANIFEST).write_text("{not json")
    with pytest.raises(ValueError, match="unreadable checksum manifest"):
        checkpoints.load_checkpoint(saved, META)


def test_update_config_keeps_the_manifest_right(saved):
    conf = json.loads((saved / "config.json").read_text())
    conf["history"].append({"epoch": 9, "val_loss": 0.5})
    ckpt.update_config(saved, conf)
    assert ckpt.verify(saved)
    assert checkpoints.load_checkpoint(saved, META)[1]["history"][-1]["epoch"] == 9
    assert sorted(p.name for p in saved.parent.iterdir()) == ["checkpoint"]


# --------------------------------------------------------------------------- v1 runs

V1_RUN = Path(__file__).resolve().parent / "data" / "pixornet_v1_run"


@pytest.fixture(scope="module")
def v1_scene():
    """The scene, patterns and model of tests/data/pixornet_v1_run: 2 epochs of a run
    written by the two-state trainer (checkpoint v1; ``uninterrupted.json``: the same
    run's 4 epochs without a stop, from the same trainer)."""
    import pixorjax as pj
    from pixorjax.train import patterns as data

    vol = pj.make_scene("tooth", resolution=16, seed=0)
    pal = pj.default_palette(vol)
    pool = data.collect_patterns(vol, pal, data.PatternConfig(views=2, size=10))
    mcfg = ModelConfig(groups=pal.num_groups, samples=pool.shape[1], widths=(4, 4, 6),
                       opnet_widths=(8,))
    ref = json.loads((V1_RUN / "uninterrupted.json").read_text())
    meta = checkpoints.scene_metadata(vol, pal, 1.0)
    return pool, mcfg, train.TrainConfig(**ref["train"]), meta, ref


def test_a_v1_run_loads_and_resumes_as_it_would_have_continued(v1_scene, tmp_path):
    """The v1 state (two Adam states) becomes the partitioned state: the same moments,
    counts and (plateau-reduced) learning rates; the resumed run's epochs are the old
    trainer's uninterrupted ones."""
    from pixorjax.train import checkpoints, optim

    pool, mcfg, cfg, meta, ref = v1_scene
    out = tmp_path / "run" / "checkpoint"
    shutil.copytree(V1_RUN / "checkpoint", out)
    model, conf = checkpoints.load_checkpoint(out, meta)
    assert conf["version"] == 1 and model.cfg == mcfg
    from pixorjax.train.loop import TrainState

    state, _ = checkpoints.restore_state(out, conf, _fresh_state(mcfg, cfg))
    assert isinstance(state, TrainState) and int(state.step) == conf["run"]["steps"] == 8
    assert optim.get_rates(state.opt_state) == pytest.approx(
        {"pixornet": cfg.lr_pixornet * 0.5, "opnet": cfg.lr_opnet * 0.5})
    for label in ("pixornet", "opnet"):  # each network's Adam count is its steps
        inner = state.opt_state.inner_states[label].inner_state
        assert int(inner.count) == int(inner.inner_state[0].count) == 8
    _, hist = train.train(pool, mcfg, cfg, metadata=meta, out=out, resume=True,
                          options=loop.RunOptions(progress=False))
    want = ref["history"]
    assert [h["epoch"] for h in hist] == [0, 1, 2, 3]
    assert [h["lr_scale"] for h in hist] == [h["lr_scale"] for h in want]
    np.testing.assert_allclose([h["val_loss"] for h in hist], [h["val_loss"] for h in want],
                               rtol=1e-5)
    saved_version = json.loads((out / "config.json").read_text())["version"]
    assert saved_version == checkpoints.CHECKPOINT_VERSION


def _fresh_state(mcfg, cfg):
    from pixorjax.train import loop, optim

    return loop.init_state(create_model(mcfg, jax.random.key(0)),
                           optim.adam(cfg.rates, optim.submodule_labels))[1]


def test_an_unknown_version_is_refused(saved):
    conf = json.loads((saved / "config.json").read_text())
    assert conf["version"] == checkpoints.CHECKPOINT_VERSION == 2
    conf["version"] = 3
    (saved / "config.json").write_text(json.dumps(conf))
    (saved / ckpt.MANIFEST).unlink()
    with pytest.raises(ValueError, match="not a pixorjax-pixornet v2 checkpoint"), \
            pytest.warns(UserWarning):
        checkpoints.load_checkpoint(saved, META)
