"""The one training loop (pixorjax.train.loop) and the per-network learning rates
(pixorjax.train.optim): early stopping, reduce-on-plateau, the time budget, hooks,
donation, resuming from a snapshot."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from pixorjax.nets.pixornet import ModelConfig, create_model
from pixorjax.train import loop, optim
from pixorjax.train import patterns as data
from pixorjax.train import pixornet as train


class _Line(nnx.Module):
    """Two linear maps, "a" and "b" (two labels, like PixOrNet and OpNet)."""

    def __init__(self, rngs):
        self.a = nnx.Linear(3, 2, rngs=rngs)
        self.b = nnx.Linear(2, 1, rngs=rngs)

    def __call__(self, x):
        return self.b(self.a(x))


def _regression(rates=None, seed=0):
    """(step fns, graphdef, fresh state, feed) of a least-squares fit, a period 4 steps
    of batches drawn from fold_in(key, step)."""
    rates = rates or {"a": 1e-2, "b": 1e-2}
    tx = optim.adam(rates, optim.submodule_labels)
    graphdef, state = loop.init_state(_Line(nnx.Rngs(params=seed)), tx)

    def batch_fn(key):
        x = jax.random.normal(key, (16, 3))
        return x, x @ jnp.array([[1.0], [-2.0], [0.5]])

    def loss_fn(model, batch):
        x, y = batch
        return jnp.mean((model(x) - y) ** 2)

    fns = loop.make_step(graphdef, tx, loss_fn, batch_fn)
    key = jax.random.key(7)

    def feed(_period, steps):
        return ((jax.random.fold_in(key, s),) for s in range(steps, steps + 1000))

    return fns, graphdef, state, feed


def _scripted(values):
    """An evaluate that returns ``values`` one after the other."""
    it = iter(values)
    return lambda state: next(it)


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def _run(cfg, values, hooks=None, rates=None):
    fns, graphdef, state, feed = _regression(rates)
    return loop.fit(fns.step, loop.Snapshot(state, None, []), feed, cfg, _scripted(values),
                    hooks or loop.Hooks())


# --------------------------------------------------------------------------- stopping

def test_patience_counts_periods_without_an_improvement_by_the_absolute_rule():
    # 0.45 and 0.41 improve on 0.5 by less than 0.1: the second stale period stops it
    cfg = loop.LoopConfig(max_periods=20, period=2, patience=2, min_delta=0.1)
    end = _run(cfg, [1.0, 0.5, 0.45, 0.41, 0.1, 0.05])
    assert [r["val_loss"] for r in end.history] == [1.0, 0.5, 0.45, 0.41]
    assert end.progress.stale == 2 and end.progress.best == 0.5 and end.progress.steps == 8
    assert loop.stop_reason(end.history, cfg) == "early_stopping"
    # patience 3: one more period, and an improvement there resets the count
    end = _run(loop.LoopConfig(max_periods=6, period=2, patience=3, min_delta=0.1),
               [1.0, 0.5, 0.45, 0.41, 0.3, 0.29])
    assert len(end.history) == 6 and end.progress.stale == 1 and end.progress.best == 0.3


def test_the_relative_rule_is_the_metric_nets():
    # 0.449 < 0.5 * (1 - 0.1) improves relatively, not absolutely (0.5 - 0.1)
    values = [1.0, 0.5, 0.46, 0.449, 0.448]
    rel = _run(loop.LoopConfig(max_periods=5, period=1, patience=2, min_delta=0.1,
                               relative=True), values)
    ab = _run(loop.LoopConfig(max_periods=5, period=1, patience=2, min_delta=0.1), values)
    assert len(rel.history) == 5 and rel.progress.best == 0.449
    assert len(ab.history) == 4 and ab.progress.best == 0.5
    cfg = loop.LoopConfig(max_periods=5, relative=True, min_delta=1e-3)
    assert cfg.improves(0.998, 1.0) and not cfg.improves(0.9995, 1.0)


def test_keep_best_keeps_the_parameters_of_the_best_period():
    seen = []

    def on_record(record, state):
        seen.append(_leaves(state.params))

    cfg = loop.LoopConfig(max_periods=4, period=2, keep_best=True)
    end = _run(cfg, [1.0, 0.5, 0.7, 0.6], loop.Hooks(on_record=on_record))
    for a, b in zip(_leaves(end.best), seen[1], strict=True):  # the second period's
        np.testing.assert_array_equal(a, b)
    assert not np.allclose(_leaves(end.state.params)[0], seen[1][0])


# --------------------------------------------------------------------------- rates

def test_reduce_on_plateau_scales_both_rates_from_their_base():
    cfg = loop.LoopConfig(max_periods=5, period=1, lr_patience=1, lr_decay=0.3,
                          rates=(("a", 1e-2), ("b", 4e-3)), record=("step", "lr_scale"))
    end = _run(cfg, [1.0, 2.0, 2.0, 0.5, 2.0], rates={"a": 1e-2, "b": 4e-3})
    assert [r["lr_scale"] for r in end.history] == pytest.approx([1, 0.3, 0.09, 0.09, 0.027])
    assert optim.get_rates(end.state.opt_state) == pytest.approx(
        {"a": 1e-2 * 0.027, "b": 4e-3 * 0.027}, rel=1e-6)


def test_each_network_trains_at_its_own_rate():
    """PixOrNet's step with lr_opnet 0: only PixOrNet's parameters move (and the other
    way round), one optimizer state for both."""
    mcfg = ModelConfig(groups=3, samples=8, widths=(4, 4), opnet_widths=(8,))
    pool = jnp.asarray(np.random.default_rng(0).integers(0, 4, (20, 8)), jnp.int8)
    ids = jnp.arange(16, dtype=jnp.int32)
    for rates, moved, still in (({"pixornet": 1e-2, "opnet": 0.0}, "pixornet", "opnet"),
                                ({"pixornet": 0.0, "opnet": 1e-2}, "opnet", "pixornet")):
        tx = optim.adam(rates, optim.submodule_labels)
        graphdef, state = loop.init_state(create_model(mcfg, jax.random.key(0)), tx)
        before = {k: _leaves(state.params[k]) for k in ("pixornet", "opnet")}
        step = train.make_train_step(graphdef, tx, mcfg.groups).step
        for i in range(3):
            state, _ = step(state, jax.random.key(i), ids, pool)
        assert int(state.step) == 3 and set(state.opt_state.inner_states) == set(rates)
        for a, b in zip(before[still], _leaves(state.params[still]), strict=True):
            np.testing.assert_array_equal(a, b)
        assert any(not np.array_equal(a, b)
                   for a, b in zip(before[moved], _leaves(state.params[moved]), strict=True))


def test_a_schedule_is_not_settable_and_labels_are_checked():
    tx = optim.adam({optim.SINGLE: lambda count: 1e-3})
    state = tx.init({"w": jnp.ones(2)})
    assert optim.get_rates(state) == {}
    with pytest.raises(ValueError, match="follows a schedule"):
        optim.set_rates(state, {optim.SINGLE: 1e-4})
    with pytest.raises(ValueError, match="without labels"):
        optim.adam({"a": 1e-3, "b": 1e-3})


# --------------------------------------------------------------------------- time, hooks

def test_the_time_budget_ends_a_period_or_a_step():
    cfg = loop.LoopConfig(max_steps=100, period=5, max_time_s=0.0)
    end = _run(cfg, [1.0] * 3)
    assert [r["step"] for r in end.history] == [5]  # after the period that passed it
    step_cfg = loop.LoopConfig(max_steps=100, period=5, max_time_s=0.0, time_check="step")
    end = _run(step_cfg, [1.0] * 3)
    assert [r["step"] for r in end.history] == [1]  # after the step that passed it
    assert loop.stop_reason(end.history, step_cfg) == "max_time"
    assert end.history[0]["seconds"] > 0


def test_hooks_add_fields_and_get_a_state_that_outlives_the_next_step():
    kept = []

    def on_record(record, state):
        kept.append(state)
        return {"twice": 2 * record["step"]}

    cfg = loop.LoopConfig(max_steps=7, period=3,
                          record=("epoch", "step", "loss", "val_loss", "lr_scale"))
    end = _run(cfg, [3.0, 2.0, 1.0], loop.Hooks(on_record=on_record))
    assert [r["step"] for r in end.history] == [3, 6, 7]  # the last period is cut at 7
    assert [r["twice"] for r in end.history] == [6, 12, 14]
    assert [r["epoch"] for r in end.history] == [0, 1, 2]
    assert list(end.history[0]) == ["epoch", "step", "loss", "val_loss", "lr_scale", "twice"]
    assert loop.stop_reason(end.history, cfg) == "max_steps"
    assert [int(s.step) for s in kept] == [3, 6, 7]  # copies: still readable
    _leaves(kept[0])


def test_saves_follow_the_period_and_the_last_period():
    saved = []
    hooks = loop.Hooks(save=lambda snap: saved.append(snap.progress.periods))
    _run(loop.LoopConfig(max_periods=5, period=1), [5, 4, 3, 2, 1], hooks)
    assert saved == [5]  # save_every_s None: the last period only
    saved.clear()
    _run(loop.LoopConfig(max_periods=5, period=1, save_every_s=0.0), [5, 4, 4, 2, 3], hooks)
    assert saved == [1, 2, 4, 5]  # after each improvement, and the last


# --------------------------------------------------------------------------- donation

def test_the_step_donates_its_state():
    fns, _, state, feed = _regression()
    (args,) = [next(iter(feed(0, 0)))]
    new, _ = fns.step(state, *args)
    assert all(x.is_deleted() for x in jax.tree.leaves(state))  # XLA on the CPU donates
    assert not any(x.is_deleted() for x in jax.tree.leaves(new))
    copied = loop.copy(new)
    fns.step(new, *args)
    assert not any(x.is_deleted() for x in jax.tree.leaves(copied))


def test_resuming_from_the_interrupt_snapshot_equals_a_straight_run():
    """Ctrl-C in the third period: the save hook gets the snapshot of the second (its
    arrays intact though the step donated the live state since); fit from it ends as a
    straight run."""
    cfg = loop.LoopConfig(max_periods=4, period=3, patience=5, keep_best=True)
    values = [1.0, 0.8, 0.9, 0.7]
    straight = _run(cfg, values)
    saved = []

    def on_record(record, state):
        if record["step"] == 9:
            raise KeyboardInterrupt

    fns, _, state, feed = _regression()
    with pytest.raises(KeyboardInterrupt):
        loop.fit(fns.step, loop.Snapshot(state, None, []), feed, cfg, _scripted(values),
                 loop.Hooks(on_record=on_record, save=saved.append))
    (snap,) = saved
    assert snap.progress.periods == 2 and len(snap.history) == 2 and int(snap.state.step) == 6
    resumed = loop.fit(fns.step, snap, feed, cfg, _scripted(values[2:]))
    assert resumed.history == [dict(r, seconds=resumed.history[i]["seconds"])
                               for i, r in enumerate(straight.history)]
    for a, b in zip(_leaves(straight.state), _leaves(resumed.state), strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(_leaves(straight.best), _leaves(resumed.best), strict=True):
        np.testing.assert_array_equal(a, b)


# --------------------------------------------------------------------------- settings

@pytest.mark.parametrize(("fields", "match"), [
    ({}, "max_steps or max_periods"),
    ({"max_steps": 0}, "max_steps must be a positive integer"),
    ({"max_steps": 5, "lr_patience": 2}, "needs the base rates"),
    ({"max_steps": 5, "lr_decay": 0.0}, "lr_decay"),
    ({"max_steps": 5, "time_check": "epoch"}, "time_check"),
    ({"max_steps": 5, "record": ("step", "accuracy")}, "accuracy"),
    ({"max_steps": 5, "max_time_s": -1.0}, "max_time_s"),
])
def test_bad_loop_settings(fields, match):
    with pytest.raises(ValueError, match=match):
        loop.LoopConfig(**fields)


def test_evaluate_is_needed_by_early_stopping():
    fns, _, state, feed = _regression()
    with pytest.raises(ValueError, match="need evaluate"):
        loop.fit(fns.step, loop.Snapshot(state, None, []), feed,
                 loop.LoopConfig(max_steps=3, patience=2))


def test_pixornets_settings_map_onto_the_loop():
    cfg = train.TrainConfig(epochs=7, patience=3, min_delta=1e-4, lr_patience=2,
                            lr_decay=0.25, lr_pixornet=1e-3, lr_opnet=2e-3, max_time_s=9.0)
    lc = train.loop_config(cfg, 30.0)
    assert (lc.max_periods, lc.period, lc.patience, lc.min_delta, lc.relative) == (
        7, None, 3, 1e-4, False)
    assert dict(lc.rates) == {"pixornet": 1e-3, "opnet": 2e-3} and lc.lr_decay == 0.25
    assert lc.keep_best and lc.save_every_s == 30.0 and lc.max_time_s == 9.0
    assert lc.record == train.RECORD
    assert len(list(data.batch_ids(cfg.num_cases, "train", cfg.batch))) == 196  # an epoch
