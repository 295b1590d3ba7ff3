"""The super-resolution size sweep: the FLOP count of a network against its
traced graph, the scoring of several networks in one run, the choice of the network to
keep, and the sweep script end to end (tiny scene, tiny networks)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import pixorjax as pj
from pixorjax.bench import sr_size
from pixorjax.bench.superres import SREvalConfig, spectrum_report
from pixorjax.methods.settings import ClusterSettings
from pixorjax.nets import sr

AUX = ("groups", "depth", "mask")
VIEW = (25.0, 15.0)


@pytest.fixture(scope="module")
def scene():
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    return vol, pj.default_palette(vol)


def _traced_conv_flops(model, x) -> int:
    """2 x multiply-adds of every convolution in the traced call, from the jaxpr's
    shapes alone: output elements x kernel taps x input channels."""
    total = 0
    for eqn in jax.make_jaxpr(model)(x).jaxpr.eqns:
        if eqn.primitive.name == "conv_general_dilated":
            out = eqn.outvars[0].aval.shape
            kernel = eqn.invars[1].aval.shape  # HWIO
            total += 2 * int(np.prod(out)) * kernel[0] * kernel[1] * kernel[2]
    return total


@pytest.mark.parametrize("cfg", [sr.SRConfig(scale=2, width=8, blocks=2, aux=AUX, groups=3),
                                 sr.SRConfig(scale=4, width=4, blocks=0),
                                 sr.SRConfig(scale=3, width=5, blocks=1, aux=("depth",))])
def test_conv_flops_equal_the_traced_convolutions(cfg):
    model = sr.create_sr(cfg, jax.random.key(0))
    h, w = 6, 5
    x = np.zeros((1, h, w, cfg.in_channels), np.float32)
    assert sr.conv_flops(cfg, h, w) == _traced_conv_flops(model, x)


def _net(w, params, gain, flops):
    return {"model": {"width": w}, "params": params, "gain_db": gain, "conv_gflops": flops}


def test_the_kept_network_is_the_cheapest_on_the_plateau():
    nets = {"big": _net(32, 100, 2.00, 4.0), "mid": _net(16, 50, 1.95, 1.0),
            "small": _net(8, 10, 1.50, 0.3), "tie": _net(16, 40, 1.91, 1.0)}
    assert sr_size.smallest_at_plateau(nets, 0.1) == "tie"  # 1 GFLOP, fewer parameters
    assert sr_size.smallest_at_plateau(nets, 0.0) == "big"
    assert sr_size.smallest_at_plateau(nets, 0.5) == "small"
    with pytest.raises(ValueError, match="tolerance_db"):
        sr_size.smallest_at_plateau(nets, -0.1)
    with pytest.raises(ValueError, match="networks is empty"):
        sr_size.smallest_at_plateau({}, 0.1)


def test_the_network_kept_across_sweeps_is_near_the_best_on_every_one():
    a = {"big": _net(32, 100, 1.59, 4.0), "mid": _net(16, 50, 1.43, 1.0),
         "small": _net(8, 10, 1.32, 0.3), "only_a": _net(4, 5, 1.6, 0.1)}
    b = {"big": _net(32, 100, 1.59, 4.0), "mid": _net(16, 50, 1.58, 1.0),
         "small": _net(8, 10, 1.51, 0.3)}
    name, short = sr_size.kept_across([a, b], 0.2)
    assert name == "mid"  # small is 0.27 dB short on a; only_a is not in b
    assert short == pytest.approx({"big": 0.01, "mid": 0.17, "small": 0.28})
    with pytest.raises(ValueError, match="within 0 dB of the best gain on every one"):
        sr_size.kept_across([a, b], 0.0)  # big is 0.01 short on a
    with pytest.raises(ValueError, match="tolerance_db"):
        sr_size.kept_across([a, b], -1.0)
    assert sr_size.kept_across([b], 0.1)[0] == "small"
    assert sr_size.kept_across([a, b], 0.3)[0] == "small"
    with pytest.raises(ValueError, match="in common"):
        sr_size.kept_across([{"x": a["big"]}, {"y": b["big"]}], 0.1)
    with pytest.raises(ValueError, match="sweeps is empty"):
        sr_size.kept_across([], 0.1)


def test_every_table_draws_the_same_held_out_tfs(scene):
    """TF t of view v comes from key v * tfs_per_view + t of the seed, in every table."""
    from pixorjax.bench.superres import held_out_tfs

    _, pal = scene
    views = [VIEW, (200.0, -30.0)]
    got = list(held_out_tfs(views, 3, pal, seed=5, alpha_max=0.5))
    keys = jax.random.split(jax.random.key(5), 6)
    assert [(az, el) for az, el, _ in got] == views
    for v, (_, _, tfs) in enumerate(got):
        for t, tf in enumerate(tfs):
            want = pj.random_tf(keys[v * 3 + t], pal, alpha_max=0.5)
            for a, b in zip(jax.tree.leaves(tf), jax.tree.leaves(want), strict=True):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_the_evaluation_config_defaults_flat_names_and_refusals(scene):
    """One config for the three held-out tables: the documented defaults, flat names
    in and out, one-line refusals naming the field, and a setting a table does not read
    refused rather than ignored."""
    cfg = SREvalConfig()
    assert (cfg.tfs_per_view, cfg.repeats, cfg.method) == (2, 3, "pixornet")
    c = cfg.cluster
    assert (c.size, c.distance, c.step, c.align, c.ratio, c.kmeans.method, c.seed,
            c.alpha_max) == (256, 3.5, 1.0, "first", 0.085, "minibatch", 0, 1.0)
    assert sr_size.SCORE_DEFAULTS == SREvalConfig(repeats=5)
    got = SREvalConfig.of(tfs_per_view=3, repeats=2, method="probe", size=32, kmeans="kmeans",
                          alpha_max=0.5)
    assert got.cluster == ClusterSettings.of(size=32, kmeans="kmeans", alpha_max=0.5)
    assert SREvalConfig.of(**got.record()) == got
    assert got.updated(cluster=ClusterSettings(), repeats=1) == SREvalConfig(repeats=1,
                                                                             tfs_per_view=3,
                                                                             method="probe")
    for x, y in zip(jax.tree.leaves(got.camera(25.0, 15.0)),
                    jax.tree.leaves(pj.Camera.orbit(25.0, 15.0, 3.5, size=(32, 32))), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    for flat, msg in (({"tfs_per_view": 0}, "tfs_per_view must be"),
                      ({"repeats": 1.5}, "repeats must be"),
                      ({"method": "nope"}, "method must be one of"),
                      ({"ratio": 2.0}, "ratio must be"), ({"colour": 1}, "unknown settings")):
        with pytest.raises(ValueError, match=msg):
            SREvalConfig.of(**flat)
    with pytest.raises(ValueError, match="cluster must be a ClusterSettings"):
        SREvalConfig(cluster={"size": 32})
    vol, pal = scene
    with pytest.raises(ValueError, match="spectrum_report does not read alpha_max: leave it"):
        spectrum_report(vol, pal, [VIEW], SREvalConfig.of(alpha_max=0.5))
    with pytest.raises(ValueError, match="does not read repeats, align, kmeans: leave them"):
        spectrum_report(vol, pal, [VIEW], SREvalConfig.of(repeats=1, align="entry",
                                                          kmeans_iter=3))


def test_untrained_networks_score_as_bicubic_and_as_masked_bicubic(scene):
    """An untrained network is the bicubic upsampling, times the mask when it takes one:
    their scores must equal the baselines' from the same run; the summary's ratio is
    the median of the pairs' ratios."""
    vol, pal = scene
    models = {"plain": sr.create_sr(sr.SRConfig(scale=2, width=4, blocks=0), jax.random.key(0)),
              "aux": sr.create_sr(sr.SRConfig(scale=4, width=4, blocks=1, aux=AUX,
                                            groups=pal.num_groups), jax.random.key(1))}
    cfg = SREvalConfig.of(tfs_per_view=1, size=16, distance=3.0, repeats=1)
    rep = sr_size.score_sr_models(vol, pal, models, [VIEW, (200.0, -30.0)], cfg)
    assert len(rep["pairs"]) == 2
    for p in rep["pairs"]:
        sc = p["scores"]
        assert sc["plain"]["psnr"] == pytest.approx(sc["bicubic_x2"]["psnr"], abs=1e-4)
        assert sc["aux"]["psnr"] == pytest.approx(sc["bicubic_masked_x4"]["psnr"], abs=1e-4)
        assert set(p["time_s"]) == {"full_dvr", "plain", "aux"}
        assert min(p["time_s"].values()) > 0
    nets = rep["summary"]["networks"]
    assert nets["plain"]["gain_db"] == pytest.approx(0.0, abs=1e-4)
    assert nets["plain"]["bicubic_masked_psnr"] is None
    assert nets["aux"]["gain_over_masked_db"] == pytest.approx(0.0, abs=1e-4)
    assert nets["aux"]["gain_db"] > 0  # the mask alone beats bicubic here
    ratios = [p["time_s"]["aux"] / p["time_s"]["full_dvr"] for p in rep["pairs"]]
    assert nets["aux"]["sr_over_full_dvr"] == pytest.approx(float(np.median(ratios)))
    assert nets["aux"]["conv_gflops"] == pytest.approx(
        sr.conv_flops(models["aux"].cfg, 4, 4) / 1e9)
    with pytest.raises(ValueError, match="models is empty"):
        sr_size.score_sr_models(vol, pal, {}, [VIEW])
    with pytest.raises(ValueError, match="does not read ratio, kmeans"):
        sr_size.score_sr_models(vol, pal, models, [VIEW],
                                cfg.updated(ratio=0.2, kmeans="kmeans"))
    with pytest.raises(ValueError, match="taken by the baselines"):
        sr_size.score_sr_models(vol, pal, {"bicubic_x2": models["plain"]}, [VIEW])
    with pytest.raises(ValueError, match="at least one pair"):
        sr_size.score_sr_models(vol, pal, models, [], cfg)


def test_the_sweep_script_trains_scores_resumes_and_reports(tmp_path, capsys):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "experiments"))
    import sr_size_sweep

    argv = ["--volume", "scene:tooth?resolution=16", "--widths", "2", "--blocks", "0",
            "--train-steps", "2", "--size", "16", "--views", "1", "--tfs", "1",
            "--repeats", "1", "--train-colors", "2", "--runs", str(tmp_path / "runs"),
            "--results", str(tmp_path / "r")]
    sr_size_sweep.main([*argv, "--stage", "train"])
    assert not (tmp_path / "r" / "sr_size").exists()  # training only: nothing scored
    ckpts = sorted(p.name for p in (tmp_path / "runs" / "sr_size").glob("*/x2/*"))
    assert ckpts == ["w2_b0"]
    sr_size_sweep.main(argv)  # loads it, scores it
    assert "x2: loaded" in capsys.readouterr().out
    (path,) = (tmp_path / "r" / "sr_size").glob("*_x2.json")
    rep = json.loads(path.read_text())
    assert rep["keep"] == "w2_b0" and rep["scale"] == 2
    assert rep["summary"]["networks"]["w2_b0"]["training"]["steps"] == 2  # from its history
    assert path.with_name(path.stem + "_size.png").is_file()
    sr_size_sweep.main(["--report", "--results", str(tmp_path / "r")])
    out = capsys.readouterr().out
    assert "| 2 x 0 (kept) |" in out and "x2, over 1 sweeps: keep w2_b0" in out
    with pytest.raises(SystemExit, match="--widths"):
        sr_size_sweep.main([*argv, "--widths", "0"])
    with pytest.raises(SystemExit, match="--aux"):
        sr_size_sweep.main([*argv, "--aux", "depth,nope"])
    for bad, match in ((["--train-steps", "0"], "SRTrainConfig.steps"),
                       (["--scale", "3"], "sr_size_sweep: "), (["--repeats", "0"], "--repeats"),
                       (["--tolerance", "-1"], "--tolerance")):
        with pytest.raises(SystemExit, match=match):
            sr_size_sweep.main([*argv, *bad])
