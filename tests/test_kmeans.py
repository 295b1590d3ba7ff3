"""The JAX k-means against scikit-learn and plain numpy."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from sklearn.cluster import KMeans
from sklearn.datasets import make_blobs
from sklearn.metrics import adjusted_rand_score

from pixorjax.cluster import clustering as cluster
from pixorjax.cluster import kmeans as K
from pixorjax.cluster.clustering import KMeansSettings


@pytest.mark.parametrize("seed", [0, 1])
def test_same_partition_and_inertia_as_scikit_learn_on_blobs(seed):
    x, truth = make_blobs(1500, centers=9, n_features=4, cluster_std=0.4, random_state=seed)
    x = x.astype(np.float32)
    ours = cluster.cluster_rays(x, 9, kmeans=cluster.KMeansSettings("jax", n_init=3), seed=seed)
    ref = KMeans(9, n_init=3, random_state=seed).fit(x)
    lab = np.asarray(ours.labels)
    assert adjusted_rand_score(ref.labels_, lab) == 1.0  # the same partition, relabelled
    assert adjusted_rand_score(truth, lab) == 1.0
    inertia = np.sum((x - np.asarray(ours.centers)[lab]) ** 2)
    assert inertia == pytest.approx(ref.inertia_, rel=0.01)


@pytest.mark.parametrize("seed_batch", [4, 8])
def test_seeding_in_rounds_matches_scikit_learn_on_continuous_data(seed_batch):
    """On data without separated blobs (ray features are such), k-means++ in rounds ends
    at scikit-learn's inertia. (On well-separated blobs it can miss a blob that
    one-at-a-time k-means++ finds: two draws of a round may land in one blob.)"""
    rng = np.random.default_rng(0)
    x = (rng.normal(size=(4000, 8)) * np.linspace(1, 0.2, 8)).astype(np.float32)
    ref = KMeans(64, n_init=1, random_state=0).fit(x).inertia_

    def inertia(**kw):
        km = cluster.KMeansSettings("jax", seed_batch=seed_batch, **kw)
        c = cluster.cluster_rays(x, 64, km, seed=0)
        return np.sum((x - np.asarray(c.centers)[np.asarray(c.labels)]) ** 2)

    assert inertia() == pytest.approx(ref, rel=0.03)
    assert ref < inertia(max_iter=1) < 1.25 * ref  # one Lloyd step: close, not converged


def test_a_lloyd_step_against_numpy_with_an_empty_cluster():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(40, 3)).astype(np.float32)
    w = rng.uniform(0.5, 2.0, 40).astype(np.float32)
    c = x[:4].copy()
    c[3] = 100.0  # nobody's nearest: empty
    got = np.asarray(K._update(jnp.asarray(x), jnp.asarray(w), jnp.asarray(c), 16))
    # padding rows (weight 0) and inactive centres change nothing
    xp = np.concatenate([x, np.full((5, 3), 1e3, np.float32)])
    wp = np.concatenate([w, np.zeros(5, np.float32)])
    cp = np.concatenate([c, np.zeros((2, 3), np.float32)])
    padded = K._update(jnp.asarray(xp), jnp.asarray(wp), jnp.asarray(cp), 16,
                       jnp.arange(6) < 4)
    np.testing.assert_allclose(np.asarray(padded)[:4], got, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(padded)[4:], 0.0)
    d = ((x[:, None].astype(np.float64) - c[None]) ** 2).sum(-1)
    lab = d.argmin(1)
    for j in range(3):
        m = lab == j
        np.testing.assert_allclose(got[j], (w[m, None] * x[m]).sum(0) / w[m].sum(), rtol=1e-5)
    farthest = np.argmax(d[np.arange(40), lab])
    np.testing.assert_array_equal(got[3], x[farthest])


def test_weights_are_repeated_rows():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(30, 2)).astype(np.float32)
    reps = rng.integers(1, 4, 30)
    a = K.kmeans(x, reps, 3, jax.random.key(0))
    lab, centers = np.asarray(a[0]), np.asarray(a[1])
    for j in range(3):  # each centre is the weighted mean of its members (converged)
        m = lab == j
        if m.any():
            np.testing.assert_allclose(centers[j], np.average(x[m], 0, reps[m]), atol=1e-4)
    assert float(a[2]) == pytest.approx(float(np.sum(reps * ((x - centers[lab]) ** 2).sum(1))),
                                        rel=1e-4)


def test_seeding_picks_distinct_data_points_and_follows_the_key():
    x = jnp.asarray(np.random.default_rng(5).normal(size=(200, 3)), jnp.float32)
    w = jnp.ones(200)
    a = np.asarray(K.kmeans_plusplus(x, w, 10, 12, jax.random.key(1)))
    b = np.asarray(K.kmeans_plusplus(x, w, 10, 12, jax.random.key(1)))
    np.testing.assert_array_equal(a[10:], 0.0)
    a, b = a[:10], b[:10]
    np.testing.assert_array_equal(a, b)
    rows = [np.flatnonzero((np.asarray(x) == r).all(1)) for r in a]
    assert all(r.size == 1 for r in rows) and len({int(r[0]) for r in rows}) == 10


def test_views_of_similar_size_share_one_compilation():
    rng = np.random.default_rng(6)
    K.cached_kmeans_fn.cache_clear()
    for n, k in ((900, 40), (960, 50), (1020, 60)):  # one row bucket (1024), one k bucket
        lab, centers, _, _ = K.kmeans(rng.normal(size=(n, 3)), np.ones(n), k, jax.random.key(0))
        assert lab.shape == (n,) and centers.shape == (k, 3)
        assert int(lab.max()) < k and np.unique(np.asarray(lab)).size == k
    assert K.cached_kmeans_fn.cache_info().currsize == 1
    assert K.cached_kmeans_fn(K.K_BUCKET, K.KMeansConfig())._cache_size() == 1  # compiled once


def test_max_iter_bounds_the_lloyd_iterations():
    x, _ = make_blobs(800, centers=20, n_features=3, cluster_std=2.0, random_state=2)
    seen = []
    for it in (1, 100):
        c = cluster.cluster_rays(x, 20, kmeans=cluster.KMeansSettings("jax", max_iter=it), seed=0,
                                 progress=lambda n, inertia: seen.append((n, inertia)))
        assert c.num_clusters == 20
    (n1, i1), (n100, i100) = seen
    assert n1 == 1 < n100 and i100 < i1  # more iterations, lower inertia


def test_bad_config():
    with pytest.raises(ValueError, match="max_iter"):
        K.KMeansConfig(max_iter=-1)
    with pytest.raises(ValueError, match="seed_batch"):
        K.KMeansConfig(seed_batch=3)


@pytest.mark.parametrize("k,batch", [(10, 4), (12, 4), (7, 1)])
def test_seeding_in_rounds_assigns_every_row_to_its_nearest_seed(k, batch):
    rng = np.random.default_rng(7)
    x = rng.normal(size=(64, 3)).astype(np.float32)
    w = np.ones(64, np.float32)
    w[50:] = 0.0  # padding rows: never seeded
    c, lab, d2 = (np.asarray(a) for a in K.kmeans_plusplus_rounds(
        jnp.asarray(x), jnp.asarray(w), k, 16, jax.random.key(3), batch))
    np.testing.assert_array_equal(c[k:], 0.0)  # the last round's extra draws are dropped
    rows = [np.flatnonzero((x == r).all(1)) for r in c[:k]]
    assert all(r.size == 1 and r[0] < 50 for r in rows)  # data rows of weight > 0 ...
    assert len({int(r[0]) for r in rows}) == k  # ... all distinct
    d = ((x[:, None].astype(np.float64) - c[None, :k]) ** 2).sum(-1)
    np.testing.assert_array_equal(lab, d.argmin(1))
    np.testing.assert_allclose(d2, d.min(1), rtol=1e-4, atol=1e-5)
    again = np.asarray(K.kmeans_plusplus_rounds(jnp.asarray(x), jnp.asarray(w), k, 16,
                                                jax.random.key(3), batch)[0])
    np.testing.assert_array_equal(again, c)


def test_seeding_in_rounds_follows_d2_sampling():
    # two far groups: after the first round the next seeds come from the uncovered group
    x = np.concatenate([np.zeros((100, 2)), np.full((100, 2), 10.0)]).astype(np.float32)
    x += np.random.default_rng(8).normal(scale=0.01, size=x.shape).astype(np.float32)
    hits = 0
    for s in range(20):
        c = np.asarray(K.kmeans_plusplus_rounds(jnp.asarray(x), jnp.ones(200), 2, 2,
                                                jax.random.key(s), 1)[0])
        hits += (c[0, 0] > 5) != (c[1, 0] > 5)
    assert hits == 20  # D^2 sampling: the second seed lies in the other group every time


def test_zero_iterations_keep_the_seeds_as_centres():
    x, _ = make_blobs(600, centers=12, n_features=3, random_state=3)
    x = x.astype(np.float32)
    c = cluster.cluster_rays(x, 12,
                             kmeans=cluster.KMeansSettings("jax", max_iter=0, seed_batch=4), seed=0)
    rep = np.asarray(c.representative)
    np.testing.assert_allclose(np.asarray(c.centers), x[rep], atol=1e-6)  # seeds are rows
    d = ((x[:, None] - x[rep][None]) ** 2).sum(-1)
    np.testing.assert_array_equal(np.asarray(c.labels), d.argmin(1))


def test_nearest_k_against_brute_force():
    rng = np.random.default_rng(9)
    x, c = rng.normal(size=(300, 5)), rng.normal(size=(40, 5))
    got = np.asarray(K.nearest_k(x, c, 4, chunk=64))
    want = np.argsort(((x[:, None] - c[None]) ** 2).sum(-1), axis=1)[:, :4]
    np.testing.assert_array_equal(got, want)
    with pytest.raises(ValueError, match="q must be"):
        K.nearest_k(x, c, 41)


# ----------------------------------------------------------- restricted (candidate) search

def _active_mask(k, inactive):
    return np.array([i not in inactive for i in range(k)])


def test_centre_graph_lists_the_nearest_active_centres_self_first():
    rng = np.random.default_rng(4)
    c = rng.normal(size=(256, 5)).astype(np.float32)
    active = _active_mask(256, {3, 70, 200})
    got = np.asarray(K.centre_graph(jnp.asarray(c), jnp.asarray(active), 6))
    d = ((c[:, None] - c[None]) ** 2).sum(-1)
    d[:, ~active] = np.inf
    want = np.argsort(d, axis=1, kind="stable")[:, :6]
    np.testing.assert_array_equal(got[active], want[active])
    assert np.all(got[active][:, 0] == np.flatnonzero(active))  # itself first
    assert not np.isin(got[active], [3, 70, 200]).any()


def test_nearest_candidates_is_the_argmin_over_the_candidate_list():
    rng = np.random.default_rng(5)
    x = rng.normal(size=(512, 4)).astype(np.float32)
    c = rng.normal(size=(128, 4)).astype(np.float32)
    active = _active_mask(128, {9, 17})
    lab = rng.choice(np.flatnonzero(active), 512).astype(np.int32)
    graph = np.asarray(K.centre_graph(jnp.asarray(c), jnp.asarray(active), 8))
    got_l, got_d = (np.asarray(a) for a in K.nearest_candidates(
        jnp.asarray(x), jnp.asarray(c), jnp.asarray(lab), jnp.asarray(graph),
        jnp.asarray(active), chunk=64))
    cand = graph[lab]
    d = ((x[:, None] - c[cand]) ** 2).sum(-1)
    np.testing.assert_array_equal(got_l, cand[np.arange(512), d.argmin(1)])
    np.testing.assert_allclose(got_d, d.min(1), rtol=1e-5)
    # every centre a candidate: the exact nearest active centre
    full = np.asarray(K.centre_graph(jnp.asarray(c), jnp.asarray(active), 126))
    got_l = np.asarray(K.nearest_candidates(jnp.asarray(x), jnp.asarray(c), jnp.asarray(lab),
                                            jnp.asarray(full), jnp.asarray(active))[0])
    d = ((x[:, None] - c[None]) ** 2).sum(-1)
    d[:, ~active] = np.inf
    np.testing.assert_array_equal(got_l, d.argmin(1))
    q3 = np.asarray(K.nearest_k_candidates(jnp.asarray(x), jnp.asarray(c), jnp.asarray(lab),
                                           jnp.asarray(full), jnp.asarray(active), 3))
    np.testing.assert_array_equal(q3, np.argsort(d, axis=1)[:, :3])


def test_a_relocated_centre_takes_its_row():
    x = np.array([[0.0], [0.1], [0.2], [5.0], [0.05], [0.15]], np.float32)
    w = np.ones(6, np.float32)
    c = np.array([[0.1], [9.0], [-9.0]], np.float32)  # 1 and 2 empty
    lab = np.zeros(6, np.int32)
    dist = ((x[:, 0] - 0.1) ** 2).astype(np.float32)
    new, lab2 = (np.asarray(a) for a in K._means(
        jnp.asarray(x), jnp.asarray(w), jnp.asarray(lab), jnp.asarray(dist),
        jnp.asarray(c), jnp.ones(3, bool), relabel=True))
    assert new[1, 0] == 5.0 and lab2[3] == 1  # the farthest row, and it moved there
    assert new[2, 0] in (0.2, 0.0) and lab2[int(np.flatnonzero(x[:, 0] == new[2, 0])[0])] == 2
    assert (lab2 == 0).sum() == 4


def _inertia(x, c):
    return float(np.sum((x - np.asarray(c.centers)[np.asarray(c.labels)]) ** 2))


def test_candidate_lloyd_never_raises_the_inertia_and_is_exact_with_every_centre():
    rng = np.random.default_rng(0)
    x = (rng.normal(size=(3000, 6)) * np.linspace(1, 0.3, 6)).astype(np.float32)
    def fit(**kw):
        return cluster.cluster_rays(x, 100, KMeansSettings("jax", seed_batch=16, **kw), seed=0)

    exact, every = fit(max_iter=4), fit(max_iter=4, candidates=256)
    np.testing.assert_array_equal(np.asarray(exact.labels), np.asarray(every.labels))
    seq = [_inertia(x, fit(max_iter=i, candidates=8)) for i in range(5)]
    assert all(b <= a * (1 + 1e-6) for a, b in zip(seq, seq[1:], strict=False)), seq
    assert seq[-1] < 0.9 * seq[0]  # the iterations do work
    assert seq[-1] < 1.1 * _inertia(x, exact)  # and end near the exact Lloyd's


def test_candidates_below_zero_are_refused():
    with pytest.raises(ValueError, match="candidates"):
        K.KMeansConfig(candidates=-1)
    with pytest.raises(ValueError, match="candidates"):
        KMeansSettings("jax", max_iter=1, seed_batch=16, candidates=-2)



def test_a_seeding_batch_larger_than_the_rows():
    """A view of a few rays: the rows (and their bucket) are fewer than a seeding round's
    draws; one round then draws every seed, and the clusters are the blobs."""
    x, truth = make_blobs(12, centers=3, n_features=4, cluster_std=0.05, random_state=2)
    x = x.astype(np.float32)
    c = cluster.cluster_rays(x, 3, KMeansSettings("jax", **cluster.INTERACTIVE), seed=0)
    assert adjusted_rand_score(truth, np.asarray(c.labels)) == 1.0
    seeds, lab, _ = (np.asarray(a) for a in K.kmeans_plusplus_rounds(
        jnp.asarray(x), jnp.ones(12), 5, 64, jax.random.key(0), 64))
    rows = [np.flatnonzero((x == r).all(1)) for r in seeds[:5]]
    assert all(r.size == 1 for r in rows) and len({int(r[0]) for r in rows}) == 5
    np.testing.assert_array_equal(seeds[5:], 0.0)
    assert lab.max() < 5
