"""The super-resolution network's training pairs from cached samples and the
background-weighted loss."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pixorjax as pj
from pixorjax.nets import sr as nets_sr
from pixorjax.train import sr
from pixorjax.train.loop import RunOptions
from pixorjax.train.sr_pairs import PairConfig, masked_loss, pair_images, view_pair_images


@pytest.fixture(scope="module")
def scene():
    vol = pj.make_scene("tooth", resolution=20, seed=0)
    return vol, pj.default_palette(vol)


def test_pairs_are_the_exact_renders_of_their_tfs(scene):
    """Each image from the cached samples is the exact DVR of its TF with the colouring's
    colours (the first colouring: the TF's own), up to float rounding."""
    vol, pal = scene
    cam = pj.Camera.orbit(40.0, 15.0, 3.5, size=(18, 16))
    keys = jax.random.split(jax.random.key(3), 2)
    imgs = view_pair_images(vol, pal, cam, keys, PairConfig(colors_per_tf=3))
    assert imgs.shape == (6, 16, 18, 4) and imgs.dtype == np.float32
    render = pj.make_render_fn()
    for t, key in enumerate(keys):
        tf = pj.random_tf(key, pal)
        for c in range(3):
            colors = tf.colors if c == 0 else pj.random_tf(jax.random.fold_in(key, c),
                                                           pal).colors
            want = np.asarray(render(vol, cam, tf.with_colors(colors)))
            assert want[..., 3].max() > 0.2
            np.testing.assert_allclose(imgs[t * 3 + c], want, rtol=0, atol=2e-4)
    assert not np.allclose(imgs[0], imgs[1])  # another colouring, another image
    np.testing.assert_array_equal(imgs[0][..., 3], imgs[1][..., 3])  # the same opacities


def test_training_images_from_cached_samples(scene):
    """SRTrainConfig.colors_per_tf > 1 makes the training images from cached samples:
    views x TFs x colourings of them, the first the exact image of the first view's TF."""
    vol, pal = scene
    cfg = sr.SRTrainConfig(views=2, tfs_per_view=2, colors_per_tf=2, size=16)
    imgs = sr.render_training_images(vol, pal, cfg)
    assert imgs.shape == (8, 16, 16, 4)
    one = sr.render_training_images(vol, pal, sr.SRTrainConfig(
        views=2, tfs_per_view=2, size=16))
    np.testing.assert_allclose(imgs[0], one[0], rtol=0, atol=2e-4)  # same view and TF
    np.testing.assert_allclose(imgs[6], one[3], rtol=0, atol=2e-4)
    np.testing.assert_allclose(
        pair_images(vol, pal, [[10.0, 5.0]], jax.random.key(0), PairConfig(size=16))[0],
        np.asarray(pj.make_render_fn()(vol, pj.Camera.orbit(10.0, 5.0, 3.5, size=(16, 16)),
                                       pj.random_tf(jax.random.split(jax.random.key(0), 1)[0],
                                                    pal))), rtol=0, atol=2e-4)


@pytest.mark.parametrize("kind", ["l1", "l2"])
@pytest.mark.parametrize("weight", [0.0, 0.25, 1.0])
def test_masked_loss_against_numpy(kind, weight):
    rng = np.random.default_rng(1)
    target = rng.uniform(size=(2, 5, 6, 4)).astype(np.float32)
    target[0, :2, :, :] = 0.0  # empty background pixels
    target[1, 4, 5, :] = 0.0
    pred = rng.uniform(size=target.shape).astype(np.float32)
    d = (pred - target).astype(np.float64)
    err = np.abs(d).mean(-1) if kind == "l1" else (d * d).mean(-1)
    w = np.where(target[..., 3] > 0, 1.0, weight)
    want = (w * err).sum() / w.sum()
    got = float(masked_loss(jnp.asarray(pred), jnp.asarray(target), kind, weight))
    assert abs(got - want) <= 1e-6 * want
    if weight == 1.0:
        plain = np.abs(d).mean() if kind == "l1" else (d * d).mean()
        assert abs(got - plain) <= 1e-6 * plain


def test_bad_background_weight():
    with pytest.raises(ValueError, match="background_weight must be in"):
        sr.SRTrainConfig(background_weight=2.0)
    with pytest.raises(ValueError, match="colors_per_tf must be a positive integer"):
        sr.SRTrainConfig(colors_per_tf=0)
    with pytest.raises(ValueError, match="PairConfig.tfs_per_view must be a positive"):
        PairConfig(tfs_per_view=0)
    with pytest.raises(ValueError, match="alpha_max in"):
        PairConfig(alpha_max=1.5)
    assert sr.SRTrainConfig(colors_per_tf=3, size=32).pairs == PairConfig(
        tfs_per_view=2, colors_per_tf=3, size=32)


def test_training_with_a_light_background_weight(scene):
    """The weighted loss trains (a few steps from the same start): its recorded loss is
    the weighted one, which differs from the plain mean on the same crops."""
    vol, pal = scene
    net = nets_sr.SRConfig(scale=2, width=8, blocks=1)
    base = dict(steps=6, batch=2, patch=4, views=1, tfs_per_view=2, size=16, log_every=3)
    images = sr.render_training_images(vol, pal, sr.SRTrainConfig(**base))
    hist = {}
    for w in (1.0, 0.1):
        cfg = sr.SRTrainConfig(**base, background_weight=w)
        _, hist[w] = sr.train_sr(images, net, cfg, options=RunOptions(progress=False))
    assert all(np.isfinite(h["loss"]) for h in hist[0.1])
    assert hist[0.1][0]["loss"] != pytest.approx(hist[1.0][0]["loss"], rel=1e-3)


def test_ssim_in_jax_equals_the_reported_ssim():
    """The SSIM loss is the SSIM the tables report (scikit-image through image.ssim)."""
    from pixorjax.core.image import ssim as reported
    from pixorjax.train.sr_pairs import ssim

    rng = np.random.default_rng(0)
    x = rng.random((20, 24, 4))
    y = np.clip(x + 0.1 * rng.standard_normal(x.shape), 0, 1)
    y[:6, :8] = 0.0  # an empty corner, as DVR images have
    got = float(ssim(jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32)))
    assert got == pytest.approx(reported(x, y), abs=2e-5)
    both = ssim(jnp.asarray(np.stack([x, y]), jnp.float32),
                jnp.asarray(np.stack([y, y]), jnp.float32))
    assert float(both) == pytest.approx((reported(x, y) + 1.0) / 2, abs=2e-5)  # batch mean
    # low contrast, where the constants and the sample covariance's n / (n - 1) count
    lo_x, lo_y = 0.5 + 0.01 * x, 0.5 + 0.01 * y
    assert float(ssim(jnp.asarray(lo_x, jnp.float32), jnp.asarray(lo_y, jnp.float32))) == \
        pytest.approx(reported(lo_x, lo_y), abs=2e-5)


def test_training_tfs_follow_alpha_max(scene):
    """SRTrainConfig.alpha_max reaches the training TFs on both paths (exact DVR and
    cached samples): the images are the exact renders of random_tf(..., alpha_max)."""
    vol, pal = scene
    cfg = sr.SRTrainConfig(views=1, tfs_per_view=1, size=16, alpha_max=0.3)
    k_views, k_tfs = jax.random.split(jax.random.key(cfg.seed), 4)[:2]
    az, el = sr.random_views(k_views, 1)[0]
    cam = pj.Camera.orbit(float(az), float(el), cfg.distance, size=(16, 16))
    tf = pj.random_tf(jax.random.split(k_tfs, 1)[0], pal, alpha_max=0.3)
    want = np.asarray(pj.make_render_fn()(vol, cam, tf))
    for c in (1, 2):
        imgs = sr.render_training_images(
            vol, pal, sr.SRTrainConfig(**{**cfg.__dict__, "colors_per_tf": c}))
        np.testing.assert_allclose(imgs[0], want, rtol=0, atol=2e-4)
    with pytest.raises(ValueError, match="alpha_max"):
        sr.SRTrainConfig(alpha_max=0.0)
