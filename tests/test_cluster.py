"""Ray classification and the cluster renderer (Algorithm 1), tiny scene."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import pixorjax as pj
from pixorjax import cluster
from pixorjax.models import ModelConfig, create_model


def test_nearest_members_brute_force():
    rng = np.random.default_rng(0)
    f = rng.normal(size=(50, 3))
    labels = rng.integers(0, 6, 50)
    labels[:6] = np.arange(6)
    centers = rng.normal(size=(6, 3))
    got = cluster.nearest_members(f, labels, centers)
    for c in range(6):
        members = np.flatnonzero(labels == c)
        d = ((f[members] - centers[c]) ** 2).sum(1)
        assert got[c] == members[np.argmin(d)]


@pytest.mark.parametrize("method", cluster.METHODS)
def test_cluster_rays_is_seeded_and_has_no_empty_cluster(method):
    rng = np.random.default_rng(1)
    f = np.concatenate([rng.normal(c, 0.05, size=(40, 2)) for c in (0.0, 1.0, 2.0)])
    a = cluster.cluster_rays(f, 3, method=method, seed=4)
    b = cluster.cluster_rays(f, 3, method=method, seed=4)
    np.testing.assert_array_equal(np.asarray(a.labels), np.asarray(b.labels))
    labels = np.asarray(a.labels)
    assert a.num_clusters == 3 and set(labels) == {0, 1, 2}
    # three well separated blobs: each cluster is one blob, its representative inside it
    for c in range(3):
        blob = set(labels[40 * c:40 * (c + 1)])
        assert len(blob) == 1
    rep = np.asarray(a.representative)
    np.testing.assert_array_equal(labels[rep], np.arange(3))
    np.testing.assert_array_equal(cluster.assign(f, a.centers), labels)


def test_cluster_rays_bad_input():
    f = np.zeros((5, 2))
    with pytest.raises(ValueError, match="num_clusters"):
        cluster.cluster_rays(f, 6)
    with pytest.raises(ValueError, match="num_clusters"):
        cluster.cluster_rays(f, 0)
    with pytest.raises(ValueError, match="method"):
        cluster.cluster_rays(f, 2, method="dbscan")
    with pytest.raises(ValueError, match="NaN"):
        cluster.cluster_rays(np.full((5, 2), np.nan), 2)
    with pytest.raises(ValueError, match="ratio"):
        cluster.num_clusters_for(10, 0.0)
    with pytest.raises(ValueError, match="ratio"):
        cluster.num_clusters_for(10, 1.5)
    assert cluster.num_clusters_for(1000, 0.085) == 85


def _one_cluster_per_ray(fg):
    f = fg.values.shape[0]
    return cluster.Clustering(labels=np.arange(f, dtype=np.int32),
                              representative=np.arange(f, dtype=np.int32),
                              centers=np.zeros((f, 1), np.float32))


def test_one_cluster_per_ray_reproduces_the_exact_rgb(view):
    vol, pal, cam, fg = view
    tf = pj.random_tf(jax.random.key(2), pal)
    cv = cluster.cluster_view(fg, _one_cluster_per_ray(fg), pal.edges, vol.max_samples(1.0))
    render, rgb, alpha = cluster.make_cluster_render_fns()
    got = np.asarray(render(cv, tf))
    exact = np.asarray(pj.render(vol, cam, tf)).reshape(-1, 4)
    np.testing.assert_allclose(got[:, :3], exact[:, :3], atol=2e-5)
    # alpha: Eq. 4 with each ray's own counts and the midrange group alpha
    ids = np.asarray(pj.tf.group_ids(fg.values, pal.edges))
    counts = np.stack([(ids == g).sum(1) for g in range(1, pal.num_groups + 1)], 1)
    lo, hi = (np.asarray(x, np.float64) for x in pj.tf.opacity_bounds(tf))
    want = 1.0 - np.prod((1.0 - 0.5 * (lo + hi)) ** counts, axis=1)
    np.testing.assert_allclose(got[np.asarray(fg.index), 3], want, atol=1e-5)
    background = np.setdiff1d(np.arange(got.shape[0]), np.asarray(fg.index))
    assert np.all(got[background] == 0)
    np.testing.assert_allclose(np.asarray(alpha(cv, tf)), want, atol=1e-5)
    assert np.asarray(rgb(cv, tf)).shape == (fg.values.shape[0], 3)


def test_one_cluster_gives_one_colour(view):
    vol, pal, _, fg = view
    f = fg.values.shape[0]
    one = cluster.Clustering(labels=np.zeros(f, np.int32), representative=np.array([3], np.int32),
                             centers=np.zeros((1, 1), np.float32))
    cv = cluster.cluster_view(fg, one, pal.edges, vol.max_samples(1.0))
    render, _, _ = cluster.make_cluster_render_fns()
    got = np.asarray(render(cv, pj.random_tf(jax.random.key(5), pal)))[np.asarray(fg.index)]
    assert np.unique(got[:, :3], axis=0).shape[0] == 1


def test_encode_matches_the_model(view):
    vol, pal, _, fg = view
    model = create_model(ModelConfig(groups=pal.num_groups, samples=vol.max_samples(1.0),
                                     widths=(4, 4, 6), opnet_widths=(4,)), jax.random.key(0))
    lat = np.asarray(cluster.make_encode_fn(model, chunk=13)(fg, pal.edges))
    ids = pj.tf.group_ids(fg.values, pal.edges)
    np.testing.assert_allclose(lat, np.asarray(model.encode(ids)), atol=1e-6)
    assert lat.shape == (fg.values.shape[0], 6)


def test_duplicate_features_are_never_split():
    f = np.repeat(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [5.0, 5.0]]), [10, 3, 3, 1],
                  axis=0)
    c = cluster.cluster_rays(f, 8)  # more clusters than distinct vectors
    labels = np.asarray(c.labels)
    assert c.num_clusters == 4
    for v in np.unique(f, axis=0):
        assert len(set(labels[(f == v).all(1)])) == 1
    c2 = cluster.cluster_rays(f, 2, seed=1)
    labels = np.asarray(c2.labels)
    assert c2.num_clusters == 2 and len(set(labels[:10])) == 1
