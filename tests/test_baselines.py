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
