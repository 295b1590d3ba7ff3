"""The exact renderer against the independent numpy reference (tests/reference.py)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pixorjax as pj
from pixorjax.cluster import algorithm1 as cluster
from pixorjax.core import dvr as R
from pixorjax.core import space as S
from pixorjax.core import tf as core_tf
from pixorjax.core.camera import Rays, generate_rays, intersect_box
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.exact import make_render_fn
from pixorjax.renderer.samples import (
    foreground,
    make_contributions_fn,
    make_recomposite_fn,
    make_sample_fn,
)
from pixorjax.renderer.skipping import make_space_grid_fn, space_ranges
from tests import reference as ref

jax.config.update("jax_enable_x64", False)


# --------------------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def scene():
    vol = pj.make_scene("tooth", resolution=20, seed=1)
    pal = pj.default_palette(vol)
    return vol, pal


def _tf(pal, seed, alpha_max=0.6):
    return pj.random_tf(jax.random.key(seed), pal, alpha_max=alpha_max)


def _cam(size=24, az=35.0, el=25.0, **kw):
    return pj.Camera.orbit(az, el, 3.2, size=(size, size), **kw)


def _near_edge(values, edges, tol=2e-4):
    """True for rays with a sample within ``tol`` of a group edge (float32 may flip them)."""
    e = np.asarray(edges, np.float64)
    return np.array([np.any(np.abs(v[:, None] - e[None, :]) < tol) if v.size else False
                     for v in values])


def _reference_image(vol, cam, tf, step=1.0):
    rays = generate_rays(cam, vol.box_min, vol.box_max)
    o, d = np.asarray(rays.origins, np.float64), np.asarray(rays.directions, np.float64)
    dt = step * vol.voxel_size
    n_max = vol.max_samples(step)
    out, vals = [], []
    for r in range(o.shape[0]):
        rgba, v = ref.render_ray(np.asarray(vol.data), vol.box_min, vol.box_max, o[r], d[r], dt,
                                 n_max, tf.edges, tf.colors, tf.alpha_range, tf.control,
                                 step=step)
        out.append(rgba)
        vals.append(v)
    return np.asarray(out).reshape(cam.height, cam.width, 4), vals


# --------------------------------------------------------------------------- sampling

@pytest.mark.parametrize("shape", [(2, 2, 2), (5, 6, 7), (9, 4, 3)])
def test_trilinear_matches_numpy(shape):
    rng = np.random.default_rng(0)
    data = rng.random(shape).astype(np.float32)
    nz, ny, nx = shape
    idx = rng.uniform(-1, 1, (500, 3)) + rng.random((500, 3)) * [nx, ny, nz]
    idx[:8] = [[0, 0, 0], [nx - 1, ny - 1, nz - 1], [nx - 1, 0, 0], [0, ny - 1, 0],
               [0, 0, nz - 1], [nx - 1.5, 0.5, 0.25], [-3, -3, -3], [nx + 5, ny + 5, nz + 5]]
    want = ref.trilinear(data, idx)
    got_eager = np.asarray(R.trilinear(jnp.asarray(data), jnp.asarray(idx, jnp.float32)))
    got_jit = np.asarray(jax.jit(R.trilinear)(jnp.asarray(data), jnp.asarray(idx, jnp.float32)))
    for got in (got_eager, got_jit):
        np.testing.assert_allclose(got, want, atol=2e-6)
    # Exact at grid points.
    gi = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1)
    gi = gi.reshape(-1, 3)
    np.testing.assert_allclose(np.asarray(R.trilinear(jnp.asarray(data), jnp.asarray(gi, float))),
                               data[gi[:, 2], gi[:, 1], gi[:, 0]], atol=1e-7)


def test_max_samples_follow_the_scene(scene):
    vol, _ = scene
    for step in (0.5, 1.0, 2.0):
        n = vol.max_samples(step)
        dt = step * vol.voxel_size
        assert n == int(np.floor(vol.diagonal / dt * (1 + 1e-6))) + 1
        # The main diagonal is the longest chord: a ray along it takes n samples.
        o = np.asarray(vol.box_min) - 0.5 * np.asarray(vol.box_max)
        d = np.asarray(vol.box_max) - np.asarray(vol.box_min)
        d = d / np.linalg.norm(d)
        rays = Rays(origins=jnp.asarray([o], jnp.float32), directions=jnp.asarray([d]),
                       t_near=None, t_far=None, hit=None)
        tn, tf_, hit = intersect_box(rays.origins, rays.directions, vol.box_min, vol.box_max)
        rays = rays.replace(t_near=tn, t_far=tf_, hit=hit)
        g = R.ray_geometry(rays, vol.data.shape, vol.box_min, vol.box_max, dt, n)
        assert abs(int(g.n_valid[0]) - n) <= 1
    with pytest.raises(ValueError, match="step"):
        vol.max_samples(0.0)


# --------------------------------------------------------------------------- Eq. 1, 2

def _random_alpha(rng, shape):
    a = rng.random(shape)
    a[rng.random(shape) < 0.15] = 0.0
    a[rng.random(shape) < 0.05] = 1.0
    return a


def test_ray_geometry_counts_a_sample_on_the_exit_face():
    """Samples sit at t_near + i dt for i * dt <= chord: a chord of exactly k steps takes
    k + 1 samples, also when float32 rounding leaves it a hair short (1.8 - 1.2 in float32
    is 2.9999995 steps of 0.2); a miss takes none and n_max caps the count."""
    box_min, box_max, shape = (0.0, 0.0, 0.0), (1.0, 2.0, 4.0), (5, 9, 3)  # (Z, Y, X)
    f32 = lambda *x: jnp.asarray(x, jnp.float32)  # noqa: E731
    rays = Rays(origins=f32(*[[0.5, 0.5, -1.0]] * 5), directions=f32(*[[0.0, 0.0, 1.0]] * 5),
                   t_near=f32(1.0, 1.0, 1.2, 1.0, 1.0), t_far=f32(2.0, 1.999, 1.8, 2.0, 2.0),
                   hit=jnp.asarray([True, True, True, False, True]))
    assert float(rays.t_far[2] - rays.t_near[2]) / 0.2 < 3  # short of 3 steps in float32
    g = R.ray_geometry(rays, shape, box_min, box_max, 0.25, 64)
    np.testing.assert_array_equal(np.asarray(g.n_valid), [5, 4, 3, 0, 5])
    fifth = R.ray_geometry(rays, shape, box_min, box_max, 0.2, 64)
    assert int(fifth.n_valid[2]) == 4  # 3 steps of 0.2: four samples, the last on the exit
    assert int(R.ray_geometry(rays, shape, box_min, box_max, 0.25, 3).n_valid[0]) == 3
    # index space: x, y, z scale by (X - 1, Y - 1, Z - 1) / box size = (2, 4, 1)
    np.testing.assert_allclose(np.asarray(g.start[0]), [1.0, 2.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(g.delta[0]), [0.0, 0.0, 0.25], atol=1e-7)
    assert g.start.dtype == g.delta.dtype == jnp.float32 and g.n_valid.dtype == jnp.int32


@pytest.mark.parametrize("n", [1, 7, 64])
def test_composite_matches_loop(n):
    rng = np.random.default_rng(n)
    alpha = _random_alpha(rng, (4, 5, n))  # [..., n]: a batch of any rank
    rgb = rng.random((4, 5, n, 3))
    got = np.asarray(jax.jit(R.composite)(jnp.asarray(rgb, jnp.float32),
                                          jnp.asarray(alpha, jnp.float32)))
    assert got.shape == (4, 5, 4)
    for i, j in np.ndindex(4, 5):
        c, a = ref.composite_ray(rgb[i, j], alpha[i, j])
        np.testing.assert_allclose(got[i, j, :3], c, atol=1e-5)
        np.testing.assert_allclose(got[i, j, 3], a, atol=1e-5)


@pytest.mark.parametrize("threshold", [1e-3, 1e-2, 0.1])
def test_early_termination_error_is_bounded(threshold):
    rng = np.random.default_rng(3)
    alpha = jnp.asarray(rng.random((200, 80)) * 0.3, jnp.float32)
    rgb = jnp.asarray(rng.random((200, 80, 3)), jnp.float32)
    exact = R.composite(rgb, alpha)
    ert = R.composite(rgb, alpha, early_stop=threshold)
    err = float(jnp.abs(exact - ert).max())
    assert err <= threshold + 1e-6
    assert err > 0  # it does change the result for these dense rays


@pytest.mark.parametrize("threshold", [1e-2, 0.1])
def test_early_termination_drops_every_sample_behind_the_threshold(threshold):
    """The rule itself, by a loop: a sample counts while the transmittance in front of it
    is at least the threshold; the first one below it and all behind add nothing."""
    rng = np.random.default_rng(4)
    alpha = rng.random((60, 50)) * 0.3
    rgb = rng.random((60, 50, 3))
    got = np.asarray(R.composite(jnp.asarray(rgb, jnp.float32), jnp.asarray(alpha, jnp.float32),
                                 early_stop=threshold))
    ids = np.ones((60, 5), np.int32)  # the marcher's unrolled block, one colour
    dense = np.minimum(alpha[:, :5] * 3, 0.9)  # most rays end inside these 5 samples
    one = rng.random(3)
    blk_rgb, blk = (np.asarray(x) for x in R.composite_block(
        jnp.zeros((60, 3)), jnp.ones(60), jnp.asarray(ids), jnp.asarray(dense, jnp.float32),
        jnp.asarray(one[None], jnp.float32), early_stop=threshold))
    for r in range(60):
        c, t = np.zeros(3), 1.0
        for a, col in zip(alpha[r], rgb[r], strict=True):
            if t < threshold:
                break
            c, t = c + t * a * col, t * (1 - a)
        np.testing.assert_allclose(got[r, :3], c, atol=1e-5)
        np.testing.assert_allclose(got[r, 3], 1 - t, atol=1e-5)
        c5, t5 = 0.0, 1.0
        for a in dense[r]:
            if t5 >= threshold:
                c5, t5 = c5 + t5 * a, t5 * (1 - a)
        assert blk[r] == pytest.approx(t5, abs=1e-5)
        np.testing.assert_allclose(blk_rgb[r], c5 * one, atol=1e-5)
    assert (blk < threshold).mean() > 0.2  # rays did end inside the block


def test_transmittance_defaults_and_the_threshold_itself():
    """exclusive_transmittance without early_stop is the plain exclusive product (no ray
    terminated); a transmittance exactly at the threshold still counts (only those below
    it are dropped, the marcher's rule); group_contributions applies its early_stop."""
    rng = np.random.default_rng(11)
    m, stop = 3, 0.1
    alpha = rng.random((20, 30)) * 0.4
    ids = rng.integers(0, m + 1, (20, 30))
    a = 2 * alpha * (ids > 0)
    # halves are exact in float32: T = 1, 1/2, 1/4, 1/8, ...; at early_stop 1/4 the
    # sample whose T is exactly 1/4 counts, the next (1/8) does not
    half = jnp.full((1, 6), 0.5, jnp.float32)

    @jax.jit
    def run(alpha, ids, a):
        block = R.composite_block(jnp.zeros((1, 3)), jnp.ones(1), jnp.ones((1, 6), jnp.int32),
                                  half, jnp.ones((1, 3)), early_stop=0.25)[1]
        return (R.exclusive_transmittance(alpha), R.exclusive_transmittance(half, 0.25), block,
                *R.group_contributions(ids, a, m, early_stop=stop))

    plain, at_half, block, contrib, trans = (np.asarray(x) for x in run(
        jnp.asarray(alpha, jnp.float32), jnp.asarray(ids, jnp.int32), jnp.asarray(a, jnp.float32)))
    want = np.concatenate([np.ones((20, 1)), np.cumprod(1 - alpha, -1)[:, :-1]], -1)
    np.testing.assert_allclose(plain, want, rtol=1e-5)
    np.testing.assert_array_equal(at_half, [[1.0, 0.5, 0.25, 0.0, 0.0, 0.0]])
    assert block[0] == 0.125  # the marcher takes the same three samples
    _, whole = R.composite_block(jnp.zeros((1, 3)), jnp.ones(1), jnp.ones((1, 6), jnp.int32),
                                 half, jnp.ones((1, 3)))  # by default every sample counts
    assert float(whole[0]) == 0.5 ** 6
    # Eq. 2 with early termination: a loop with the same rule
    for r in range(20):
        w, tr = np.zeros(m), 1.0
        for g, x in zip(ids[r], a[r], strict=True):
            if tr < stop:
                break
            if g > 0:
                w[g - 1] += x * tr
            tr *= 1 - x
        np.testing.assert_allclose(contrib[r], w, atol=1e-5)
        assert trans[r] == pytest.approx(tr, abs=1e-5)
    assert (np.prod(1 - a, -1) < 0.5 * stop).mean() > 0.5  # most rays do end early


def test_render_of_a_box_filled_to_its_faces_matches_numpy():
    """Every voxel, the border too, holds a sample: a ray's sample count comes from its
    chord through the box, not from empty space around the object."""
    data = 0.4 + 0.5 * np.random.default_rng(2).random((9, 12, 10)).astype(np.float32)
    vol = pj.volume_from_array(data, name="full", background=0.0,
                               palette_edges=[0.3, 0.6, 1.0])
    tf = _tf(pj.default_palette(vol), 5, alpha_max=0.4)
    for cam in (_cam(14), pj.Camera.orbit(-60.0, -30.0, 3.0, size=(14, 14))):
        want, vals = _reference_image(vol, cam, tf)
        got = np.asarray(pj.render(vol, cam, tf))
        risky = _near_edge(vals, tf.edges).reshape(cam.height, cam.width)
        np.testing.assert_allclose(got[~risky], want[~risky], atol=5e-5)
        assert 0.1 < np.median(want[..., 3][want[..., 3] > 0]) < 0.999  # not saturated


@pytest.mark.parametrize("m", [1, 3, 9])
def test_group_contributions_and_recolor_are_exact(m):
    rng = np.random.default_rng(m)
    n = 40
    ids = rng.integers(0, m + 1, (30, n))
    alpha = _random_alpha(rng, (30, n)) * (ids > 0)
    contrib, trans = jax.jit(R.group_contributions, static_argnums=2)(
        jnp.asarray(ids, jnp.int32), jnp.asarray(alpha, jnp.float32), m)
    for r in range(30):
        np.testing.assert_allclose(np.asarray(contrib[r]),
                                   ref.contributions_ray(ids[r], alpha[r], m), atol=1e-5)
        np.testing.assert_allclose(float(trans[r]), np.prod(1 - alpha[r]), atol=1e-5)
    # [..., n]: a batch of rank 3 gives the same rays' contributions
    c3, t3 = R.group_contributions(jnp.asarray(ids.reshape(5, 6, n), jnp.int32),
                                   jnp.asarray(alpha.reshape(5, 6, n), jnp.float32), m)
    assert c3.shape == (5, 6, m) and t3.shape == (5, 6)
    np.testing.assert_allclose(np.asarray(t3).reshape(-1), np.asarray(trans), atol=1e-6)
    np.testing.assert_allclose(np.asarray(c3).reshape(30, m), np.asarray(contrib), atol=1e-6)
    # Recolouring with any palette equals a full Eq. 1 composite with those colours.
    for seed in range(3):
        colors = np.random.default_rng(seed).random((m, 3))
        table = np.concatenate([np.zeros((1, 3)), colors])
        full = R.composite(jnp.asarray(table[ids], jnp.float32), jnp.asarray(alpha, jnp.float32))
        rec = R.recolor(contrib, jnp.asarray(colors, jnp.float32))
        np.testing.assert_allclose(np.asarray(rec), np.asarray(full[:, :3]), atol=1e-5)
    counts = R.group_counts(jnp.asarray(ids, jnp.int32), m)
    np.testing.assert_array_equal(np.asarray(counts),
                                  np.stack([(ids == g).sum(-1) for g in range(1, m + 1)], -1))


# --------------------------------------------------------------------------- Eq. 4

@pytest.mark.parametrize("n_max", [1, 2, 187, 2048])
def test_fast_pow_matches_float64_power(n_max):
    rng = np.random.default_rng(n_max)
    base = np.concatenate([[0.0, 1.0, 0.5, 1e-7, 1 - 1e-7], rng.random(400)])
    expo = rng.integers(0, n_max + 1, base.shape)
    expo[:5] = [0, n_max, n_max, 1, n_max]
    got = np.asarray(jax.jit(R.fast_pow, static_argnums=2)(
        jnp.asarray(base, jnp.float32), jnp.asarray(expo, jnp.int32), n_max))
    want = np.power(base.astype(np.float32).astype(np.float64), expo)
    assert np.all(np.isfinite(got))
    # Relative error grows like (number of multiplies) * eps; absolute error stays tiny.
    np.testing.assert_allclose(got, want, rtol=4 * np.log2(n_max + 1) * 1.2e-7 * 8, atol=1e-30)
    assert np.abs(got - want).max() < 1e-5


def test_num_bits_is_the_bit_length():
    """The loop length of fast_pow: the bits of n (1 for 0), e.g. 2 for 3 and 3 for 4."""
    assert [R.num_bits(n) for n in range(6)] == [1, 1, 2, 2, 3, 3]
    assert all(R.num_bits(n) == n.bit_length() for n in range(1, 5000))
    assert R.num_bits(2 ** 50) == 51 and R.num_bits(2 ** 53 - 1) == 53  # no float log2


def test_fast_pow_computes_in_float32_whatever_the_base():
    """A float16 base is read as float32 first: its squares are float32 products, not
    rounded to float16 at each squaring (which is about 1% off at exponent 1000)."""
    base = np.array([0.999, 0.9995, 0.99, 0.5, 0.7], np.float16)
    expo = np.array([1000, 2000, 300, 3, 17])
    got = np.asarray(jax.jit(R.fast_pow, static_argnums=2)(
        jnp.asarray(base), jnp.asarray(expo, jnp.int32), 2048))
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, np.power(base.astype(np.float64), expo), rtol=2e-5)


def test_eq4_where_its_values_are_of_order_one():
    """Few samples per group and moderate alphas: transmittances between about 0.01 and 1,
    where a different approximation (a mean alpha per ray, a sum instead of a product, a
    wrong exponent) shows."""
    rng = np.random.default_rng(8)
    m = 9
    counts = rng.integers(0, 5, size=(4, 16, m))  # [..., m]: a batch of any rank
    ga = rng.uniform(0.0, 0.15, size=(4, 16, m))
    got = np.asarray(R.eq4_transmittance(jnp.asarray(counts, jnp.int32),
                                         jnp.asarray(ga, jnp.float32), 64))
    want = np.prod((1.0 - ga.astype(np.float32).astype(np.float64)) ** counts, -1)
    assert 1e-3 < want.min() and 0.05 < np.median(want) < 0.8  # order one, not underflow
    np.testing.assert_allclose(got, want, rtol=2e-6, atol=0)
    assert got.shape == (4, 16)
    swapped = np.prod((1.0 - ga[..., ::-1]) ** counts, -1)  # the wrong group's alpha
    assert np.abs(got - swapped).max() > 1e-2


def test_eq4_is_exact_for_constant_group_alpha_and_finite_gradients():
    rng = np.random.default_rng(7)
    m, n = 9, 2048
    counts = rng.multinomial(n, np.ones(m) / m, size=16)
    ga = rng.random((16, m))
    ga[0] = 0.0
    ga[1] = 1.0
    ga[2, :4] = 1.0
    got = R.eq4_transmittance(jnp.asarray(counts, jnp.int32), jnp.asarray(ga, jnp.float32), n)
    want = np.prod(np.power(1 - ga.astype(np.float32).astype(np.float64), counts), -1)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4, atol=1e-30)
    g = jax.grad(lambda a: R.eq4_transmittance(jnp.asarray(counts, jnp.int32), a, n).sum())(
        jnp.asarray(ga, jnp.float32))
    assert np.all(np.isfinite(np.asarray(g)))


# --------------------------------------------------------------------------- full renders

def test_render_matches_numpy_reference(scene):
    vol, pal = scene
    tf = _tf(pal, 0)
    cam = _cam(20)
    want, vals = _reference_image(vol, cam, tf)
    got = np.asarray(pj.render(vol, cam, tf))
    risky = _near_edge(vals, tf.edges).reshape(cam.height, cam.width)
    assert risky.mean() < 0.1
    np.testing.assert_allclose(got[~risky], want[~risky], atol=5e-5)
    assert (want[..., 3] > 0.05).mean() > 0.1  # the view actually shows the object


def test_render_orthographic_and_inside_camera(scene):
    vol, pal = scene
    tf = _tf(pal, 1)
    for cam in (_cam(16, orthographic=True), pj.Camera.orbit(10, 5, 0.3, size=(16, 16))):
        want, vals = _reference_image(vol, cam, tf)
        got = np.asarray(pj.render(vol, cam, tf))
        risky = _near_edge(vals, tf.edges).reshape(cam.height, cam.width)
        np.testing.assert_allclose(got[~risky], want[~risky], atol=5e-5)


CONFIGS = [
    dict(skip_empty=False),
    dict(brick=2),
    dict(chunk=37),  # does not divide the ray count
    dict(block=5, chunk=100),
    dict(differentiable=True, chunk=128),
    dict(step=0.5),
]


@pytest.mark.parametrize("kw", CONFIGS, ids=[str(c) for c in CONFIGS])
def test_render_configurations_agree(scene, kw):
    vol, pal = scene
    tf = _tf(pal, 2)
    cam = _cam(24)
    base = np.asarray(make_render_fn(RenderConfig(step=kw.get("step", 1.0)))(vol, cam, tf))
    got = np.asarray(make_render_fn(RenderConfig(**kw))(vol, cam, tf))
    diff = np.abs(got - base).max(-1)
    # Identical sampling arithmetic: only float noise, and at most a rare edge flip.
    assert np.mean(diff > 1e-5) <= 0.01
    assert np.quantile(diff, 0.99) < 1e-5


def test_early_stop_error_in_renders(scene):
    vol, pal = scene
    tf = _tf(pal, 3, alpha_max=1.0)
    cam = _cam(24)
    exact = np.asarray(pj.render(vol, cam, tf))
    for thr in (1e-3, 1e-2, 5e-2):
        approx = np.asarray(pj.render(vol, cam, tf, early_stop=thr))
        assert np.abs(approx - exact).max() <= thr + 1e-5


def test_samples_recomposite_and_recolor_equal_render(scene):
    vol, pal = scene
    tf = _tf(pal, 4)
    cam = _cam(24)
    cfg = RenderConfig()
    img = np.asarray(pj.render(vol, cam, tf)).reshape(-1, 4)
    vs = make_sample_fn(cfg)(vol, cam, tf.edges)
    assert vs.values.shape == (cam.num_rays, vol.max_samples(1.0))
    fg = foreground(vs, tf.edges)
    assert 0 < fg.values.shape[0] < cam.num_rays
    # Packing: each row holds the ray's samples from its first to its last group sample.
    vals, e0 = np.asarray(vs.values), float(tf.edges[0])
    for row in (0, fg.values.shape[0] // 2, fg.values.shape[0] - 1):
        ray = vals[int(fg.index[row])]
        hits = np.flatnonzero(ray >= e0)
        seg = ray[hits[0]:hits[-1] + 1]
        assert int(fg.length[row]) == seg.size
        np.testing.assert_array_equal(np.asarray(fg.values[row, :seg.size]), seg)
        assert np.all(np.asarray(fg.values[row, seg.size:]) == R.PAD)
    rec = np.asarray(make_recomposite_fn(cfg)(fg, tf))
    diff = np.abs(rec - img).max(-1)
    assert np.mean(diff > 1e-5) <= 0.01 and np.quantile(diff, 0.99) < 1e-5
    contrib, trans, counts = make_contributions_fn(cfg)(vs.values, tf)
    np.testing.assert_allclose(1 - np.asarray(trans), rec[:, 3], atol=1e-5)
    np.testing.assert_allclose(np.asarray(R.recolor(contrib, tf.colors)), rec[:, :3], atol=1e-5)
    ert = np.asarray(make_recomposite_fn(RenderConfig(early_stop=1e-2))(fg, tf))
    assert np.abs(ert - rec).max() <= 1e-2 + 1e-6
    # Any new palette: recolour from cached contributions == full render with it.
    new = tf.with_colors(jax.random.uniform(jax.random.key(9), tf.colors.shape))
    full = np.asarray(pj.render(vol, cam, new)).reshape(-1, 4)
    d2 = np.abs(np.asarray(R.recolor(contrib, new.colors)) - full[:, :3]).max(-1)
    assert np.mean(d2 > 1e-5) <= 0.01 and np.quantile(d2, 0.99) < 1e-5
    # Counts agree with the pattern.
    pat = np.asarray(vs.pattern(tf))
    np.testing.assert_array_equal(np.asarray(counts),
                                  np.stack([(pat == g).sum(-1) for g in range(1, 10)], -1))


def test_background_rays(scene):
    vol, pal = scene
    tf = _tf(pal, 5)
    cam = _cam(24)
    vs = make_sample_fn(RenderConfig())(vol, cam, tf.edges)
    bg = np.asarray(vs.background(tf))
    hit = np.asarray(vs.hit)
    img = np.asarray(pj.render(vol, cam, tf)).reshape(-1, 4)
    assert bg[~hit].all()  # missing the box -> background
    assert bg.any() and (~bg).any()
    assert (bg & hit).any()  # some rays cross the box through air only
    np.testing.assert_array_equal(img[bg], 0.0)
    values = np.asarray(vs.values)
    assert np.all(values[bg] < float(tf.edges[0]))
    # A camera looking away from the box sees only background.
    away = pj.Camera(eye=jnp.array([0.0, 0.0, 3.0]), forward=jnp.array([0.0, 0.0, 1.0]),
                     right=jnp.array([1.0, 0.0, 0.0]), up=jnp.array([0.0, 1.0, 0.0]),
                     width=8, height=8)
    vs2 = make_sample_fn(RenderConfig())(vol, away, tf.edges)
    assert np.asarray(vs2.background(tf)).all()


def test_empty_space_skipping_is_exact_on_samples(scene):
    vol, pal = scene
    cam = _cam(24)
    a = make_sample_fn(RenderConfig(skip_empty=True))(vol, cam, pal.edges)
    b = make_sample_fn(RenderConfig(skip_empty=False))(vol, cam, pal.edges)
    e0 = float(pal.edges[0])
    # Every sample that is a sample (>= e0) without skipping is kept, bit for bit.
    keep = np.asarray(b.values) >= e0
    np.testing.assert_array_equal(np.asarray(a.values)[keep], np.asarray(b.values)[keep])
    assert np.all(np.asarray(a.values)[~keep] < e0)


# --------------------------------------------------------------------------- gradients

def _fd(f, x, eps):
    x = np.asarray(x, np.float64)
    g = np.zeros_like(x)
    for i in np.ndindex(x.shape):
        xp, xm = x.copy(), x.copy()
        xp[i] += eps
        xm[i] -= eps
        g[i] = (f(xp) - f(xm)) / (2 * eps)
    return g


GRAD_SIZE = 10


@pytest.fixture(scope="module")
def grad_setup(scene):
    """One jitted loss and its gradient, shared by the gradient tests (compiled once)."""
    vol, _ = scene
    cam = _cam(GRAD_SIZE)
    w = jax.random.uniform(jax.random.key(0), (GRAD_SIZE, GRAD_SIZE, 4))

    def loss(t, data):
        img = pj.render(vol.replace(data=data), cam, t, differentiable=True, chunk=64, block=4)
        return jnp.sum(w * img)

    return jax.jit(loss), jax.jit(jax.grad(loss, argnums=(0, 1))), cam


def test_gradients_match_finite_differences(scene, grad_setup):
    vol, pal = scene
    loss, grad, _ = grad_setup
    tf = pj.make_tf(pal, np.tile([0.1, 0.5], (9, 1)), np.tile([0.2, 0.9, 0.4], (9, 1)))
    g_tf, g_data = grad(tf, vol.data)
    for name, eps in (("colors", 1e-2), ("alpha_range", 1e-3), ("control", 1e-3)):
        def f(x, name=name):
            return float(loss(tf.replace(**{name: jnp.asarray(x, jnp.float32)}), vol.data))
        fd = _fd(f, getattr(tf, name), eps)
        got = np.asarray(getattr(g_tf, name))
        assert np.all(np.isfinite(got))
        np.testing.assert_allclose(got, fd, rtol=0.05, atol=2e-2 * np.abs(fd).max() + 1e-4)
    # Volume values: a few voxels with the largest gradient (away from group edges).
    gd = np.asarray(g_data)
    assert np.all(np.isfinite(gd)) and np.abs(gd).max() > 0
    data = np.asarray(vol.data)
    flat_edges = np.asarray(pal.edges)
    checked = 0
    for c in np.argsort(-np.abs(gd).ravel())[:40]:
        z, y, x = np.unravel_index(c, data.shape)
        if np.min(np.abs(data[z, y, x] - flat_edges)) < 0.02:
            continue

        def f(val, z=z, y=y, x=x):
            d = data.copy()
            d[z, y, x] = val
            return float(loss(tf, jnp.asarray(d)))

        fd = (f(data[z, y, x] + 2e-3) - f(data[z, y, x] - 2e-3)) / 4e-3
        np.testing.assert_allclose(gd[z, y, x], fd, rtol=0.1, atol=1e-3 * np.abs(gd).max())
        checked += 1
        if checked == 3:
            break
    assert checked >= 1


@pytest.mark.parametrize("a", [0.0, 1.0])
def test_gradients_finite_at_extreme_opacity(scene, grad_setup, a):
    vol, pal = scene
    _, grad, cam = grad_setup
    tf = pj.make_tf(pal, np.full((9, 2), a), np.tile([0.2, 0.9, 0.4], (9, 1)))
    g_tf, g_data = grad(tf, vol.data)
    for leaf in jax.tree.leaves(g_tf) + [g_data]:
        assert np.all(np.isfinite(np.asarray(leaf)))
    if a == 1.0:  # an opaque first sample: d loss / d colour is the weight at hit pixels
        img = np.asarray(pj.render(vol, cam, tf))
        w = np.asarray(jax.random.uniform(jax.random.key(0), (GRAD_SIZE, GRAD_SIZE, 4)))
        hitw = (w[..., :3] * (img[..., 3:4] > 0.5)).sum((0, 1))
        np.testing.assert_allclose(np.asarray(g_tf.colors).sum(0), hitw, rtol=1e-4)


@pytest.mark.parametrize("r,b", [(1, 1), (100, 3), (1000, 13)])
def test_bucket_positions_is_a_stable_counting_sort(r, b):
    keys = np.random.default_rng(r).integers(0, b, r)
    pos = np.asarray(jax.jit(R.bucket_positions, static_argnums=1)(jnp.asarray(keys), b))
    want = np.empty(r, int)
    want[np.argsort(keys, kind="stable")] = np.arange(r)
    np.testing.assert_array_equal(pos, want)


# --------------------------------------------------------------------------- opacity correction

def _slab_tf(alpha=0.1):
    pal = pj.Palette(edges=jnp.asarray([0.1, 0.5, 1.0]), colors=jnp.asarray([[1.0, 0, 0],
                                                                          [0, 1.0, 0]]))
    return pj.TransferFunction(edges=pal.edges, colors=pal.colors,
                               alpha_range=jnp.full((2, 2), alpha), control=jnp.ones((2, 2)))


@pytest.mark.parametrize("step", [1.0, 0.5, 0.25, 0.125])
def test_a_constant_slab_has_the_closed_form_opacity_at_every_step(step):
    """32 voxels of opacity 0.1: 1 - 0.9^32 = 0.966 whatever the step (without the
    correction: 0.9987 at step 0.5, 0.999998 at 0.25)."""
    n = int(32 / step)
    values = jnp.full((1, n), 0.3, jnp.float32)  # group 1 all along
    _, trans, _ = make_contributions_fn(RenderConfig(step=step))(values, _slab_tf())
    assert float(1 - trans[0]) == pytest.approx(1 - 0.9 ** 32, rel=1e-4)  # float32, 256 steps
    ids, alpha = core_tf.classify(values, _slab_tf(), step)
    np.testing.assert_allclose(np.asarray(alpha), 1 - 0.9 ** step, rtol=1e-6)
    # Eq. 4 with the same counts: the same closed form
    got = cluster.ray_alpha(jnp.asarray([[n, 0]], jnp.int32), _slab_tf(), n, step=step)
    assert float(got[0]) == pytest.approx(1 - 0.9 ** 32, rel=1e-4)


def test_opacity_correction_is_the_identity_at_the_reference_step():
    a = jnp.linspace(0.0, 1.0, 11)
    assert core_tf.opacity_correction(a, 1.0) is a  # no arithmetic: step-1 images unchanged
    half = np.asarray(core_tf.opacity_correction(a, 0.5))
    np.testing.assert_allclose(half, 1 - np.sqrt(1 - np.asarray(a)), atol=1e-6)
    g = jax.grad(lambda x: core_tf.opacity_correction(x, 0.5).sum())(a)
    assert np.all(np.isfinite(np.asarray(g)))  # finite at alpha 1 too


def test_render_at_half_a_voxel_matches_numpy_with_the_correction(scene):
    vol, pal = scene
    tf, cam = _tf(pal, 5), _cam(16)
    want, vals = _reference_image(vol, cam, tf, step=0.5)
    got = np.asarray(pj.render(vol, cam, tf, step=0.5))
    risky = _near_edge(vals, tf.edges).reshape(cam.height, cam.width)
    np.testing.assert_allclose(got[~risky], want[~risky], atol=5e-5)


def test_finer_steps_converge(scene):
    vol, pal = scene
    tf, cam = _tf(pal, 6), _cam(24)
    img = {s: np.asarray(pj.render(vol, cam, tf, step=s)) for s in (1.0, 0.5, 0.25, 0.125)}
    coarse = np.abs(img[1.0] - img[0.5]).mean()
    fine = np.abs(img[0.25] - img[0.125]).mean()
    assert fine < 0.5 * coarse  # a limit, not ever more opaque
    # the image's opacity stays put (without the correction it grows with 1 / step)
    assert abs(img[0.125][..., 3].mean() - img[1.0][..., 3].mean()) < 0.05


def test_recolour_and_eq4_exact_at_half_a_voxel(scene):
    vol, pal = scene
    tf, cam = _tf(pal, 8), _cam(20)
    cfg = RenderConfig(step=0.5)
    vs = make_sample_fn(cfg)(vol, cam, tf.edges)
    contrib, trans, counts = make_contributions_fn(cfg)(vs.values, tf)
    new = tf.with_colors(jax.random.uniform(jax.random.key(3), tf.colors.shape))
    full = np.asarray(pj.render(vol, cam, new, step=0.5)).reshape(-1, 4)
    d = np.abs(np.asarray(R.recolor(contrib, new.colors)) - full[:, :3]).max(-1)
    assert np.mean(d > 1e-5) <= 0.01 and np.quantile(d, 0.99) < 1e-5
    np.testing.assert_allclose(1 - np.asarray(trans), full[:, 3], atol=1e-5)
    # Eq. 4 is exact where each group's opacity is constant: a TF with flat groups
    flat = tf.replace(alpha_range=jnp.repeat(tf.alpha_range[:, :1], 2, axis=1))
    ref_alpha = np.asarray(pj.render(vol, cam, flat, step=0.5)).reshape(-1, 4)[:, 3]
    got = np.asarray(cluster.ray_alpha(counts, flat, vol.max_samples(0.5), step=0.5))
    np.testing.assert_allclose(got, ref_alpha, atol=1e-5)


def test_peak_memory_is_bounded_by_the_chunk(scene):
    """XLA's compiled temp memory: O(rays x a few words) + O(chunk x block), never
    O(rays x n) as a whole-image [R, n] sample array would be."""
    vol, pal = scene
    tf = _tf(pal, 7)
    step = 0.25
    n = vol.max_samples(step)

    def temp_bytes(size, chunk):  # a plain jax.jit function: lowered and compiled as such
        cfg = RenderConfig(chunk=chunk, step=step)
        occ = make_space_grid_fn(cfg)(vol, tf.edges[0])
        exe = make_render_fn(cfg).lower(vol, _cam(size), tf, occ).compile()
        return exe.memory_analysis().temp_size_in_bytes

    assert temp_bytes(64, 128) < temp_bytes(64, 4096)  # the chunk sets the working set
    per_ray = (temp_bytes(128, 128) - temp_bytes(64, 128)) / (128 * 128 - 64 * 64)
    assert per_ray < 0.5 * n * 4  # bytes per extra ray: far below one float per sample


# --------------------------------------------------------------------------- empty space
# Empty-space skipping is exact: the occupancy grid, the probed ray ranges and the render
# with and without skipping, on a volume whose axes all differ (so that a mistake that
# swaps or shifts an axis shows), against brute force in numpy.

THRESHOLD = 0.5
SHAPE = (21, 14, 9)  # Z, Y, X: every axis a different length, none a multiple of 2 or 4


def _blobs():
    """Two small bright blobs off every symmetry plane of a [21, 14, 9] grid, each near
    the low end of one axis and the high end of another (so that reading one axis for
    another lands far from them); the rest empty."""
    z, y, x = np.meshgrid(*(np.arange(n) for n in SHAPE), indexing="ij")
    a = np.exp(-((z - 17.0) ** 2 + (y - 12.0) ** 2 + (x - 1.0) ** 2) / 1.5)
    b = np.exp(-((z - 2.5) ** 2 + (y - 2.0) ** 2 + (x - 7.5) ** 2) / 1.5)
    return np.maximum(a, b).astype(np.float32)


@pytest.fixture(scope="module")
def volume():
    data = _blobs()
    return pj.volume_from_array(data, spacing=(1.0, 1.3, 0.8), name="blobs", background=0.0,
                                palette_edges=[THRESHOLD, 0.75, 1.0])


def _brute_occupancy(data, threshold, brick, dilation):
    """A brick is occupied if any voxel of [b B, (b + 2) B) (clipped: the brick and the
    next, which holds the shared face (b + 1) B) reaches the threshold; then dilated by
    ``dilation`` bricks (a cube)."""
    g = [-(-n // brick) for n in data.shape]
    occ = np.zeros(g, bool)
    for bz in range(g[0]):
        for by in range(g[1]):
            for bx in range(g[2]):
                cell = data[bz * brick:(bz + 2) * brick, by * brick:(by + 2) * brick,
                            bx * brick:(bx + 2) * brick]
                occ[bz, by, bx] = cell.max() >= threshold
    out = np.zeros_like(occ)
    for i in zip(*np.nonzero(occ), strict=True):
        lo = [max(0, c - dilation) for c in i]
        out[lo[0]:i[0] + dilation + 1, lo[1]:i[1] + dilation + 1, lo[2]:i[2] + dilation + 1] = 1
    return out


@pytest.mark.parametrize("brick,dilation", [(1, 1), (2, 1), (2, 2), (4, 1), (3, 0)])
def test_occupancy_is_the_brute_force_grid(brick, dilation):
    data = _blobs()
    got = np.asarray(S.occupancy(jnp.asarray(data), THRESHOLD, brick, dilation))
    want = _brute_occupancy(data, THRESHOLD, brick, dilation)
    assert got.shape == want.shape
    np.testing.assert_array_equal(got, want)
    assert 0 < want.sum() < want.size  # the test has something to find and to skip


def test_occupancy_of_codes_of_negative_values_and_by_default():
    """The grid of a compact volume's integer codes (value = code * scale, a brick of
    zeros holds no sample even at a threshold of one code), of values below zero (an
    empty brick is -inf, not 0), and with the default dilation of one brick."""
    data = _blobs()
    want = _brute_occupancy(data, THRESHOLD, 2, 1)
    np.testing.assert_array_equal(np.asarray(S.occupancy(jnp.asarray(data), THRESHOLD, 2)),
                                  want)
    np.testing.assert_array_equal(  # the same grid shifted down by 1
        np.asarray(S.occupancy(jnp.asarray(data - 1), THRESHOLD - 1, 2, 1)),
        _brute_occupancy(data - 1, THRESHOLD - 1, 2, 1))
    for dtype, top in ((np.uint8, 128), (np.uint16, 4096)):  # scale: a power of 2, exact
        codes = np.round(data * top).astype(dtype)
        for threshold in (THRESHOLD, 1 / top):
            got = S.occupancy(jnp.asarray(codes), threshold, 2, 1, scale=1 / top)
            want = _brute_occupancy(codes / top, threshold, 2, 1)
            np.testing.assert_array_equal(np.asarray(got), want)
            assert 0 < want.sum() < want.size


def _geometry(volume, cam, step):
    rays = generate_rays(cam, volume.box_min, volume.box_max)
    n_max = volume.max_samples(step)
    geom = R.ray_geometry(rays, volume.data.shape, volume.box_min, volume.box_max,
                            step * volume.voxel_size, n_max)
    return geom, n_max


CAMERAS = [(35.0, 25.0), (-120.0, -40.0), (80.0, 10.0), (200.0, 60.0)]


RANGE_CONFIGS = [RenderConfig(space="probe", brick=2, probe=2, step=1.0),
                 RenderConfig(space="probe", brick=1, probe=1, step=0.5),
                 RenderConfig(space="probe", brick=4, probe=1, step=1.0),
                 RenderConfig(space="probe", brick=2, probe=3, step=0.7),
                 RenderConfig(space="leap", brick=2, leap_cap=8, leap_iters=12, step=1.0),
                 RenderConfig(space="leap", brick=1, leap_cap=3, leap_iters=4, step=0.5),
                 RenderConfig(space="leap", brick=4, leap_cap=2, leap_iters=50, step=1.0),
                 RenderConfig(space="leap", brick=2, leap_cap=16, leap_iters=2, step=0.7)]


def _all_samples(volume, geom, n_max):
    return np.asarray(R.collect_samples(functools.partial(R.trilinear, volume.data), geom,
                                        n_max, first=jnp.zeros_like(geom.n_valid),
                                        last=geom.n_valid))


@pytest.mark.parametrize("az,el", CAMERAS)
@pytest.mark.parametrize("cfg", RANGE_CONFIGS, ids=lambda c: f"{c.space}-b{c.brick}-s{c.step}")
def test_every_sample_above_the_threshold_lies_in_its_range(volume, az, el, cfg):
    cam = pj.Camera.orbit(az, el, 2.6, size=(20, 20))
    geom, n_max = _geometry(volume, cam, cfg.step)
    first, last = space_ranges(volume.data, THRESHOLD, geom, n_max, cfg)
    values, first, last = _all_samples(volume, geom, n_max), np.asarray(first), np.asarray(last)
    above = values >= THRESHOLD
    k = np.arange(values.shape[1])[None, :]
    outside = above & ((k < first[:, None]) | (k >= last[:, None]))
    assert not outside.any(), f"{outside.sum()} samples above the threshold skipped"
    assert above.any()
    assert (last - first).sum() < np.asarray(geom.n_valid).sum()  # and it skips some
    assert (first <= last).all() and (last <= np.asarray(geom.n_valid)).all()


def test_the_grids_and_ranges_called_with_their_defaults(volume):
    """Without ``scale`` or ``probe`` (as a user calls them): the grids of the values
    themselves, and probes one brick apart, the spacing the default grid is dilated for."""
    data, raw = volume.data, np.asarray(volume.data)
    _, dilation = S.probe_spacing(2, 1.0, 1)
    occ = S.probe_grid(data, THRESHOLD, 2, 1.0, 1)
    np.testing.assert_array_equal(np.asarray(occ), _brute_occupancy(raw, THRESHOLD, 2, dilation))
    np.testing.assert_array_equal(np.asarray(S.occupancy(data, THRESHOLD, 2)),
                                  _brute_occupancy(raw, THRESHOLD, 2, 1))
    np.testing.assert_array_equal(np.asarray(S.leap_grid(data, THRESHOLD, 2, 4)),
                                  _brute_distance(_brute_occupancy(raw, THRESHOLD, 2, 1), 4))
    geom, n_max = _geometry(volume, pj.Camera.orbit(35.0, 25.0, 2.6, size=(12, 12)), 1.0)
    got = [np.asarray(x) for x in S.probe_ranges(occ, geom, 2, 1.0, n_max)]
    want = [np.asarray(x) for x in S.probe_ranges(occ, geom, 2, 1.0, n_max, probe=1)]
    np.testing.assert_array_equal(got, want)
    assert 0 < (got[1] - got[0]).sum() < np.asarray(geom.n_valid).sum()


def _brute_probe_ranges(occ, geom, brick, stride):
    """probe_ranges by a loop: probe every stride-th sample (index space, float64), first
    = the first hit probe's sample, last = one past the probe after the last hit one,
    capped at n; (0, 0) without a hit. Also, per ray, whether a probe
    after the first (which is geom.start itself) lies within 1e-4 brick of an inner brick
    face (float32 may round it either way)."""
    start, delta = np.asarray(geom.start, np.float64), np.asarray(geom.delta, np.float64)
    n = np.asarray(geom.n_valid)
    first, last, near = np.zeros(n.size, int), np.zeros(n.size, int), np.zeros(n.size, bool)
    top = np.array(occ.shape[::-1]) - 1
    for r in range(n.size):
        hits = []
        for k in range(0, n[r], stride):
            p = (start[r] + k * delta[r]) / brick
            face = np.round(p)  # an inner face of the grid: rounding there moves the cell
            near[r] |= k > 0 and np.any((np.abs(p - face) < 1e-4) & (face >= 1) & (face <= top))
            x, y, z = np.clip(np.floor(p).astype(int), 0, top)
            if occ[z, y, x]:
                hits.append(k)
        if hits:
            first[r], last[r] = hits[0], min(hits[-1] + stride + 1, n[r])
    return first, last, near


def _probe_ranges_as_the_loop(vol, cam, step, probe):
    """probe_ranges of a view (bricks of 2) checked against :func:`_brute_probe_ranges`
    on every ray without a probe at a brick face; returns (first, last, geom, n_max)."""
    geom, n_max = _geometry(vol, cam, step)
    occ = S.probe_grid(vol.data, THRESHOLD, 2, step, probe)
    stride, _ = S.probe_spacing(2, step, probe)
    first, last = (np.asarray(x) for x in S.probe_ranges(occ, geom, 2, step, n_max, probe))
    bf, bl, near = _brute_probe_ranges(np.asarray(occ), geom, 2, stride)
    assert near.mean() < 0.2 and (bl > bf).sum() > 20
    np.testing.assert_array_equal(first[~near], bf[~near])
    np.testing.assert_array_equal(last[~near], bl[~near])
    return first, last, geom, n_max


@pytest.mark.parametrize("stride_probe,step", [(1, 1.0), (2, 1.0), (1, 0.5), (3, 0.7)])
def test_probe_ranges_are_the_loop_over_probes(volume, stride_probe, step):
    """The probes' ranges exactly (not only a cover): a looser first or last fails."""
    for az, el in ((35.0, 25.0), (225.0, -35.0)):
        _probe_ranges_as_the_loop(volume, pj.Camera.orbit(az, el, 2.6, size=(14, 14)), step,
                                  stride_probe)


@pytest.mark.parametrize("stride_probe,step", [(1, 1.0), (2, 1.0), (3, 0.7)])
def test_probe_ranges_reach_the_end_of_the_longest_chord(stride_probe, step):
    """A blob in the far corner, seen along the box diagonal: the central rays' chords
    hold n_max samples, and the probes must go on to their last one."""
    data = np.zeros((16, 16, 16), np.float32)
    data[:3, 13:, 13:] = 1.0  # z low, y and x high: the corner opposite the camera
    vol = pj.volume_from_array(data, name="corner", background=0.0,
                               palette_edges=[THRESHOLD, 0.75, 1.0])
    cam = pj.Camera.orbit(225.0, 35.26439, 4.0, size=(15, 15), orthographic=True,
                          ortho_height=0.6)
    first, last, geom, n_max = _probe_ranges_as_the_loop(vol, cam, step, stride_probe)
    assert np.asarray(geom.n_valid).max() >= n_max - 1
    values = _all_samples(vol, geom, n_max)
    k = np.arange(values.shape[1])[None, :]
    assert not ((values >= THRESHOLD) & ((k < first[:, None]) | (k >= last[:, None]))).any()


def _brute_distance(occ, cap):
    """Chebyshev distance in bricks to the nearest occupied brick, capped: a loop."""
    where = np.argwhere(occ)
    out = np.full(occ.shape, cap, np.int64)
    for i in np.ndindex(occ.shape):
        if len(where):
            out[i] = min(cap, np.abs(where - np.asarray(i)).max(axis=1).min())
    return out


@pytest.mark.parametrize("cap", [1, 2, 5, 255])
def test_chebyshev_distance_is_the_brute_force_one(cap):
    occ = _brute_occupancy(_blobs(), THRESHOLD, 2, 0)
    got = np.asarray(S.chebyshev_distance(jnp.asarray(occ), cap))
    assert got.dtype == np.uint8
    np.testing.assert_array_equal(got, _brute_distance(occ, cap))
    empty = np.asarray(S.chebyshev_distance(jnp.zeros((3, 4, 5), bool), 7))
    assert (empty == 7).all()
    with pytest.raises(ValueError, match="cap"):
        S.chebyshev_distance(jnp.asarray(occ), 256)
    grid = np.asarray(S.leap_grid(jnp.asarray(_blobs()), THRESHOLD, 2, cap))
    np.testing.assert_array_equal(grid, _brute_distance(
        _brute_occupancy(_blobs(), THRESHOLD, 2, 1), cap))


def _first_occupied(volume, geom, n_max, brick, reverse=False):
    """Per ray, the first (or last) sample whose brick is occupied (the grid dilated by
    one brick), from float32 positions as the marcher computes them; n_valid (or -1)
    where none."""
    occ = _brute_occupancy(np.asarray(volume.data), THRESHOLD, brick, 1)
    start, delta, nv = (np.asarray(x) for x in (geom.start, geom.delta, geom.n_valid))
    out = []
    for r in range(nv.size):
        k = np.arange(nv[r], dtype=np.int32)
        p = start[r] + k[:, None].astype(np.float32) * delta[r]
        c = np.clip(np.floor(p / np.float32(brick)).astype(int), 0,
                    np.asarray(occ.shape[::-1]) - 1)
        hit = np.nonzero(occ[c[:, 2], c[:, 1], c[:, 0]])[0]
        out.append((hit[-1] if reverse else hit[0]) if hit.size else (-1 if reverse else nv[r]))
    return np.asarray(out)


@pytest.mark.parametrize("az,el", CAMERAS[:2])
def test_leaps_stop_at_the_first_occupied_brick_and_take_few_steps(volume, az, el):
    """With leaps enough, each end of a range is the first (last) sample in an occupied
    brick: a leap never stops early in an empty brick, nor passes an occupied one. With
    few, a bound between the ray's end and that sample. And a ray through empty space
    gets across in about chord / ((cap - 1) brick) leaps, not one per sample."""
    cam = pj.Camera.orbit(az, el, 2.6, size=(20, 20))
    geom, n_max = _geometry(volume, cam, 1.0)
    grid = S.leap_grid(volume.data, THRESHOLD, 2, 8)
    first, last = (np.asarray(x) for x in S.leap_ranges(grid, geom, 2, 1000))
    want_first = _first_occupied(volume, geom, n_max, 2)
    want_last = _first_occupied(volume, geom, n_max, 2, reverse=True) + 1
    meets = want_first < want_last
    assert meets.any() and (~meets & (np.asarray(geom.n_valid) > 0)).any()
    np.testing.assert_array_equal(first[meets], want_first[meets])
    np.testing.assert_array_equal(last[meets], want_last[meets])
    assert (first[~meets] == 0).all() and (last[~meets] == 0).all()
    f2, l2 = (np.asarray(x) for x in S.leap_ranges(grid, geom, 2, 2))
    assert (f2[meets] <= first[meets]).all() and (l2[meets] >= last[meets]).all()
    assert (f2[meets] < first[meets]).any()  # two leaps are not enough for every ray
    space = pj.volume_from_array(np.zeros((40, 50, 60), np.float32), name="empty",
                                 value_range=(0.0, 1.0))
    geom, _ = _geometry(space, cam, 1.0)
    empty = S.leap_grid(space.data, THRESHOLD, 2, 3)  # every brick at the cap
    nv, m = np.asarray(geom.n_valid), np.abs(np.asarray(geom.delta)).max(axis=1)
    per_leap = np.floor(((3 - 1) * 2 - S.LEAP_EPS) / m) + 1  # samples: (cap - 1) B - eps voxels
    leaps = int(np.ceil(nv / per_leap).max())
    assert leaps >= 8  # long chords: a leap too short or too long shows
    f3, l3 = (np.asarray(x) for x in S.leap_ranges(empty, geom, 2, leaps))
    assert (f3 == 0).all() and (l3 == 0).all()
    for iters, short in ((leaps, False), (leaps - 1, True)):  # one end alone: one leap
        end = np.asarray(S._leap(empty, 2, geom, jnp.zeros_like(geom.n_valid), 1, iters))
        assert (end < nv).any() == short  # fewer leaves the longest chords short of the end


@pytest.mark.parametrize("az,el", CAMERAS)
def test_render_with_and_without_skipping_agree(volume, az, el):
    """Exact skipping: probes, leaps, tiles that pad the image (3 on 20 pixels), single
    rays in small chunks: each image equals the render without skipping."""
    cam = pj.Camera.orbit(az, el, 2.6, size=(20, 20))
    tf = pj.random_tf(jax.random.key(3), pj.default_palette(volume), alpha_max=0.9)
    full = np.asarray(make_render_fn(RenderConfig(skip_empty=False, tile=1))(volume, cam, tf))
    assert full[..., 3].max() > 0.1  # the view shows a blob
    for cfg in (RenderConfig(space="probe", brick=2, probe=2), RenderConfig(),
                RenderConfig(tile=3), RenderConfig(space="leap", tile=1, chunk=64)):
        skip = np.asarray(make_render_fn(cfg)(volume, cam, tf))
        np.testing.assert_allclose(skip, full, atol=1e-6)


def test_collect_samples_defaults_are_the_whole_chord(volume):
    cam = pj.Camera.orbit(35.0, 25.0, 2.6, size=(8, 8))
    geom, n_max = _geometry(volume, cam, 1.0)
    sampler = functools.partial(R.trilinear, volume.data)
    got = np.asarray(R.collect_samples(sampler, geom, n_max, block=5))
    k = np.arange(n_max)
    idx = (np.asarray(geom.start)[:, None, :] + k[None, :, None] *
           np.asarray(geom.delta)[:, None, :])
    want = np.asarray(sampler(jnp.asarray(idx, jnp.float32)))
    inside = k[None, :] < np.asarray(geom.n_valid)[:, None]
    np.testing.assert_allclose(got[inside], want[inside], atol=1e-6)
    assert (got[~inside] == R.PAD).all()


def test_collect_samples_keeps_only_each_rays_range(volume):
    """Given ranges [first, last) that start after sample 0 and end before the chord
    does: the samples inside are the values at their positions, all others PAD."""
    cam = pj.Camera.orbit(35.0, 25.0, 2.6, size=(8, 8))
    geom, n_max = _geometry(volume, cam, 1.0)
    nv = np.asarray(geom.n_valid)
    rng = np.random.default_rng(5)
    first = (rng.random(nv.shape) * 0.5 * nv).astype(np.int32)
    last = first + ((nv - first) * rng.random(nv.shape)).astype(np.int32)
    got = np.asarray(R.collect_samples(functools.partial(R.trilinear, volume.data), geom,
                                       n_max, first=jnp.asarray(first), last=jnp.asarray(last)))
    k = np.arange(n_max)[None, :]
    idx = (np.asarray(geom.start, np.float64)[:, None, :] + k[..., None] *
           np.asarray(geom.delta, np.float64)[:, None, :])
    inside = (k >= first[:, None]) & (k < last[:, None])
    np.testing.assert_allclose(got[inside], ref.trilinear(volume.data, idx)[inside], atol=1e-5)
    assert (got[~inside] == R.PAD).all()
    chord = k < nv[:, None]
    assert (chord & (k < first[:, None])).any() and (chord & (k >= last[:, None])).any()


def test_march_of_given_ranges_with_early_termination(volume):
    """Given ranges [first, last) that cut one sample off each end of every chord, and
    ``early_stop``: each pixel is the Eq. 1 loop (numpy) over just those samples, stopped
    at the first one whose incoming transmittance is below the threshold. The volume's
    geometry with other values, every one of them a sample (so that each cut shows)."""
    cam = pj.Camera.orbit(35.0, 25.0, 2.6, size=(8, 8))
    geom, n_max = _geometry(volume, cam, 1.0)
    data = 0.4 + 0.5 * np.random.default_rng(6).random(SHAPE).astype(np.float32)
    tf = pj.TransferFunction(edges=jnp.asarray([0.3, 0.6, 1.0]), colors=jnp.asarray(
        [[1.0, 0.2, 0.0], [0.1, 0.4, 1.0]]), alpha_range=jnp.asarray([[0.1, 0.3], [0.4, 0.2]]),
        control=jnp.asarray([[0.0, 1.0], [1.0, 0.0]]))
    nv, start, delta = (np.asarray(x) for x in (geom.n_valid, geom.start, geom.delta))
    first, last, stop = np.minimum(1, nv), np.maximum(nv - 1, 0), 0.1
    got = np.asarray(R.march(functools.partial(R.trilinear, jnp.asarray(data)), tf, geom, n_max,
                             R.MarchConfig(early_stop=stop), first=jnp.asarray(first),
                             last=jnp.asarray(last)))
    edges, ar, ctl = (np.asarray(x) for x in (tf.edges, tf.alpha_range, tf.control))
    table = np.concatenate([np.zeros((1, 3)), np.asarray(tf.colors, np.float64)])
    vals = [ref.trilinear(data, start[r] + np.arange(nv[r])[:, None] * delta[r])
            for r in range(nv.size)]

    def loop(lo, hi, stop):
        out = []
        for r, v in enumerate(vals):
            ids, a = ref.classify(v[lo[r]:hi[r]], edges, ar, ctl)
            c, t = np.zeros(3), 1.0
            for g, x in zip(ids, a, strict=True):
                if t < stop:
                    break
                c, t = c + t * x * table[g], t * (1 - x)
            out.append([*c, 1 - t])
        return np.asarray(out)

    want = loop(first, last, stop)
    ok = ~_near_edge(vals, edges)
    np.testing.assert_allclose(got[ok], want[ok], atol=1e-5)
    # each part shows: the early stop, the cut start and the cut end
    for other in (loop(first, last, 0.0), loop(0 * nv, last, stop), loop(first, nv, stop)):
        assert np.abs(other[ok] - want[ok]).max() > 0.02


def test_range_and_grid_contracts(volume):
    """A ray that misses the box gets the range [0, 0); a brick whose largest value
    equals the threshold holds a sample (values >= the first edge are samples)."""
    cam = pj.Camera.orbit(35.0, 25.0, 6.0, size=(20, 20))  # far: the corners miss
    geom, n_max = _geometry(volume, cam, 1.0)
    miss = np.asarray(geom.n_valid) == 0
    assert miss.any()
    for cfg in (RenderConfig(space="probe"), RenderConfig(space="leap")):
        first, last = (np.asarray(x) for x in space_ranges(volume.data, THRESHOLD, geom,
                                                           n_max, cfg))
        assert (first[miss] == 0).all() and (last[miss] == 0).all()
    data = np.zeros((8, 8, 8), np.float32)
    data[5, 2, 6] = 0.5
    occ = np.asarray(S.occupancy(jnp.asarray(data), 0.5, 2, 1))
    assert occ[2, 1, 3] and not occ.all()


def test_march_defaults_and_fast_pow_shapes(volume):
    """march with its defaults: the whole chord, step 1, the while loop, no early stop."""
    cam = pj.Camera.orbit(35.0, 25.0, 2.6, size=(8, 8))
    geom, n_max = _geometry(volume, cam, 1.0)
    tf = pj.random_tf(jax.random.key(3), pj.default_palette(volume), alpha_max=0.9)
    sampler = functools.partial(R.trilinear, volume.data)
    plain = np.asarray(R.march(sampler, tf, geom, n_max))  # step 1, the fast path
    np.testing.assert_array_equal(plain, np.asarray(R.march(
        sampler, tf, geom, n_max, R.MarchConfig(step=1.0, differentiable=False))))
    assert plain[:, 3].max() > 0.1
    # and no early termination: each pixel is the plain Eq. 1 loop (numpy) over every
    # sample of its chord
    nv, start, delta = (np.asarray(x) for x in (geom.n_valid, geom.start, geom.delta))
    edges, ar, ctl = (np.asarray(x) for x in (tf.edges, tf.alpha_range, tf.control))
    table = np.concatenate([np.zeros((1, 3)), np.asarray(tf.colors, np.float64)])
    want, vals = np.zeros((nv.size, 4)), []
    for r in range(nv.size):
        v = ref.trilinear(volume.data, start[r] + np.arange(nv[r])[:, None] * delta[r])
        ids, a = ref.classify(v, edges, ar, ctl)
        rgb, acc = ref.composite_ray(table[ids], a)
        want[r] = [*rgb, acc]
        vals.append(v)
    ok = ~_near_edge(vals, edges)
    np.testing.assert_allclose(plain[ok], want[ok], atol=1e-5)
    # an exponent of lower rank than the base broadcasts to the base's shape
    np.testing.assert_array_equal(np.asarray(R.fast_pow(jnp.array([0.5, 0.2]), 0, 4)),
                                  [1.0, 1.0])


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("side", ["low", "high"])
def test_probes_and_leaps_read_the_edge_brick_just_outside_the_grid(axis, side):
    """A sample position that rounds to just outside the grid (a ray entering on a face)
    reads the edge brick, as the sampler clamps it: one occupied brick at that face and
    a ray along ``axis`` starting 1e-4 voxels outside it must find it at sample 0 (an
    unclamped index would read a brick of another row)."""
    g = (3, 4, 5)  # bricks (z, y, x) of 2 voxels
    top = [2 * n for n in g[::-1]]  # voxels per axis (x, y, z)
    cell = [1, 1, 1]  # (x, y, z) of the ray's brick off its axis
    start = [2.5, 2.5, 2.5]
    cell[axis] = 0 if side == "low" else g[::-1][axis] - 1
    start[axis] = -1e-4 if side == "low" else top[axis] + 1e-4
    delta = [0.0, 0.0, 0.0]
    delta[axis] = 1.0 if side == "low" else -1.0
    occ = np.zeros(g, bool)
    occ[cell[2], cell[1], cell[0]] = True
    geom = R.RayGeometry(start=jnp.asarray([start], jnp.float32),
                         delta=jnp.asarray([delta], jnp.float32),
                         n_valid=jnp.asarray([6], jnp.int32))
    first, last = (np.asarray(x) for x in S._probe(jnp.asarray(occ), 2, geom,
                                                    jnp.zeros(1, jnp.int32), 1, 6))
    assert first[0] == 0 and last[0] <= 2
    dist = S.chebyshev_distance(jnp.asarray(occ), 4)
    assert int(S._leap(dist, 2, geom, jnp.zeros(1, jnp.int32), 1, 10)[0]) == 0


def test_the_distance_grid_is_built_in_a_few_grids_of_memory():
    """The Chebyshev distances of a 1024^3 volume's 512^3 bricks must not cost a grid per
    dilation step: XLA's temporary buffers stay within 6 bytes per brick (an unrolled
    loop of the 7 steps took about 21, 1.9 GiB more at 512^3)."""
    occ = jax.ShapeDtypeStruct((64, 64, 64), jnp.bool_)
    mem = jax.jit(S.chebyshev_distance, static_argnums=1).lower(occ, 8).compile()
    assert mem.memory_analysis().temp_size_in_bytes <= 6 * 64 ** 3
