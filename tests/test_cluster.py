"""Ray classification and the cluster renderer (Algorithm 1), tiny scene."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import pixorjax as pj
from pixorjax.cluster import algorithm1, clustering, interpolation
from pixorjax.core import buckets, dvr
from pixorjax.core import tf as core_tf
from pixorjax.nets.pixornet import ModelConfig, create_model
from pixorjax.renderer.samples import make_recomposite_fn


def test_nearest_members_brute_force():
    rng = np.random.default_rng(0)
    f = rng.normal(size=(50, 3))
    labels = rng.integers(0, 6, 50)
    labels[:6] = np.arange(6)
    centers = rng.normal(size=(6, 3))
    got = clustering.nearest_members(f, labels, centers)
    for c in range(6):
        members = np.flatnonzero(labels == c)
        d = ((f[members] - centers[c]) ** 2).sum(1)
        assert got[c] == members[np.argmin(d)]
    # distances in float64: |3 - 1e-8| < |-3 - 1e-8|, equal in float32
    near = clustering.nearest_members(np.array([[-3.0], [3.0]], np.float32), np.array([0, 0]),
                                   np.array([[1e-8]], np.float32))
    assert near.tolist() == [1]


@pytest.mark.parametrize("method", clustering.METHODS)
def test_cluster_rays_is_seeded_and_has_no_empty_cluster(method):
    rng = np.random.default_rng(1)
    f = np.concatenate([rng.normal(c, 0.05, size=(40, 2)) for c in (0.0, 1.0, 2.0)])
    a = clustering.cluster_rays(f, 3, kmeans=clustering.KMeansSettings(method=method), seed=4)
    b = clustering.cluster_rays(f, 3, kmeans=clustering.KMeansSettings(method=method), seed=4)
    np.testing.assert_array_equal(np.asarray(a.labels), np.asarray(b.labels))
    # the default seed is 0 (uniform points: another seed ends elsewhere)
    u = rng.uniform(size=(200, 2))
    km = clustering.KMeansSettings(method)
    c0 = np.asarray(clustering.cluster_rays(u, 9, km, seed=0).centers)
    np.testing.assert_array_equal(np.asarray(clustering.cluster_rays(u, 9, km).centers),
                                  c0)
    assert not np.array_equal(np.asarray(clustering.cluster_rays(u, 9,
                                                                 kmeans=clustering.KMeansSettings(method),
                                                              seed=1).centers), c0)
    labels = np.asarray(a.labels)
    assert a.num_clusters == 3 and set(labels) == {0, 1, 2}
    # three well separated blobs: each cluster is one blob, its representative inside it
    for c in range(3):
        blob = set(labels[40 * c:40 * (c + 1)])
        assert len(blob) == 1
    rep = np.asarray(a.representative)
    np.testing.assert_array_equal(labels[rep], np.arange(3))
    np.testing.assert_array_equal(clustering.assign(f, a.centers), labels)


def test_cluster_rays_bad_input():
    f = np.zeros((5, 2))
    with pytest.raises(ValueError, match=r"num_clusters must be in \[1, 5\]"):
        clustering.cluster_rays(f, 6)
    with pytest.raises(ValueError, match=r"weights must be positive and finite, one per row \(5\)"):
        clustering.cluster_rays(f, 2, weights=np.ones(4))
    from pixorjax.renderer.mesh import device_mesh
    mesh = device_mesh()
    with pytest.raises(ValueError, match="mesh: only the 'jax' k-means"):
        clustering.cluster_rays(f, 2, kmeans=clustering.KMeansSettings(method="kmeans"), mesh=mesh)
    g = np.random.default_rng(0).normal(size=(20, 2))
    jax_km = clustering.KMeansSettings("jax")
    assert clustering.cluster_rays(g, 3, jax_km, mesh=mesh).num_clusters == 3
    with pytest.raises(ValueError, match="num_clusters"):
        clustering.cluster_rays(f, 0)
    with pytest.raises(ValueError, match="kmeans must be one of"):
        clustering.KMeansSettings(method="dbscan")
    with pytest.raises(ValueError, match="kmeans must be a KMeansSettings, got str"):
        clustering.cluster_rays(f, 2, "jax")
    with pytest.raises(ValueError, match="NaN"):
        clustering.cluster_rays(np.full((5, 2), np.nan), 2)
    with pytest.raises(ValueError, match="ratio"):
        clustering.num_clusters_for(10, 0.0)
    with pytest.raises(ValueError, match="ratio"):
        clustering.num_clusters_for(10, 1.5)
    assert clustering.num_clusters_for(1000, 0.085) == 85
    assert clustering.num_clusters_for(10, 1.0) == 10  # every ray its own cluster


def _one_cluster_per_ray(fg):
    f = fg.values.shape[0]
    return clustering.Clustering(labels=np.arange(f, dtype=np.int32),
                              representative=np.arange(f, dtype=np.int32),
                              centers=np.zeros((f, 1), np.float32))


def test_one_cluster_per_ray_reproduces_the_exact_rgb(view):
    vol, pal, cam, fg = view
    tf = pj.random_tf(jax.random.key(2), pal)
    cv = algorithm1.cluster_view(fg, _one_cluster_per_ray(fg), pal.edges, vol.max_samples(1.0))
    render, rgb, alpha = algorithm1.make_cluster_render_fns()
    got = np.asarray(render(cv, tf))
    exact = np.asarray(pj.render(vol, cam, tf)).reshape(-1, 4)
    np.testing.assert_allclose(got[:, :3], exact[:, :3], atol=2e-5)
    # alpha: Eq. 4 with each ray's own counts and the midrange group alpha
    ids = np.asarray(core_tf.group_ids(fg.values, pal.edges))
    counts = np.stack([(ids == g).sum(1) for g in range(1, pal.num_groups + 1)], 1)
    lo, hi = (np.asarray(x, np.float64) for x in core_tf.opacity_bounds(tf))
    want = 1.0 - np.prod((1.0 - 0.5 * (lo + hi)) ** counts, axis=1)
    np.testing.assert_allclose(got[np.asarray(fg.index), 3], want, atol=1e-5)
    background = np.setdiff1d(np.arange(got.shape[0]), np.asarray(fg.index))
    assert np.all(got[background] == 0)
    np.testing.assert_allclose(np.asarray(alpha(cv, tf)), want, atol=1e-5)
    assert np.asarray(rgb(cv, tf)).shape == (fg.values.shape[0], 3)


def test_equal_patterns_share_rgb_when_opacity_is_constant_in_each_group(view):
    """Why pattern clustering works, and where it stops: with one cluster per distinct
    pattern, the shared RGB is exact under a TF whose opacity is constant inside each
    group (spread 0), and not under the full random TFs (values differ inside groups)."""
    vol, pal, cam, fg = view
    ids = np.asarray(core_tf.group_ids(fg.values, pal.edges)).astype(np.float32)
    by_pattern = clustering.cluster_rays(ids, np.unique(ids, axis=0).shape[0])
    cv = algorithm1.cluster_view(fg, by_pattern, pal.edges, vol.max_samples(1.0))
    render, _, _ = algorithm1.make_cluster_render_fns()
    errors = {}
    for spread in (0.0, 1.0):
        tf = pj.random_tf(jax.random.key(4), pal, spread=spread)
        got = np.asarray(render(cv, tf))[:, :3]
        errors[spread] = np.abs(got - np.asarray(pj.render(vol, cam, tf)).reshape(-1, 4)[:, :3])
    assert errors[0.0].max() < 2e-5
    assert errors[1.0].max() > 1e-3


def test_one_cluster_gives_one_colour(view):
    vol, pal, _, fg = view
    f = fg.values.shape[0]
    one = clustering.Clustering(labels=np.zeros(f, np.int32),
                               representative=np.array([3], np.int32),
                             centers=np.zeros((1, 1), np.float32))
    cv = algorithm1.cluster_view(fg, one, pal.edges, vol.max_samples(1.0))
    render, _, _ = algorithm1.make_cluster_render_fns()
    tf = pj.random_tf(jax.random.key(5), pal)
    got = np.asarray(render(cv, tf))[np.asarray(fg.index)]
    assert np.unique(got[:, :3], axis=0).shape[0] == 1
    # ... and every member keeps its own alpha: Eq. 4 with its own counts (numpy), which
    # differ from the representative's (a member given the representative's counts fails)
    ids = np.asarray(core_tf.group_ids(fg.values, pal.edges))
    counts = np.stack([(ids == g).sum(1) for g in range(1, pal.num_groups + 1)], 1)
    assert (counts != counts[3]).any(axis=1).mean() > 0.5
    lo, hi = (np.asarray(x, np.float64) for x in core_tf.opacity_bounds(tf))
    want = 1.0 - np.prod((1.0 - 0.5 * (lo + hi)) ** counts, axis=1)
    np.testing.assert_allclose(got[:, 3], want, atol=1e-5)
    assert np.unique(np.round(want, 4)).size > 3


def test_encode_matches_the_model(view):
    vol, pal, _, fg = view
    model = create_model(ModelConfig(groups=pal.num_groups, samples=vol.max_samples(1.0),
                                     widths=(4, 4, 6), opnet_widths=(4,)), jax.random.key(0))
    lat = np.asarray(clustering.make_encode_fn(model, chunk=13)(fg, pal.edges))
    ids = core_tf.group_ids(fg.values, pal.edges)
    np.testing.assert_allclose(lat, np.asarray(model.encode(ids)), atol=1e-6)
    assert lat.shape == (fg.values.shape[0], 6)


def test_duplicate_features_are_never_split():
    f = np.repeat(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [5.0, 5.0]]), [10, 3, 3, 1],
                  axis=0)
    c = clustering.cluster_rays(f, 8)  # more clusters than distinct vectors
    labels = np.asarray(c.labels)
    assert c.num_clusters == 4
    for v in np.unique(f, axis=0):
        assert len(set(labels[(f == v).all(1)])) == 1
    c2 = clustering.cluster_rays(f, 2, seed=1)
    labels = np.asarray(c2.labels)
    assert c2.num_clusters == 2 and len(set(labels[:10])) == 1


def test_pattern_encode_matches_the_ray_encode(view):
    vol, pal, _, fg = view
    model = create_model(ModelConfig(groups=pal.num_groups, samples=vol.max_samples(1.0),
                                     widths=(4, 4, 6), opnet_widths=(4,)), jax.random.key(1))
    ids = np.asarray(core_tf.group_ids(fg.values, pal.edges))
    want = np.asarray(clustering.make_encode_fn(model)(fg, pal.edges))
    enc = clustering.make_pattern_encode_fn(model, chunk=7)
    np.testing.assert_allclose(enc(ids.astype(np.int8)), want, atol=1e-6)
    cut = ids[:, :ids.shape[1] - 2]  # shorter patterns: the tail is "no sample"
    np.testing.assert_allclose(enc(cut), np.asarray(model.encode(cut)), atol=1e-6)
    empty = enc(ids[:0])
    assert empty.shape == (0, 6) and empty.dtype == np.float32
    with pytest.raises(ValueError, match="samples"):
        enc(np.zeros((2, vol.max_samples(1.0) + 1), np.int8))
    assert enc(np.zeros((2, vol.max_samples(1.0)), np.int8)).shape == (2, 6)  # n: fits


# seed 2: a second k-means++ start would end elsewhere (found by mutation testing)
@pytest.mark.parametrize("seed", [0, 2, 3])
def test_lloyd_with_progress_is_one_uninterrupted_run(seed, monkeypatch):
    from sklearn.cluster import KMeans

    rng = np.random.default_rng(seed)
    f = np.unique(rng.normal(size=(400, 3)).astype(np.float32), axis=0)  # rows as clustered
    w = rng.integers(1, 5, f.shape[0]).astype(np.float64)  # rays per row: weighted Lloyd
    monkeypatch.setattr(clustering, "PROGRESS_ITERATIONS", 2)
    calls = []
    got = clustering.cluster_rays(f, 12, seed=seed, weights=w,
                               progress=lambda i, e: calls.append((i, e)))
    plain = KMeans(n_clusters=12, n_init=1, random_state=seed).fit(f, sample_weight=w)
    np.testing.assert_array_equal(np.asarray(got.labels), plain.labels_)
    np.testing.assert_allclose(np.asarray(got.centers), plain.cluster_centers_, atol=1e-5)
    its = [i for i, _ in calls]
    assert len(calls) >= 2 and its == sorted(its) and its[-1] >= plain.n_iter_
    inertia = [e for _, e in calls]
    assert all(a >= b - 1e-3 for a, b in zip(inertia, inertia[1:], strict=False))
    np.testing.assert_allclose(inertia[-1], plain.inertia_, rtol=1e-5)
    seen = []
    mb = clustering.cluster_rays(f, 12, kmeans=clustering.KMeansSettings(method="minibatch"),
                                 progress=lambda i, e: seen.append((i, e)))
    assert len(seen) == 1 and seen[0][0] >= 1
    c = np.asarray(mb.centers, np.float64)[np.asarray(mb.labels)]  # the end's inertia
    np.testing.assert_allclose(seen[0][1], ((f - c) ** 2).sum(), rtol=1e-4)


def test_lloyd_with_progress_stops_at_max_iter(monkeypatch):
    monkeypatch.setattr(clustering, "PROGRESS_ITERATIONS", 4)  # 4 + 2 iterations
    rng = np.random.default_rng(4)
    f = rng.normal(size=(600, 6)).astype(np.float32)  # far from converged in 6 iterations
    calls = []
    labels, centers = clustering._lloyd_with_progress(
        f, np.ones(f.shape[0]), 40, 0, lambda i, e: calls.append(i), max_iter=6)
    assert calls == [4, 6] and labels.shape == (600,) and centers.shape == (40, 6)


def test_float64_features_are_clustered_as_float32():
    """Rays whose features are equal in float32 are one point, whatever the caller's
    dtype: 4 points each given twice, 1e-12 apart in float64."""
    base = np.random.default_rng(3).normal(size=(4, 3))
    x = np.concatenate([base, base + 1e-12])
    for method in clustering.METHODS:
        c = clustering.cluster_rays(x, 6, kmeans=clustering.KMeansSettings(method=method), seed=0)
        assert c.num_clusters == 4, method
        labels = np.asarray(c.labels)
        np.testing.assert_array_equal(labels[:4], labels[4:])


@pytest.mark.parametrize("method,rows,n_init", [("minibatch", 500, 1), ("minibatch", 6000, 3),
                                               ("kmeans", 400, 4)])
def test_scikit_learn_methods_are_scikit_learns_with_their_settings(method, rows, n_init):
    """"kmeans" and "minibatch" (without an empty cluster) are scikit-learn's with the
    restarts given and mini-batches of 4096 rows; each setting changes the result here."""
    from sklearn.cluster import KMeans, MiniBatchKMeans

    def sk(n, batch=4096):
        if method == "kmeans":
            return KMeans(n_clusters=8, n_init=n, random_state=2)
        return MiniBatchKMeans(n_clusters=8, n_init=n, random_state=2, batch_size=batch)

    rng = np.random.default_rng(6)
    f = np.unique(rng.normal(size=(rows, 3)).astype(np.float32), axis=0)
    got = clustering.cluster_rays(f, 8,
                                  kmeans=clustering.KMeansSettings(method, n_init=n_init), seed=2)
    km = sk(n_init)
    want = km.fit_predict(f, sample_weight=np.ones(f.shape[0]))
    assert np.unique(want).size == 8  # no empty cluster: no Lloyd follow-up
    np.testing.assert_array_equal(np.asarray(got.labels), want)
    np.testing.assert_allclose(np.asarray(got.centers), km.cluster_centers_, atol=1e-6)
    if n_init > 1:
        assert not np.array_equal(sk(1).fit_predict(f), want)
    if rows > 4096:
        assert not np.array_equal(sk(n_init, batch=1024).fit_predict(f), want)


def test_small_counts_and_empty_inputs():
    assert clustering.num_clusters_for(1, 0.085) == 1  # one foreground ray: one cluster
    with pytest.raises(ValueError, match="no foreground ray"):
        clustering.num_clusters_for(0, 0.5)
    none = clustering.assign(np.zeros((0, 3)), np.ones((2, 3)))
    assert none.shape == (0,) and none.dtype == np.int64
    with pytest.raises(ValueError, match="patterns must have shape"):
        clustering.make_pattern_encode_fn(create_model(ModelConfig(
            groups=2, samples=4, widths=(4, 4, 6), opnet_widths=(8,)),
            jax.random.key(0)))(np.zeros(3, np.int8))


def test_weights_count_rays():
    f = np.array([[0.0, 0.0], [1.0, 0.0]])
    c = clustering.cluster_rays(f, 1, weights=[3.0, 1.0])
    np.testing.assert_allclose(np.asarray(c.centers), [[0.25, 0.0]], atol=1e-6)
    same = clustering.cluster_rays(np.array([[0.0, 0.0]] * 3 + [[1.0, 0.0]]), 1)
    np.testing.assert_allclose(np.asarray(same.centers), np.asarray(c.centers), atol=1e-6)
    for bad in ([1.0], [1.0, 0.0], [1.0, np.nan]):
        with pytest.raises(ValueError, match="weights"):
            clustering.cluster_rays(f, 1, weights=bad)


def test_clustering_from_centers_brute_force():
    rng = np.random.default_rng(2)
    f = rng.normal(size=(60, 4))
    centers = rng.normal(size=(9, 4)) * 3  # far apart: some get no member
    got = clustering.clustering_from_centers(f, centers)
    nearest = ((f[:, None] - centers[None]) ** 2).sum(-1).argmin(1)
    used = np.unique(nearest)
    assert got.num_clusters == used.size
    np.testing.assert_allclose(np.asarray(got.centers), centers[used], atol=1e-6)
    labels = np.asarray(got.labels)
    np.testing.assert_array_equal(used[labels], nearest)
    for c, row in enumerate(np.asarray(got.representative)):
        members = np.flatnonzero(labels == c)
        d = ((f[members] - centers[used[c]]) ** 2).sum(1)
        assert row == members[np.argmin(d)]
    with pytest.raises(ValueError, match="centers"):
        clustering.clustering_from_centers(f, centers[:, :3])
    with pytest.raises(ValueError, match="features"):
        clustering.clustering_from_centers(f[:0], centers)


def test_clustering_from_centers_in_float32_at_the_smallest_sizes():
    # float64 input is taken as its float32 rounding (as the assignment is): members
    # that tie in float32 keep the first, whichever is nearer in float64
    f64 = np.array([[0.0, 1.0], [1.0 - 1e-9, 0.0]])
    c64 = np.array([[0.5 + 1e-9, 0.5]])
    for f, c in ((f64, [[0.5, 0.5]]), (f64.astype(np.float32), c64)):
        got = clustering.clustering_from_centers(f, c)
        assert np.asarray(got.representative).tolist() == [0]
        assert np.asarray(got.centers).dtype == np.float32
    one = clustering.clustering_from_centers([[1.0, 2.0]], [[0.0, 0.0]])  # F = 1, K = 1
    assert np.asarray(one.labels).tolist() == [0] and one.num_clusters == 1
    for bad in ([0.0, 0.0], np.zeros((0, 2)), np.zeros((1, 2, 1))):
        with pytest.raises(ValueError, match="centers must have shape"):
            clustering.clustering_from_centers([[1.0, 2.0]], bad)


def test_minibatch_uses_the_budget_when_k_nears_the_distinct_points():
    rng = np.random.default_rng(5)
    f = np.repeat(rng.normal(size=(300, 4)), rng.integers(1, 20, 300), axis=0)
    for method in clustering.METHODS:
        c = clustering.cluster_rays(f, 240, kmeans=clustering.KMeansSettings(method=method), seed=0)
        assert c.num_clusters >= 235, method  # (sklearn may still leave a rare one empty)


@pytest.mark.parametrize("bins", [1, 2, 8])  # 8: 72 bins, the histogram path
def test_bin_counts_brute_force(view, bins):
    _, pal, _, fg = view
    got = np.asarray(algorithm1.bin_counts(fg.values, pal.edges, bins))
    e = np.asarray(core_tf.refine_edges(pal.edges, bins))
    v = np.asarray(fg.values)
    want = np.zeros((v.shape[0], e.size - 1), np.int64)
    for r in range(v.shape[0]):
        for x in v[r]:
            j = int(np.sum(x >= e[:-1]))  # 0: no sample
            if j:
                want[r, j - 1] += 1
    np.testing.assert_array_equal(got, want)
    assert got.dtype == np.int32
    if bins == 1:  # the default: one bin per colour group (the paper's Eq. 4)
        np.testing.assert_array_equal(algorithm1.bin_counts(fg.values, pal.edges), want)


def test_unique_rows_equals_numpy_up_to_order():
    rng = np.random.default_rng(4)
    x = rng.integers(0, 3, size=(500, 4)).astype(np.float32)
    x[0] = -0.0 * x[1]  # -0.0 and 0.0 are the same value
    x[1] = 0.0 * x[1]
    uniq, inverse = clustering._unique_rows(x)
    want = np.unique(x, axis=0)
    assert uniq.shape == want.shape
    assert {tuple(r) for r in uniq} == {tuple(r) for r in want}
    np.testing.assert_array_equal(uniq[inverse], x)


@pytest.mark.parametrize("rep_chunk", [8, 64, 8192])
def test_each_member_takes_its_own_representatives_rgb_in_any_chunking(view, rep_chunk):
    """The representatives are composited sorted by length in chunks of rep_chunk; every
    member still gets the exact RGB of its own cluster's representative (clusters whose
    representatives are far from length order, so a wrong row would show)."""
    vol, pal, cam, fg = view
    f = fg.values.shape[0]
    rng = np.random.default_rng(5)
    k = max(2, f // 3)
    labels = np.concatenate([np.arange(k), rng.integers(0, k, f - k)])
    rng.shuffle(labels)
    rep = np.array([rng.choice(np.flatnonzero(labels == j)) for j in range(k)])
    c = clustering.Clustering(labels=labels.astype(np.int32), representative=rep.astype(np.int32),
                           centers=np.zeros((k, 1), np.float32))
    cv = algorithm1.cluster_view(fg, c, pal.edges, vol.max_samples(1.0))
    lengths = np.asarray(cv.representatives.length)
    assert np.all(np.diff(lengths) >= 0)  # sorted, shortest first
    assert not np.array_equal(np.asarray(cv.order), np.arange(k))  # really permuted
    tf = pj.random_tf(jax.random.key(4), pal)
    fns = algorithm1.make_cluster_render_fns(algorithm1.ClusterRenderConfig(rep_chunk=rep_chunk))
    got = np.asarray(fns[1](cv, tf))  # rgb [F, 3]
    exact = np.asarray(make_recomposite_fn()(fg, tf))[np.asarray(fg.index), :3]
    want = exact[np.asarray(c.representative)[np.asarray(c.labels)]]
    np.testing.assert_allclose(got, want, atol=2e-5)
    padded = fns[0](algorithm1.pad_view(cv, rays_step=16, clusters_step=16), tf)
    np.testing.assert_allclose(np.asarray(padded), np.asarray(fns[0](cv, tf)), atol=1e-6)
    # the image: each ray's RGBA at its pixel, 0 elsewhere
    img = np.zeros((fg.num_rays, 4), np.float32)
    img[np.asarray(fg.index)] = np.c_[got, np.asarray(fns[2](cv, tf))]
    assert f < fg.num_rays  # some background
    np.testing.assert_allclose(np.asarray(padded), img, atol=1e-6)


@pytest.mark.parametrize("alpha_bins", [1, 6])
def test_eq4_bound_is_the_views_largest_count(view, alpha_bins):
    """Fast exponentiation loops over the bits of the view's largest bin count, not the
    scene's n: the same alpha as with n, and a bound that is the count's 2^b - 1."""
    vol, pal, _, fg = view
    n = vol.max_samples(1.0)
    cv = algorithm1.cluster_view(fg, _one_cluster_per_ray(fg), pal.edges, n,
                              alpha_bins=alpha_bins)
    top = int(np.asarray(cv.counts).max())
    assert cv.max_samples < n and top <= cv.max_samples < 2 * top + 1
    assert cv.max_samples & (cv.max_samples + 1) == 0  # 2^b - 1
    tf = pj.random_tf(jax.random.key(7), pal)
    want = algorithm1.ray_alpha(cv.counts, tf, n, alpha_bins=alpha_bins)
    got = algorithm1.make_cluster_render_fns()[2](cv, tf)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    tiny = algorithm1.cluster_view(fg, _one_cluster_per_ray(fg), pal.edges, 3,
                                alpha_bins=alpha_bins)
    assert tiny.max_samples == 3  # never above the scene's n


# --------------------------------------------------------------------------- interpolation

def _synthetic_clustering(x, k, seed=0):
    return clustering.cluster_rays(x, k, kmeans=clustering.KMeansSettings("kmeans"), seed=seed)


def test_interpolation_is_exact_for_rgb_linear_in_the_features():
    """RGB a linear function of the features: the ridge correction recovers every ray
    (up to the small ridge), the plain copy does not."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 5)).astype(np.float32)
    b = rng.normal(size=(5, 3)) * 0.05
    y = np.clip(0.5 + x @ b, 0, 1)  # within (0, 1): the clip does nothing
    assert 0 < y.min() and y.max() < 1
    c = _synthetic_clustering(x, 40)
    rep = np.asarray(c.representative)
    interp = interpolation.interpolation(x, c, neighbours=4, ridge=1e-6)
    got = np.asarray(interpolation.interpolate_rgb(interp, _f32(y[rep])))
    np.testing.assert_allclose(got, y, atol=2e-4)
    copy = y[rep][np.asarray(c.labels)]
    assert np.abs(copy - y).max() > 50 * np.abs(got - y).max()
    # a steeper trend: the correction overshoots [0, 1] on some rays, and RGB is clipped
    steep = 0.5 + x @ b * 8
    raw = (np.einsum("fq,fqc->fc", np.asarray(interp.weights), steep[rep][interp.neighbours])
           + np.asarray(interp.delta) @ (np.asarray(interp.solve) @ steep[rep]))
    assert raw.max() > 1.05 and raw.min() < -0.05
    got = np.asarray(interpolation.interpolate_rgb(interp, _f32(steep[rep])))
    np.testing.assert_allclose(got, np.clip(raw, 0, 1), atol=2e-4)


def test_interpolation_without_regression_is_the_inverse_distance_mean():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(300, 3))
    c = _synthetic_clustering(x, 30)
    rep = np.asarray(c.representative)
    y = rng.uniform(size=(30, 3))
    got = np.asarray(interpolation.interpolate_rgb(
        interpolation.interpolation(x, c, neighbours=3, ridge=None), _f32(y)))
    d = np.sum((x[:, None] - x[rep][None]) ** 2, -1)  # numpy reference
    nb = np.argsort(d, axis=1)[:, :3]
    w = 1.0 / (np.take_along_axis(d, nb, 1) + 1e-9 * np.mean(np.take_along_axis(d, nb, 1)))
    w /= w.sum(1, keepdims=True)
    ref = np.einsum("fq,fqc->fc", w, y[nb])
    np.testing.assert_allclose(got, ref, atol=1e-5)
    # a representative keeps its own RGB
    np.testing.assert_allclose(got[rep], y, atol=1e-5)
    one = np.asarray(interpolation.interpolate_rgb(
        interpolation.interpolation(x, c, neighbours=1, ridge=None), _f32(y)))
    np.testing.assert_allclose(one, y[np.argmin(d, axis=1)], atol=1e-6)


def test_interpolation_with_candidates_searches_the_own_clusters_neighbours():
    """candidates=m: each ray's q neighbours are the nearest among the m representatives
    nearest its own cluster's representative (numpy reference); m >= k: the exact search."""
    rng = np.random.default_rng(2)
    x = rng.normal(size=(500, 3)).astype(np.float32)
    c = _synthetic_clustering(x, 60)
    rep, lab = np.asarray(c.representative), np.asarray(c.labels)
    xr = x[rep]
    dr = ((xr[:, None] - xr[None]) ** 2).sum(-1)
    graph = np.argsort(dr, axis=1, kind="stable")[:, :8]
    cand = graph[lab]
    d = ((x[:, None] - xr[cand]) ** 2).sum(-1)
    want = np.take_along_axis(cand, np.argsort(d, axis=1, kind="stable")[:, :3], 1)
    got = interpolation.interpolation(x, c, neighbours=3, ridge=None, candidates=8)
    np.testing.assert_array_equal(np.sort(np.asarray(got.neighbours), 1), np.sort(want, 1))
    exact = interpolation.interpolation(x, c, neighbours=3, ridge=None)
    every = interpolation.interpolation(x, c, neighbours=3, ridge=None, candidates=60)
    np.testing.assert_array_equal(np.asarray(every.neighbours), np.asarray(exact.neighbours))
    assert not np.array_equal(np.asarray(got.neighbours), np.asarray(exact.neighbours))
    with pytest.raises(ValueError, match="candidates"):
        interpolation.interpolation(x, c, candidates=-1)


def _f32(x):
    return jax.numpy.asarray(x, jax.numpy.float32)


@pytest.mark.parametrize("ridge", [None, 1e-2])
def test_the_cluster_render_takes_the_interpolated_rgb(view, ridge):
    """With an interpolation packed in, every member's RGB is the interpolation of the
    representatives' exact RGB (and the alpha its own Eq. 4), before and after padding."""
    vol, pal, cam, fg = view
    f = fg.values.shape[0]
    rng = np.random.default_rng(9)
    x = rng.normal(size=(f, 3)).astype(np.float32)
    c = _synthetic_clustering(x, max(3, f // 4))
    interp = interpolation.interpolation(x, c, neighbours=3, ridge=ridge)
    cv = algorithm1.cluster_view(fg, c, pal.edges, vol.max_samples(1.0), interp=interp)
    plain = algorithm1.cluster_view(fg, c, pal.edges, vol.max_samples(1.0))
    tf = pj.random_tf(jax.random.key(6), pal)
    render, rgb, alpha = algorithm1.make_cluster_render_fns(algorithm1.ClusterRenderConfig())
    exact = np.asarray(make_recomposite_fn()(fg, tf))[np.asarray(fg.index), :3]
    rep_rgb = exact[np.asarray(c.representative)]
    want = np.asarray(interpolation.interpolate_rgb(interp, _f32(rep_rgb)))
    got = np.asarray(render(cv, tf)).reshape(-1, 4)[np.asarray(fg.index)]
    np.testing.assert_allclose(got[:, :3], want, atol=2e-5)
    np.testing.assert_allclose(got[:, 3], np.asarray(alpha(plain, tf)), atol=1e-6)
    assert np.abs(np.asarray(rgb(plain, tf)) - want).max() > 1e-3  # not the plain copy
    padded = render(algorithm1.pad_view(cv, rays_step=16, clusters_step=16, samples_step=8), tf)
    np.testing.assert_allclose(np.asarray(padded), np.asarray(render(cv, tf)), atol=1e-6)


def test_the_cluster_alpha_takes_its_configs_mode_and_step(view):
    """make_cluster_render_fns' alpha is Eq. 4 with ClusterRenderConfig's alpha_mode and
    its render step (each away from the defaults, which give another alpha)."""
    vol, pal, _, fg = view
    cv = algorithm1.cluster_view(fg, _one_cluster_per_ray(fg), pal.edges, vol.max_samples(1.0))
    tf = pj.random_tf(jax.random.key(3), pal, alpha_max=0.3)
    plain = np.asarray(algorithm1.ray_alpha(cv.counts, tf, cv.max_samples))
    for mode, step in (("mean", 1.0), ("midrange", 0.5)):
        cfg = algorithm1.ClusterRenderConfig(render=pj.RenderConfig(step=step), alpha_mode=mode)
        got = np.asarray(algorithm1.make_cluster_render_fns(cfg)[2](cv, tf))
        want = algorithm1.ray_alpha(cv.counts, tf, cv.max_samples, mode=mode, step=step)
        np.testing.assert_allclose(got, np.asarray(want), atol=1e-6)
        assert np.abs(got - plain).max() > 1e-3
    with pytest.raises(ValueError, match="alpha_bins must be >= 1"):
        algorithm1.cluster_view(fg, _one_cluster_per_ray(fg), pal.edges, 8, alpha_bins=0)


@pytest.mark.parametrize("mode,bins", [("midrange", 1), ("mean", 1), ("midrange", 4)])
def test_ray_alpha_takes_its_mode_and_bins(view, mode, bins):
    """Eq. 4 with the per-group alpha of ``mode`` (one bin) or the bins' mean opacities,
    against np.power and the TF's opacity curve in numpy."""
    _, pal, _, _ = view
    tf = pj.random_tf(jax.random.key(7), pal, alpha_max=0.3)
    m = tf.num_groups
    counts = np.random.default_rng(1).integers(0, 3, (12, m * bins)) * (
        np.random.default_rng(2).random((12, m * bins)) < 0.5 / bins)
    got = np.asarray(algorithm1.ray_alpha(jnp_i32(counts), tf, 64, alpha_bins=bins, mode=mode))
    a, b = np.asarray(tf.alpha_range, np.float64).T
    c = np.asarray(tf.control, np.float64)
    if bins == 1 and mode == "midrange":
        ga = a + (b - a) * 0.5 * (c.min(1) + c.max(1))
    elif bins == 1:
        ga = a + (b - a) * (0.5 * (c[:, :-1] + c[:, 1:])).mean(1)  # the curve's mean
    else:  # each bin's mean opacity: the curve sampled densely inside the bin
        u = (np.arange(400) + 0.5) / 400
        xs = np.linspace(0, 1, c.shape[1])
        ga = np.concatenate([[a[g] + (b[g] - a[g]) * np.interp((j + u) / bins, xs, c[g]).mean()
                              for j in range(bins)] for g in range(m)])
    want = 1 - np.prod((1 - ga) ** counts, -1)
    np.testing.assert_allclose(got, want, atol=2e-4 if bins > 1 else 2e-6)
    assert 0.05 < np.median(want) < 0.95  # of order one, where mistakes show
    if bins == 1:
        other = algorithm1.ray_alpha(jnp_i32(counts), tf, 64,
                                  mode="mean" if mode == "midrange" else "midrange")
        assert np.abs(np.asarray(other) - got).max() > 1e-3  # the choice matters here


def jnp_i32(x):
    return jax.numpy.asarray(x, jax.numpy.int32)


def test_jax_kmeans_keeps_the_best_restart_and_reports_progress():
    """method "jax": rows as _unique_rows orders them, restart i seeded by
    fold_in(key(seed), i), the lowest inertia kept, and progress(iterations, inertia)."""
    from pixorjax.cluster import kmeans

    x = np.random.default_rng(3).normal(size=(300, 3)).astype(np.float32)
    calls = []
    got = clustering.cluster_rays(x, 9, kmeans=clustering.KMeansSettings("jax", n_init=3), seed=2,
                               progress=lambda i, e: calls.append((i, e)))
    uniq, inverse = clustering._unique_rows(x)
    runs = [kmeans.kmeans(uniq, np.ones(uniq.shape[0]), 9,
                          jax.random.fold_in(jax.random.key(2), i)) for i in range(3)]
    inertia = [float(r[2]) for r in runs]
    best = runs[int(np.argmin(inertia))]
    assert int(np.argmin(inertia)) != 0  # the best restart is not the first here
    labels = np.asarray(best[0])[inverse]
    np.testing.assert_array_equal(np.unique(labels, return_inverse=True)[1].reshape(-1),
                                  np.asarray(got.labels))
    ((iters, reported),) = calls
    assert isinstance(iters, int) and iters >= 1
    assert reported == pytest.approx(min(inertia), rel=1e-6)


def test_cluster_rays_edges_of_its_ranges():
    one = clustering.cluster_rays(np.ones((1, 3)), 1)  # a single ray
    assert one.num_clusters == 1
    x = np.random.default_rng(0).normal(size=(7, 2))
    every = clustering.cluster_rays(x, 7)  # k = F: every ray its own cluster
    assert every.num_clusters == 7
    with pytest.raises(ValueError, match=r"features must have shape \[F, D\]"):
        clustering.cluster_rays(np.zeros((0, 3)), 1)


def test_minibatch_follow_up_starts_from_its_centres():
    """When mini-batches leave clusters empty, Lloyd continues from their centres."""
    from sklearn.cluster import KMeans, MiniBatchKMeans

    rng = np.random.default_rng(5)
    f = np.repeat(rng.normal(size=(300, 4)), rng.integers(1, 20, 300), axis=0)
    uniq, inverse = np.unique(f.astype(np.float32), axis=0, return_inverse=True)
    w = np.bincount(inverse.reshape(-1)).astype(np.float64)
    mb = MiniBatchKMeans(n_clusters=240, n_init=1, random_state=0, batch_size=4096)
    first = mb.fit_predict(uniq, sample_weight=w)
    assert np.unique(first).size < 240  # the follow-up runs
    km = KMeans(n_clusters=240, init=mb.cluster_centers_, n_init=1,
                max_iter=clustering.PROGRESS_ITERATIONS)
    want = km.fit_predict(uniq, sample_weight=w)[inverse.reshape(-1)]
    mini = clustering.KMeansSettings("minibatch")
    got = np.asarray(clustering.cluster_rays(f, 240, mini, seed=0).labels)
    np.testing.assert_array_equal(got, np.unique(want, return_inverse=True)[1].reshape(-1))


def test_assign_and_bin_counts_at_the_edges(view):
    # centres are float32 like the features: 1 - 1e-9 is 1.0, a tie that the first wins
    assert clustering.assign(np.array([[0.5]]), np.array([[0.0], [1.0 - 1e-9]])).tolist() == [0]
    _, pal, _, _ = view
    e = np.asarray(core_tf.refine_edges(pal.edges, 2))
    values = np.concatenate([e[:-1], (e[:-1] + e[1:]) / 2])[None, :].astype(np.float32)
    got = np.asarray(algorithm1.bin_counts(values, pal.edges, 2))[0]
    # a value on an edge belongs to the bin above it (searchsorted side="right")
    np.testing.assert_array_equal(got, np.full(e.size - 1, 2))


@pytest.mark.parametrize("factor", [3, 8])
def test_refined_ids_are_the_binary_search_on_every_edge(factor):
    """Values on every refined edge, one ulp either side of it, PAD, and beyond the top:
    the group-then-offset ids equal the search over all refined edges."""
    rng = np.random.default_rng(1)
    for edges in (np.array([0.05, 0.1, 0.3, 0.3001, 0.7, 1.0]),
                  *(np.sort(rng.uniform(-3, 3, 7)) for _ in range(20))):
        edges = edges.astype(np.float32)
        e = np.asarray(core_tf.refine_edges(edges, factor))
        v = np.concatenate([e, np.nextafter(e, -np.inf), np.nextafter(e, np.inf),
                            [-4.0, e[0] - 1, e[-1] + 1], rng.uniform(-3, 3, 300)])
        v = v.astype(np.float32)
        got = np.asarray(core_tf.refined_ids(v, edges, factor))
        np.testing.assert_array_equal(got, np.searchsorted(e[:-1], v, side="right"))


def test_interpolation_ridge_is_the_documented_operator():
    rng = np.random.default_rng(8)
    x = rng.normal(size=(120, 3))
    c = _synthetic_clustering(x, 15)
    rep = np.asarray(c.representative)
    ridge = 0.3
    interp = interpolation.interpolation(x, c, neighbours=2, ridge=ridge)
    xb = np.concatenate([x[rep], np.ones((rep.size, 1))], axis=1)
    gram = xb.T @ xb
    lam = ridge * np.trace(gram) / gram.shape[0]
    want = np.linalg.solve(gram + lam * np.eye(gram.shape[0]), xb.T)
    np.testing.assert_allclose(np.asarray(interp.solve), want, rtol=1e-4, atol=1e-6)
    assert interp.solve.dtype == np.float32
    # float32 features far from the origin: the solve is still made in float64
    x32 = (x + 30.0).astype(np.float32)
    xb = np.concatenate([x32[rep].astype(np.float64), np.ones((rep.size, 1))], axis=1)
    gram = xb.T @ xb
    lam = 1e-7 * np.trace(gram) / gram.shape[0]
    want = np.linalg.solve(gram + lam * np.eye(gram.shape[0]), xb.T)
    got = np.asarray(interpolation.interpolation(x32, c, neighbours=2, ridge=1e-7).solve)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4 * np.abs(want).max())


def test_interpolation_defaults_and_bad_input():
    """Four neighbours by default; candidates=1 searches the q nearest representatives of
    the ray's own (m = max(candidates, q)); bad arguments are named."""
    rng = np.random.default_rng(5)
    x = rng.normal(size=(200, 3)).astype(np.float32)
    c = _synthetic_clustering(x, 20)
    assert interpolation.interpolation(x, c).neighbours.shape == (200, 4)
    one = interpolation.interpolation(x, c, neighbours=3, ridge=None, candidates=1)
    three = interpolation.interpolation(x, c, neighbours=3, ridge=None, candidates=3)
    exact = interpolation.interpolation(x, c, neighbours=3, ridge=None)
    np.testing.assert_array_equal(np.asarray(one.neighbours), np.asarray(three.neighbours))
    assert not np.array_equal(np.asarray(one.neighbours), np.asarray(exact.neighbours))
    with pytest.raises(ValueError, match="one row per clustered ray"):
        interpolation.interpolation(x[:-1], c)
    with pytest.raises(ValueError, match="one row per clustered ray"):
        interpolation.interpolation(x[:, 0], c)
    with pytest.raises(ValueError, match="neighbours must be >= 1"):
        interpolation.interpolation(x, c, neighbours=0)


def test_jax_kmeans_uses_the_settings_it_is_given():
    """max_iter, seed_batch and candidates reach the JAX k-means: cluster_rays' labels
    are those of kmeans.kmeans with that KMeansConfig, and 0 iterations differ from 100,
    1 candidate from all of them, here."""
    from pixorjax.cluster import kmeans

    x = np.random.default_rng(4).normal(size=(300, 3)).astype(np.float32)
    uniq, inverse = clustering._unique_rows(x)
    out = {}
    for it, cand in ((0, 0), (100, 0), (100, 1)):
        km = clustering.KMeansSettings("jax", max_iter=it, seed_batch=4, candidates=cand)
        got = clustering.cluster_rays(x, 9, km, seed=2)
        want = kmeans.kmeans(uniq, np.ones(uniq.shape[0]), 9, jax.random.fold_in(
            jax.random.key(2), 0), kmeans.KMeansConfig(max_iter=it, seed_batch=4,
                                                       candidates=cand))[0]
        want = np.unique(np.asarray(want)[inverse], return_inverse=True)[1].reshape(-1)
        np.testing.assert_array_equal(np.asarray(got.labels), want)
        out[it, cand] = want
    assert not np.array_equal(out[0, 0], out[100, 0])
    assert not np.array_equal(out[100, 1], out[100, 0])


@pytest.mark.parametrize("bins", [1, 6])
def test_bin_counts_of_a_batch_of_views(view, bins):
    """Rays of rank 3 (two views stacked): each view's counts as on its own."""
    _, pal, _, fg = view
    v = np.asarray(fg.values)
    stacked = np.stack([v, v[::-1]])  # [2, F, L]
    got = np.asarray(algorithm1.bin_counts(stacked, pal.edges, bins))
    for b in range(2):
        np.testing.assert_array_equal(got[b], np.asarray(algorithm1.bin_counts(stacked[b],
                                                                            pal.edges, bins)))
    assert got.shape == (2,) + got.shape[1:] and got.shape[1] == v.shape[0]


def test_minibatch_follow_up_is_a_few_lloyd_iterations(monkeypatch):
    """When mini-batches leave clusters empty, the follow-up is KMeans from their centres
    for at most PROGRESS_ITERATIONS iterations, not a full run."""
    import sklearn.cluster

    seen = []

    class Recording(sklearn.cluster.KMeans):
        def fit_predict(self, *a, **kw):
            seen.append((self.max_iter, isinstance(self.init, np.ndarray)))
            return super().fit_predict(*a, **kw)

    monkeypatch.setattr(sklearn.cluster, "KMeans", Recording)
    rng = np.random.default_rng(5)
    f = np.repeat(rng.normal(size=(300, 4)), rng.integers(1, 20, 300), axis=0)
    clustering.cluster_rays(f, 240, kmeans=clustering.KMeansSettings(method="minibatch"), seed=0)
    assert seen == [(clustering.PROGRESS_ITERATIONS, True)]


def test_assign_in_chunks_is_the_brute_force_argmin():
    """More rows than a chunk: every row gets its nearest centre (numpy reference)."""
    rng = np.random.default_rng(3)
    f, c = rng.normal(size=(10, 2)), rng.normal(size=(4, 2))
    want = np.argmin(((f[:, None] - c[None]) ** 2).sum(-1), axis=1)
    for chunk in (1, 3, 64):
        np.testing.assert_array_equal(clustering.assign(f, c, chunk=chunk), want)


def test_a_view_without_foreground_rays_packs():
    """No foreground ray (a camera that misses the volume): an empty view, no error."""
    from pixorjax.renderer.samples import ForegroundSamples
    fg = ForegroundSamples(values=np.zeros((0, 8), np.float32), length=np.zeros(0, np.int32),
                           index=np.zeros(0, np.int32), num_rays=16)
    none = np.zeros(0, np.int32)
    c = clustering.Clustering(labels=none, representative=none,
                           centers=np.zeros((0, 1), np.float32))
    cv = algorithm1.cluster_view(fg, c, np.array([0.1, 0.5, 1.0], np.float32), 15)
    assert cv.counts.shape == (0, 2) and cv.max_samples <= 1


def test_padded_view_keeps_its_arrays_and_pads_with_nothing(view):
    """pad_view's contract, array by array: the view's rows and columns unchanged in
    front, padded representatives empty (PAD values, length 0), padded rays past the
    image, and the default ray bucket the smaller of the geometric and RAYS_STEP ones."""
    vol, pal, _, fg = view
    f = fg.values.shape[0]
    k = max(2, f // 3)
    labels = np.concatenate([np.arange(k), np.arange(f - k) % k]).astype(np.int32)
    rep = np.array([np.flatnonzero(labels == j)[0] for j in range(k)], np.int32)
    c = clustering.Clustering(labels=labels, representative=rep,
                           centers=np.zeros((k, 1), np.float32))
    cv = algorithm1.cluster_view(fg, c, pal.edges, vol.max_samples(1.0))
    reps = cv.representatives
    kk, w = reps.values.shape
    assert reps.index.dtype == np.int32
    np.testing.assert_array_equal(reps.index, np.arange(kk))  # rows of their own
    p = algorithm1.pad_view(cv, rays_step=7, clusters_step=16, samples_step=8)
    pv = np.asarray(p.representatives.values)
    kp, wp = -(-kk // 16) * 16, -(-w // 8) * 8
    assert pv.shape == (kp, wp) and (kp, wp) != (kk, w)
    np.testing.assert_array_equal(pv[:kk, :w], np.asarray(reps.values))
    assert (pv[kk:] == dvr.PAD).all() and (pv[:, w:] == dvr.PAD).all()
    np.testing.assert_array_equal(np.asarray(p.representatives.length)[kk:], 0)
    idx = np.asarray(p.representatives.index)
    assert idx.dtype == np.int32
    np.testing.assert_array_equal(idx, np.arange(kp))
    fp = -(-f // 7) * 7
    np.testing.assert_array_equal(np.asarray(p.index)[:f], np.asarray(cv.index))
    assert (np.asarray(p.index)[f:] == cv.num_rays).all() and p.labels.shape == (fp,)
    np.testing.assert_array_equal(np.asarray(p.counts)[:f], np.asarray(cv.counts))
    order = np.asarray(cv.order)
    np.testing.assert_array_equal(p.order, np.r_[order, np.arange(kk, kp)])
    assert p.order.dtype == np.int32
    wide = algorithm1.pad_view(cv.replace(order=order.astype(np.int64)), clusters_step=16)
    assert wide.order.dtype == np.int32
    assert algorithm1.pad_view(cv.replace(order=None), clusters_step=16).order is None
    big = algorithm1.pad_view(cv)
    want = min(buckets.geometric(f), buckets.bucket(f, algorithm1.RAYS_STEP))
    assert big.labels.shape == (want,) and want != fp


def test_assign_works_in_float32():
    """Features are compared in float32, as the renderer makes them: 0.5 + 1e-9 is 0.5,
    a tie between the centres 0 and 1 that the first wins."""
    x = np.array([[0.5 + 1e-9]], np.float64)
    np.testing.assert_array_equal(clustering.assign(x, np.array([[0.0], [1.0]])), [0])
