"""Training loop, early stopping and checkpoints (tiny scene, tiny model)."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

import pixorjax as pj
from pixorjax import data, train
from pixorjax.models import ModelConfig


@pytest.fixture(scope="module")
def setup():
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    pal = pj.default_palette(vol)
    pool = data.collect_patterns(vol, pal, data.PatternConfig(views=3, size=12))
    mcfg = ModelConfig(groups=pal.num_groups, samples=pool.shape[1], widths=(8, 8, 16),
                       opnet_widths=(32, 32))
    meta = train.scene_metadata(vol, pal, 1.0)
    return vol, pal, pool, mcfg, meta


TCFG = train.TrainConfig(num_cases=1200, batch=200, epochs=6, patience=100, lr_pixornet=3e-3,
                         lr_opnet=3e-3, seed=1)


@pytest.fixture(scope="module")
def trained(setup, tmp_path_factory):
    _, _, pool, mcfg, meta = setup
    out = tmp_path_factory.mktemp("ckpt") / "model"
    model, hist = train.train(pool, mcfg, TCFG, metadata=meta, out=out, progress=False)
    return model, hist, out


def test_training_lowers_the_loss(trained):
    _, hist, _ = trained
    assert len(hist) == TCFG.epochs
    assert hist[-1]["train_loss"] < 0.7 * hist[0]["train_loss"]
    assert min(h["val_loss"] for h in hist) < hist[0]["val_loss"]


def test_checkpoint_round_trip_and_refusal(setup, trained):
    vol, pal, pool, _, meta = setup
    model, _, out = trained
    assert not out.with_name(out.name + ".tmp").exists()
    conf = json.loads((out / "config.json").read_text())
    assert conf["scene"]["groups"] == pal.num_groups and conf["train"]["seed"] == 1
    loaded, _ = train.load_checkpoint(out, meta)
    fn = data.make_batch_fn(pal.num_groups)
    p, a, _, _ = fn(jax.random.key(5), np.arange(32), pool)
    np.testing.assert_array_equal(np.asarray(model(p, a)), np.asarray(loaded(p, a)))
    other = dict(meta, groups=meta["groups"] + 1, edges=meta["edges"][:-1])
    with pytest.raises(ValueError, match="groups"):
        train.load_checkpoint(out, other)
    with pytest.raises(FileNotFoundError):
        train.load_checkpoint(out.parent / "missing", meta)


def test_same_seed_same_weights(setup, trained):
    _, _, pool, mcfg, meta = setup
    model, _, _ = trained
    cfg = train.TrainConfig(**{**TCFG.__dict__, "epochs": TCFG.epochs})
    again, _ = train.train(pool, mcfg, cfg, metadata=meta, progress=False)
    a = jax.tree.leaves(pj_state(model))
    b = jax.tree.leaves(pj_state(again))
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def pj_state(model):
    from flax import nnx

    return nnx.state(model, nnx.Param)


def test_bad_config():
    with pytest.raises(ValueError, match="batch"):
        train.TrainConfig(batch=0)
