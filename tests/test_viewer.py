"""The interactive viewer: each camera's setup once, renders as
cluster_view_for's, clear errors."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import pixorjax as pj
from pixorjax.apps.clustered import cluster_view_for
from pixorjax.cluster import algorithm1, clustering
from pixorjax.cluster.clustering import INTERACTIVE
from pixorjax.eval.scoring import EvalConfig
from pixorjax.methods.settings import ClusterSettings

SETTINGS = ClusterSettings.of(ratio=0.2, kmeans="jax", alpha_bins=4, rgb_neighbours=2,
                           rgb_regression=True)


@pytest.fixture(scope="module")
def scene():
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    return vol, pj.default_palette(vol)


def _cam(az, size=16):
    return pj.Camera.orbit(az, 20.0, 3.0, size=(size, size))


def test_viewer_renders_what_cluster_view_for_renders_and_caches_setups(scene):
    vol, pal = scene
    viewer = pj.Viewer(vol, palette=pal, method="probe", settings=SETTINGS, cache=1)
    tf = pj.random_tf(jax.random.key(3), pal)
    a = viewer.view(_cam(30.0))
    img = viewer.render(tf)
    ref = cluster_view_for(None, vol, pal, SETTINGS, method="probe", camera=_cam(30.0))
    np.testing.assert_allclose(img, ref.image(tf), atol=1e-6)
    assert img.shape == (16, 16, 4) and img[..., 3].max() > 0
    assert viewer.view(_cam(30.0)) is a and viewer.log[-1]["cached"]
    assert viewer.log[-1]["setup_s"] == 0.0 and not viewer.log[0]["cached"]
    b = viewer.view(_cam(120.0))  # cache=1: the first view is dropped
    assert not viewer.log[-1]["cached"]
    assert b._render is a._render  # one jitted re-render for every view (compiled once)
    viewer.view(_cam(30.0))
    assert not viewer.log[-1]["cached"]
    # the exact image of the current view, and the cluster render near it
    assert pj.psnr(viewer.exact(tf), viewer.render(tf)) > 20.0


def test_viewer_errors(scene):
    vol, pal = scene
    viewer = pj.Viewer(vol, palette=pal, settings=SETTINGS)
    tf = pj.random_tf(jax.random.key(0), pal)
    with pytest.raises(ValueError, match="no view yet"):
        viewer.render(tf)
    with pytest.raises(ValueError, match="camera must be a pixorjax Camera"):
        viewer.view((30.0, 20.0))
    away = pj.Camera.orbit(30.0, 20.0, 3.0, size=(8, 8))
    away = away.replace(forward=-away.forward)  # looking away from the volume
    with pytest.raises(ValueError, match="shows no sample"):
        viewer.view(away)
    viewer.view(_cam(30.0))
    other = pj.random_tf(jax.random.key(0), pj.default_palette(vol, 3))
    with pytest.raises(ValueError, match="colour groups"):
        viewer.render(other)
    with pytest.raises(ValueError, match="unknown|known"):
        pj.Viewer(vol, method="nope")
    with pytest.raises(ValueError, match="kmeans"):
        ClusterSettings.of(kmeans="faiss")


def test_camera_path_totals_are_prefix_sums_of_measured_frames(scene):
    from pixorjax.bench.path import camera_path, path_totals

    vol, pal = scene
    viewer = pj.Viewer(vol, palette=pal, settings=SETTINGS)
    tfs = [pj.random_tf(jax.random.key(s), pal) for s in range(3)]
    out = camera_path(viewer, [_cam(a) for a in (10.0, 100.0)], tfs, changes=(1, 4))
    v = out["views"]
    assert len(v) == 2 and all(len(x["render_s"]) == 4 and len(x["psnr"]) == 4 for x in v)
    p1, p4 = out["paths"][1], out["paths"][4]
    want = sum(x["setup_s"] + x["render_s"][0] for x in v)
    assert p1["viewer_s"] == pytest.approx(want)
    assert p4["exact_s"] == pytest.approx(sum(sum(x["exact_s"]) for x in v))
    assert p4["speedup"] == pytest.approx(p4["exact_s"] / p4["viewer_s"])
    assert p4["min_psnr"] <= p4["mean_psnr"] and p1 == path_totals(v, 1)
    # the first image of a move is the exact one, before the setup is finished
    assert all(0 < x["first_image_s"] < x["setup_s"] for x in v)
    assert p1["first_image_frames"] == pytest.approx(
        np.mean([x["first_image_s"] / x["exact_s"][0] for x in v]))
    assert p1["fast_image_s"] == pytest.approx(want / 2)
    # frame 3 of a view reuses tfs[0]: the same image as frame 0 of that view, same PSNR
    assert v[0]["psnr"][3] == pytest.approx(v[0]["psnr"][0])
    with pytest.raises(ValueError, match="non-empty"):
        camera_path(viewer, [], tfs)


def test_camera_path_times_a_peer_on_every_frame(scene):
    """A peer renderer gets each view's camera and each frame's TF before its timed render;
    its totals are prefix sums like the exact DVR's."""
    from pixorjax.bench.path import camera_path

    class Peer:
        def __init__(self):
            self.calls = []

        def set_camera(self, cam):
            self.calls.append(("camera", cam.eye.tolist()))

        def set_tf(self, tf):
            self.calls.append(("tf", float(np.asarray(tf.colors).sum())))

        def render(self):
            self.calls.append(("render",))

    vol, pal = scene
    viewer = pj.Viewer(vol, palette=pal, settings=SETTINGS)
    tfs = [pj.random_tf(jax.random.key(s), pal) for s in range(2)]
    peer = Peer()
    cams = [_cam(a) for a in (10.0, 100.0)]
    out = camera_path(viewer, cams, tfs, changes=(1, 3), peer=peer)
    want = []
    for cam in cams:
        want.append(("camera", cam.eye.tolist()))
        for j in range(3):
            want += [("tf", float(np.asarray(tfs[j % 2].colors).sum())), ("render",)]
    assert peer.calls == want
    v, p3 = out["views"], out["paths"][3]
    assert all(len(x["peer_s"]) == 3 for x in v)
    assert p3["peer_s"] == pytest.approx(sum(sum(x["peer_s"]) for x in v))
    assert p3["speedup_vs_peer"] == pytest.approx(p3["peer_s"] / p3["viewer_s"])
    assert "peer_s" not in camera_path(viewer, cams[:1], tfs, changes=(1,))["paths"][1]


def test_padded_view_renders_the_same_image(scene):
    vol, pal = scene
    cv = cluster_view_for(None, vol, pal, SETTINGS, method="probe", camera=_cam(60.0))
    padded = algorithm1.pad_view(cv.view, rays_step=64, clusters_step=16, samples_step=8)
    assert padded.labels.shape[0] % 64 == 0 and padded.labels.shape[0] > cv.labels.size
    assert padded.representatives.values.shape[0] % 16 == 0
    assert (np.asarray(padded.index)[cv.labels.size:] >= 16 * 16).all()  # write no pixel
    for seed in range(3):
        tf = pj.random_tf(jax.random.key(seed), pal)
        want = cv.image(tf)
        got = np.asarray(cv._render(padded, tf)).reshape(want.shape)
        np.testing.assert_allclose(got, want, atol=1e-6)
        np.testing.assert_allclose(cv.bucketed().image(tf), want, atol=1e-6)


def test_the_interactive_settings_reach_the_jax_kmeans(scene, monkeypatch):
    vol, pal = scene
    s = ClusterSettings.interactive(ratio=0.2)
    assert s.kmeans.method == "jax" and s.ratio == 0.2
    assert (s.kmeans.max_iter, s.kmeans.seed_batch, s.kmeans.candidates) == (
        INTERACTIVE["max_iter"], INTERACTIVE["seed_batch"], INTERACTIVE["candidates"])
    seen = []
    real = clustering.cluster_rays

    def spy(features, k, kmeans, **kwargs):
        seen.append(kmeans)
        return real(features, k, kmeans, **kwargs)

    monkeypatch.setattr(clustering, "cluster_rays", spy)
    pj.Viewer(vol, palette=pal, method="probe").view(_cam(40.0))  # default: interactive
    assert seen == [s.kmeans]


@pytest.mark.parametrize("field,value,name", [
    ("kmeans_iter", -1, "max_iter"), ("kmeans_seed_batch", 3, "seed_batch"),
    ("kmeans_seed_batch", 0, "seed_batch"), ("candidates", -1, "candidates"),
    ("kmeans", "dbscan", "kmeans must be one of")])
def test_bad_kmeans_settings_are_refused_by_name(field, value, name):
    with pytest.raises(ValueError, match=name):
        ClusterSettings.of(**{field: value})
    with pytest.raises(ValueError, match=name):
        EvalConfig.of(**{field: value})
    with pytest.raises(ValueError, match=r"unknown settings \['kmeans_iters'\]"):
        ClusterSettings.of(kmeans_iters=3)


def test_a_move_shows_the_exact_image_first_and_sets_up_behind_it(scene, monkeypatch):
    vol, pal = scene
    viewer = pj.Viewer(vol, palette=pal, method="probe", settings=SETTINGS)
    tf = pj.random_tf(jax.random.key(4), pal)
    first = viewer.move(_cam(40.0), tf)
    assert viewer._pending is not None  # the setup runs in the background
    # the view is the new camera's once settled, and the first image was its exact image
    from pixorjax.apps.viewer import camera_key

    assert camera_key(viewer.current.camera) == camera_key(_cam(40.0))
    assert viewer._pending is None
    np.testing.assert_array_equal(first, viewer.exact(tf))
    assert viewer.log[-1]["setup_s"] > 0 and not viewer.log[-1]["cached"]
    ref = cluster_view_for(None, vol, pal, SETTINGS, method="probe", camera=_cam(40.0))
    np.testing.assert_allclose(viewer.render(tf), ref.image(tf), atol=1e-6)
    # a second move: the image is of the new camera, not the old one
    second = viewer.move(_cam(80.0), tf)
    assert np.abs(second - first).max() > 1e-3
    np.testing.assert_array_equal(second, viewer.exact(tf))
    # back to a cached camera: current at once, no setup
    again = viewer.move(_cam(40.0), tf)
    assert viewer._pending is None and viewer.log[-1]["cached"]
    np.testing.assert_array_equal(again, first)
    # a setup that fails raises at the next call that needs the view
    monkeypatch.setattr(viewer, "_setup", lambda camera: (_ for _ in ()).throw(
        ValueError("view of this camera shows no sample")))
    viewer.move(_cam(120.0), tf)
    with pytest.raises(ValueError, match="shows no sample"):
        viewer.render(tf)
    with pytest.raises(ValueError, match="camera must be"):
        viewer.move("front", tf)
    other = pj.random_tf(jax.random.key(0), pj.default_palette(vol, 3))
    with pytest.raises(ValueError, match="tf has 3 colour groups"):
        viewer.move(_cam(50.0), other)
