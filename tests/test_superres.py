"""Super-resolution from partially rendered images (Sec. 3.5.3, 5.5): network shapes,
the sampling pattern, inputs (a) and (b), training, checkpoints and refusals (tiny scene,
tiny network)."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

import pixorjax as pj
from pixorjax.apps import clustered as applications
from pixorjax.bench import superres
from pixorjax.cluster import algorithm1, partial
from pixorjax.cluster import clustering as cluster_clustering
from pixorjax.methods import baselines
from pixorjax.nets import sr as nets_sr
from pixorjax.renderer import partial as renderer_partial
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.exact import cached_fn
from pixorjax.renderer.samples import foreground, make_recomposite_fn, make_sample_fn
from pixorjax.train import sr
from pixorjax.train.loop import RunOptions

SIZE = 16
VIEW = (25.0, 15.0)
DIST = 3.0
TCFG = sr.SRTrainConfig(steps=60, batch=4, patch=None, lr=3e-3, loss="l2", views=2,
                       tfs_per_view=2, size=SIZE, distance=DIST, seed=1, log_every=10)
NET = nets_sr.SRConfig(scale=2, width=8, blocks=1)
QUIET = RunOptions(progress=False)


@pytest.fixture(scope="module")
def scene():
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    return vol, pj.default_palette(vol)


@pytest.fixture(scope="module")
def clustered(scene):
    """A 16x16 view clustered by histogram features, and its clustering (to know which
    pixels' rays are representatives)."""
    vol, pal = scene
    cam = pj.Camera.orbit(*VIEW, DIST, size=(SIZE, SIZE))
    fg = foreground(cached_fn(make_sample_fn, RenderConfig())(vol, cam, pal.edges), pal.edges)
    feats = baselines.histogram_features(fg, pal.edges, 2)
    k = cluster_clustering.num_clusters_for(int(fg.values.shape[0]), 0.3)
    clustering = cluster_clustering.cluster_rays(feats, k, cluster_clustering.KMeansSettings(),
                                                 seed=0)
    view = algorithm1.cluster_view(fg, clustering, pal.edges, vol.max_samples(1.0))
    cv = applications.ClusteredView(view=view, height=SIZE, width=SIZE,
                                    num_clusters=clustering.num_clusters, setup_s={})
    rep_pixels = np.asarray(fg.index)[np.asarray(clustering.representative)]
    return cam, cv, rep_pixels


@pytest.fixture(scope="module")
def trained(scene, tmp_path_factory):
    vol, pal = scene
    images = sr.render_training_images(vol, pal, TCFG)
    meta = sr.sr_metadata(vol, pal, NET.scale, TCFG)
    out = tmp_path_factory.mktemp("sr") / "sr_x2"
    model, hist = sr.train_sr(images, NET, TCFG, metadata=meta, out=out, options=QUIET)
    return images, model, hist, meta, out


def test_config_validation():
    assert nets_sr.SRConfig(scale=4).stages == (2, 2) and nets_sr.SRConfig(scale=3).stages == (3,)
    for bad in ({"scale": 1}, {"scale": 2.0}, {"width": 0}, {"blocks": -1}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            nets_sr.SRConfig(**bad)
    with pytest.raises(ValueError, match="loss"):
        sr.SRTrainConfig(loss="l3")
    with pytest.raises(ValueError, match="patch"):
        sr.SRTrainConfig(patch=0)


@pytest.mark.parametrize("scale", [2, 4])
def test_shapes_and_the_untrained_net_is_bicubic(scale):
    model = nets_sr.create_sr(nets_sr.SRConfig(scale=scale, width=8, blocks=1), jax.random.key(0))
    x = jax.random.uniform(jax.random.key(1), (2, 4, 3, 4))
    y, up = jax.jit(lambda x: (model(x), nets_sr.upsample(x, scale)))(x)  # one compilation
    assert y.shape == (2, 4 * scale, 3 * scale, 4) and y.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(y), np.asarray(up), atol=1e-6)  # zero tail
    o = scale // 2  # the bicubic upsampling interpolates the pattern pixels
    np.testing.assert_allclose(np.asarray(up[:, o::scale, o::scale]), np.asarray(x),
                               atol=1e-5)
    assert nets_sr.make_sr_fn(model)(x[0]).shape == (4 * scale, 3 * scale, 4)


def test_outputs_and_gradients_are_finite():
    model = nets_sr.create_sr(nets_sr.SRConfig(scale=2, width=8, blocks=2), jax.random.key(0))
    x = jax.random.uniform(jax.random.key(2), (1, 4, 4, 4))
    target = jax.random.uniform(jax.random.key(3), (1, 8, 8, 4))
    graphdef, params = nnx.split(model, nnx.Param)

    def loss(p):
        return jnp.mean((nnx.merge(graphdef, p)(x) - target) ** 2)

    grads = jax.jit(jax.grad(loss))(params)
    leaves = jax.tree.leaves(grads)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in leaves)
    assert float(jnp.abs(grads["tail"]["kernel"][...]).max()) > 0


def test_sampling_pattern_and_bad_scales(scene):
    np.testing.assert_array_equal(renderer_partial.lowres_pixels(4, 4, 2), [5, 7, 13, 15])
    np.testing.assert_array_equal(renderer_partial.lowres_pixels(4, 8, 4), [18, 22])
    vol, pal = scene
    cam = pj.Camera.orbit(*VIEW, DIST, size=(SIZE, SIZE))
    tf = pj.random_tf(jax.random.key(0), pal)
    for bad in (3, 5, 32):
        with pytest.raises(ValueError, match=f"scale {bad} does not divide"):
            renderer_partial.partial_exact(vol, cam, tf, bad)
    with pytest.raises(ValueError, match="scale must be an integer >= 2"):
        renderer_partial.lowres_pixels(16, 16, 1)


def test_input_a_is_the_full_image_at_the_pattern(scene):
    vol, pal = scene
    cam = pj.Camera.orbit(*VIEW, DIST, size=(SIZE, SIZE))
    tf = pj.random_tf(jax.random.key(4), pal)
    full = np.asarray(pj.render(vol, cam, tf))
    for s in (2, 4):
        a = np.asarray(renderer_partial.partial_exact(vol, cam, tf, s))
        assert a.shape == (SIZE // s, SIZE // s, 4)
        np.testing.assert_allclose(a, renderer_partial.lowres_image(full, s), atol=1e-5)
        fgp = renderer_partial.pattern_foreground(vol, cam, pal.edges, s)  # the cached reference
        cached = make_recomposite_fn()(fgp, tf)
        np.testing.assert_allclose(np.asarray(cached).reshape(a.shape), a, atol=1e-5)


def test_input_b_equals_input_a_where_the_ray_is_a_representative(scene, clustered):
    vol, pal = scene
    cam, cv, rep_pixels = clustered
    s = 2
    pv = partial.partial_cluster_view(cv, s)
    pix = renderer_partial.lowres_pixels(SIZE, SIZE, s)
    fg_low = np.isin(pix, cv.index)
    on_rep = np.flatnonzero(np.isin(pix, rep_pixels))
    assert on_rep.size >= 1 and pv.pixel.shape[0] == fg_low.sum()
    # only the covered clusters' representatives are cast
    row = {int(p): r for r, p in enumerate(cv.index)}
    covered = np.unique([cv.labels[row[int(p)]] for p in pix[fg_low]])
    assert pv.num_cast == covered.size < cv.num_clusters
    fn = partial.make_partial_cluster_fn()
    for key, spread in ((5, 0.0), (6, 1.0)):
        tf = pj.random_tf(jax.random.key(key), pal, spread=spread)
        a = np.asarray(renderer_partial.partial_exact(vol, cam, tf, s)).reshape(-1, 4)
        b = np.asarray(fn(pv, tf)).reshape(-1, 4)
        np.testing.assert_allclose(b, np.asarray(partial.partial_cluster(cv, tf, s)).reshape(-1, 4))
        # RGB is the representative's exact RGB; with constant opacity per group
        # (spread 0) Eq. 4 is exact, so the whole RGBA matches
        chans = slice(None) if spread == 0 else slice(0, 3)
        np.testing.assert_allclose(b[on_rep, chans], a[on_rep, chans], atol=1e-5)
        np.testing.assert_array_equal(b[~fg_low], 0.0)
        np.testing.assert_allclose(a[~fg_low], 0.0, atol=1e-6)


def test_training_lowers_the_loss(trained):
    images, model, hist, _, out = trained
    assert images.shape == (4, SIZE, SIZE, 4)
    assert [h["step"] for h in hist] == list(range(10, 61, 10))
    assert hist[-1]["loss"] < 0.7 * hist[0]["loss"]
    low = jnp.asarray(renderer_partial.lowres_image(images, 2))  # the whole set, against the start
    start = float(jnp.mean((nets_sr.upsample(low, 2) - images) ** 2))  # the untrained net
    assert float(jnp.mean((model(low) - images) ** 2)) < 0.7 * start
    assert not out.with_name(out.name + ".tmp").exists()


def test_checkpoint_round_trip_and_refusals(scene, trained, tmp_path):
    vol, pal = scene
    images, model, _, meta, out = trained
    conf = json.loads((out / "config.json").read_text())
    assert conf["scene"]["scale"] == 2 and conf["model"]["width"] == NET.width
    loaded, _ = sr.load_sr(out, meta)
    x = jnp.asarray(renderer_partial.lowres_image(images[:1], 2))
    np.testing.assert_array_equal(np.asarray(model(x)), np.asarray(loaded(x)))
    with pytest.raises(ValueError, match="scale: checkpoint 2 vs scene 4"):
        sr.load_sr(out, dict(meta, scale=4))
    other = pj.make_scene("vertebra", resolution=16, seed=0)
    with pytest.raises(ValueError, match="volume_sha256_16"):
        sr.load_sr(out, sr.sr_metadata(other, pj.default_palette(other), 2, TCFG))
    with pytest.raises(FileNotFoundError, match="no config.json"):
        sr.load_sr(tmp_path / "missing", meta)
    with pytest.raises(ValueError, match="metadata"):
        sr.train_sr(images, NET, TCFG, out=tmp_path / "x", options=QUIET)
    with pytest.raises(ValueError, match="scale 2 does not divide"):
        sr.train_sr(images[:, :15], NET, TCFG, options=QUIET)
    # a flipped byte in the parameters is refused, naming the file (checksum manifest)
    import shutil

    from pixorjax.io import checkpoint as ckpt

    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    assert ckpt.verify(bad)
    f = max((p for p in (bad / "params").rglob("*") if p.is_file()),
            key=lambda p: p.stat().st_size)
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 4
    f.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=f"{f.name}: damaged, its sha256"):
        sr.load_sr(bad, meta)


def test_evaluation_refuses_missing_models(scene):
    vol, pal = scene
    with pytest.raises(ValueError, match="needs a trained model"):
        superres.evaluate_superres(None, vol, pal, {2: None}, [VIEW])
    with pytest.raises(ValueError, match="no super-resolution model"):
        superres.evaluate_superres(None, vol, pal, {}, [VIEW], features=lambda fg, e: None)
    # a setting the evaluation does not read is refused, not ignored
    with pytest.raises(ValueError, match="does not read view"):
        superres.evaluate_superres(None, vol, pal, {2: None}, [VIEW],
                                   superres.SREvalConfig.of(view=VIEW, method="probe"))


# --------------------------------------------------------------------------- spectrum

def _dft_lowpass_mse(x, scale):
    """The MSE of x's band-limited approximation by explicit DFT matrices (no np.fft)."""
    h, w, _ = x.shape

    def mat(n):
        k = np.arange(n)
        return np.exp(-2j * np.pi * np.outer(k, k) / n)

    def keep(n):  # frequency k/n, folded to [-1/2, 1/2), within 1/(2 scale)
        f = np.arange(n) / n
        f = np.minimum(f, 1 - f)
        return f <= 0.5 / scale + 1e-12

    fy, fx = mat(h), mat(w)
    spec = np.einsum("yk,kxc->yxc", fy, np.einsum("xj,kjc->kxc", fx, x))
    spec *= (keep(h)[:, None] & keep(w)[None, :])[..., None]
    low = np.einsum("ky,yxc->kxc", np.conj(fy), np.einsum("jx,kxc->kjc", np.conj(fx), spec))
    low = low.real / (h * w)
    return float(np.mean((x - low) ** 2))


@pytest.mark.parametrize("scale", [2, 4])
def test_energy_above_nyquist_against_cosines_and_an_explicit_dft(scale):
    from pixorjax.core.image import energy_above_nyquist, psnr_of_mse

    n = 32
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float64)
    below = np.cos(2 * np.pi * (n // (2 * scale) - 1) * xx / n)  # under the subsampled Nyquist
    above = np.cos(2 * np.pi * (n // (2 * scale) + 1) * yy / n)  # just over it
    img = np.stack([0.3 + 0.2 * below, 0.5 * above, 0.2 * below + 0.1 * above], axis=-1)
    # closed form: a cosine of amplitude A has mean square A^2 / 2; only `above` counts
    want = (0.0 + 0.5 ** 2 / 2 + 0.1 ** 2 / 2) / 3
    assert energy_above_nyquist(img, scale) == pytest.approx(want, rel=1e-9)
    rng = np.random.default_rng(scale)
    noise = rng.random((12, 20, 4))
    assert energy_above_nyquist(noise, scale) == pytest.approx(
        _dft_lowpass_mse(noise, scale), rel=1e-9)
    assert energy_above_nyquist(np.full((8, 8, 4), 0.7), scale) == pytest.approx(0.0, abs=1e-20)
    assert psnr_of_mse(0.01) == pytest.approx(20.0) and psnr_of_mse(0.0) == float("inf")


def test_spectrum_fractions_and_the_report_against_an_explicit_dft(scene):
    n = 16
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float64)
    ref = np.stack([0.5 + 0.2 * np.cos(2 * np.pi * xx / n)] * 4, axis=-1)
    high = np.cos(2 * np.pi * 7 * yy / n)[..., None] * np.ones(4)  # above x2's Nyquist
    sp = superres.spectrum(ref, 2, hf=ref + 0.1 * high, dc=ref + 0.05, same=ref)
    assert sp["hf_error_above"] == pytest.approx(1.0)
    assert sp["dc_error_above"] == pytest.approx(0.0, abs=1e-12)
    assert np.isnan(sp["same_error_above"]) and sp["band_limited_psnr"] > 200  # rounding
    volume, palette = scene
    views = np.array([[30.0, 20.0]])
    rep = superres.spectrum_report(volume, palette, views,
                                   superres.SREvalConfig.of(tfs_per_view=1, size=16),
                                   scales=(2, 4))
    cam = pj.Camera.orbit(30.0, 20.0, 3.5, size=(16, 16))
    tf = pj.random_tf(jax.random.split(jax.random.key(0), 1)[0], palette)
    ref = np.asarray(pj.render(volume, cam, tf), np.float64)
    for s in (2, 4):
        e = rep["pairs"][0]["scales"][str(s)]
        want = 10 * np.log10(1.0 / _dft_lowpass_mse(ref, s))
        assert e["band_limited_psnr"] == pytest.approx(want, abs=1e-3)
        assert 0.0 <= e["bicubic_error_above"] <= 1.0
        assert rep["summary"][str(s)]["pairs"] == 1


# --------------------------------------------------------------------------- auxiliary inputs

AUX = ("groups", "depth", "mask")


def test_view_aux_against_a_loop_over_each_rays_samples(scene):
    vol, pal = scene
    cam = pj.Camera.orbit(*VIEW, DIST, size=(SIZE, SIZE))
    samples = cached_fn(make_sample_fn, RenderConfig())(vol, cam, pal.edges)
    maps = renderer_partial.view_aux(samples, pal.edges)
    values, edges = np.asarray(samples.values), np.asarray(pal.edges, np.float64)
    m, n = pal.num_groups, values.shape[1]
    assert maps["groups"].shape == (SIZE, SIZE, m)
    for r in range(values.shape[0]):
        y, x = divmod(r, SIZE)
        ids = [next((g + 1 for g in range(m) if edges[g] <= v < edges[g + 1]
                     or (g == m - 1 and v >= edges[g])), 0) for v in values[r]]
        want = [ids.count(g) / n for g in range(1, m + 1)]
        np.testing.assert_allclose(maps["groups"][y, x], want, atol=1e-6)
        first = next((i for i, g in enumerate(ids) if g), None)
        assert maps["depth"][y, x, 0] == pytest.approx(1.0 if first is None else first / n)
        assert maps["mask"][y, x, 0] == (first is not None)
    assert 0 < maps["mask"].mean() < 1  # both kinds of pixel on this view


def test_sr_input_layout_and_space_to_depth():
    cfg = nets_sr.SRConfig(scale=2, width=8, blocks=1, aux=AUX, groups=3)
    assert cfg.in_channels == 4 + 3 + 1 + 4
    rng = np.random.default_rng(0)
    low = rng.random((2, 4, 4, 4)).astype(np.float32)
    aux = {"groups": rng.random((2, 8, 8, 3)), "depth": rng.random((2, 8, 8, 1)),
           "mask": (rng.random((2, 8, 8, 1)) > 0.5).astype(np.float32)}
    x = nets_sr.sr_input(low, aux, cfg)
    assert x.shape == (2, 4, 4, 12)
    np.testing.assert_array_equal(x[..., :4], low)
    np.testing.assert_allclose(x[..., 4:7], aux["groups"][:, 1::2, 1::2])  # the pattern's
    np.testing.assert_allclose(x[..., 7:8], aux["depth"][:, 1::2, 1::2])
    back = np.asarray(nets_sr.depth_to_space(jnp.asarray(x[..., 8:12]), 2))
    np.testing.assert_array_equal(back, aux["mask"])  # the full-res mask, every pixel
    with pytest.raises(ValueError, match=r"missing: \['depth'\]"):
        nets_sr.sr_input(low, {"groups": aux["groups"], "mask": aux["mask"]}, cfg)
    with pytest.raises(ValueError, match="'groups' has shape"):
        nets_sr.sr_input(low, {**aux, "groups": aux["groups"][..., :2]}, cfg)
    with pytest.raises(ValueError, match="trained without auxiliary"):
        nets_sr.sr_input(low, aux, nets_sr.SRConfig())
    for bad in ({"aux": ("alpha",)}, {"aux": ("depth", "depth")}, {"aux": ("groups",)}):
        with pytest.raises(ValueError, match="SRConfig"):
            nets_sr.SRConfig(**bad)


def test_a_network_with_auxiliary_inputs_trains_saves_and_refuses_inputs_without_them(
        scene, tmp_path):
    vol, pal = scene
    tcfg = dataclasses.replace(TCFG, steps=20, colors_per_tf=2)
    images, maps = sr.render_training_images(vol, pal, tcfg, aux=True)
    index = sr.aux_index(tcfg)
    assert images.shape[0] == index.size == 8 and maps["mask"].shape == (2, SIZE, SIZE, 1)
    # the exact-DVR path gives the same maps of the same views
    _, maps1 = sr.render_training_images(vol, pal, dataclasses.replace(tcfg, colors_per_tf=1),
                                        aux=True)
    for k in AUX:
        np.testing.assert_array_equal(maps[k], maps1[k])
    cfg = dataclasses.replace(NET, aux=AUX, groups=pal.num_groups)
    meta = sr.sr_metadata(vol, pal, 2, tcfg)
    with pytest.raises(ValueError, match="auxiliary"):
        sr.train_sr(images, cfg, tcfg, options=QUIET)
    model, _ = sr.train_sr(images, cfg, tcfg, aux=maps, metadata=meta, out=tmp_path / "aux",
                          options=QUIET)
    # the maps of the 2 views go to their images as aux_index says: the same run as with
    # the maps given per image
    per_image, _ = sr.train_sr(images, cfg, tcfg, aux={k: v[index] for k, v in maps.items()},
                               options=QUIET)
    for a, b in zip(jax.tree.leaves(nnx.state(model)), jax.tree.leaves(nnx.state(per_image)),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="maps must be of V views"):
        sr.train_sr(images[:7], cfg, tcfg, aux=maps, options=QUIET)
    loaded, conf = sr.load_sr(tmp_path / "aux", meta)
    assert tuple(conf["model"]["aux"]) == AUX and loaded.cfg == cfg
    fn = nets_sr.make_sr_fn(loaded)
    low = renderer_partial.lowres_image(images[0], 2)
    one = {k: v[0] for k, v in maps.items()}
    out = np.asarray(fn(low, one))
    np.testing.assert_allclose(out, np.asarray(nets_sr.make_sr_fn(model)(low, one)), atol=1e-6)
    np.testing.assert_array_equal(out[one["mask"][..., 0] == 0], 0.0)  # known background
    with pytest.raises(ValueError, match="trained with the auxiliary inputs"):
        fn(low)
    with pytest.raises(ValueError, match="trained without auxiliary"):
        nets_sr.make_sr_fn(nets_sr.create_sr(NET, jax.random.key(0)))(low, one)


def test_the_l1_plus_ssim_loss_is_the_mix_of_the_reported_scores(trained):
    """The first step's loss (an untrained network is bicubic) against L1 and the SSIM of
    the tables (scikit-image), mixed by SSIM_WEIGHT."""
    from pixorjax.core.image import ssim as reported
    from pixorjax.train.sr import SSIM_WEIGHT

    images = trained[0][:1]
    cfg = dataclasses.replace(TCFG, steps=1, batch=1, log_every=1, loss="l1+ssim")
    _, hist = sr.train_sr(images, NET, cfg, options=QUIET)
    pred = np.asarray(nets_sr.upsample(jnp.asarray(renderer_partial.lowres_image(images, 2)), 2))[0]
    want = ((1 - SSIM_WEIGHT) * np.mean(np.abs(pred - images[0]))
            + SSIM_WEIGHT * (1 - reported(images[0], pred)))
    assert hist[0]["loss"] == pytest.approx(want, rel=1e-4)


def test_evaluation_end_to_end_with_probe_clustering_and_auxiliary_inputs(scene):
    """One tiny view through evaluate_superres: (b) clustered by the model-free probe
    features; an untrained plain network is bicubic, so SR(a) scores as bicubic(a); a
    network with auxiliary inputs gets its maps (and their setup is timed)."""
    vol, pal = scene
    plain = nets_sr.create_sr(NET, jax.random.key(0))
    aux = nets_sr.create_sr(nets_sr.SRConfig(scale=4, width=8, blocks=1, aux=AUX,
                                 groups=pal.num_groups), jax.random.key(1))
    cfg = superres.SREvalConfig.of(tfs_per_view=1, size=32, distance=DIST, ratio=0.3,
                                   repeats=1, kmeans="kmeans", method="probe")
    rep = superres.evaluate_superres(None, vol, pal, {2: plain, 4: aux}, [VIEW], cfg)
    (pair,) = rep["pairs"]
    sc = pair["scales"]["2"]["scores"]
    assert sc["sr_a"]["psnr"] == pytest.approx(sc["bicubic_a"]["psnr"], abs=1e-4)
    assert set(pair["scales"]) == {"2", "4"} and "aux_maps" in rep["setup_s"][0]
    assert "band_limited_psnr" in pair["scales"]["4"]["spectrum"]
    assert rep["summary"]["4"]["median_spectrum"]["sr_a_error_above"] >= 0
    # the untrained network with the mask is bicubic times the mask
    sc4 = pair["scales"]["4"]["scores"]
    assert sc4["sr_a"]["psnr"] == pytest.approx(sc4["bicubic_masked_a"]["psnr"], abs=1e-4)
    assert "bicubic_masked_a" not in sc
    t = pair["scales"]["4"]["time_s"]  # timed round-robin with the full DVR
    assert rep["summary"]["4"]["median_ratio"]["sr_over_full_dvr"] == pytest.approx(
        t["sr"] / t["full_dvr"])
