"""Algorithm 1 against the baselines on one tiny view: the report's schema and sanity."""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pytest

import pixorjax as pj
from pixorjax.eval import scoring as pipeline
from pixorjax.eval import tables
from pixorjax.nets.pixornet import ModelConfig, create_model


@pytest.fixture(scope="module")
def report():
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    pal = pj.default_palette(vol)
    model = create_model(ModelConfig(groups=pal.num_groups, samples=vol.max_samples(1.0),
                                     widths=(4, 4, 6), opnet_widths=(8,)), jax.random.key(0))
    cfg = pipeline.EvalConfig.of(ratio=0.2, tfs=2, size=16, repeats=1, probe_tfs=2, hist_bins=2,
                              distance=3.0, fit_views=3, fit_size=12)
    return pipeline.evaluate_view(model, vol, pal, dataclasses.replace(cfg, ratios=(0.5,))), cfg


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
    # SLIC casts its budget: its own superpixels and the splits that made up the rest
    for entry in (rep, half):
        slic = entry["methods"]["slic"]
        assert slic["rays_cast"] == entry["rays"]["rendered"]
        info = slic["info"]
        assert info["slic_superpixels"] + info["split"] == slic["rays_cast"]
        assert len(info["requests"]) == len(info["counts"]) >= 1
    assert all("info" not in m for n, m in rep["methods"].items() if n != "slic")


def test_more_rays_is_not_worse_for_probe_features(report):
    """Sanity: with every ray its own cluster, probe-feature clustering is near exact."""
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    pal = pj.default_palette(vol)
    _, cfg = report
    full = cfg.updated(ratio=1.0, methods=("probe",))
    rep = pipeline.evaluate_view(None, vol, pal, full)
    low = report[0]["methods"]["probe"]["psnr"]
    assert np.median(rep["methods"]["probe"]["psnr"]) >= np.median(low)


def test_bad_config():
    with pytest.raises(ValueError, match="ratio"):
        pipeline.EvalConfig.of(ratio=0.0)
    with pytest.raises(ValueError, match="ratio"):
        pipeline.EvalConfig.of(ratio=1.2)
    with pytest.raises(ValueError, match="unknown methods"):
        pipeline.EvalConfig.of(methods=("pixornet", "magic"))
    with pytest.raises(ValueError, match="spread"):
        pipeline.EvalConfig.of(spread=1.5)
    with pytest.raises(ValueError, match="fit_views"):
        pipeline.EvalConfig.of(fit_views=0)
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    with pytest.raises(ValueError, match="trained model"):
        pipeline.evaluate_view(None, vol, pj.default_palette(vol),
                               pipeline.EvalConfig.of(size=8, tfs=1))


def test_target_checks_follow_the_report(report):
    rep, _ = report
    checks = tables.target_checks(rep)
    s = tables.summary(rep)
    gap = s["pixornet"]["psnr"]["median"] - s["slic"]["psnr"]["median"]
    c = checks["pixornet - slic (dB)"]
    assert c["value"] == pytest.approx(gap) and c["target"] == 8.0 and c["met"] == (gap >= 8)
    t = rep["timing_s"]
    c = checks["pixornet time / dvr"]
    assert c["value"] == pytest.approx(t["pixornet"] / t["dvr"])
    assert c["met"] == (t["pixornet"] / t["dvr"] <= 1 / 12)
    assert checks["pixornet p5 (dB)"]["value"] == pytest.approx(
        np.percentile(rep["methods"]["pixornet"]["psnr"], 5))
    assert tables.target_checks({**rep, "methods": {"slic": rep["methods"]["slic"]}}) == {}


def test_volume_tables_and_figures(report, tmp_path):
    rep, _ = report
    two = [{**rep, "volume": "scene:a"}, {**rep, "volume": "b.raw"}]
    md = tables.volume_tables(two)
    for name in ("Table 4", "Table 5", "Targets", "| scene:a |", "| b.raw |", "pixornet_views"):
        assert name in md
    med = np.median(rep["methods"]["probe"]["psnr"])
    assert f"{med:.2f}" in md
    paths = tables.plot_report(rep, tmp_path)
    runs = [{"spread": sp, "methods": rep["methods"]} for sp in (0.0, 1.0)]
    paths.append(tables.plot_stability({"a": {**rep, "spreads": runs}}, tmp_path / "s.png"))
    for p in paths:
        assert p.is_file() and p.stat().st_size > 1000


def _rerun_of(rep, methods, shift):
    """A copy of ``rep`` holding only ``methods``, their PSNRs raised by ``shift`` and one
    ray fewer cast (a re-run of some methods on the same view)."""
    def entry(e):
        ms = {m: {**e["methods"][m], "psnr": [p + shift for p in e["methods"][m]["psnr"]],
                  "rays_cast": e["methods"][m]["rays_cast"] - 1} for m in methods}
        return {**e, "methods": ms, "errors": {},
                "timing_s": {k: v for k, v in e["timing_s"].items()
                             if k in (*methods, "dvr", "recomposite")}}

    return json.loads(json.dumps({**entry(rep), "sweep": [entry(e) for e in rep["sweep"]]}))


def test_merge_reports_replaces_the_rerun_methods_only(report):
    rep, _ = report
    later = _rerun_of(rep, ["slic", "lowres"], 1.5)
    merged = tables.merge_reports(rep, later)
    assert merged["merged"] == ["lowres", "slic"]
    for entry, main, new in ((merged, rep, later),
                             (merged["sweep"][0], rep["sweep"][0], later["sweep"][0])):
        assert set(entry["methods"]) == set(main["methods"])
        for m in entry["methods"]:
            assert entry["methods"][m] == (new if m in ("slic", "lowres") else main)["methods"][m]
    assert merged["timing_s"]["pixornet"] == rep["timing_s"]["pixornet"]
    md = tables.before_after_table([(rep, later)])
    s0, s1 = tables.summary(rep), tables.summary(later)
    for m in ("slic", "lowres"):
        assert f"| {s0[m]['rays_cast']} -> {s1[m]['rays_cast']} |" in md
        assert f"{s0[m]['psnr']['median']:.2f} ({s0[m]['psnr']['p5']:.2f}) -> " \
               f"{s1[m]['psnr']['median']:.2f}" in md
    info = rep["methods"]["slic"]["info"]
    assert f"| {info['slic_superpixels']} / {info['split']} |" in md
    assert md.count("\n") == 1 + 2 * (1 + len(rep["sweep"]))  # 2 methods x 2 ratios
    other = {**later, "config": {**later["config"], "seed": 1}}
    with pytest.raises(ValueError, match="seed"):
        tables.merge_reports(rep, other)
    with pytest.raises(ValueError, match="rays"):
        tables.merge_reports(rep, {**later, "rays": {**later["rays"], "rendered": 1}})


def test_volume_tables_show_the_rays_each_method_cast(report):
    rep, _ = report
    md = tables.volume_tables([rep])
    lines = md[md.index("Rays cast per re-render"):].splitlines()
    head = lines[2].split(" | ")
    row = next(line for line in lines if line.startswith("| ")
               and not line.startswith("| volume")).strip("| ").split(" | ")
    budget = rep["rays"]["rendered"]
    assert row[1] == str(budget)
    for name, cell in zip(head[2:], row[2:], strict=True):
        cast = rep["methods"][name.strip(" |")]["rays_cast"]
        assert cell.startswith(f"{cast} (")
        assert cell.endswith("(every ray)") if name.strip(" |") == "opnet" else \
            cell.endswith(f"({100 * cast / budget:.0f}%)")


def test_spread_zero_makes_pattern_clustering_exact_for_rgb():
    """With constant opacity per group, a cluster per distinct pattern (histograms with a
    bin per sample) is exact: shared RGB and the Eq. 4 alpha (its midrange is then the
    opacity itself); under the full random TFs it is not."""
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    pal = pj.default_palette(vol)
    cfg = pipeline.EvalConfig.of(ratio=1.0, tfs=2, size=16, repeats=1, methods=("histogram",),
                              hist_bins=vol.max_samples(1.0), distance=3.0)
    rep = pipeline.evaluate_view(None, vol, pal, dataclasses.replace(cfg, spreads=(0.0, 1.0)))
    flat, full = rep["spreads"]
    assert flat["spread"] == 0.0 and "timing_s" not in flat
    assert min(flat["methods"]["histogram"]["psnr"]) > 90  # float32 round-off only
    assert max(full["methods"]["histogram"]["psnr"]) < 60
    # spread 1 is the default TF set: the same scores as the main report
    assert full["methods"]["histogram"]["psnr"] == rep["methods"]["histogram"]["psnr"]
    alone = pipeline.evaluate_view(None, vol, pal, dataclasses.replace(cfg, spread=0.0))
    assert alone["methods"]["histogram"]["psnr"] == flat["methods"]["histogram"]["psnr"]
    with pytest.raises(ValueError, match="spreads"):
        pipeline.evaluate_view(None, vol, pal, dataclasses.replace(cfg, spreads=(2.0,)))


# --------------------------------------------------------------------------- failing methods

class _Broken:
    """Test classifiers registered for one test: one that always raises, one that raises
    only above a budget (so it fails in the sweep, not in the main entry)."""

    def __init__(self):
        from pixorjax import methods as classifiers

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
        from pixorjax import methods as classifiers

        for c in self.classes:
            classifiers.register(c())
        return self

    def __exit__(self, *exc):
        from pixorjax.methods import base

        for c in self.classes:
            base._REGISTRY.pop(c.name, None)


def test_a_failing_method_is_recorded_and_the_others_are_scored():
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    pal = pj.default_palette(vol)
    cfg = pipeline.EvalConfig.of(ratio=0.2, tfs=2, size=16, repeats=1, probe_tfs=2, hist_bins=2,
                              distance=3.0, methods=("probe", "histogram"))
    alone = pipeline.evaluate_view(None, vol, pal,
                                   dataclasses.replace(cfg,
                                                       ratios=(0.5,), families=("gaussian",)))
    partials = []
    with _Broken() as broken:
        bad = dataclasses.replace(cfg, methods=("probe", "broken_test", "greedy_test",
                                                "histogram"))
        bad = dataclasses.replace(bad, ratios=(0.5,), families=("gaussian",))
        rep = pipeline.evaluate_view(None, vol, pal, bad, keep_images=True, keep_worst=True,
                                     on_result=partials.append)
        # the failing preparation is not retried where it is reused (the family entry)
        assert len(broken.calls) == 2
        md = tables.markdown_tables(rep)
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


def test_sweep_table_gives_each_budget_and_the_share_cast(report):
    rep, _ = report
    md = tables.sweep_table(rep).splitlines()
    names = [c.strip() for c in md[0].strip("| ").split(" | ")][1:]
    assert len(md) == 2 + 1 + len(rep["sweep"])
    for line, entry in zip(md[2:], sorted([rep, *rep["sweep"]],
                                          key=lambda r: r["rays"]["ratio"]), strict=True):
        cells = line.strip("| ").split(" | ")
        assert cells[0] == f"{100 * entry['rays']['ratio']:g}"
        fg = entry["rays"]["total"] - entry["rays"]["background"]
        for name, cell in zip(names, cells[1:], strict=True):
            e = entry["methods"][name]
            assert cell.startswith(f"{np.median(e['psnr']):.2f}")
            under = e["rays_cast"] < 0.99 * entry["rays"]["rendered"]
            assert cell.endswith(f"({100 * e['rays_cast'] / fg:.1f}%)") == under, name


def test_merge_reports_takes_families_variants_setup_and_scaled_times():
    def entry(methods, psnr, dvr, **extra):
        return {"rays": {"ratio": 0.085, "rendered": 10}, "errors": {},
                "methods": {m: {"psnr": [psnr], "rays_cast": 10} for m in methods},
                "timing_s": {"dvr": dvr, **{m: dvr / 10 for m in methods}}, **extra}

    def report(methods, psnr, dvr):
        fam = {"family": "gaussian", **entry(methods, psnr + 100, dvr)}
        var = {"settings": {"alpha_bins": 1}, **entry(methods, psnr + 200, dvr)}
        return {**entry(methods, psnr, dvr), "config": {"seed": 0}, "sweep": [],
                "families": [fam], "variants": [var],
                "setup_s": {"sample": 1.0, **{f"{m}_features": 2.0 for m in methods}},
                "first_image_s": {m: psnr for m in methods},
                "break_even_tfs": {m: psnr for m in methods}}

    main = report(["probe", "metric"], 40.0, 1.0)
    later = report(["pixornet", "probe"], 30.0, 2.0)  # its DVR twice as slow
    merged = tables.merge_reports(main, later)
    for e, shift in ((merged, 0), (merged["families"][0], 100), (merged["variants"][0], 200)):
        assert e["methods"]["metric"]["psnr"] == [40.0 + shift]
        assert e["methods"]["probe"]["psnr"] == [30.0 + shift]
        assert e["methods"]["pixornet"]["psnr"] == [30.0 + shift]
        # later's re-render is 1/10 of its own DVR: so it stays 1/10 of main's
        assert e["timing_s"]["pixornet"] == pytest.approx(0.1)
        assert e["timing_s"]["dvr"] == 1.0
    assert merged["families"][0]["family"] == "gaussian"
    assert merged["first_image_s"] == {"probe": 30.0, "metric": 40.0, "pixornet": 30.0}
    assert merged["break_even_tfs"]["metric"] == 40.0
    assert merged["setup_s"] == {"sample": 1.0, "probe_features": 2.0,
                                 "metric_features": 2.0, "pixornet_features": 2.0}
