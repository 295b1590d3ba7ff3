"""Timing helpers of the benchmark scripts."""

from __future__ import annotations

import numpy as np
import pytest

from pixorjax import bench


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
    from pixorjax.bench import peak_rss_mb, reset_peak_rss

    big = np.ones(64 * 2**20 // 8)  # 64 MiB, touched
    high = peak_rss_mb()
    del big
    if not reset_peak_rss():
        pytest.skip("no peak reset on this system")
    assert peak_rss_mb() < high - 32  # the freed 64 MiB no longer counts
