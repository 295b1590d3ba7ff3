"""Ray patterns and test cases for PixOrNet+OpNet training."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import pixorjax as pj
from pixorjax.core.camera import sphere_views
from pixorjax.renderer.samples import make_sample_fn
from pixorjax.train import patterns as data
from tests import reference as ref


@pytest.fixture(scope="module")
def scene():
    vol = pj.make_scene("tooth", resolution=20, seed=2)
    return vol, pj.default_palette(vol)


@pytest.fixture(scope="module")
def pool(scene):
    vol, pal = scene
    return data.collect_patterns(vol, pal, data.PatternConfig(views=4, size=16))


def test_collect_patterns(scene, pool):
    vol, pal = scene
    n = vol.max_samples(1.0)
    assert pool.dtype == np.int8 and pool.shape[1] == n and pool.shape[0] > 20
    assert np.unique(pool, axis=0).shape[0] == pool.shape[0]  # unique rows
    assert pool.min() >= 0 and pool.max() <= pal.num_groups
    assert np.all((pool != 0).any(1))  # no background pattern
    assert np.all(pool[:, 0] != 0)  # aligned at the first sample
    again = data.collect_patterns(vol, pal, data.PatternConfig(views=4, size=16))
    np.testing.assert_array_equal(pool, again)
    entry = data.collect_patterns(vol, pal, data.PatternConfig(views=4, size=16, align="entry"))
    # Aligning only merges patterns that differ by leading empty samples.
    assert entry.shape[0] >= pool.shape[0]
    np.testing.assert_array_equal(np.unique(data.align_first(entry), axis=0), pool)


def test_collect_pattern_counts(scene, pool):
    vol, pal = scene
    cfg = data.PatternConfig(views=4, size=16)
    got, counts = data.collect_patterns(vol, pal, cfg, return_counts=True)
    np.testing.assert_array_equal(got, pool)
    # Brute force: every foreground ray of every view, counted in a dict.
    sample = make_sample_fn(pj.RenderConfig())
    seen = {}
    for az, el in sphere_views(cfg.views):
        cam = pj.Camera.orbit(float(az), float(el), cfg.distance, size=(cfg.size, cfg.size))
        pat = np.asarray(sample(vol, cam, pal.edges).pattern(pal.edges), np.int8)
        for row in data.align_first(pat[(pat != 0).any(1)]):
            seen[row.tobytes()] = seen.get(row.tobytes(), 0) + 1
    assert counts.dtype == np.int64 and counts.shape == (pool.shape[0],)
    assert [seen[row.tobytes()] for row in pool] == counts.tolist()
    assert counts.sum() == sum(seen.values())


def test_align_first():
    p = np.array([[0, 0, 3, 1, 0], [2, 0, 1, 0, 0], [0, 0, 0, 0, 4]], np.int8)
    np.testing.assert_array_equal(data.align_first(p),
                                  [[3, 1, 0, 0, 0], [2, 0, 1, 0, 0], [4, 0, 0, 0, 0]])


def test_test_cases_follow_the_paper_and_the_reference(scene, pool):
    _, pal = scene
    m = pal.num_groups
    fn = data.make_batch_fn(m)
    key = jax.random.key(3)
    ids = np.arange(64)
    pat, alpha, target, ranges = (np.asarray(x) for x in fn(key, ids, pool))
    assert target.shape == (64, m + 1)
    for b in range(64):
        assert any((pool == pat[b]).all(1))
        np.testing.assert_array_equal(alpha[b][pat[b] == 0], 0.0)
        for g in range(1, m + 1):
            sel = pat[b] == g
            a, hi = ranges[b, g - 1]
            assert 0 <= a <= hi <= 1
            assert np.all((alpha[b][sel] >= a - 1e-6) & (alpha[b][sel] <= hi + 1e-6))
        want = ref.contributions_ray(pat[b], alpha[b], m)
        np.testing.assert_allclose(target[b, :m], want, atol=1e-5)
        np.testing.assert_allclose(target[b, m], np.prod(1 - alpha[b]), atol=1e-5)
    # Same key and id -> same case; another key -> another case.
    again = np.asarray(fn(key, ids, pool)[1])
    np.testing.assert_array_equal(alpha, again)
    other = np.asarray(fn(jax.random.key(4), ids, pool)[1])
    assert not np.array_equal(alpha, other)


def test_splits_and_batches(scene, pool):
    _, pal = scene
    tr, va, te = (data.split_ids(600, s) for s in data.SPLITS)
    assert (tr.size, va.size, te.size) == (400, 100, 100)
    assert not (set(tr) & set(va) or set(tr) & set(te) or set(va) & set(te))
    key = jax.random.key(0)
    got = list(data.batches(key, pool, pal.num_groups, 60, "validation", 4))
    assert [b[0].shape[0] for b in got] == [4, 4, 2]
    shuffled = list(data.batches(key, pool, pal.num_groups, 60, "validation", 10,
                                 shuffle_key=jax.random.key(1)))
    # A shuffle visits the same cases in another order.
    a = np.sort(np.concatenate([np.asarray(b[2]).sum(1) for b in got]))
    b = np.sort(np.concatenate([np.asarray(x[2]).sum(1) for x in shuffled]))
    np.testing.assert_allclose(a, b, atol=1e-6)
    with pytest.raises(ValueError, match="split"):
        data.split_ids(60, "dev")
    with pytest.raises(ValueError, match="align"):
        data.PatternConfig(align="middle")


def test_subsample_patterns_is_seeded_nested_and_within_the_pool(pool):
    key = jax.random.key(11)
    k = pool.shape[0] // 3
    got = data.subsample_patterns(pool, k, key)
    assert got.dtype == pool.dtype and got.shape == (k, pool.shape[1])
    # Rows of the pool, each once, in the pool's (sorted) order.
    idx = [int(np.flatnonzero((pool == row).all(1))[0]) for row in got]
    assert idx == sorted(set(idx))
    np.testing.assert_array_equal(got, data.subsample_patterns(pool, k, key))
    other = data.subsample_patterns(pool, k, jax.random.key(12))
    assert not np.array_equal(got, other)
    # Nested: a smaller draw of the same key is a subset of a larger one.
    small = data.subsample_patterns(pool, k // 2, key)
    assert {r.tobytes() for r in small} <= {r.tobytes() for r in got}
    np.testing.assert_array_equal(data.subsample_patterns(pool, pool.shape[0] + 5, key), pool)
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="positive integer"):
            data.subsample_patterns(pool, bad, key)


def test_angle_to_views():
    cfg = data.PatternConfig(views=24)
    for az, el in sphere_views(24)[[0, 7, 23]]:
        assert data.angle_to_views((az, el), cfg) < 1e-5
        # A view 360 degrees round is the same direction.
        assert data.angle_to_views((az + 360.0, el), cfg) < 1e-5
    # One view at the north pole: the angle is 90 - elevation.
    one = data.PatternConfig(views=1)
    el0 = float(sphere_views(1)[0, 1])
    np.testing.assert_allclose(data.angle_to_views((123.0, 89.999), one), 89.999 - el0,
                               atol=1e-3)
    assert data.angle_to_views((30.0, 20.0), cfg) > 5  # the evaluation view of the sweeps
