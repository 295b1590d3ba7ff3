"""Training loop, early stopping and checkpoints (tiny scene, tiny model)."""

from __future__ import annotations

import json
import signal

import jax
import numpy as np
import pytest

import pixorjax as pj
from pixorjax.nets.pixornet import ModelConfig
from pixorjax.train import checkpoints, loop, runs
from pixorjax.train import patterns as data
from pixorjax.train import pixornet as train

QUIET = loop.RunOptions(progress=False)


@pytest.fixture(scope="module")
def setup():
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    pal = pj.default_palette(vol)
    pool = data.collect_patterns(vol, pal, data.PatternConfig(views=3, size=12))
    mcfg = ModelConfig(groups=pal.num_groups, samples=pool.shape[1], widths=(8, 8, 16),
                       opnet_widths=(32, 32))
    meta = checkpoints.scene_metadata(vol, pal, 1.0)
    return vol, pal, pool, mcfg, meta


TCFG = train.TrainConfig(num_cases=1200, batch=200, epochs=6, patience=100, lr_pixornet=3e-3,
                         lr_opnet=3e-3, seed=1)


@pytest.fixture(scope="module")
def trained(setup, tmp_path_factory):
    _, _, pool, mcfg, meta = setup
    out = tmp_path_factory.mktemp("ckpt") / "model"
    model, hist = train.train(pool, mcfg, TCFG, metadata=meta, out=out, options=QUIET)
    return model, hist, out


def test_training_lowers_the_loss(trained):
    _, hist, _ = trained
    assert len(hist) == TCFG.epochs
    assert hist[-1]["train_loss"] < 0.7 * hist[0]["train_loss"]
    assert min(h["val_loss"] for h in hist) < hist[0]["val_loss"]
    assert train.stop_reason(hist, TCFG) == "epochs"


def test_checkpoint_round_trip_and_refusal(setup, trained):
    vol, pal, pool, _, meta = setup
    model, _, out = trained
    assert not out.with_name(out.name + ".tmp").exists()
    conf = json.loads((out / "config.json").read_text())
    assert conf["scene"]["groups"] == pal.num_groups and conf["train"]["seed"] == 1
    loaded, _ = checkpoints.load_checkpoint(out, meta)
    fn = data.make_batch_fn(pal.num_groups)
    p, a, _, _ = fn(jax.random.key(5), np.arange(32), pool)
    np.testing.assert_array_equal(np.asarray(model(p, a)), np.asarray(loaded(p, a)))
    other = dict(meta, groups=meta["groups"] + 1, edges=meta["edges"][:-1])
    with pytest.raises(ValueError, match="groups"):
        checkpoints.load_checkpoint(out, other)
    with pytest.raises(FileNotFoundError):
        checkpoints.load_checkpoint(out.parent / "missing", meta)


def test_the_same_scene_rounded_elsewhere_still_fits_and_another_volume_does_not(setup,
                                                                                  trained):
    # a procedural scene built on another CPU differs by a few ulps (numpy's vector
    # maths rounds differently), so its digest differs: the block-mean sketch decides
    vol, pal, _, _, meta = setup
    _, _, out = trained
    v = np.asarray(vol.values)
    ulps = np.where(np.arange(v.size).reshape(v.shape) % 7 == 0,
                    np.nextafter(np.nextafter(v, 2), 2), v)  # 1 voxel in 7, 2 ulps up
    moved = checkpoints.scene_metadata(vol.replace(data=ulps), pal, 1.0)
    assert moved["volume_sha256_16"] != meta["volume_sha256_16"]
    checkpoints.load_checkpoint(out, moved)
    edited = v.copy()
    edited[:4, :4, :4] += 0.01  # one small edit in one block: another volume
    other = checkpoints.scene_metadata(vol.replace(data=edited), pal, 1.0)
    with pytest.raises(ValueError, match="volume_sha256_16"):
        checkpoints.load_checkpoint(out, other)
    conf = json.loads((out / "config.json").read_text())
    assert "volume_sketch" in conf["scene"]
    old = checkpoints.same_sketch(None, moved["volume_sketch"])  # a checkpoint without one
    assert not old and not checkpoints.same_sketch(moved["volume_sketch"][:-1],
                                              moved["volume_sketch"])


def test_volume_sketch_is_the_mean_of_each_array_split_block():
    rng = np.random.default_rng(0)
    for shape in ((10, 7, 13), (3, 5, 4)):
        v = rng.random(shape).astype(np.float32)
        parts = [np.array_split(np.arange(n), min(4, n)) for n in shape]
        ref = [v[np.ix_(a, b, c)].astype(np.float64).mean()
               for a in parts[0] for b in parts[1] for c in parts[2]]
        np.testing.assert_allclose(checkpoints.volume_sketch(v), ref, rtol=0, atol=1e-9)


def test_same_seed_same_weights(setup, trained):
    _, _, pool, mcfg, meta = setup
    model, _, _ = trained
    cfg = train.TrainConfig(**{**TCFG.__dict__, "epochs": TCFG.epochs})
    again, _ = train.train(pool, mcfg, cfg, metadata=meta, options=QUIET)
    a = jax.tree.leaves(pj_state(model))
    b = jax.tree.leaves(pj_state(again))
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_resume_equals_an_uninterrupted_run(setup, tmp_path, monkeypatch):
    _, _, pool, mcfg, meta = setup
    cfg = train.TrainConfig(**{**TCFG.__dict__, "epochs": 4})
    straight, hist = train.train(pool, mcfg, cfg, metadata=meta, options=QUIET)
    out = tmp_path / "run"
    half = train.TrainConfig(**{**TCFG.__dict__, "epochs": 2})
    train.train(pool, mcfg, half, metadata=meta, out=out, options=QUIET)
    assert json.loads((out / "config.json").read_text())["run"]["epoch"] == 2
    resumed, hist2 = train.train(pool, mcfg, cfg, metadata=meta, out=out, resume=True,
                                 options=QUIET)
    assert [h["epoch"] for h in hist2] == [0, 1, 2, 3]
    np.testing.assert_array_equal([h["val_loss"] for h in hist2], [h["val_loss"] for h in hist])
    for x, y in zip(jax.tree.leaves(pj_state(straight)), jax.tree.leaves(pj_state(resumed)),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # Ctrl-C during epoch 2 keeps the two finished epochs, and resuming continues exactly.
    def interrupt(record, model):
        if record["epoch"] == 2:
            raise KeyboardInterrupt

    out2 = tmp_path / "interrupted"
    seen_handlers, real_save = [], checkpoints.save_checkpoint

    def save(*args, **kwargs):
        seen_handlers.append(signal.getsignal(signal.SIGINT))
        return real_save(*args, **kwargs)

    monkeypatch.setattr(train, "save_checkpoint", save)
    # as in a terminal (a suite started in the background inherits SIGINT ignored)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    with pytest.raises(KeyboardInterrupt):
        train.train(pool, mcfg, cfg, metadata=meta, out=out2,
                    options=loop.RunOptions(progress=False, callback=interrupt))
    monkeypatch.undo()
    assert json.loads((out2 / "config.json").read_text())["run"]["epoch"] == 2
    # a second Ctrl-C waits for the save after the first one (not for the others)
    assert seen_handlers[-1] == signal.SIG_IGN and signal.SIG_IGN not in seen_handlers[:-1]
    assert signal.getsignal(signal.SIGINT) is not signal.SIG_IGN  # and was restored
    signal.signal(signal.SIGINT, previous)
    _, hist3 = train.train(pool, mcfg, cfg, metadata=meta, out=out2, resume=True,
                           options=QUIET)
    np.testing.assert_array_equal([h["val_loss"] for h in hist3], [h["val_loss"] for h in hist])
    # A changed learning rate cannot resume the run; a changed epoch bound can.
    other = train.TrainConfig(**{**cfg.__dict__, "lr_opnet": 1e-2})
    with pytest.raises(ValueError, match="lr_opnet"):
        train.train(pool, mcfg, other, metadata=meta, out=out, resume=True, options=QUIET)
    with pytest.raises(ValueError, match="widths"):
        train.train(pool, ModelConfig(**{**mcfg.__dict__, "widths": (8, 8, 8)}), cfg,
                    metadata=meta, out=out, resume=True, options=QUIET)
    with pytest.raises(ValueError, match="align"):
        train.train(pool, mcfg, cfg, metadata=dict(meta, align="entry"), out=out,
                    resume=True, options=QUIET)


def test_callback_records_and_early_stopping(setup):
    _, _, pool, mcfg, meta = setup
    seen = []

    def cb(record, model):
        seen.append(record["epoch"])
        return {"extra": record["epoch"] * 2}

    cfg = train.TrainConfig(**{**TCFG.__dict__, "epochs": 50, "patience": 2, "lr_patience": 1,
                               "min_delta": 1.0})  # nothing counts as improvement
    _, hist = train.train(pool, mcfg, cfg, metadata=meta,
                          options=loop.RunOptions(progress=False, callback=cb))
    assert len(hist) == 3 and seen == [0, 1, 2]  # first epoch improves on inf, then 2 stale
    assert [h["extra"] for h in hist] == [0, 2, 4]
    assert [h["lr_scale"] for h in hist] == [1.0, 0.5, 0.25]  # reduce on plateau
    assert all(h["seconds"] > 0 for h in hist) and hist[-1]["steps"] == 3 * 4
    assert train.stop_reason(hist, cfg) == "early_stopping"
    # A time budget that ends the run before the patience runs out.
    timed = train.TrainConfig(**{**cfg.__dict__, "max_time_s": 1e-9})
    _, hist = train.train(pool, mcfg, timed, metadata=meta, options=QUIET)
    assert len(hist) == 1 and train.stop_reason(hist, timed) == "max_time"


def test_stop_reason_replays_the_early_stopping_rule():
    cfg = train.TrainConfig(epochs=6, patience=2, min_delta=0.1)

    def hist(*vals):
        return [{"val_loss": v} for v in vals]

    # 0.45 and 0.44 improve on 0.5 by less than min_delta: two stale epochs.
    assert train.stop_reason(hist(1.0, 0.5, 0.45, 0.44), cfg) == "early_stopping"
    assert train.stop_reason(hist(1.0, 0.5, 0.45), cfg) == "interrupted"
    timed = train.TrainConfig(**{**cfg.__dict__, "max_time_s": 60.0})
    assert train.stop_reason(hist(1.0, 0.5, 0.45), timed) == "max_time"
    assert train.stop_reason(hist(1.0, 0.8, 0.6, 0.4, 0.2, 0.05), cfg) == "epochs"
    # Stale counting restarts after an improvement.
    assert train.stop_reason(hist(1.0, 0.95, 0.5, 0.45), timed) == "max_time"
    assert train.stop_reason([], timed) == "max_time"


def pj_state(model):
    from flax import nnx

    return nnx.state(model, nnx.Param)


def test_set_rates_changes_the_update_of_its_label_only():
    from pixorjax.train import optim

    tx = optim.adam({"a": 1e-2, "b": 1e-2}, lambda p: {"w": "a", "v": "b"})
    params = {"w": np.ones(3, np.float32), "v": np.ones(2, np.float32)}
    grads = {"w": np.full(3, 0.5, np.float32), "v": np.full(2, 0.5, np.float32)}
    state = tx.init(params)
    u1, _ = tx.update(grads, state, params)
    slow = optim.set_rates(state, {"a": 2.5e-3})
    u2, _ = tx.update(grads, slow, params)
    np.testing.assert_allclose(np.asarray(u2["w"]), np.asarray(u1["w"]) / 4, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(u2["v"]), np.asarray(u1["v"]))
    assert optim.get_rates(slow) == pytest.approx({"a": 2.5e-3, "b": 1e-2})


def test_bad_config():
    with pytest.raises(ValueError, match="batch"):
        train.TrainConfig(batch=0)
    with pytest.raises(ValueError, match="lr_decay"):
        train.TrainConfig(lr_decay=0.0)
    with pytest.raises(ValueError, match="lr_patience"):
        train.TrainConfig(lr_patience=-1)


def test_value_aware_run_round_trip(tmp_path):
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    cfg = train.TrainConfig(num_cases=600, batch=200, epochs=1, seed=0)
    pcfg = data.PatternConfig(views=2, size=10)
    net = runs.NetSpec(refine=2, model={"widths": (4, 4, 6), "opnet_widths": (8,)})
    model, _, pool, base = runs.train_volume(vol, tmp_path / "run", net=net, patterns=pcfg,
                                             cfg=cfg, options=QUIET)
    m = pj.default_palette(vol).num_groups
    assert base.num_groups == m and model.cfg.groups == 2 * m and pool.max() > m
    conf = json.loads((tmp_path / "run" / "run.json").read_text())["scene"]
    assert conf["refine"] == 2 and conf["groups"] == 2 * m
    loaded, pal, step, align = checkpoints.load_run(tmp_path / "run", vol)
    np.testing.assert_array_equal(np.asarray(pal.edges), np.asarray(base.edges))
    p = np.asarray(pool[:5], np.int32)
    a = np.full(p.shape, 0.3, np.float32)
    np.testing.assert_array_equal(np.asarray(loaded(p, a)), np.asarray(model(p, a)))
    assert (step, align) == (1.0, "first")
    with pytest.raises(ValueError, match="does not match"):
        checkpoints.load_run(tmp_path / "run", pj.make_scene("tooth", resolution=18, seed=0))


def test_precompile_leaves_nothing_to_compile_in_the_run(setup):
    _, _, pool, mcfg, meta = setup
    # 1300 cases: train 866 = 4 x 200 + 66, validation 217 = 200 + 17 (new shapes).
    cfg = train.TrainConfig(**{**TCFG.__dict__, "num_cases": 1300, "epochs": 2})
    assert train.precompile(pool, mcfg, cfg) > 0
    compiles = []

    def listen(event, seconds, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(seconds)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        model, hist = train.train(pool, mcfg, cfg, metadata=meta, options=QUIET)
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert compiles == [] and len(hist) == 2
    # The run is the one without precompiling (same seed, same weights).
    train._train_fns.cache_clear()
    again, hist2 = train.train(pool, mcfg, cfg, metadata=meta, options=QUIET)
    assert [h["val_loss"] for h in hist] == [h["val_loss"] for h in hist2]
    for x, y in zip(jax.tree.leaves(pj_state(model)), jax.tree.leaves(pj_state(again)),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_resume_never_restarts_silently(setup, tmp_path):
    vol, _, pool, mcfg, meta = setup
    with pytest.raises(ValueError, match="nothing to resume"):
        train.train(pool, mcfg, TCFG, metadata=meta, out=tmp_path / "none", resume=True,
                    options=QUIET)
    with pytest.raises(ValueError, match="needs the checkpoint folder"):
        train.train(pool, mcfg, TCFG, metadata=meta, resume=True, options=QUIET)
    out = tmp_path / "run"
    with pytest.raises(ValueError, match="nothing to resume"):  # before any work
        runs.train_volume(vol, out, patterns=data.PatternConfig(views=2, size=10),
                          cfg=TCFG, resume=True, options=QUIET)
    assert not (out / "run.json").exists() and not (out / "patterns.npy").exists()


def test_resume_after_a_crash_between_the_two_renames(setup, tmp_path, monkeypatch):
    """kill -9 between the renames of a save (no checkpoint/, only checkpoint.old and a
    complete checkpoint.tmp): loading gets the new state, resuming continues from it and
    ends as an uninterrupted run."""
    from pixorjax.io import checkpoint as ckpt

    _, _, pool, mcfg, meta = setup
    cfg = train.TrainConfig(**{**TCFG.__dict__, "epochs": 4})
    _, hist = train.train(pool, mcfg, cfg, metadata=meta, options=QUIET)
    out = tmp_path / "run" / "checkpoint"
    train.train(pool, mcfg, train.TrainConfig(**{**TCFG.__dict__, "epochs": 2}),
                metadata=meta, out=out, options=QUIET)
    real = ckpt._rename

    def crash_on_the_second(src, dst):
        if src.name == "checkpoint.tmp" and dst == out.resolve():
            raise SystemExit("killed")  # not caught by train's KeyboardInterrupt handler
        real(src, dst)

    monkeypatch.setattr(ckpt, "_rename", crash_on_the_second)
    with pytest.raises(SystemExit):
        train.train(pool, mcfg, train.TrainConfig(**{**TCFG.__dict__, "epochs": 3}),
                    metadata=meta, out=out, resume=True, options=QUIET)
    monkeypatch.undo()
    assert sorted(p.name for p in out.parent.iterdir()) == ["checkpoint.old", "checkpoint.tmp"]
    with pytest.warns(UserWarning, match="interrupted"):
        _, conf = checkpoints.load_checkpoint(out, meta)
    assert conf["run"]["epoch"] == 3
    _, hist2 = train.train(pool, mcfg, cfg, metadata=meta, out=out, resume=True,
                           options=QUIET)
    assert sorted(p.name for p in out.parent.iterdir()) == ["checkpoint"]
    assert [h["epoch"] for h in hist2] == [0, 1, 2, 3]
    np.testing.assert_array_equal([h["val_loss"] for h in hist2], [h["val_loss"] for h in hist])
