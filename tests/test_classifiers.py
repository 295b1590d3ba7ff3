"""One interface for every ray classifier: the registry, every
registered method through evaluate_view, the stronger non-learned bars, the oracle and
the narrow-peak TF family."""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pytest

import pixorjax as pj
from pixorjax import methods as classifiers
from pixorjax.cluster import algorithm1 as cluster
from pixorjax.core import tf_families
from pixorjax.core.tf import classify, group_mean_alpha
from pixorjax.eval import scoring as pipeline
from pixorjax.eval import tables
from pixorjax.methods import baselines
from pixorjax.nets.pixornet import ModelConfig, create_model


@pytest.fixture(scope="module")
def scene():
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    return vol, pj.default_palette(vol)


def _tiny_cfg(**kw):
    base = dict(ratio=0.2, tfs=2, size=16, repeats=1, probe_tfs=2, hist_bins=2, distance=3.0,
                fit_views=3, fit_size=12)
    return pipeline.EvalConfig.of(**{**base, **kw})


@pytest.fixture(scope="module")
def every_method(scene):
    vol, pal = scene
    model = create_model(ModelConfig(groups=pal.num_groups, samples=vol.max_samples(1.0),
                                     widths=(4, 4, 6), opnet_widths=(8,)), jax.random.key(0))
    cfg = _tiny_cfg(methods=tuple(m for m in classifiers.names() if m != "metric"))
    rep = pipeline.evaluate_view(model, vol, pal, dataclasses.replace(cfg, families=("gaussian",)),
                                 keep_worst=True)
    return rep, cfg


def test_every_registered_method_writes_the_table5_schema(every_method, tmp_path):
    rep, cfg = every_method
    worst = rep.pop("worst_images")
    fam = rep["families"][0]
    fam_worst = fam.pop("worst_images")
    json.dumps(rep)  # JSON-ready once the images are popped
    assert set(rep["methods"]) == set(cfg.methods)
    for name, m in rep["methods"].items():
        assert len(m["psnr"]) == len(m["ssim"]) == cfg.tfs, name
        assert np.all(np.isfinite(m["psnr"])) and m["rays_cast"] >= 1, name
        method = classifiers.get(name)
        timed = not method.reference
        assert (name in rep["timing_s"]) == timed, name
        # the worst TF's images are the ones scored
        w = worst[name]
        assert w["tf"] == int(np.argmin(m["psnr"]))
        assert pj.psnr(w["exact"], w["image"]) == pytest.approx(m["psnr"][w["tf"]], abs=1e-6)
    assert fam["family"] == "gaussian" and set(fam["methods"]) == set(cfg.methods)
    assert set(fam_worst) == set(cfg.methods)
    png = tables.plot_worst(worst, rep, tmp_path / "worst.png", "tiny")
    assert png.stat().st_size > 1000
    s = tables.summary(rep)
    assert s["oracle"]["time_s"] is None and s["probe"]["time_s"] > 0
    assert "not timed" in tables.markdown_tables(rep)


def test_what_a_camera_move_costs_each_method(every_method):
    """setup_total_s, first_image_s and break_even_tfs recomputed from the
    breakdown in setup_s: a method pays the sampling pass and every step it used,
    including the features another method computed first (probe_histogram)."""
    rep, _ = every_method
    s, t, k = rep["setup_s"], rep["timing_s"], rep["rays"]["rendered"]
    assert s["sample"] > 0
    pack = [n for n in s if n.startswith(f"probe_pack_k{k}_")]
    assert len(pack) == 1
    want = s["sample"] + s["probe_features"] + s[f"probe_clustering_k{k}"] + s[pack[0]]
    assert rep["setup_total_s"]["probe"] == pytest.approx(want)
    assert rep["first_image_s"]["probe"] == pytest.approx(want + t["probe"])
    gain = t["dvr"] - t["probe"]
    assert rep["break_even_tfs"]["probe"] == (pytest.approx(want / gain) if gain > 0 else None)
    both = s["probe_features"] + s["histogram_features"]  # probe_histogram's own inputs
    assert rep["setup_total_s"]["probe_histogram"] > s["sample"] + both
    timed = {n for n in rep["methods"] if not classifiers.get(n).reference}
    assert set(rep["first_image_s"]) == timed
    table = tables.markdown_tables(rep)
    assert "first image after the move" in table
    assert f"| probe | {rep['setup_total_s']['probe']:.2f} |" in table


def test_unknown_method_names_are_refused_with_the_known_ones():
    with pytest.raises(ValueError, match="unknown method 'magic'; known: pixornet"):
        classifiers.get("magic")
    with pytest.raises(ValueError, match=r"unknown methods \['magic'\]; known: .*probe64"):
        pipeline.EvalConfig.of(methods=("probe", "magic"))
    with pytest.raises(ValueError, match="at least one"):
        pipeline.EvalConfig.of(methods=())
    with pytest.raises(ValueError, match="unknown TF family"):
        pipeline.EvalConfig.of(family="flat")
    with pytest.raises(ValueError, match="taken"):
        classifiers.register(classifiers.get("probe"))


def test_oracle_with_every_ray_its_own_cluster_has_the_exact_rgb(scene):
    """At a budget of every ray, clusters of equal exact RGBA share exactly that RGB."""
    vol, pal = scene
    cfg = _tiny_cfg(ratio=1.0, methods=("oracle",))
    view, k_tfs = pipeline._sample_view(vol, pal, cfg, {}, None)
    prepared = classifiers.get("oracle").prepare(view, view.num_fg)
    tf = pj.random_tf(jax.random.key(3), pal)
    exact = np.asarray(pj.render(vol, view.camera, tf))
    np.testing.assert_allclose(prepared.image(tf)[..., :3], exact[..., :3], atol=2e-5)


def test_probe_histogram_gives_both_blocks_the_same_weight(scene):
    vol, pal = scene
    cfg = _tiny_cfg(methods=("probe_histogram",))
    view, _ = pipeline._sample_view(vol, pal, cfg, {}, None)
    f = classifiers.get("probe_histogram").view_features(view)
    d_probe = classifiers.get("probe").view_features(view).shape[1]
    left, right = f[:, :d_probe], f[:, d_probe:]
    assert left.var(0).sum() == pytest.approx(1.0, rel=1e-4)
    assert right.var(0).sum() == pytest.approx(1.0, rel=1e-4)
    assert right.shape[1] == pal.num_groups * cfg.cluster.features.hist_bins


def test_probe_variants_use_their_own_number_of_tfs(scene):
    vol, pal = scene
    cfg = _tiny_cfg(methods=("probe16",))
    view, _ = pipeline._sample_view(vol, pal, cfg, {}, None)
    f16 = classifiers.get("probe16").view_features(view)
    assert f16.shape == (view.num_fg, min(64, 16 * (pal.num_groups + 1), view.num_fg))
    # the same distances as the unreduced 16-TF features, up to what PCA dropped
    full = baselines.probe_features(view.fg, baselines.probe_tfs(
        view.keys["probe"], pal, 16, alpha_max=cfg.cluster.alpha_max), view.render_config)
    kept = np.sum(f16.var(0)) / np.sum(full.var(0))
    assert 0.95 < kept <= 1.0 + 1e-4


def test_random_gaussian_tf_has_narrow_peaks(scene):
    _, pal = scene
    a = tf_families.random_gaussian_tf(jax.random.key(1), pal)
    b = tf_families.random_gaussian_tf(jax.random.key(1), pal)
    np.testing.assert_array_equal(np.asarray(a.alpha_range), np.asarray(b.alpha_range))
    # opacity over the value range: mostly zero, peaks at most 1
    v = np.linspace(float(pal.edges[0]), 1.0, 4001).astype(np.float32)
    _, alpha = classify(v, a)
    alpha = np.asarray(alpha)
    assert 0.2 * 0.99 <= alpha.max() <= 1.0
    assert np.mean(alpha > 0.05 * alpha.max()) < 0.5  # narrow: most of the range is clear
    with pytest.raises(ValueError, match="peaks"):
        tf_families.random_gaussian_tf(jax.random.key(1), pal, peaks=(0, 2))
    with pytest.raises(ValueError, match="unknown TF family"):
        tf_families.family_tf("flat", jax.random.key(0), pal)


def test_cluster_view_for_takes_any_registered_classifier(scene):
    vol, pal = scene
    settings = pj.ClusterSettings.of(ratio=0.3, size=16, distance=3.0)
    cv = pj.cluster_view_for(None, vol, pal, settings, method="histogram")
    tf = pj.random_tf(jax.random.key(2), pal)
    approx, exact, db = cv.compare(vol, tf)
    assert approx.shape == exact.shape == (16, 16, 4) and np.isfinite(db)
    assert "histogram_features" in cv.setup_s and "sample" in cv.setup_s
    with pytest.raises(ValueError, match="pixornet model is needed"):
        pj.cluster_view_for(None, vol, pal, settings, method="pixornet")
    with pytest.raises(ValueError, match="not a ray classifier"):
        pj.cluster_view_for(None, vol, pal, settings, method="lowres")


# --------------------------------------------------------------------------- value-binned Eq. 4

def _numpy_binned_transmittance(values, tf, bins, points=16):
    """Independent reference: numpy counts per value bin and mean opacity per bin."""
    e = np.asarray(tf.edges, np.float64)
    sub = np.concatenate([np.concatenate([np.linspace(e[g], e[g + 1], bins + 1)[:-1]
                                          for g in range(len(e) - 1)]), e[-1:]])
    v = np.asarray(values, np.float64)
    idx = np.searchsorted(sub, v, side="right") - 1  # bin of each sample, -1 below
    idx = np.where(v >= e[-1], len(sub) - 2, idx)
    counts = np.stack([(idx == b).sum(-1) for b in range(len(sub) - 1)], -1)
    alpha = []
    for b in range(len(sub) - 1):
        u = sub[b] + (sub[b + 1] - sub[b]) * (np.arange(points) + 0.5) / points
        g = b // bins  # the bin's group (0-based)
        lo, hi = e[g], e[g + 1]
        c = np.asarray(tf.control[g], np.float64)
        shape = np.interp((u - lo) / (hi - lo), np.linspace(0, 1, c.size), c)
        a, bb = np.asarray(tf.alpha_range[g], np.float64)
        alpha.append(np.mean(a + (bb - a) * shape))
    return np.prod((1.0 - np.asarray(alpha)) ** counts, axis=-1)


def _exact_transmittance(values, tf):
    _, a = classify(jnp_f32(values), tf)
    return np.prod(1.0 - np.asarray(a, np.float64), axis=-1)


def jnp_f32(x):
    import jax.numpy as jnp

    return jnp.asarray(x, jnp.float32)


@pytest.mark.parametrize("bins", [1, 3, 8])
def test_value_binned_eq4_matches_numpy(scene, bins):
    pass

    vol, pal = scene
    cfg = _tiny_cfg()
    view, _ = pipeline._sample_view(vol, pal, cfg, {}, None)
    tf = tf_families.random_gaussian_tf(jax.random.key(4), pal)
    counts = cluster.bin_counts(view.fg.values, pal.edges, bins)
    assert counts.shape == (view.num_fg, pal.num_groups * bins)
    ref_counts_total = np.sum(np.asarray(view.fg.values) >= float(pal.edges[0]), axis=-1)
    np.testing.assert_array_equal(np.asarray(counts).sum(-1), ref_counts_total)
    got = 1.0 - np.asarray(cluster.ray_alpha(counts, tf, view.max_samples, alpha_bins=bins,
                                             mode="mean"))
    if bins == 1:  # one bin per group: the paper's per-group alpha ("mean" mode)
        ga = np.asarray(group_mean_alpha(tf, "mean"), np.float64)
        ref = np.prod((1.0 - ga) ** np.asarray(counts), axis=-1)
        np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-6)
    else:
        ref = _numpy_binned_transmittance(view.fg.values, tf, bins)
        np.testing.assert_allclose(got, ref, rtol=1e-3, atol=1e-5)


def test_value_binned_eq4_tends_to_the_exact_alpha(scene):
    """Narrow opacity peaks: more bins, closer to Eq. 3's exact product; the paper's one
    alpha per group is far off there."""
    pass

    vol, pal = scene
    view, _ = pipeline._sample_view(vol, pal, _tiny_cfg(), {}, None)
    errors = {}
    for bins in (1, 4, 16):
        counts = cluster.bin_counts(view.fg.values, pal.edges, bins)
        e = []
        for seed in range(4):
            tf = tf_families.random_gaussian_tf(jax.random.key(seed), pal)
            exact = _exact_transmittance(view.fg.values, tf)
            got = 1.0 - np.asarray(cluster.ray_alpha(counts, tf, view.max_samples,
                                                     alpha_bins=bins))
            e.append(np.mean(np.abs(got - exact)))
        errors[bins] = float(np.mean(e))
    assert errors[16] < errors[4] < errors[1]
    assert errors[16] < 0.25 * errors[1]


def test_alpha_bins_reach_the_cluster_render(scene):
    """Every ray its own cluster: RGB exact whatever the bins; alpha nearer the exact one
    with bins than with the paper's one alpha per group."""
    vol, pal = scene
    tf = tf_families.random_gaussian_tf(jax.random.key(7), pal)
    err = {}
    for bins in (1, 8):
        settings = pj.ClusterSettings.of(ratio=1.0, size=16, distance=3.0, alpha_bins=bins)
        cv = pj.cluster_view_for(None, vol, pal, settings, method="probe")
        assert cv.view.counts.shape[1] == pal.num_groups * bins
        approx, exact, _ = cv.compare(vol, tf)
        np.testing.assert_allclose(approx[..., :3], exact[..., :3], atol=2e-5)
        err[bins] = float(np.abs(approx[..., 3] - exact[..., 3]).mean())
    assert err[8] < 0.5 * err[1]
    with pytest.raises(ValueError, match="alpha_bins"):
        pj.ClusterSettings.of(alpha_bins=0)


def test_variants_score_the_same_clusterings_as_a_run_with_those_settings(scene):
    vol, pal = scene
    methods = ("probe", "histogram", "slic", "oracle")
    main = _tiny_cfg(methods=methods, alpha_bins=4, rgb_neighbours=3, rgb_regression=True)
    paper = {"alpha_bins": 1, "rgb_neighbours": 1, "rgb_regression": False}
    rep = pipeline.evaluate_view(None, vol, pal, dataclasses.replace(
        main, families=("gaussian",), variants=(paper,)))
    (var,) = rep["variants"]
    assert var["settings"] == paper and "oracle" not in var["methods"]
    assert set(var["timing_s"]) >= {"probe", "histogram", "slic", "dvr"}
    alone = pipeline.evaluate_view(None, vol, pal, dataclasses.replace(
        _tiny_cfg(methods=methods[:3]), families=("gaussian",)))
    for name in methods[:3]:
        np.testing.assert_allclose(var["methods"][name]["psnr"],
                                   alone["methods"][name]["psnr"], atol=1e-9)
        np.testing.assert_allclose(var["families"][0]["methods"][name]["psnr"],
                                   alone["families"][0]["methods"][name]["psnr"], atol=1e-9)
    # the main settings are restored after the variants
    assert rep["config"]["alpha_bins"] == 4
    with pytest.raises(ValueError, match="variants may set"):
        dataclasses.replace(main, variants=({"ratio": 0.5},))  # refused by the config


def test_a_sweep_without_the_oracle_still_plots(scene, tmp_path):
    vol, pal = scene
    rep = pipeline.evaluate_view(None, vol, pal, dataclasses.replace(
        _tiny_cfg(methods=("probe", "oracle")), ratios=(0.5,)))
    assert "oracle" in rep["methods"] and "oracle" not in rep["sweep"][0]["methods"]
    paths = tables.plot_report(rep, tmp_path)
    assert all(p.stat().st_size > 1000 for p in paths)


def test_a_new_classifier_is_an_entry_not_a_branch(scene):
    """The README's example: a subclass registered by name runs everywhere."""
    from pixorjax.methods import base

    class Depth(classifiers.Classifier):
        name = "depth_test"

        def features(self, view):
            return np.asarray(view.fg.length, np.float32)[:, None]

    vol, pal = scene
    classifiers.register(Depth())
    try:
        rep = pipeline.evaluate_view(None, vol, pal, _tiny_cfg(methods=("depth_test",)))
        assert len(rep["methods"]["depth_test"]["psnr"]) == 2
        cv = pj.cluster_view_for(None, vol, pal, pj.ClusterSettings.of(size=16, distance=3.0),
                                 method="depth_test")
        assert cv.num_clusters >= 1
    finally:
        base._REGISTRY.pop("depth_test")


def test_exact_rgb_has_the_exact_rgb_and_algorithm_1s_alpha(scene):
    pass

    vol, pal = scene
    cfg = _tiny_cfg(methods=("exact_rgb",), alpha_bins=4)
    view, _ = pipeline._sample_view(vol, pal, cfg, {}, None)
    tf = tf_families.random_gaussian_tf(jax.random.key(5), pal)
    img = classifiers.get("exact_rgb").prepare(view, 3).image(tf)
    exact = np.asarray(pj.render(vol, view.camera, tf))
    np.testing.assert_allclose(img[..., :3], exact[..., :3], atol=2e-5)
    counts = cluster.bin_counts(view.fg.values, pal.edges, 4)
    want = np.asarray(cluster.ray_alpha(counts, tf, view.max_samples, alpha_bins=4))
    np.testing.assert_allclose(img.reshape(-1, 4)[np.asarray(view.fg.index), 3], want,
                               atol=1e-6)


def test_a_step_computed_inside_another_is_counted_once():
    """View.once: the features a clustering computes on the way are its own step, not
    also part of the clustering's seconds (the steps add up to the setup)."""
    import time

    view = classifiers.View(None, None, None, None, None, None)

    def features():
        time.sleep(0.1)
        return 1

    def clustering():
        view.once("features", features)
        time.sleep(0.02)
        return 2

    t0 = time.perf_counter()
    view.once("clustering", clustering)
    total = time.perf_counter() - t0
    assert view.setup_s["features"] >= 0.1
    assert 0.02 <= view.setup_s["clustering"] < 0.08  # not 0.12: features left out
    assert sum(view.setup_s.values()) == pytest.approx(total, abs=0.01)
    view.once("clustering", clustering)  # kept: nothing recomputed or re-timed
    assert sum(view.setup_s.values()) == pytest.approx(total, abs=0.01)
