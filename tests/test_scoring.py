"""One view's scores recomputed for every method from a plain implementation.

``evaluate_view`` scores each method's re-render against the exact DVR image. Here the
same view is done again in plain float64 numpy (``tests/reference.py``: per-ray loops
for the exact image, Eq. 2 contributions, group counts, ``np.power`` Eq. 4, Keys'
bicubic kernel, the PSNR formula), from each method's clustering only, and every score
of the report must match. The parts a method chooses are checked on their own
definitions: the foreground rays, the probe and histogram features (each probe TF its
own key), the representatives (the member nearest its cluster's centre), the low-res
grid (the largest within the budget), so that a mistake in the scoring, in the TFs, in
a feature or in a baseline's budget changes a number here.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest
from skimage.metrics import structural_similarity

import pixorjax as pj
from pixorjax import methods as classifiers
from pixorjax.core.camera import generate_rays
from pixorjax.core.tf_families import family_tf, random_tf
from pixorjax.eval import scoring as pipeline
from pixorjax.nets.pixornet import ModelConfig, create_model
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.exact import cached_fn
from pixorjax.renderer.samples import foreground, make_sample_fn
from tests import reference as ref

pytestmark = pytest.mark.xdist_group("scoring")

SIZE = 12
# every method of the main tables, the stronger probe bars and the alpha-only cap
METHODS = (*pipeline.METHODS, "probe16", "probe_histogram", "exact_rgb")
# float32 against float64 (and Eq. 4 by repeated squaring against np.power) moves a
# PSNR of 15-60 dB by far less than this; every planted mistake moves one by more
PSNR_TOL = 0.02
SSIM_TOL = 1e-4


@pytest.fixture(scope="module")
def case():
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    pal = pj.default_palette(vol)
    model = create_model(ModelConfig(groups=pal.num_groups, samples=vol.max_samples(1.0),
                                     widths=(4, 4, 6), opnet_widths=(8,)), jax.random.key(0))
    cfg = pipeline.EvalConfig.of(ratio=0.25, tfs=2, size=SIZE, repeats=1, probe_tfs=3,
                              hist_bins=2, distance=3.0, fit_views=3, fit_size=12,
                              methods=METHODS)
    report = pipeline.evaluate_view(model, vol, pal, cfg)
    return vol, pal, model, cfg, report


@pytest.fixture(scope="module")
def plain(case):
    """The view in plain numpy: each pixel's sample values, the foreground, the test TFs
    (drawn from the seed's first key as the pipeline documents) and their exact images."""
    vol, pal, _, cfg, _ = case
    cam = pj.Camera.orbit(*cfg.cluster.view, cfg.cluster.distance, size=(SIZE, SIZE))
    values = _ray_values(vol, cam)
    edges = np.asarray(pal.edges, np.float64)
    fg = np.array([v.size > 0 and bool(np.any(v >= edges[0])) for v in values])
    k_tfs = jax.random.split(jax.random.key(cfg.cluster.seed), 3)[0]
    tfs = [family_tf(cfg.family, k, pal, alpha_max=cfg.cluster.alpha_max, spread=cfg.spread)
           for k in jax.random.split(k_tfs, cfg.tfs)]
    exact = [_exact(values, tf) for tf in tfs]
    return {"cam": cam, "values": values, "fg": fg, "tfs": tfs, "exact": exact}


@pytest.fixture(scope="module")
def view(case, plain):
    """The library's sampled view (what every method prepares from)."""
    vol, pal, model, cfg, _ = case
    rcfg = RenderConfig(step=cfg.cluster.step)
    samples = cached_fn(make_sample_fn, rcfg)(vol, plain["cam"], pal.edges)
    fgs = foreground(samples, pal.edges, shift=cfg.cluster.align == "first")
    _, keys = classifiers.view_keys(cfg.cluster.seed)
    return classifiers.View(volume=vol, palette=pal, camera=plain["cam"], fg=fgs,
                            render_config=rcfg, settings=cfg.cluster, models={"pixornet": model},
                            keys=keys)


def _ray_values(vol, cam):
    rays = generate_rays(cam, vol.box_min, vol.box_max)
    o, d = np.asarray(rays.origins, np.float64), np.asarray(rays.directions, np.float64)
    data = np.asarray(vol.data)
    return [ref.ray_values(data, vol.box_min, vol.box_max, o[r], d[r], vol.voxel_size,
                           vol.max_samples(1.0)) for r in range(o.shape[0])]


def _classified(v, tf):
    return ref.classify(v, tf.edges, tf.alpha_range, tf.control)


def _exact(values, tf):
    table = np.concatenate([np.zeros((1, 3)), np.asarray(tf.colors, np.float64)])
    out = np.zeros((len(values), 4))
    for r, v in enumerate(values):
        ids, alpha = _classified(v, tf)
        rgb, acc = ref.composite_ray(table[ids], alpha)
        out[r] = [*rgb, acc]
    return out.reshape(SIZE, SIZE, 4)


def _aligned(v, edges):
    """The ray's samples from its first one in a group (the pipeline's "first")."""
    inside = np.flatnonzero(v >= edges[0])
    return v[inside[0]:inside[-1] + 1]


def _counts(plain, pixels, tf):
    m = tf.num_groups
    return np.array([ref.group_counts(_classified(plain["values"][p], tf)[0], m)
                     for p in pixels])


def _algorithm1(plain, pixels, labels, rep_pixels, t):
    """Algorithm 1 in numpy: a member takes its representative's exact RGB and its own
    Eq. 4 alpha; background pixels are 0."""
    tf, exact = plain["tfs"][t], plain["exact"][t].reshape(-1, 4)
    out = np.zeros((SIZE * SIZE, 4))
    out[pixels, :3] = exact[rep_pixels[labels], :3]
    out[pixels, 3] = ref.eq4_alpha(_counts(plain, pixels, tf), tf.alpha_range, tf.control)
    return out.reshape(SIZE, SIZE, 4)


def _lowres(case, plain, k, t):
    vol, _, _, cfg, _ = case
    s = np.sqrt(k / (SIZE * SIZE))
    lw = max(1, min(SIZE, int(np.floor(SIZE * s))))
    lh = max(1, min(SIZE, k // lw))
    low = plain["cam"].replace(width=lw, height=lh)
    tf = plain["tfs"][t]
    table = np.concatenate([np.zeros((1, 3)), np.asarray(tf.colors, np.float64)])
    img = np.zeros((lh * lw, 4))
    for r, v in enumerate(_ray_values(vol, low)):
        ids, alpha = _classified(v, tf)
        rgb, acc = ref.composite_ray(table[ids], alpha)
        img[r] = [*rgb, acc]
    return ref.bicubic(img.reshape(lh, lw, 4), SIZE, SIZE), lw * lh


def _network(case, plain, pixels, t):
    """Every foreground ray's aligned pattern and alphas through the model, recoloured
    by Eq. 2 in numpy."""
    model, tf = case[2], plain["tfs"][t]
    edges = np.asarray(tf.edges, np.float64)
    rays = [_classified(_aligned(plain["values"][p], edges), tf) for p in pixels]
    width = max(ids.size for ids, _ in rays)
    ids = np.zeros((len(rays), width), np.int32)
    alpha = np.zeros((len(rays), width), np.float32)
    for r, (i, a) in enumerate(rays):
        ids[r, :i.size], alpha[r, :a.size] = i, a
    pred = np.asarray(model(ids, alpha), np.float64)
    m = tf.num_groups
    out = np.zeros((SIZE * SIZE, 4))
    out[pixels, :3] = pred[:, :m] @ np.asarray(tf.colors, np.float64)
    out[pixels, 3] = 1.0 - pred[:, m]
    return out.reshape(SIZE, SIZE, 4)


def _check_scores(entry, images, plain, name):
    assert len(entry["psnr"]) == len(images), name
    for t, img in enumerate(images):
        want = ref.psnr(plain["exact"][t], img)
        assert abs(entry["psnr"][t] - want) < PSNR_TOL, (name, t, entry["psnr"][t], want)
        s = structural_similarity(plain["exact"][t], img, data_range=1.0, channel_axis=-1)
        assert abs(entry["ssim"][t] - s) < SSIM_TOL, (name, t)


def test_the_foreground_and_its_rows_are_the_plain_ones(case, plain, view):
    _, pal, _, _, report = case
    pixels = np.asarray(view.fg.index)
    assert np.array_equal(np.sort(pixels), np.flatnonzero(plain["fg"]))
    edges = np.asarray(pal.edges, np.float64)
    for row, p in enumerate(pixels):  # each row holds its own pixel's aligned samples
        v = _aligned(plain["values"][p], edges)
        np.testing.assert_allclose(np.asarray(view.fg.values[row, :v.size]), v, atol=1e-5)
        assert int(view.fg.length[row]) == v.size
    f = int(plain["fg"].sum())
    rays = report["rays"]
    assert rays["total"] == SIZE * SIZE and rays["background"] == SIZE * SIZE - f
    assert rays["rendered"] == max(1, round(case[3].cluster.ratio * f))


def test_probe_and_histogram_features_are_their_definitions(case, plain, view):
    _, pal, _, cfg, _ = case
    pixels = np.asarray(view.fg.index)
    k_probe = jax.random.split(jax.random.key(cfg.cluster.seed), 3)[2]
    probes = [random_tf(k, pal, alpha_max=cfg.cluster.alpha_max)
              for k in jax.random.split(k_probe, cfg.cluster.features.probe_tfs)]
    m = pal.num_groups
    want = []
    for p in pixels:
        row = []
        for tf in probes:
            ids, alpha = _classified(plain["values"][p], tf)
            row += [*ref.contributions_ray(ids, alpha, m), np.prod(1.0 - alpha)]
        want.append(row)
    got = classifiers.get("probe").features(view)
    np.testing.assert_allclose(got, np.asarray(want), atol=2e-5)

    edges = np.asarray(pal.edges, np.float64)
    aligned = [_aligned(plain["values"][p], edges) for p in pixels]
    length, bins = max(v.size for v in aligned), cfg.cluster.features.hist_bins
    want = np.zeros((pixels.size, m * bins))
    for r, v in enumerate(aligned):
        ids = ref.classify(v, pal.edges, np.zeros((m, 2)), np.zeros((m, 2)))[0]
        for i, g in enumerate(ids):
            if g > 0:
                want[r, (g - 1) * bins + (i * bins) // length] += 1
    np.testing.assert_array_equal(classifiers.get("histogram").features(view), want)


def _member_nearest(features, labels, centers):
    """For each cluster, its member nearest the centre (numpy argmin per cluster)."""
    f, c = np.asarray(features, np.float64), np.asarray(centers, np.float64)
    out = []
    for j in range(c.shape[0]):
        members = np.flatnonzero(labels == j)
        out.append(members[np.argmin(((f[members] - c[j]) ** 2).sum(1))])
    return np.asarray(out)


@pytest.mark.parametrize("name", [m for m in METHODS if m not in ("lowres", "opnet",
                                                                    "exact_rgb")])
def test_every_classifier_scores_as_algorithm1_in_numpy(case, plain, view, name):
    report = case[4]
    k = report["rays"]["rendered"]
    prepared = classifiers.get(name).prepare(view, k)
    c = prepared.clustering
    labels, rep = np.asarray(c.labels), np.asarray(c.representative)
    pixels = np.asarray(view.fg.index)
    assert np.array_equal(np.unique(labels), np.arange(rep.size))  # no empty cluster
    assert labels[rep].tolist() == list(range(rep.size))  # each its own cluster's member
    assert rep.size <= k and report["methods"][name]["rays_cast"] == rep.size
    if name == "slic":  # image space: the member pixel nearest the centroid of its pixels
        # segmented: the premultiplied RGB under the initial TF (the seed's second key)
        k_init = jax.random.split(jax.random.key(case[3].cluster.seed), 3)[1]
        init = _exact(plain["values"], random_tf(k_init, view.palette,
                                                 alpha_max=case[3].cluster.alpha_max))
        np.testing.assert_allclose(classifiers.get("slic").features(view), init[..., :3],
                                   atol=5e-5)
        yx = np.stack([pixels // SIZE, pixels % SIZE], 1).astype(np.float64)
        centroids = np.stack([yx[labels == j].mean(0) for j in range(rep.size)])
        np.testing.assert_allclose(np.asarray(c.centers), centroids, atol=1e-4)
        feats = yx
    else:
        feats = classifiers.get(name).ray_features(view)  # what it clustered
    assert np.array_equal(rep, _member_nearest(feats, labels, c.centers)), name
    images = [_algorithm1(plain, pixels, labels, pixels[rep], t)
              for t in range(len(plain["tfs"]))]
    _check_scores(report["methods"][name], images, plain, name)


def test_lowres_gets_the_whole_budget_and_scores_as_bicubic_in_numpy(case, plain):
    report = case[4]
    k = report["rays"]["rendered"]
    images = []
    for t in range(len(plain["tfs"])):
        img, cast = _lowres(case, plain, k, t)
        images.append(img)
    assert report["methods"]["lowres"]["rays_cast"] == cast <= k
    assert cast > k * 0.75  # the largest grid of the image's aspect within the budget
    _check_scores(report["methods"]["lowres"], images, plain, "lowres")


def test_the_network_and_the_alpha_cap_score_as_computed_in_numpy(case, plain, view):
    report = case[4]
    pixels = np.flatnonzero(plain["fg"])
    f = pixels.size
    nets = [_network(case, plain, np.asarray(view.fg.index), t)
            for t in range(len(plain["tfs"]))]
    assert report["methods"]["opnet"]["rays_cast"] == f
    _check_scores(report["methods"]["opnet"], nets, plain, "opnet")
    caps = [_algorithm1(plain, pixels, np.arange(f), pixels, t)
            for t in range(len(plain["tfs"]))]
    assert report["methods"]["exact_rgb"]["rays_cast"] == f
    _check_scores(report["methods"]["exact_rgb"], caps, plain, "exact_rgb")
