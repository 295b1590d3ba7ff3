"""Baselines of ray classification: histogram and probe-TF features, SLIC, low-res."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import pixorjax as pj
from pixorjax.core import tf as core_tf
from pixorjax.methods import baselines
from pixorjax.renderer import samples as exact
from pixorjax.renderer.samples import make_contributions_fn


@pytest.mark.parametrize("bins", [1, 3])
def test_histogram_features_brute_force(view, bins):
    _, pal, _, fg = view
    got = baselines.histogram_features(fg, pal.edges, bins)
    ids = np.asarray(core_tf.group_ids(fg.values, pal.edges))
    m, length = pal.num_groups, ids.shape[1]
    want = np.zeros((ids.shape[0], m * bins))
    for r in range(ids.shape[0]):
        for i in range(length):
            if ids[r, i] > 0:
                want[r, (ids[r, i] - 1) * bins + (i * bins) // length] += 1
    np.testing.assert_array_equal(got, want)
    assert got.dtype == np.float32
    with pytest.raises(ValueError, match="bins"):
        baselines.histogram_features(fg, pal.edges, 0)


def test_probe_features_partition_of_unity(view):
    _, pal, _, fg = view
    tfs = baselines.probe_tfs(jax.random.key(0), pal, 3)
    f = baselines.probe_features(fg, tfs)
    m = pal.num_groups
    assert f.shape == (fg.values.shape[0], 3 * (m + 1))
    # contributions plus transmittance sum to one per TF
    np.testing.assert_allclose(f.reshape(-1, 3, m + 1).sum(-1), 1.0, atol=1e-5)


def test_slic_never_covers_background(view):
    vol, pal, cam, fg = view
    img = np.asarray(pj.render(vol, cam, pj.random_tf(jax.random.key(1), pal)))[..., :3]
    c = baselines.slic_clustering(img, fg, 12)
    labels, rep = np.asarray(c.labels), np.asarray(c.representative)
    assert labels.shape == (fg.values.shape[0],)
    # the budget is met exactly (SLIC alone makes fewer; the largest are split)
    assert set(labels) == set(range(c.num_clusters)) and c.num_clusters == 12
    np.testing.assert_array_equal(labels[rep], np.arange(c.num_clusters))
    # representatives are foreground rays (rows of fg), so never background pixels
    assert np.all(np.isin(np.asarray(fg.index)[rep], np.asarray(fg.index)))


def test_lowres_size_and_upsample():
    for w, h, r in [(512, 512, 1000), (320, 200, 777), (10, 10, 1), (8, 8, 500)]:
        lw, lh = baselines.lowres_size(w, h, r)
        assert 1 <= lw <= w and 1 <= lh <= h and lw * lh <= max(r, 1)
        assert type(lw) is int and type(lh) is int  # a grid shape
    assert baselines.lowres_size(512, 512, 1024) == (32, 32)
    flat = np.full((4, 5, 4), 0.25, np.float32)
    np.testing.assert_allclose(baselines.upsample(flat, 9, 11), 0.25, atol=1e-6)
    # cubic convolution reproduces a linear ramp away from the borders (pixel centres at
    # (i + 0.5) * scale - 0.5 in input coordinates)
    ramp = np.broadcast_to((0.1 + 0.05 * np.arange(10, dtype=np.float32))[None, :, None],
                           (6, 10, 4))
    up = baselines.upsample(ramp, 6, 40)
    x = (np.arange(40) + 0.5) / 4.0 - 0.5
    inner = (x > 2) & (x < 7)
    np.testing.assert_allclose(up[:, inner, 0], np.broadcast_to(0.1 + 0.05 * x[inner],
                                                                (6, inner.sum())), atol=1e-5)
    with pytest.raises(ValueError, match="rays"):
        baselines.lowres_size(4, 4, 0)


def _thin_and_disconnected_mask():
    """A 64^2 mask with a block, two 1-pixel lines and six isolated pixels, on which
    masked SLIC leaves pixels unlabelled (all of them when asked for one superpixel)."""
    mask = np.zeros((64, 64), bool)
    mask[8:28, 6:26] = True
    mask[40, :] = True
    mask[:, 50] = True
    for y, x in [(2, 2), (60, 3), (5, 60), (58, 33), (30, 40), (20, 62)]:
        mask[y, x] = True
    return mask


def test_fill_unlabelled_takes_the_nearest_labelled_pixel():
    mask = _thin_and_disconnected_mask()
    rng = np.random.default_rng(0)
    seg = np.where(mask & (rng.random(mask.shape) < 0.3), rng.integers(1, 6, mask.shape), 0)
    seg[0, 0] = 7  # outside the mask: ignored, and 0 in the result
    got = baselines.fill_unlabelled(seg, mask)
    assert got[0, 0] == 0 and np.all(got[~mask] == 0) and np.all(got[mask] > 0)
    lab = np.argwhere(mask & (seg > 0))
    for y, x in np.argwhere(mask & (seg <= 0)):
        d = ((lab - [y, x]) ** 2).sum(1)
        # the label is one of the labelled pixels at the smallest distance (ties allowed)
        assert got[y, x] in seg[tuple(lab[d == d.min()].T)]
    np.testing.assert_array_equal(got[mask & (seg > 0)], seg[mask & (seg > 0)])
    none = baselines.fill_unlabelled(np.zeros((64, 64), np.int32), mask)  # none labelled
    np.testing.assert_array_equal(none, mask.astype(int))
    assert none.dtype == np.int32  # the labels' integer type, not a float mask


def _ring_image(shape=(64, 64)):
    """float64 RGB rings around (20, 30), [H, W, 3]: colour changes every few pixels, as
    the ray-sampling rings of a rendered view do, so masked SLIC merges many pieces."""
    yy, xx = np.mgrid[:shape[0], :shape[1]]
    r = np.hypot(yy - 20.0, xx - 30.0)
    return np.stack([0.5 + 0.5 * np.sin(1.7 * r + p) for p in (0, 2, 4)], -1)


def _mask_fg(mask):
    from pixorjax.renderer.samples import ForegroundSamples

    index = np.flatnonzero(mask)
    return ForegroundSamples(values=np.zeros((index.size, 1), np.float32),
                             length=np.ones(index.size, np.int32), index=index,
                             num_rays=mask.size)


def _check_representatives(c, index, width):
    labels, rep = np.asarray(c.labels), np.asarray(c.representative)
    yx = np.stack([index // width, index % width], 1).astype(np.float64)
    for j in range(c.num_clusters):  # each representative is the member nearest the centroid
        members = yx[labels == j]
        d = ((members - members.mean(0)) ** 2).sum(1)
        assert ((yx[rep[j]] - members.mean(0)) ** 2).sum() == pytest.approx(d.min())
        np.testing.assert_allclose(np.asarray(c.centers)[j], members.mean(0), rtol=1e-6)


@pytest.mark.parametrize("budget", [1, 5, 20, 100, 400, 533, 600])
def test_slic_reaches_its_budget_on_thin_and_disconnected_masks(budget, monkeypatch):
    import skimage.segmentation

    raw_slic, calls = skimage.segmentation.slic, []
    monkeypatch.setattr(skimage.segmentation, "slic",
                        lambda *a, **kw: calls.append(raw_slic(*a, **kw)) or calls[-1])
    mask = _thin_and_disconnected_mask()
    fg = _mask_fg(mask)
    index = np.asarray(fg.index)
    info = {}
    c = baselines.slic_clustering(_ring_image(), fg, budget, info=info)
    labels, rep, k = np.asarray(c.labels), np.asarray(c.representative), c.num_clusters
    # exactly the budget (one cluster per pixel when the budget is above the pixels)
    assert k == min(budget, index.size) <= budget
    assert set(labels.tolist()) == set(range(k))  # every pixel labelled, no empty cluster
    np.testing.assert_array_equal(labels[rep], np.arange(k))
    if budget in (20, 100, 400):
        assert info["slic_superpixels"] < budget  # the top-up did the rest
    assert info["split"] == k - info["slic_superpixels"]
    assert info["counts"] and len(info["counts"]) == len(info["requests"]) == len(calls)
    # the search kept the SLIC run with the most superpixels within the budget (pixels it
    # left out joined the nearest superpixel), and the clusters refine that run's
    # superpixels: each cluster lies inside one of them
    runs = [(s, baselines.fill_unlabelled(s, mask).flat[index]) for s in calls]
    within = [(s, f) for s, f in runs if np.unique(f).size <= budget]
    if not within:
        assert info["slic_superpixels"] == 1
    else:
        assert info["slic_superpixels"] == max(np.unique(f).size for _, f in within)
        kept = [(s, f) for s, f in within if np.unique(f).size == info["slic_superpixels"]
                and np.unique(np.stack([labels, f]), axis=1).shape[1] == k]
        assert kept
        if budget in (20, 100, 400):  # SLIC left pixels out there: fill_unlabelled ran
            assert any(np.any(s[mask] <= 0) for s, _ in kept)
    _check_representatives(c, index, 64)


def test_slic_that_always_overshoots_starts_from_one_superpixel(monkeypatch):
    """A SLIC that labels every pixel on its own never fits the budget: the search keeps
    one superpixel (the whole foreground) and the splits make the budget, never more."""
    import skimage.segmentation

    def every_pixel(img, *, mask, start_label, **kw):
        return np.where(mask, np.arange(mask.size).reshape(mask.shape) + start_label, 0)

    monkeypatch.setattr(skimage.segmentation, "slic", every_pixel)
    mask = _thin_and_disconnected_mask()
    fg = _mask_fg(mask)
    info = {}
    c = baselines.slic_clustering(_ring_image(), fg, 37, info=info)
    assert c.num_clusters == 37 and info["slic_superpixels"] == 1 and info["split"] == 36
    assert min(info["counts"]) > 37
    _check_representatives(c, np.asarray(fg.index), 64)


def test_split_largest_halves_the_largest_along_its_long_axis():
    yx = np.stack(np.mgrid[:4, :20], -1).reshape(-1, 2).astype(np.float64)  # 4 x 20
    one = np.zeros(len(yx), int)
    two = baselines.split_largest(one, yx, 2)
    np.testing.assert_array_equal(two, (yx[:, 1] >= 10) != (two[0] == 1))
    four = baselines.split_largest(one, yx, 4)
    assert sorted(np.bincount(four).tolist()) == [20, 20, 20, 20]
    for j in range(4):  # each part is a 4 x 5 block of columns
        cols = np.unique(yx[four == j, 1])
        assert cols.size == 5 and cols.max() - cols.min() == 4
    # the largest goes first (a 2-point cluster waits for the 80-point one)
    three = baselines.split_largest(np.r_[one, [1, 1]], np.r_[yx, [[9, 0], [9, 1]]], 3)
    assert np.all(three[-2:] == 1) and np.unique(three[:-2]).size == 2
    np.testing.assert_array_equal(baselines.split_largest(four, yx, 3), four)  # enough
    every = baselines.split_largest(one, yx, 100)  # more than the points: one each
    assert np.unique(every).size == len(yx)
    # int64 whatever the labels' integer type; no points, no clusters
    assert baselines.split_largest(one.astype(np.int32), yx, 2).dtype == np.int64
    empty = baselines.split_largest(np.zeros(0, np.int32), np.zeros((0, 2)), 3)
    assert empty.shape == (0,) and empty.dtype == np.int64


def _scripted_slic(monkeypatch, count):
    """Replace scikit-image's SLIC by one that makes ``count(n_segments, call)``
    superpixels (mask pixels in raster order, labels shuffled per call), recording each
    call's labels."""
    import skimage.segmentation

    made = []

    def fake(img, n_segments, mask, **_):
        g = min(int(count(n_segments, len(made))), int(mask.sum()))
        lab = np.random.default_rng(len(made)).permutation(int(mask.sum())) % g + 1
        seg = np.zeros(mask.shape, np.int64)
        seg[mask] = lab
        made.append(lab)
        return seg

    monkeypatch.setattr(skimage.segmentation, "slic", fake)
    return made


@pytest.mark.parametrize("count, want, requests", [
    # twice the request: 200 > 100 so hi = 100, sqrt(1 * 100) = 10 -> 20; lo = 10,
    # sqrt(10 * 100) = 31.6 -> 64; lo = 31.6, sqrt(3162) = 56.2 -> 112 > 100; hi = 56.2,
    # sqrt(1778) = 42.2 -> 84; lo = 42.2, sqrt(2371) = 48.7 -> 98 >= 95: stop
    (lambda n, _: 2 * n, 100, [100, 10, 32, 56, 42, 49]),
    # half the request: 50, lo = 100, sqrt(100 * 1600) = 400 -> 200, hi = 400, 200 -> 100
    (lambda n, _: n // 2, 100, [100, 400, 200]),
    (lambda n, _: 95, 100, [100]),  # 95% of the budget is enough
    (lambda n, _: n, 100, [100]),
    (lambda n, _: n, 1, [1]),  # a budget of one asks for one
])
def test_slic_search_bisects_the_request_in_log_space(monkeypatch, count, want, requests):
    mask = np.zeros((20, 20), bool)
    mask[2:18, 1:19] = True
    _scripted_slic(monkeypatch, count)
    info = {}
    c = baselines.slic_clustering(np.zeros((20, 20, 3)), _mask_fg(mask), want, info=info)
    assert info["requests"] == requests
    assert info["counts"] == [min(int(count(r, 0)), int(mask.sum())) for r in requests]
    assert np.unique(np.asarray(c.labels)).size == want


def test_slic_search_stops_after_tries_runs(monkeypatch):
    # counts that jump over the budget (200 above a request of 50, else 10) never settle
    mask = np.ones((20, 20), bool)
    _scripted_slic(monkeypatch, lambda n, _: 200 if n > 50 else 10)
    # (one run asks for 100, gets 200: over the budget, so the search result is one)
    for tries, runs, found in ((None, 10, 10), (3, 3, 10), (1, 1, 1)):
        info = {}
        kw = {} if tries is None else {"tries": tries}
        c = baselines.slic_clustering(np.zeros((20, 20, 3)), _mask_fg(mask), 100, info=info,
                                      **kw)
        assert len(info["requests"]) == runs and info["slic_superpixels"] == found
        assert np.unique(np.asarray(c.labels)).size == 100  # the top-up splits to the budget


def test_slic_search_keeps_the_first_of_equal_counts_and_checks_memory(monkeypatch):
    from pixorjax.core import limits

    mask = np.ones((10, 10), bool)
    made = _scripted_slic(monkeypatch, lambda n, call: [200, 50, 50][call] if call < 3
                          else 200)
    needs = []
    monkeypatch.setattr(limits, "check_memory", lambda need, what: needs.append(need))
    info = {"requests": [], "counts": []}
    got = baselines._slic_search(np.zeros((10, 10, 3)), mask, np.arange(100), 80, 1.0, 5,
                                 info)
    assert info["counts"][:3] == [100, 50, 50]  # (capped at the 100 pixels)
    np.testing.assert_array_equal(got, made[1])  # the first labelling of 50, not the second
    # the estimate is scikit-image's float64 pixels x segments distance array
    assert needs == [8.0 * 100 * r for r in info["requests"]]


def test_two_means_refines_the_axis_split_and_keeps_both_parts():
    x = np.r_[np.arange(9.0), 30.0]  # the mean (6.6) splits off {7, 8, 30}; Lloyd: {30}
    side = baselines._two_means(np.stack([np.zeros(10), x], 1))
    assert sorted([side.sum(), (~side).sum()]) == [1, 9] and side[-1] != side[0]
    for n in (2, 3):  # identical points: halves in order, both non-empty
        side = baselines._two_means(np.ones((n, 2)))
        assert 0 < side.sum() < n
        np.testing.assert_array_equal(side, np.arange(n) >= n // 2)
    # ties, laid out along the sign LAPACK gives the principal axis: a point at the mean
    # stays in the first part; in Lloyd's step a point as near both centroids stays too
    for xs, parts in (([-1.0, 0.0, 1.0], 1), ([0.0, 3.0, 4.0, 5.0], 2)):
        line = np.stack([np.asarray(xs), np.zeros(len(xs))], 1)
        q = line - line.mean(0)
        sign = np.sign(np.linalg.eigh(q.T @ q)[1][0, -1])
        side = baselines._two_means(line * sign)
        assert side.sum() == parts and (q[side, 0] > 0).all()
    # two overlapping blobs, and a set the axis split does not settle: the split ends
    # where Lloyd's rule holds, each point in the second part strictly nearer its
    # centroid, every other point not
    rng, far = np.random.default_rng(3), np.random.default_rng(0)  # far: 3 points apart
    for p in (np.r_[rng.normal(0, 1, (40, 2)), rng.normal(2.5, 1, (40, 2))],
              np.r_[far.normal(0, 1, (20, 2)), far.normal(0, 1, (3, 2)) * 0.3
                    + far.uniform(3, 8, 2)]):
        side = baselines._two_means(p)
        c0, c1 = p[~side].mean(0), p[side].mean(0)
        d0, d1 = ((p - c0) ** 2).sum(1), ((p - c1) ** 2).sum(1)
        assert (d1[side] < d0[side]).all() and (d1[~side] >= d0[~side]).all()


def test_two_means_stops_after_iters_lloyd_steps():
    # 45 points on a line whose Lloyd iteration takes 12 steps to settle (found by a
    # search): the split after k steps, in 1-D, is a threshold at the midpoint of the two
    # parts' means, starting at the mean; a point on the threshold stays in the first part
    x = np.asarray([30, 33, 45, 198, 203, 249, 255, 493, 516, 520, 541, 552, 568, 572,
                    589, 598, 612, 614, 622, 636, 647, 675, 685, 724, 749, 751, 778, 785,
                    787, 791, 812, 817, 867, 889, 903, 914, 919, 920, 922, 924, 927, 933,
                    939, 955, 967], np.float64)
    t, splits = x.mean(), []
    for _ in range(20):
        splits.append(x > t)
        t = (x[x <= t].mean() + x[x > t].mean()) / 2
    settled = next(k for k in range(19) if np.array_equal(splits[k], splits[k + 1]))
    assert settled == 12  # so the default 10 steps stop before it
    line = np.stack([x, np.zeros_like(x)], 1)
    for iters, want in ((None, splits[10]), (0, splits[0]), (3, splits[3]), (11, splits[11]),
                        (50, splits[12])):
        got = baselines._two_means(line) if iters is None else baselines._two_means(line,
                                                                                     iters)
        assert np.array_equal(got, want) or np.array_equal(got, ~want), iters  # axis sign


def test_pca_reduce_keeps_distances_within_the_rank():
    rng = np.random.default_rng(0)
    x = (rng.normal(size=(200, 3)) @ rng.normal(size=(3, 10))).astype(np.float32)  # rank 3
    y = baselines.pca_reduce(x, 3)
    assert y.shape == (200, 3) and y.dtype == np.float32
    d = lambda a: np.sum((a[:, None] - a[None]) ** 2, -1)  # noqa: E731
    np.testing.assert_allclose(d(y), d(x), rtol=1e-3, atol=1e-3)
    same = baselines.pca_reduce(x.astype(np.float64), 20)  # fewer columns: unchanged
    assert same.shape == (200, 10) and same.dtype == np.float32
    assert baselines.pca_reduce(x[:5], 8).shape == (5, 5)  # at most one per row
    with pytest.raises(ValueError, match="dims"):
        baselines.pca_reduce(x, 0)
    assert baselines.pca_reduce(x, 1).shape == (200, 1)
    # wide enough for scikit-learn's randomized solver: the seed (default 0) is used
    w = np.random.default_rng(1).normal(size=(600, 520)).astype(np.float32)
    np.testing.assert_array_equal(baselines.pca_reduce(w, 8), baselines.pca_reduce(w, 8, seed=0))
    assert not np.array_equal(baselines.pca_reduce(w, 8, seed=1), baselines.pca_reduce(w, 8))
    np.testing.assert_array_equal(baselines.pca_reduce(x, 10), x)  # as many: unchanged


def test_probe_features_are_each_tfs_contributions_in_order(view):
    _, pal, _, fg = view
    tfs = baselines.probe_tfs(jax.random.key(2), pal, 3)
    f = baselines.probe_features(fg, tfs)  # one call on rows padded to a bucket
    fn = make_contributions_fn(pj.RenderConfig())
    m = pal.num_groups
    for t, tf in enumerate(tfs):  # TF-major blocks: contributions then transmittance
        contrib, trans, _ = fn(fg.values, tf)
        block = f[:, t * (m + 1):(t + 1) * (m + 1)]
        np.testing.assert_allclose(block[:, :m], np.asarray(contrib), atol=1e-6)
        np.testing.assert_allclose(block[:, m], np.asarray(trans), atol=1e-6)


def test_padded_foreground_adds_only_empty_rows(view):
    _, pal, _, fg = view
    padded = exact.pad_foreground(fg)
    f, w = fg.values.shape
    assert padded.values.shape[0] >= f and padded.values.shape[1] >= w
    np.testing.assert_array_equal(np.asarray(padded.values)[:f, :w], np.asarray(fg.values))
    assert (np.asarray(padded.values)[f:] < pal.edges[0]).all()  # no sample
    assert (np.asarray(padded.values)[:, w:] < pal.edges[0]).all()
    assert (np.asarray(padded.length)[f:] == 0).all()
    assert (np.asarray(padded.index)[f:] == fg.num_rays).all()  # past the view


def test_slic_that_cannot_fit_is_refused_before_it_starts(view, monkeypatch):
    """scikit-image's masked SLIC needs float64 pixels x segments: refused with a clear
    ValueError (recorded as that method's error) instead of the OOM killer ending the run."""
    from pixorjax.core import limits

    vol, pal, cam, fg = view
    img = np.asarray(pj.render(vol, cam, pj.random_tf(jax.random.key(0), pal)))[..., :3]
    monkeypatch.setattr(limits, "available_bytes", lambda device=False: 1000)
    monkeypatch.setattr(limits, "UNCHECKED_BYTES", 0)  # small requests are not checked
    with pytest.raises(ValueError, match="SLIC's masked initialisation"):
        baselines.slic_clustering(img, fg, 8)


def test_slic_settings_that_change_the_segmentation():
    """SLIC runs on float64 pixels (float32 input segments differently in scikit-image)
    at compactness 1 (colour first); both are part of the baseline's definition."""
    img = _ring_image() + np.random.default_rng(0).random((64, 64, 3)) * 0.2
    mask = np.hypot(*(np.mgrid[:64, :64] - 32.0)) < 28
    fg = _mask_fg(mask)
    base = np.asarray(baselines.slic_clustering(img, fg, 150).labels)
    as32 = baselines.slic_clustering(img.astype(np.float32), fg, 150)
    np.testing.assert_array_equal(np.asarray(as32.labels), base)
    one = baselines.slic_clustering(img, fg, 150, compactness=1.0)
    np.testing.assert_array_equal(np.asarray(one.labels), base)
    other = baselines.slic_clustering(img, fg, 150, compactness=2.0)
    assert not np.array_equal(np.asarray(other.labels), base)
    with pytest.raises(ValueError, match="no foreground pixel"):
        baselines.slic_clustering(img, _mask_fg(np.zeros((64, 64), bool)), 5)
    with pytest.raises(ValueError, match="num_segments must be >= 1, got 0"):
        baselines.slic_clustering(img, fg, 0)


def test_probe_tfs_keep_alpha_max_and_dims_are_checked(view):
    _, pal, _, _ = view
    tfs = baselines.probe_tfs(jax.random.key(0), pal, 4, alpha_max=0.2)
    assert max(float(np.max(t.alpha_range)) for t in tfs) <= 0.2 + 1e-7
    assert max(float(np.max(t.alpha_range)) for t in baselines.probe_tfs(
        jax.random.key(0), pal, 4)) > 0.3
    with pytest.raises(ValueError, match="dims must be >= 1"):
        baselines.pca_reduce(np.ones((5, 3)), 0)
    assert len(baselines.probe_tfs(jax.random.key(0), pal, 1)) == 1  # one probe TF
    with pytest.raises(ValueError, match="count must be >= 1, got 0"):
        baselines.probe_tfs(jax.random.key(0), pal, 0)


def test_unit_variance_is_float32_of_total_variance_one():
    x = np.random.default_rng(1).normal(size=(50, 4)) * [1.0, 2.0, 3.0, 0.5]
    y = baselines.unit_variance(x)  # float64 in
    assert y.dtype == np.float32
    assert float(y.astype(np.float64).var(axis=0).sum()) == pytest.approx(1.0, rel=1e-5)
    small = baselines.unit_variance(x * 0.1)  # total variance below 1: scaled up
    assert float(small.astype(np.float64).var(axis=0).sum()) == pytest.approx(1.0, rel=1e-5)
    np.testing.assert_array_equal(baselines.unit_variance(np.ones((3, 2))), 1.0)  # 0: kept


def test_probe_features_use_the_render_settings_given(view):
    """The probe features follow the renderer's settings (here the step, whose opacity
    correction changes every contribution)."""
    from pixorjax.renderer.samples import contributions_under

    _, pal, _, fg = view
    tfs = baselines.probe_tfs(jax.random.key(2), pal, 2)
    half = pj.RenderConfig(step=0.5)
    got = baselines.probe_features(fg, tfs, half)
    want = contributions_under(fg.values, tfs, half)
    np.testing.assert_array_equal(got, want.reshape(want.shape[0], -1))
    assert not np.allclose(got, baselines.probe_features(fg, tfs), atol=1e-3)
