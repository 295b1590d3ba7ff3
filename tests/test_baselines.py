"""Baselines of ray classification: histogram and probe-TF features, SLIC, low-res."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import pixorjax as pj
from pixorjax import baselines


@pytest.mark.parametrize("bins", [1, 3])
def test_histogram_features_brute_force(view, bins):
    _, pal, _, fg = view
    got = baselines.histogram_features(fg, pal.edges, bins)
    ids = np.asarray(pj.tf.group_ids(fg.values, pal.edges))
    m, length = pal.num_groups, ids.shape[1]
    want = np.zeros((ids.shape[0], m * bins))
    for r in range(ids.shape[0]):
        for i in range(length):
            if ids[r, i] > 0:
                want[r, (ids[r, i] - 1) * bins + (i * bins) // length] += 1
    np.testing.assert_array_equal(got, want)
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
    # the budget is met closely from below (SLIC alone would make far fewer)
    assert set(labels) == set(range(c.num_clusters)) and 9 <= c.num_clusters <= 12
    np.testing.assert_array_equal(labels[rep], np.arange(c.num_clusters))
    # representatives are foreground rays (rows of fg), so never background pixels
    assert np.all(np.isin(np.asarray(fg.index)[rep], np.asarray(fg.index)))


def test_lowres_size_and_upsample():
    for w, h, r in [(512, 512, 1000), (320, 200, 777), (10, 10, 1), (8, 8, 500)]:
        lw, lh = baselines.lowres_size(w, h, r)
        assert 1 <= lw <= w and 1 <= lh <= h and lw * lh <= max(r, 1)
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
    np.testing.assert_array_equal(baselines.fill_unlabelled(np.zeros((64, 64), int), mask),
                                  mask.astype(int))


def _nearest_labels(seg, mask, final):
    """For each pixel SLIC left out, the final labels of its nearest labelled pixels."""
    lab = np.argwhere(mask & (seg > 0))
    out = {}
    for y, x in np.argwhere(mask & (seg <= 0)):
        d = ((lab - [y, x]) ** 2).sum(1)
        out[(y, x)] = set(final[tuple(lab[d == d.min()].T)].tolist())
    return out


@pytest.mark.parametrize("budget", [1, 5, 50, 100])
def test_slic_labels_every_pixel_of_thin_and_disconnected_masks(budget, monkeypatch):
    import skimage.segmentation

    from pixorjax.renderer import ForegroundSamples

    raw_slic, calls = skimage.segmentation.slic, []
    monkeypatch.setattr(skimage.segmentation, "slic",
                        lambda *a, **kw: calls.append(raw_slic(*a, **kw)) or calls[-1])
    mask = _thin_and_disconnected_mask()
    img = np.random.default_rng(0).random((64, 64, 3))
    index = np.flatnonzero(mask)
    fg = ForegroundSamples(values=np.zeros((index.size, 1), np.float32),
                           length=np.ones(index.size, np.int32), index=index,
                           num_rays=mask.size)
    c = baselines.slic_clustering(img, fg, budget)
    labels, rep, k = np.asarray(c.labels), np.asarray(c.representative), c.num_clusters
    assert labels.shape == (index.size,) and 1 <= k <= budget
    assert set(labels.tolist()) == set(range(k))  # every pixel labelled, no empty cluster
    np.testing.assert_array_equal(labels[rep], np.arange(k))
    # the SLIC run kept is one whose superpixels are the clusters on the pixels it
    # labelled (asked for one superpixel, SLIC labels nothing and the mask is one
    # cluster); each pixel it left out joined (one of) its nearest labelled pixels'
    final = np.full(mask.shape, -1)
    final.flat[index] = labels
    def same_clusters(s):
        on = mask & (s > 0)
        return on.any() and len(np.unique(s[on] * (k + 1) + final[on])) == len(np.unique(s[on]))

    kept = [s for s in calls if same_clusters(s)]
    if budget > 1:
        kept = [s for s in kept if np.any(s[mask] <= 0)]
        assert kept  # SLIC did leave pixels out in the run kept
        assert any(all(final[p] in near for p, near in _nearest_labels(s, mask, final).items())
                   for s in kept)
    else:
        assert np.all(calls[-1][mask] <= 0) and k == 1
    yx = np.stack([index // 64, index % 64], 1).astype(np.float64)
    for j in range(k):  # each representative is the member nearest the centroid
        members = yx[labels == j]
        d = ((members - members.mean(0)) ** 2).sum(1)
        assert ((yx[rep[j]] - members.mean(0)) ** 2).sum() == pytest.approx(d.min())
        np.testing.assert_allclose(np.asarray(c.centers)[j], members.mean(0), rtol=1e-6)


def test_probe_features_are_each_tfs_contributions_in_order(view):
    _, pal, _, fg = view
    tfs = baselines.probe_tfs(jax.random.key(2), pal, 3)
    f = baselines.probe_features(fg, tfs)  # one call on rows padded to a bucket
    fn = pj.make_contributions_fn(pj.RenderConfig())
    m = pal.num_groups
    for t, tf in enumerate(tfs):  # TF-major blocks: contributions then transmittance
        contrib, trans, _ = fn(fg.values, tf)
        block = f[:, t * (m + 1):(t + 1) * (m + 1)]
        np.testing.assert_allclose(block[:, :m], np.asarray(contrib), atol=1e-6)
        np.testing.assert_allclose(block[:, m], np.asarray(trans), atol=1e-6)


def test_padded_foreground_adds_only_empty_rows(view):
    _, pal, _, fg = view
    padded = pj.renderer.pad_foreground(fg)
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
    from pixorjax import limits

    vol, pal, cam, fg = view
    img = np.asarray(pj.render(vol, cam, pj.random_tf(jax.random.key(0), pal)))[..., :3]
    monkeypatch.setattr(limits, "available_bytes", lambda device=False: 1000)
    monkeypatch.setattr(limits, "UNCHECKED_BYTES", 0)  # small requests are not checked
    with pytest.raises(ValueError, match="SLIC's masked initialisation"):
        baselines.slic_clustering(img, fg, 8)
