"""The learned metric embedding: its geometry, losses, training, checkpoint and
its rows in the evaluation and the tables."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

import pixorjax as pj
from pixorjax.core import tf as core_tf
from pixorjax.eval import report as rp
from pixorjax.eval import scoring as pipeline
from pixorjax.nets.metric import MetricNet, MetricNetConfig, tf_code
from pixorjax.nets.params import param_count
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.samples import make_contributions_fn
from pixorjax.train import checkpoints, loop, metric, objectives, runs
from pixorjax.train.metric import MetricConfig, MetricData, MetricObjective, MetricOptim
from pixorjax.train.objectives import OBJECTIVES

QUIET = loop.RunOptions(progress=False)
TINY = MetricConfig.of(views=3, size=12, max_steps=60, val_every=20, teacher_tfs=6,
                       probe_tfs=3, widths=(16,), latent=4, batch=64, bank_tfs=8, step_tfs=4)


@pytest.fixture(scope="module")
def scene():
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    return vol, pj.default_palette(vol)


@pytest.fixture(scope="module")
def trained(scene, tmp_path_factory):
    vol, pal = scene
    out = tmp_path_factory.mktemp("metric") / "run"
    model, info, _ = runs.metric_volume(vol, out, palette=pal, cfg=TINY, options=QUIET)
    return model, info, out


def test_rgb_features_distance_is_the_expected_rgb_error_under_random_colours(scene):
    """Monte Carlo over uniform colours (numpy) against the closed form of the features."""
    vol, pal = scene
    values = metric.training_rays(vol, pal, TINY.data, RenderConfig())[:40]
    tfs = [pj.random_tf(jax.random.key(s), pal) for s in range(2)]
    f = metric.rgb_features(values, tfs)
    fn = make_contributions_fn(RenderConfig())
    rng = np.random.default_rng(0)
    i, j = 3, 17
    want = []
    for tf in tfs:
        contrib = np.asarray(fn(values, tf)[0], np.float64)
        dc = contrib[i] - contrib[j]
        cols = rng.uniform(size=(200_000, pal.num_groups, 3))
        want.append(np.mean(np.sum(np.einsum("g,sgc->sc", dc, cols) ** 2, -1)))
    got = float(np.sum((f[i] - f[j]) ** 2))
    assert got == pytest.approx(np.mean(want), rel=0.02)
    assert got > 1e-4  # the two rays differ


def _net(cfg, dims=4, groups=2, seed=1):
    palette = pj.Palette(edges=jnp.linspace(0.1, 1, groups + 1), colors=jnp.zeros((groups, 3)))
    probe = metric._stack([pj.random_tf(jax.random.key(0), palette)])
    return MetricNet(cfg.net, probe, np.zeros(dims), np.ones(dims),
                     decoder=cfg.objective.has_decoder, rngs=nnx.Rngs(params=seed)), palette


def _np_pairs(z, y, fn):
    """The mean over the off-diagonal pairs of fn(latent squared distance, target's)."""
    return np.mean([fn(np.sum((z[a] - z[b]) ** 2), np.sum((y[a] - y[b]) ** 2))
                    for a in range(len(z)) for b in range(len(z)) if a != b])


def test_losses_match_numpy_on_a_few_pairs():
    rng = np.random.default_rng(0)
    cfg = MetricConfig.of(latent=3, widths=(5,), probe_tfs=1)
    net, _ = _net(cfg)
    x = rng.normal(size=(5, 4)).astype(np.float32)
    y = rng.normal(size=(5, 3)).astype(np.float32)
    z = np.asarray(net(jnp.asarray(x)), np.float64)
    yy = y.astype(np.float64)
    batch = (jnp.asarray(x), jnp.asarray(y))
    # distill: mean squared distance to the teacher's coordinates
    ref = np.mean(np.sum((z - yy) ** 2, -1))
    assert float(OBJECTIVES["distill"].loss(net, batch, cfg)) == pytest.approx(ref, rel=1e-5)
    # pairwise: stress on the square roots of squared distances, off-diagonal pairs
    ref = _np_pairs(z, yy, lambda dz, dy: (np.sqrt(dz + 1e-6) - np.sqrt(dy + 1e-6)) ** 2)
    assert float(OBJECTIVES["pairwise"].loss(net, batch, cfg)) == pytest.approx(ref, rel=1e-4)


def test_stress_and_decoder_losses_match_numpy():
    """The log-ratio stress against the mean over a batch's TFs, and the decoder's relative
    error, each recomputed in float64 numpy (the decoder's layers by hand)."""
    rng = np.random.default_rng(1)
    cfg = MetricConfig.of(latent=3, widths=(5,), probe_tfs=1, objective="stress+decoder",
                          decoder_widths=(6,), tf_code_bins=2, decoder_tfs=2,
                          decoder_weight=0.7, activation="gelu")
    net, _ = _net(cfg, groups=2)
    x = rng.normal(size=(5, 4)).astype(np.float32)
    y = rng.uniform(size=(5, 3, 3)).astype(np.float32)  # [B, T, m + 1]
    code = rng.uniform(size=(3, 4)).astype(np.float32)  # [T, m * bins]
    batch = {"x": jnp.asarray(x), "y": jnp.asarray(y), "code": jnp.asarray(code)}
    z = np.asarray(net(jnp.asarray(x)), np.float64)
    target = y.reshape(5, -1).astype(np.float64) / np.sqrt(3)
    stress = _np_pairs(z, target, lambda dz, dy: (np.log(dz + 1e-5) - np.log(dy + 1e-5)) ** 2)
    assert float(OBJECTIVES["stress"].loss(net, batch, cfg)) == pytest.approx(stress, rel=1e-4)
    (k1, b1), (k2, b2) = [(np.asarray(layer.kernel[...], np.float64),
                           np.asarray(layer.bias[...], np.float64))
                          for layer in net.decoder.layers]
    gelu = lambda v: np.asarray(jax.nn.gelu(jnp.asarray(v)), np.float64)  # noqa: E731
    pred = np.stack([[gelu(np.concatenate([z[b], code[t]]) @ k1 + b1) @ k2 + b2
                      for t in range(2)] for b in range(5)])
    recon = np.sum((pred - y[:, :2]) ** 2) / np.sum(y[:, :2].astype(np.float64) ** 2)
    assert float(OBJECTIVES["decoder"].loss(net, batch, cfg)) == pytest.approx(recon, rel=1e-4)
    assert float(OBJECTIVES["stress+decoder"].loss(net, batch, cfg)) == \
        pytest.approx(stress + 0.7 * recon, rel=1e-4)


def test_tf_conditioned_decoder_follows_the_tf_alone():
    """Same latents, only the TF changes: the decoder's output changes; the same TF twice
    gives the same output."""
    cfg = MetricConfig.of(latent=3, widths=(5,), probe_tfs=1, objective="decoder",
                          decoder_widths=(8,), tf_code_bins=4)
    net, palette = _net(cfg, groups=2)
    z = jnp.asarray(np.random.default_rng(2).normal(size=(4, 3)), jnp.float32)
    tfs = [pj.random_tf(jax.random.key(s), palette) for s in (3, 4)]
    codes = jnp.stack([tf_code(tf, 4) for tf in (*tfs, tfs[0])])
    out = np.asarray(net.decode(z, codes))
    assert out.shape == (4, 3, 3)
    assert np.abs(out[:, 0] - out[:, 1]).max() > 1e-4
    np.testing.assert_allclose(out[:, 0], out[:, 2])
    assert np.abs(np.asarray(codes[0] - codes[1])).max() > 1e-3


def test_skip_path_starts_at_the_descriptor_metric():
    """With the linear path at the principal axes and the MLP's last layer at zero, the
    untrained latent's distances are the descriptor's (latent >= descriptor width)."""
    rng = np.random.default_rng(3)
    desc = rng.normal(size=(30, 4)) * np.array([3.0, 1.0, 0.2, 0.05])
    desc = desc.astype(np.float32)
    cfg = MetricNetConfig(latent=4, widths=(7,), probe_tfs=1, skip=True)
    palette = pj.Palette(edges=jnp.linspace(0.1, 1, 4), colors=jnp.zeros((3, 3)))
    probe = metric._stack([pj.random_tf(jax.random.key(0), palette)])
    net = MetricNet(cfg, probe, desc.mean(0), desc.std(0), rngs=nnx.Rngs(params=0))
    net.init_linear(desc)
    z = np.asarray(net(jnp.asarray(desc)), np.float64)
    d = desc.astype(np.float64)
    dz = np.sum((z[:, None] - z[None]) ** 2, -1)
    dd = np.sum((d[:, None] - d[None]) ** 2, -1)
    np.testing.assert_allclose(dz, dd, rtol=1e-4, atol=1e-5)
    assert MetricConfig.from_dict({"latent": 4}).net.skip is False  # runs saved before it


def test_near_neighbours_are_the_nearest():
    rng = np.random.default_rng(4)
    f = rng.normal(size=(50, 6)).astype(np.float32)
    got = objectives.neighbours(f, 3, seed=0)
    d = np.sum((f[:, None] - f[None]) ** 2, -1)
    np.fill_diagonal(d, np.inf)
    want = np.argsort(d, axis=1)[:, :3]
    np.testing.assert_array_equal(np.sort(got, 1), np.sort(want, 1))


@pytest.mark.parametrize("objective", sorted(OBJECTIVES))
def test_every_objective_trains_and_round_trips(scene, tmp_path, objective):
    vol, pal = scene
    cfg = MetricConfig.of(**{**TINY.record(), "objective": objective, "bank_tfs": 6,
                             "step_tfs": 4, "skip": True, "neighbours": 2,
                             "decoder_widths": (8,), "decoder_tfs": 2, "activation": "gelu",
                             "schedule": "cosine"})
    model, info, _ = runs.metric_volume(vol, tmp_path / "run", palette=pal, cfg=cfg,
                                        options=QUIET)
    assert info["best_val_loss"] < info["history"][0]["val_loss"] or \
        info["history"][-1]["val_loss"] < info["history"][0]["val_loss"]
    again, _, _, _ = checkpoints.load_metric_run(tmp_path / "run", vol)
    assert again.cfg == cfg.net and (again.decoder is None) == (not cfg.objective.has_decoder)
    assert MetricConfig.from_dict(checkpoints.read_metric_config(tmp_path / "run")["metric"]) == cfg
    x = np.random.default_rng(0).uniform(size=(6, 20)).astype(np.float32)
    z = model(jnp.asarray(model.descriptor(x)))
    np.testing.assert_array_equal(np.asarray(z), np.asarray(again(jnp.asarray(
        again.descriptor(x)))))
    if model.decoder is not None:
        code = jnp.stack([tf_code(pj.random_tf(jax.random.key(5), pal), 16)])
        np.testing.assert_array_equal(np.asarray(model.decode(z, code)),
                                      np.asarray(again.decode(z, code)))


def test_descriptor_is_value_aware(trained, scene):
    """Two rays with the same pattern of group ids but other values inside the groups."""
    model, _, _ = trained
    _, pal = scene
    e = np.asarray(pal.edges)
    lo = e[1:3] + 0.1 * (e[2:4] - e[1:3])  # groups 2 and 3, low in each
    hi = e[1:3] + 0.9 * (e[2:4] - e[1:3])  # the same groups, high in each
    ray_a = np.array([lo[0]] * 5 + [lo[1]] * 5, np.float32)
    ray_b = np.array([hi[0]] * 5 + [hi[1]] * 5, np.float32)
    ids = core_tf.group_ids(jnp.asarray(np.stack([ray_a, ray_b])), pal.edges)
    assert np.array_equal(np.asarray(ids[0]), np.asarray(ids[1]))  # equal patterns
    d = model.descriptor(np.stack([ray_a, ray_b]))
    z = np.asarray(model(jnp.asarray(d)))
    assert np.abs(d[0] - d[1]).max() > 1e-3
    assert np.abs(z[0] - z[1]).max() > 1e-4


def test_training_lowers_the_loss_and_the_checkpoint_round_trips(trained, scene):
    model, info, out = trained
    vol, _ = scene
    h = info["history"]
    assert h[-1]["val_loss"] < h[0]["val_loss"] or info["best_val_loss"] < h[0]["val_loss"]
    assert info["parameters"] == param_count(model) > 0
    again, _, step, align = checkpoints.load_metric_run(out, vol)
    x = np.random.default_rng(0).uniform(size=(6, 20)).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(model(jnp.asarray(model.descriptor(x)))),
                                  np.asarray(again(jnp.asarray(again.descriptor(x)))))
    assert checkpoints.checkpoint_kind(out) == "metric" and step == 1.0 and align == "first"
    other = pj.make_scene("tooth", resolution=16, seed=1)
    with pytest.raises(ValueError, match="does not match the scene"):
        checkpoints.load_metric_run(out, other)


def test_metric_rows_in_the_evaluation_and_the_tables(trained, scene):
    model, _, _ = trained
    vol, pal = scene
    cfg = pipeline.EvalConfig.of(ratio=0.2, tfs=3, size=16, repeats=1, probe_tfs=2, hist_bins=2,
                              distance=3.0, methods=("probe", "probe16", "metric", "oracle"),
                              alpha_bins=4, rgb_neighbours=2, rgb_regression=True)
    paper = {"alpha_bins": 1, "rgb_neighbours": 1, "rgb_regression": False}
    rep = pipeline.evaluate_view({"metric": model}, vol, pal, dataclasses.replace(
        cfg, families=("gaussian",), variants=(paper,)))
    rep["volume"] = vol.name
    ms = rep["methods"]
    assert len(ms["metric"]["psnr"]) == 3 and "metric" in rep["timing_s"]
    c = rp.embedding_targets(rep, "random")
    assert c["method"] == "metric"
    want = np.median(ms["metric"]["psnr"]) - np.median(ms["probe"]["psnr"])
    assert c["median - probe median (dB)"]["value"] == pytest.approx(want)
    assert c["min (dB)"]["target"] == max(25.0, min(ms["probe"]["psnr"]))
    assert "gaussian" in rp.targets_table([rep])
    ablation = rp.ablation_table([rep], methods=("probe", "metric"))
    assert ablation.count("\n") == 3  # header, rule, the variant and the main settings
    assert "4 bin(s)/group, RGB 2-NN + ridge" in ablation
    assert "metric" in rp.quality_table([rep], "gaussian")
    with pytest.raises(ValueError, match="metric model is needed"):
        pj.cluster_view_for(None, vol, pal, pj.ClusterSettings.of(size=16), method="metric")


def test_bad_metric_config():
    for flat, field in ((dict(objective="triplet"), "objective"), (dict(latent=0), "latent"),
                        (dict(gaussian_fraction=2.0), "gaussian_fraction"),
                        (dict(activation="tanh"), "activation"),
                        (dict(neighbours=-1), "neighbours"), (dict(decoder_tfs=0), "decoder_tfs"),
                        (dict(neighbours=64, batch=64), "neighbours"), (dict(lr=0.0), "lr"),
                        (dict(alpha_max=1.5), "alpha_max"), (dict(schedule="step"), "schedule")):
        with pytest.raises(ValueError, match=f"^{field} ") as err:
            MetricConfig.of(**flat)
        assert "\n" not in str(err.value)
    with pytest.raises(TypeError, match="latnet"):
        MetricConfig.of(latnet=3)


def test_metric_config_of_record_and_from_dict_round_trip():
    """The flat names reach their part; record() gives them back; from_dict reads a record
    and an old flat dict lacking the later fields (LEGACY)."""
    cfg = MetricConfig.of(max_time_s=180, objective="distill", latent=8, views=2, batch=32)
    assert cfg.optim == MetricOptim(max_time_s=180, batch=32)
    assert cfg.objective == MetricObjective(name="distill")
    assert cfg.data == MetricData(views=2) and cfg.net == MetricNetConfig(latent=8)
    flat = cfg.record()
    assert flat["objective"] == "distill" and flat["max_time_s"] == 180 and len(flat) == 27
    assert MetricConfig.of(**flat) == cfg == MetricConfig.from_dict(flat)
    old = {k: v for k, v in MetricConfig().record().items() if k not in metric.LEGACY}
    legacy = MetricConfig.from_dict(json.loads(json.dumps(old)))
    assert legacy == MetricConfig.of(**{**old, **metric.LEGACY})
    assert (legacy.net.skip, legacy.net.activation, legacy.optim.schedule) == \
        (False, "relu", "constant")
    assert not cfg.objective.uses_bank and MetricConfig().objective.uses_bank
    assert MetricConfig.of(objective="stress+decoder").objective.has_decoder
