"""Tests for the TF explorer's library side: :func:`pixorjax.core.tf.group_tf`,
:meth:`ClusteredView.compare`, :func:`explore_tf` and :func:`slic_view_for`.

Clusterings use the histogram baseline's features (no trained model); the view is a
16-voxel tooth at 16x16 pixels.
"""

from __future__ import annotations

import functools

import jax
import numpy as np
import pytest

import pixorjax as pj
from pixorjax.apps import clustered as applications
from pixorjax.apps.clustered import slic_view_for
from pixorjax.core.tf import classify, group_tf
from pixorjax.methods import baselines
from pixorjax.methods.settings import ClusterSettings

SETTINGS = ClusterSettings.of(size=16, ratio=0.3, distance=3.0, kmeans="kmeans")


@pytest.fixture(scope="module")
def scene():
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    return vol, pj.default_palette(vol)


@pytest.fixture(scope="module")
def clustered(scene):
    vol, pal = scene
    feats = functools.partial(baselines.histogram_features, bins=4)
    return applications.cluster_view_for(None, vol, pal, SETTINGS, features=feats)


# --------------------------------------------------------------------------- group_tf

def test_group_tf_from_a_palette(scene):
    _, pal = scene
    m = pal.num_groups
    colors = np.linspace(0, 1, 3 * m).reshape(m, 3)
    ops = np.linspace(0.1, 0.9, m)
    tf = group_tf(pal, colors, ops)
    np.testing.assert_allclose(np.asarray(tf.colors), colors, atol=1e-7)
    np.testing.assert_allclose(np.asarray(tf.alpha_range), np.stack([ops, ops], -1), atol=1e-7)
    np.testing.assert_array_equal(np.asarray(tf.edges), np.asarray(pal.edges))
    # constant opacity inside each group: every sample of group g has ops[g]
    e = np.asarray(pal.edges)
    v = (e[:-1] + 0.3 * (e[1:] - e[:-1])).astype(np.float32)
    ids, alpha = classify(v, tf)
    np.testing.assert_array_equal(np.asarray(ids), np.arange(1, m + 1))
    np.testing.assert_allclose(np.asarray(alpha), ops, atol=1e-6)


def test_group_tf_keeps_what_it_does_not_replace(scene):
    _, pal = scene
    m = pal.num_groups
    base = pj.random_tf(jax.random.key(0), pal, control_points=4)
    same = group_tf(base)
    for name in ("edges", "colors", "alpha_range", "control"):
        np.testing.assert_array_equal(np.asarray(getattr(same, name)),
                                      np.asarray(getattr(base, name)))
    ranges = np.tile([0.2, 0.4], (m, 1))
    tf = group_tf(base, opacities=ranges)
    np.testing.assert_allclose(np.asarray(tf.alpha_range), ranges, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(tf.control), np.asarray(base.control))
    np.testing.assert_array_equal(np.asarray(tf.colors), np.asarray(base.colors))


def test_group_tf_reads_colour_strings(scene):
    _, pal = scene
    m = pal.num_groups
    tf = group_tf(pal, ["#ff0000"] * (m - 1) + ["tab:blue"])
    np.testing.assert_allclose(np.asarray(tf.colors[0]), [1.0, 0.0, 0.0])
    np.testing.assert_allclose(np.asarray(tf.colors[-1]), [0.12156863, 0.46666667, 0.70588235],
                               atol=1e-6)


@pytest.mark.parametrize("kwargs,match", [
    (dict(colors=np.zeros((3, 3))), "colors"),
    (dict(colors=np.full((9, 3), 1.5)), "colors"),
    (dict(colors=["#ff0000"] * 8 + ["not a colour"]), "colors"),
    (dict(opacities=np.zeros(4)), "opacities"),
    (dict(opacities=np.full(9, -0.1)), "opacities"),
    (dict(opacities=np.full((9, 2), np.nan)), "opacities"),
])
def test_group_tf_refuses_bad_values(scene, kwargs, match):
    _, pal = scene
    assert pal.num_groups == 9
    with pytest.raises(ValueError, match=match):
        group_tf(pal, **kwargs)
    with pytest.raises(ValueError, match="base"):
        group_tf("tooth")


# --------------------------------------------------------------------------- explorer

def test_compare_gives_the_cluster_and_the_exact_image(scene, clustered):
    vol, pal = scene
    tf = pj.random_tf(jax.random.key(1), pal, alpha_max=0.5)
    approx, exact, score = clustered.compare(vol, tf)
    assert approx.shape == exact.shape == (16, 16, 4)
    np.testing.assert_array_equal(approx, clustered.image(tf))
    ref = np.asarray(pj.render(vol, SETTINGS.camera(), tf))
    np.testing.assert_allclose(exact, ref, atol=1e-6)
    assert score == pytest.approx(pj.psnr(exact, approx))
    assert np.isfinite(score) and score > 10


def test_explore_tf_is_group_tf_then_compare(scene, clustered):
    vol, pal = scene
    m = pal.num_groups
    colors = np.tile([0.9, 0.5, 0.1], (m, 1))
    ops = np.full(m, 0.3)
    approx, exact, score = pj.explore_tf(clustered, vol, pal, colors, ops)
    a2, e2, s2 = clustered.compare(vol, group_tf(pal, colors, ops))
    np.testing.assert_array_equal(approx, a2)
    np.testing.assert_array_equal(exact, e2)
    assert score == s2
    # one colour everywhere: every pixel's RGB is that colour times a weight (Eq. 2), in
    # the exact image (the weight is its alpha) and in the cluster render (its
    # representative's alpha)
    for img in (approx, exact):
        weight = img[..., :1] / colors[0, 0]
        np.testing.assert_allclose(img[..., :3], weight * colors[0], atol=1e-5)
    np.testing.assert_allclose(exact[..., :1] / colors[0, 0], exact[..., 3:], atol=1e-5)


def test_exact_needs_a_camera(scene, clustered):
    vol, pal = scene
    bare = applications.ClusteredView(view=clustered.view, height=16, width=16,
                                      num_clusters=clustered.num_clusters, setup_s={},
                                      _render=clustered._render)
    with pytest.raises(ValueError, match="camera"):
        bare.exact(vol, pj.make_tf(pal))


def test_cluster_view_for_needs_a_model_or_features(scene):
    vol, pal = scene
    with pytest.raises(ValueError, match="model"):
        applications.cluster_view_for(None, vol, pal, SETTINGS)


def test_slic_view_for(scene, clustered):
    vol, pal = scene
    initial = pj.random_tf(jax.random.key(2), pal, alpha_max=0.5)
    sv = slic_view_for(vol, pal, initial, SETTINGS)
    assert 1 <= sv.num_clusters <= clustered.num_clusters
    np.testing.assert_array_equal(sv.index, clustered.index)  # the same foreground rays
    tf = pj.random_tf(jax.random.key(3), pal, alpha_max=0.5)
    approx, exact, score = sv.compare(vol, tf)
    assert approx.shape == (16, 16, 4) and np.isfinite(score)
    # every cluster's RGB is its representative's: at most k distinct foreground colours
    rgb = approx.reshape(-1, 4)[sv.index, :3]
    assert np.unique(rgb.round(6), axis=0).shape[0] <= sv.num_clusters
    with pytest.raises(ValueError, match="initial_tf"):
        slic_view_for(vol, pal, initial.replace(colors=initial.colors + 2.0), SETTINGS)


def test_settings_camera_is_the_views():
    cam = SETTINGS.camera()
    assert (cam.width, cam.height) == (16, 16)
    ref = pj.Camera.orbit(*SETTINGS.view, SETTINGS.distance, size=(16, 16))
    np.testing.assert_array_equal(np.asarray(cam.eye), np.asarray(ref.eye))
