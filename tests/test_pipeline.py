"""Algorithm 1 against the baselines on one tiny view: the report's schema and sanity."""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pytest

import pixorjax as pj
from pixorjax import pipeline
from pixorjax.models import ModelConfig, create_model


@pytest.fixture(scope="module")
def report():
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    pal = pj.default_palette(vol)
    model = create_model(ModelConfig(groups=pal.num_groups, samples=vol.max_samples(1.0),
                                     widths=(4, 4, 6), opnet_widths=(8,)), jax.random.key(0))
    cfg = pipeline.EvalConfig(ratio=0.2, tfs=2, size=16, repeats=1, probe_tfs=2, hist_bins=2,
                              distance=3.0, fit_views=3, fit_size=12)
    return pipeline.evaluate_view(model, vol, pal, cfg, ratios=(0.5,)), cfg


def test_report_schema(report):
    rep, cfg = report
    json.dumps(rep)  # JSON-ready
    rays = rep["rays"]
    assert set(rays) == {"total", "background", "rendered", "ratio"}
    assert rays["total"] == 16 * 16 and 0 < rays["background"] < rays["total"]
    assert rays["rendered"] == round(0.2 * (rays["total"] - rays["background"]))
    assert set(rep["methods"]) == set(pipeline.METHODS)
    for name, m in rep["methods"].items():
        assert len(m["psnr"]) == len(m["ssim"]) == cfg.tfs, name
        assert all(np.isfinite(m["ssim"])), name
        assert m["rays_cast"] <= rays["rendered"] or name == "opnet"
    for name in (*pipeline.METHODS, "dvr", "recomposite", "pixornet_alpha_update"):
        assert rep["timing_s"][name] > 0, name
    (half,) = rep["sweep"]
    assert half["rays"]["ratio"] == 0.5 and half["rays"]["rendered"] > rays["rendered"]
    assert set(half["methods"]) == set(pipeline.METHODS)
    assert rep["spreads"] == []
    assert rep["model"]["refine"] == 1 and rep["model"]["groups"] == 9
    # OpNet does not depend on the ratio; the same TFs give the same scores
    assert half["methods"]["opnet"]["psnr"] == rep["methods"]["opnet"]["psnr"]


def test_more_rays_is_not_worse_for_probe_features(report):
    """Sanity: with every ray its own cluster, probe-feature clustering is near exact."""
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    pal = pj.default_palette(vol)
    _, cfg = report
    full = dataclasses.replace(cfg, ratio=1.0, methods=("probe",))
    rep = pipeline.evaluate_view(None, vol, pal, full)
    low = report[0]["methods"]["probe"]["psnr"]
    assert np.median(rep["methods"]["probe"]["psnr"]) >= np.median(low)


def test_bad_config():
    with pytest.raises(ValueError, match="ratio"):
        pipeline.EvalConfig(ratio=0.0)
    with pytest.raises(ValueError, match="ratio"):
        pipeline.EvalConfig(ratio=1.2)
    with pytest.raises(ValueError, match="unknown methods"):
        pipeline.EvalConfig(methods=("pixornet", "magic"))
    with pytest.raises(ValueError, match="spread"):
        pipeline.EvalConfig(spread=1.5)
    with pytest.raises(ValueError, match="fit_views"):
        pipeline.EvalConfig(fit_views=0)
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    with pytest.raises(ValueError, match="trained model"):
        pipeline.evaluate_view(None, vol, pj.default_palette(vol),
                               pipeline.EvalConfig(size=8, tfs=1))


def test_target_checks_follow_the_report(report):
    rep, _ = report
    checks = pipeline.target_checks(rep)
    s = pipeline.summary(rep)
    gap = s["pixornet"]["psnr"]["median"] - s["slic"]["psnr"]["median"]
    c = checks["pixornet - slic (dB)"]
    assert c["value"] == pytest.approx(gap) and c["target"] == 8.0 and c["met"] == (gap >= 8)
    t = rep["timing_s"]
    c = checks["pixornet time / dvr"]
    assert c["value"] == pytest.approx(t["pixornet"] / t["dvr"])
    assert c["met"] == (t["pixornet"] / t["dvr"] <= 1 / 12)
    assert checks["pixornet p5 (dB)"]["value"] == pytest.approx(
        np.percentile(rep["methods"]["pixornet"]["psnr"], 5))
    assert pipeline.target_checks({**rep, "methods": {"slic": rep["methods"]["slic"]}}) == {}


def test_volume_tables_and_figures(report, tmp_path):
    rep, _ = report
    two = [{**rep, "volume": "scene:a"}, {**rep, "volume": "b.raw"}]
    md = pipeline.volume_tables(two)
    for name in ("Table 4", "Table 5", "Targets", "| scene:a |", "| b.raw |", "pixornet_views"):
        assert name in md
    med = np.median(rep["methods"]["probe"]["psnr"])
    assert f"{med:.2f}" in md
    paths = pipeline.plot_report(rep, tmp_path)
    runs = [{"spread": sp, "methods": rep["methods"]} for sp in (0.0, 1.0)]
    paths.append(pipeline.plot_stability({"a": {**rep, "spreads": runs}}, tmp_path / "s.png"))
    for p in paths:
        assert p.is_file() and p.stat().st_size > 1000


def test_spread_zero_makes_pattern_clustering_exact_for_rgb():
    """With constant opacity per group, a cluster per distinct pattern (histograms with a
    bin per sample) is exact: shared RGB and the Eq. 4 alpha (its midrange is then the
    opacity itself); under the full random TFs it is not."""
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    pal = pj.default_palette(vol)
    cfg = pipeline.EvalConfig(ratio=1.0, tfs=2, size=16, repeats=1, methods=("histogram",),
                              hist_bins=vol.max_samples(1.0), distance=3.0)
    rep = pipeline.evaluate_view(None, vol, pal, cfg, spreads=(0.0, 1.0))
    flat, full = rep["spreads"]
    assert flat["spread"] == 0.0 and "timing_s" not in flat
    assert min(flat["methods"]["histogram"]["psnr"]) > 90  # float32 round-off only
    assert max(full["methods"]["histogram"]["psnr"]) < 60
    # spread 1 is the default TF set: the same scores as the main report
    assert full["methods"]["histogram"]["psnr"] == rep["methods"]["histogram"]["psnr"]
    alone = pipeline.evaluate_view(None, vol, pal, dataclasses.replace(cfg, spread=0.0))
    assert alone["methods"]["histogram"]["psnr"] == flat["methods"]["histogram"]["psnr"]
    with pytest.raises(ValueError, match="spreads"):
        pipeline.evaluate_view(None, vol, pal, cfg, spreads=(2.0,))


# --------------------------------------------------------------------------- failing methods

class _Broken:
    """Test classifiers registered for one test: one that always raises, one that raises
    only above a budget (so it fails in the sweep, not in the main entry)."""

    def __init__(self):
        from pixorjax import classifiers

        calls = self.calls = []

        class Broken(classifiers.Classifier):
            name = "broken_test"

            def features(self, view):
                calls.append(view.num_fg)
                raise RuntimeError("no features here\nsecond line")

        class Greedy(classifiers.Classifier):
            name = "greedy_test"

            def features(self, view):
                return np.asarray(view.fg.length, np.float32)[:, None]

            def clustering(self, view, k):
                if k > 0.3 * view.num_fg:
                    raise MemoryError("too many clusters")
                return super().clustering(view, k)

        self.classes = (Broken, Greedy)

    def __enter__(self):
        from pixorjax import classifiers

        for c in self.classes:
            classifiers.register(c())
        return self

    def __exit__(self, *exc):
        from pixorjax.classifiers import base

        for c in self.classes:
            base._REGISTRY.pop(c.name, None)


def test_a_failing_method_is_recorded_and_the_others_are_scored():
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    pal = pj.default_palette(vol)
    cfg = pipeline.EvalConfig(ratio=0.2, tfs=2, size=16, repeats=1, probe_tfs=2, hist_bins=2,
                              distance=3.0, methods=("probe", "histogram"))
    alone = pipeline.evaluate_view(None, vol, pal, cfg, ratios=(0.5,), families=("gaussian",))
    partials = []
    with _Broken() as broken:
        bad = dataclasses.replace(cfg, methods=("probe", "broken_test", "greedy_test",
                                                "histogram"))
        rep = pipeline.evaluate_view(None, vol, pal, bad, ratios=(0.5,), families=("gaussian",),
                                     keep_images=True, keep_worst=True,
                                     on_result=partials.append)
        # the failing preparation is not retried where it is reused (the family entry)
        assert len(broken.calls) == 2
        md = pipeline.markdown_tables(rep)
    assert rep["errors"] == {"broken_test": "RuntimeError: no features here",
                             "greedy_test": "MemoryError: too many clusters"}
    (half,), (fam,) = rep["sweep"], rep["families"]
    assert set(rep["methods"]) == set(fam["methods"]) == {"probe", "greedy_test", "histogram"}
    assert set(half["methods"]) == {"probe", "histogram"}
    assert set(half["errors"]) == {"broken_test", "greedy_test"}
    assert set(fam["errors"]) == {"broken_test"}
    assert set(rep["images"]) == {"exact", "probe", "greedy_test", "histogram"}
    assert "broken_test" not in rep["timing_s"] and rep["timing_s"]["histogram"] > 0
    # the others score exactly as in a run without the failing methods
    for entry, ref in ((rep, alone), (half, alone["sweep"][0]),
                       (fam, alone["families"][0])):
        for name in ("probe", "histogram"):
            assert entry["methods"][name]["psnr"] == ref["methods"][name]["psnr"], name
    assert "| broken_test | failed: RuntimeError: no features here |" in md
    assert "| greedy_test | failed" not in md  # scored at the main ratio
    # results were published as they arrived, JSON-ready, each a superset of the last
    assert all(p["partial"] and "images" not in p for p in partials)
    json.dumps(partials)
    assert set(partials[0]["methods"]) == {"probe"} and partials[0]["errors"] == {}
    assert partials[1]["errors"] == {"broken_test": "RuntimeError: no features here"}
    assert partials[-1]["families"][0]["methods"] == json.loads(json.dumps(fam["methods"]))
    assert [len(p["sweep"]) for p in partials if "sweep" in p][0] == 1
    for a, b in zip(partials, partials[1:], strict=False):
        assert set(a["methods"]) <= set(b["methods"]) and set(a["errors"]) <= set(b["errors"])
