"""Timing helpers of the benchmark scripts."""

from __future__ import annotations

import numpy as np
import pytest

from pixorjax.core import tf as tfm
from pixorjax.core import tf_families
from pixorjax.eval import timing as bench


def test_round_robin_interleaves_and_takes_medians(monkeypatch):
    order = []
    ticks = iter(range(10_000))

    def clock():  # every call to timed() reads the clock twice: start, end
        return next(ticks)

    monkeypatch.setattr(bench.time, "perf_counter", clock)

    def make(name, cost):
        def fn():
            order.append(name)
            for _ in range(cost - 1):  # each unit of cost advances the clock once more
                next(ticks)
            return 0
        return fn

    calls = {"a": (make("a", 1), ()), "b": (make("b", 3), ())}
    out = bench.time_round_robin(calls, repeats=3, warmup=1)
    assert order == ["a", "b"] + ["a", "b"] * 3  # warm-up of each, then rounds in turn
    assert out == {"a": 1, "b": 3}


def test_round_robin_bad_repeats():
    with pytest.raises(ValueError, match="repeats"):
        bench.time_round_robin({"a": (lambda: 0, ())}, repeats=0)


def test_peak_rss_resets_to_the_current_memory():
    from pixorjax.eval.timing import peak_rss_mb, reset_peak_rss

    big = np.ones(64 * 2**20 // 8)  # 64 MiB, touched
    high = peak_rss_mb()
    del big
    if not reset_peak_rss():
        pytest.skip("no peak reset on this system")
    assert peak_rss_mb() < high - 32  # the freed 64 MiB no longer counts


@pytest.mark.parametrize("form", ["lookup", "ramps"])
def test_opacity_form_switches_the_classification_while_tracing(form):
    # both forms are the same function: each against the numpy reference, at a K that
    # would take the other form by default, and the default is back afterwards
    import jax
    import jax.numpy as jnp

    from pixorjax.eval import timing as bench
    pass
    from tests.reference import classify as ref_classify

    keep = tfm.RAMP_MAX_CONTROL
    k = 4 if form == "lookup" else keep + 8
    edges = jnp.asarray([0.1, 0.4, 0.7, 1.0], jnp.float32)
    palette = tfm.Palette(edges=edges, colors=jnp.ones((3, 3), jnp.float32))
    tf = tf_families.random_tf(jax.random.key(1), palette, control_points=k)
    values = np.random.default_rng(0).uniform(0.0, 1.0, 4096).astype(np.float32)
    seen = []
    real = tfm._opacity_ramps

    def spy(*a):
        seen.append(1)
        return real(*a)

    tfm._opacity_ramps = spy
    try:
        with bench.opacity_form(form):
            assert tfm.RAMP_MAX_CONTROL == bench.OPACITY_FORMS[form]
            ids, alpha = jax.jit(tfm.classify)(values, tf)
    finally:
        tfm._opacity_ramps = real
    assert tfm.RAMP_MAX_CONTROL == keep
    assert bool(seen) == (form == "ramps")
    ref_ids, ref_alpha = ref_classify(values, np.asarray(tf.edges), np.asarray(tf.alpha_range),
                                      np.asarray(tf.control))
    np.testing.assert_array_equal(np.asarray(ids), ref_ids)
    np.testing.assert_allclose(np.asarray(alpha), ref_alpha, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="form"):
        with bench.opacity_form("table"):
            pass

