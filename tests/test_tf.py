"""Tests for pixorjax.core.tf: colour-group transfer functions (paper Sec. 3.1, 4.1).

Every expected value comes from an independent plain-numpy (float64) computation or a
closed form, never from pixorjax itself.
"""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pixorjax.core import tf as core_tf
from pixorjax.core.tf import (
    Palette,
    TransferFunction,
    check_tf,
    classify,
    default_palette,
    group_mean_alpha,
    make_tf,
    opacity_bounds,
    validate_edges,
)
from pixorjax.core.tf_families import gaussian_tf, random_tf
from pixorjax.core.volume import volume_from_array
from pixorjax.io import tf_files
from pixorjax.io.tf_files import TF_FORMAT, TF_VERSION, load_paraview_colors, load_tf, save_tf

PAD = -1.0  # padding sentinel of ray patterns: always "no sample"

# Eager JAX compiles every primitive per shape (seconds on a small CPU), so most tests use
# jitted entry points; eager classify is covered explicitly. random_tf stays eager: its
# per-shape primitives are cheaper to compile than a jitted random_tf (threefry), and the
# tests reuse a few (m, K) shapes only.
classify_jit = jax.jit(classify)
group_mean_alpha_jit = jax.jit(group_mean_alpha, static_argnames="mode")


@jax.jit
def group_alphas(tf: TransferFunction):
    """(midrange, mean, (lo, hi) opacity bounds) in one compile."""
    return (group_mean_alpha(tf, "midrange"), group_mean_alpha(tf, "mean"),
            opacity_bounds(tf))


def cls(values, tf: TransferFunction):
    """classify_jit on values padded with PAD to a fixed length (one compile per TF shape)."""
    v = np.asarray(values, np.float32)
    flat = v.reshape(-1)
    n = max(512, -(-flat.size // 512) * 512)
    padded = np.full(n, PAD, np.float32)
    padded[: flat.size] = flat
    ids, alpha = classify_jit(jnp.asarray(padded), tf)
    return (np.asarray(ids)[: flat.size].reshape(v.shape),
            np.asarray(alpha)[: flat.size].reshape(v.shape))


def rtf(seed: int, palette: Palette, k: int = 4, **kw) -> TransferFunction:
    """random_tf(jax.random.key(seed), palette, control_points=k)."""
    return random_tf(jax.random.key(seed), palette, control_points=k, **kw)


# --------------------------------------------------------------------------- helpers

def random_edges(rng: np.random.Generator, m: int, *, lo: float = 0.05, hi: float = 1.0,
                 min_gap: float = 0.02) -> np.ndarray:
    """m + 1 strictly increasing float32-representable edges from lo to hi."""
    gaps = min_gap + rng.random(m)
    gaps = gaps / gaps.sum() * (hi - lo)
    e = np.concatenate([[lo], lo + np.cumsum(gaps)])
    e[-1] = hi
    return e.astype(np.float32)


def random_palette(seed: int, m: int, **kw) -> Palette:
    rng = np.random.default_rng(seed)
    edges = random_edges(rng, m, **kw)
    colors = rng.random((m, 3)).astype(np.float32)
    return Palette(edges=jnp.asarray(edges), colors=jnp.asarray(colors))


def np_tf(tf: TransferFunction):
    """The TF's arrays as float64 numpy (exact copies of the float32 values)."""
    return (np.asarray(tf.edges, np.float64), np.asarray(tf.colors, np.float64),
            np.asarray(tf.alpha_range, np.float64), np.asarray(tf.control, np.float64))


def ref_classify(values, tf: TransferFunction):
    """Independent reference: searchsorted for the group, np.interp for the opacity."""
    edges, _, ar, ctrl = np_tf(tf)
    m, k = ctrl.shape
    v = np.asarray(values, np.float64).reshape(-1)
    idx = np.searchsorted(edges, v, side="right")  # number of edges <= v
    ids = np.where(v < edges[0], 0, np.minimum(idx, m))
    alpha = np.zeros_like(v)
    for i, (val, g) in enumerate(zip(v, ids, strict=True)):
        if g == 0:
            continue
        lo, hi = edges[g - 1], edges[g]
        knots = lo + (hi - lo) * np.linspace(0.0, 1.0, k)
        shape = np.interp(val, knots, ctrl[g - 1])  # clamps above the last knot
        a, b = ar[g - 1]
        alpha[i] = a + (b - a) * shape
    shp = np.shape(values)
    return ids.reshape(shp), alpha.reshape(shp)


def knots_of(tf: TransferFunction) -> np.ndarray:
    """float64 knot positions of every group, [m, K]."""
    edges, _, _, ctrl = np_tf(tf)
    u = np.linspace(0.0, 1.0, ctrl.shape[1])
    return edges[:-1, None] + (edges[1:] - edges[:-1])[:, None] * u[None, :]


def away_from(values: np.ndarray, points: np.ndarray, margin: float) -> np.ndarray:
    """Mask of values farther than ``margin`` from every point."""
    d = np.abs(values[:, None] - np.asarray(points, np.float64).reshape(-1)[None, :])
    return d.min(axis=1) > margin


def sample_values(tf: TransferFunction, rng: np.random.Generator, n: int = 300) -> np.ndarray:
    """float32 values: random ones away from edges, every edge exactly, PAD, 0 and 1."""
    edges = np.asarray(tf.edges, np.float64)
    v = rng.uniform(-0.1, 1.05, 4 * n).astype(np.float32)
    v = v[away_from(v.astype(np.float64), edges, 1e-5)][:n]
    extra = np.concatenate([np.asarray(tf.edges), np.float32([PAD, 0.0, 1.0])])
    return np.concatenate([v, extra]).astype(np.float32)


# --------------------------------------------------------------------------- classify

# K <= RAMP_MAX_CONTROL sums ramps, above it looks its segment up: both forms here
MK = [(m, k) for m in (1, 3, 9) for k in (2, 4, 7)] + [(3, 16), (3, 17), (9, 32)]
CLASSIFY_CASES = [(m, k, True) for m, k in MK] + [(3, 4, False)]


@pytest.mark.parametrize("m, k, jit", CLASSIFY_CASES,
                         ids=[f"m{m}-K{k}-{'jit' if j else 'eager'}" for m, k, j in CLASSIFY_CASES])
def test_classify_matches_numpy_reference(m, k, jit):
    seed = 100 * m + k
    rng = np.random.default_rng(seed)
    tf = rtf(seed, random_palette(seed, m), k)
    values = sample_values(tf, rng)
    ids, alpha = cls(values, tf) if jit else classify(jnp.asarray(values), tf)
    assert ids.dtype == np.int32 and ids.shape == values.shape
    assert alpha.dtype == np.float32 and alpha.shape == values.shape
    ref_ids, ref_alpha = ref_classify(values, tf)
    np.testing.assert_array_equal(np.asarray(ids), ref_ids)
    np.testing.assert_allclose(np.asarray(alpha), ref_alpha, rtol=0, atol=1e-6)


@pytest.mark.parametrize("m", [1, 3, 9])
def test_classify_edges_belong_to_upper_group(m):
    tf = rtf(m, random_palette(m, m), 4)
    edges = np.asarray(tf.edges)
    _, _, ar, ctrl = np_tf(tf)
    ids, alpha = cls(edges, tf)
    # edges[g] (0-based) opens group g + 1 (1-based); the last edge closes group m.
    np.testing.assert_array_equal(np.asarray(ids), list(range(1, m + 1)) + [m])
    start = ar[:, 0] + (ar[:, 1] - ar[:, 0]) * ctrl[:, 0]
    end = ar[-1, 0] + (ar[-1, 1] - ar[-1, 0]) * ctrl[-1, -1]
    np.testing.assert_allclose(np.asarray(alpha), np.append(start, end), rtol=0, atol=1e-6)
    # Just below an edge is still the lower group (or no sample below edges[0]).
    below = np.nextafter(edges, np.float32(-np.inf))
    ids_b, alpha_b = cls(below, tf)
    np.testing.assert_array_equal(np.asarray(ids_b), list(range(0, m)) + [m])
    assert float(alpha_b[0]) == 0.0


@pytest.mark.parametrize("m", [1, 3])
def test_classify_no_sample_and_above_range(m):
    # A palette that stops short of 1: values above edges[-1] stay in group m (clamped).
    pal = random_palette(7 + m, m, lo=0.2, hi=0.8)
    tf = rtf(3, pal, 4)
    _, _, ar, ctrl = np_tf(tf)
    v = np.float32([PAD, -0.5, 0.0, 0.1999, 0.81, 0.95, 1.0, 1.5])
    ids, alpha = cls(v, tf)
    np.testing.assert_array_equal(np.asarray(ids), [0, 0, 0, 0, m, m, m, m])
    end = ar[-1, 0] + (ar[-1, 1] - ar[-1, 0]) * ctrl[-1, -1]
    np.testing.assert_allclose(np.asarray(alpha), [0, 0, 0, 0] + [end] * 4, atol=1e-6)
    # NaN is never >= an edge: group id 0.
    ids_n, _ = cls([np.nan], tf)
    assert int(ids_n[0]) == 0


def test_classify_nan_value_has_zero_alpha():
    tf = rtf(3, random_palette(8, 3), 4)
    _, alpha = cls([np.nan, PAD], tf)
    np.testing.assert_array_equal(alpha, [0.0, 0.0])


@pytest.mark.parametrize("shape", [(3, 4), (2, 3, 5)])
def test_classify_keeps_batch_shape(shape):
    tf = rtf(0, random_palette(0, 3), 4)
    v = np.random.default_rng(1).uniform(-0.2, 1.0, shape).astype(np.float32)
    ids, alpha = classify_jit(jnp.asarray(v), tf)
    assert ids.shape == shape and alpha.shape == shape
    ref_ids, ref_alpha = ref_classify(v, tf)
    np.testing.assert_array_equal(np.asarray(ids), ref_ids)
    np.testing.assert_allclose(np.asarray(alpha), ref_alpha, atol=1e-6)
    assert np.all((np.asarray(alpha) >= 0) & (np.asarray(alpha) <= 1))


def test_make_tf_default_ramp():
    pal = random_palette(5, 4)
    tf = make_tf(pal)
    np.testing.assert_allclose(np.asarray(tf.alpha_range), np.tile([0.05, 0.5], (4, 1)))
    np.testing.assert_allclose(np.asarray(tf.control), np.tile([0.0, 1.0], (4, 1)))
    e = np.asarray(pal.edges, np.float64)
    centres = (0.5 * (e[:-1] + e[1:])).astype(np.float32)
    ids, alpha = cls(centres, tf)
    np.testing.assert_array_equal(np.asarray(ids), [1, 2, 3, 4])
    # Linear ramp from 0.05 to 0.5: 0.275 at the interval centre.
    np.testing.assert_allclose(np.asarray(alpha), 0.275, atol=1e-6)
    tf5 = make_tf(pal, control_points=5)
    assert tf5.control.shape == (4, 5)
    np.testing.assert_allclose(np.asarray(tf5.control[0]), [0, 0.25, 0.5, 0.75, 1.0])


def test_palette_and_tf_accessors():
    pal = random_palette(2, 3)
    tf = make_tf(pal)
    assert pal.num_groups == 3 and tf.num_groups == 3
    np.testing.assert_array_equal(np.asarray(tf.palette.edges), np.asarray(pal.edges))
    np.testing.assert_array_equal(np.asarray(tf.palette.colors), np.asarray(pal.colors))
    new = tf.with_colors(np.zeros((3, 3)))
    assert new.colors.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(new.colors), 0.0)
    np.testing.assert_array_equal(np.asarray(new.control), np.asarray(tf.control))


# --------------------------------------------------------------------------- random_tf

@pytest.mark.parametrize("m, k", MK)
def test_random_tf_shapes_ranges_and_determinism(m, k):
    pal = random_palette(m, m)
    alpha_max = 0.6
    tf = rtf(11, pal, k, alpha_max=alpha_max)
    assert tf.edges.shape == (m + 1,) and tf.colors.shape == (m, 3)
    assert tf.alpha_range.shape == (m, 2) and tf.control.shape == (m, k)
    for arr in (tf.edges, tf.colors, tf.alpha_range, tf.control):
        assert arr.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(tf.edges), np.asarray(pal.edges))
    _, colors, ar, ctrl = np_tf(tf)
    assert np.all((colors >= 0) & (colors <= 1))
    assert np.all((ar >= 0) & (ar <= alpha_max))
    assert np.all(ar[:, 0] <= ar[:, 1])
    assert np.all((ctrl >= 0) & (ctrl <= 1))
    check_tf(tf)  # a valid TF

    same = rtf(11, pal, k, alpha_max=alpha_max)
    for name in ("edges", "colors", "alpha_range", "control"):
        np.testing.assert_array_equal(np.asarray(getattr(tf, name)),
                                      np.asarray(getattr(same, name)))
    other = rtf(12, pal, k, alpha_max=alpha_max)
    for name in ("colors", "alpha_range", "control"):
        assert not np.array_equal(np.asarray(getattr(tf, name)),
                                  np.asarray(getattr(other, name))), name


def test_random_tf_same_key_value_not_object():
    pal = random_palette(4, 3)
    a = random_tf(jax.random.key(5), pal, control_points=4)
    b = random_tf(jax.random.key(5), pal.replace(colors=jnp.ones((3, 3))), control_points=4)
    for name in ("edges", "colors", "alpha_range", "control"):
        # The palette's colours are replaced, so they do not influence the draw.
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)))
    assert a.control.shape == (3, 4) and a.alpha_range.shape == (3, 2)


def test_random_tf_alpha_max_is_respected_over_many_keys():
    pal = random_palette(0, 9)
    tfs = [rtf(s, pal, 4, alpha_max=0.3) for s in range(16)]
    ar = np.stack([np.asarray(t.alpha_range) for t in tfs])
    assert ar.max() <= 0.3 and ar.min() >= 0.0
    assert ar.max() > 0.2  # the range is actually used


@pytest.mark.parametrize("kwargs, match", [
    ({"control_points": 1}, "control_points"),
    ({"control_points": 0}, "control_points"),
    ({"alpha_max": 0.0}, "alpha_max"),
    ({"alpha_max": -0.5}, "alpha_max"),
    ({"alpha_max": 1.5}, "alpha_max"),
    ({"alpha_max": float("nan")}, "alpha_max"),
    ({"spread": -0.1}, "spread"),
    ({"spread": 1.5}, "spread"),
    ({"spread": float("nan")}, "spread"),
])
def test_random_tf_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        random_tf(jax.random.key(0), random_palette(0, 3), **kwargs)


@pytest.mark.parametrize("spread", [0.0, 0.3, 1.0])
def test_random_tf_spread_shrinks_ranges_about_their_midpoints(spread):
    pal = random_palette(2, 5)
    full = rtf(3, pal, 4)
    tf = rtf(3, pal, 4, spread=spread)
    _, c0, ar0, k0 = np_tf(full)
    _, c1, ar1, k1 = np_tf(tf)
    np.testing.assert_array_equal(c0, c1)
    np.testing.assert_array_equal(k0, k1)
    np.testing.assert_allclose(ar1.mean(-1), ar0.mean(-1), atol=1e-6)
    np.testing.assert_allclose(ar1[:, 1] - ar1[:, 0], spread * (ar0[:, 1] - ar0[:, 0]),
                               atol=1e-6)
    if spread == 0:  # constant opacity inside every group, whatever the value
        lo, hi = np.asarray(pal.edges[:-1]), np.asarray(pal.edges[1:])
        x = lo[:, None] + (hi - lo)[:, None] * np.linspace(0.01, 0.99, 7)
        _, a = core_tf.classify(jnp.asarray(x, jnp.float32), tf)
        np.testing.assert_allclose(np.asarray(a), np.repeat(ar1[:, :1], 7, axis=1), atol=1e-6)


# --------------------------------------------------------------------------- group alpha

def dense_group_opacity(tf: TransferFunction, g: int, n: int = 6001):
    """float64 (x, opacity) on a dense grid of group g (0-based) that contains every knot."""
    edges, _, ar, ctrl = np_tf(tf)
    lo, hi = edges[g], edges[g + 1]
    x = np.linspace(lo, hi, n)  # (n - 1) is a multiple of K - 1 for K in {2, 4, 7}
    knots = lo + (hi - lo) * np.linspace(0.0, 1.0, ctrl.shape[1])
    a, b = ar[g]
    return x, a + (b - a) * np.interp(x, knots, ctrl[g])


def swapped_ranges(tf: TransferFunction) -> TransferFunction:
    """The same TF with a > b in every group (a decreasing mapping)."""
    return tf.replace(alpha_range=tf.alpha_range[:, ::-1])


@pytest.mark.parametrize("swap", [False, True], ids=["a<=b", "a>b"])
@pytest.mark.parametrize("m, k", [(1, 2), (3, 4), (9, 7)])
def test_group_mean_alpha_against_dense_numpy(m, k, swap):
    tf = rtf(m * 10 + k, random_palette(m + k, m), k)
    if swap:
        tf = swapped_ranges(tf)
    mid, mean, (lo_b, hi_b) = jax.tree.map(np.asarray, group_alphas(tf))
    assert mid.shape == mean.shape == lo_b.shape == hi_b.shape == (m,)
    for g in range(m):
        x, op = dense_group_opacity(tf, g)
        np.testing.assert_allclose(mid[g], 0.5 * (op.min() + op.max()), atol=1e-4)
        np.testing.assert_allclose(lo_b[g], op.min(), atol=1e-4)
        np.testing.assert_allclose(hi_b[g], op.max(), atol=1e-4)
        avg = np.trapezoid(op, x) / (x[-1] - x[0])
        np.testing.assert_allclose(mean[g], avg, atol=1e-4)


def test_group_mean_alpha_closed_forms():
    pal = random_palette(1, 2)
    # Group 1: constant shape 1 -> alpha b everywhere. Group 2: a tent 0 -> 1 -> 0.
    tf = make_tf(pal, alpha_range=[[0.1, 0.7], [0.2, 0.6]],
                 control=[[1.0, 1.0, 1.0], [0.0, 1.0, 0.0]])
    np.testing.assert_allclose(np.asarray(group_mean_alpha_jit(tf, "midrange")), [0.7, 0.4],
                               atol=1e-6)
    # Mean of the tent is 1/2: a + (b - a) / 2 = 0.4.
    np.testing.assert_allclose(np.asarray(group_mean_alpha_jit(tf, "mean")), [0.7, 0.4],
                               atol=1e-6)
    tf2 = make_tf(pal, alpha_range=[[0.0, 1.0], [0.0, 1.0]],
                  control=[[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    # Shape 0,0,1 over two equal segments: mean 1/4; midrange 1/2.
    np.testing.assert_allclose(np.asarray(group_mean_alpha_jit(tf2, "mean")), [0.25, 0.25],
                               atol=1e-6)
    np.testing.assert_allclose(np.asarray(group_mean_alpha_jit(tf2, "midrange")), [0.5, 0.5],
                               atol=1e-6)
    # "midrange" is the default mode.
    np.testing.assert_array_equal(np.asarray(group_mean_alpha_jit(tf2)),
                                  np.asarray(group_mean_alpha_jit(tf2, "midrange")))


@pytest.mark.parametrize("mode", ["max", "", "MEAN", None])
def test_group_mean_alpha_bad_mode(mode):
    tf = make_tf(random_palette(0, 2))
    with pytest.raises(ValueError, match="mode"):
        group_mean_alpha(tf, mode)


# --------------------------------------------------------------------------- gaussian_tf

def gaussian_sum(v, centers, widths, peaks, *, clip: bool = True):
    v = np.asarray(v, np.float64)[..., None]
    c, w, p = (np.asarray(x, np.float64) for x in (centers, widths, peaks))
    s = (p * np.exp(-0.5 * ((v - c) / w) ** 2)).sum(-1)
    return np.clip(s, 0.0, 1.0) if clip else s


GAUSS_CASES = [
    ([0.5], [0.1], [0.8]),
    ([0.3, 0.7], [0.05, 0.12], [0.6, 0.9]),
    ([0.45, 0.55], [0.08, 0.08], [0.9, 0.9]),  # overlapping: clipped to 1 near 0.5
]


@pytest.mark.parametrize("m, k", [(1, 4), (3, 16), (9, 4)])
def test_gaussian_tf_at_knots(m, k):
    pal = random_palette(40 + m, m, lo=0.1)
    for centers, widths, peaks in GAUSS_CASES:
        tf = gaussian_tf(pal, centers, widths, peaks, control_points=k)
        check_tf(tf)
        assert tf.control.shape == (m, k)
        knots = knots_of(tf).reshape(-1)
        kv = knots.astype(np.float32)
        _, alpha = cls(kv, tf)
        expect = gaussian_sum(kv, centers, widths, peaks)
        np.testing.assert_allclose(np.asarray(alpha), expect, rtol=0, atol=1e-5)
        # The per-group range is the min / max over the knots.
        per_group = gaussian_sum(knots_of(tf), centers, widths, peaks)
        np.testing.assert_allclose(np.asarray(tf.alpha_range[:, 0]), per_group.min(-1),
                                   atol=1e-6)
        np.testing.assert_allclose(np.asarray(tf.alpha_range[:, 1]), per_group.max(-1),
                                   atol=1e-6)
    # The overlapping case really exercises the clip at 1.
    assert gaussian_sum([0.5], *GAUSS_CASES[2], clip=False)[0] > 1.0


@pytest.mark.parametrize("m, k", [(1, 4), (3, 16)])
def test_gaussian_tf_between_knots(m, k):
    centers, widths, peaks = [0.3, 0.7], [0.05, 0.12], [0.6, 0.35]  # sum stays below 1
    pal = random_palette(50 + m, m, lo=0.1)
    tf = gaussian_tf(pal, centers, widths, peaks, control_points=k)
    knots = knots_of(tf)  # [m, K]
    # Points at fractions 1/4, 1/2, 3/4 of every knot segment.
    fr = np.array([0.25, 0.5, 0.75])
    left, right = knots[:, :-1, None], knots[:, 1:, None]
    v = (left + (right - left) * fr).reshape(-1).astype(np.float32)
    _, alpha = cls(v, tf)
    alpha = np.asarray(alpha, np.float64)
    # Exactly the linear interpolation of the Gaussian sampled at the knots ...
    gl = gaussian_sum(left, centers, widths, peaks)
    gr = gaussian_sum(right, centers, widths, peaks)
    lin = (gl + (gr - gl) * fr).reshape(-1)
    np.testing.assert_allclose(alpha, lin, rtol=0, atol=1e-5)
    # ... hence close to the Gaussian itself: |f - lin| <= h^2 / 8 * max|f''|.
    h = (knots[:, 1] - knots[:, 0]).max()
    f2 = sum(p / w**2 for w, p in zip(widths, peaks, strict=True))
    true = gaussian_sum(v, centers, widths, peaks)
    assert np.max(np.abs(alpha - true)) <= h * h / 8 * f2 + 1e-5


def test_gaussian_tf_flat_group_and_bad_arguments():
    # A Gaussian far from a group makes it (numerically) flat: control 0, a == b.
    pal = Palette(edges=jnp.asarray([0.0, 0.1, 1.0], jnp.float32),
                  colors=jnp.zeros((2, 3), jnp.float32))
    tf = gaussian_tf(pal, [0.9], [0.01], [0.5], control_points=5)
    np.testing.assert_array_equal(np.asarray(tf.control[0]), 0.0)
    np.testing.assert_allclose(np.asarray(tf.alpha_range[0]), [0.0, 0.0], atol=1e-12)
    for args in (([0.5, 0.6], [0.1], [0.5]),     # unequal lengths
                 ([0.5], [0.0], [0.5]),           # zero width
                 ([0.5], [-0.1], [0.5])):         # negative width
        with pytest.raises(ValueError, match="widths"):
            gaussian_tf(pal, *args)


# --------------------------------------------------------------------------- default_palette

def foreground_volume(seed: int, background: float, **kw):
    rng = np.random.default_rng(seed)
    data = rng.random((12, 14, 16))
    data[:, :, :5] = 0.0  # a block of air (exactly 0 after normalization)
    return volume_from_array(data, background=background, name=f"vol{seed}", **kw)


def test_default_palette_uses_suggested_edges():
    edges = (0.1, 0.25, 0.5, 0.9)
    vol = foreground_volume(0, 0.1, palette_edges=edges)
    pal = default_palette(vol)
    assert pal.num_groups == 3 and pal.colors.shape == (3, 3)
    np.testing.assert_array_equal(np.asarray(pal.edges), np.float32(edges))
    assert pal.edges.dtype == jnp.float32 and pal.colors.dtype == jnp.float32
    c = np.asarray(pal.colors)
    assert np.all((c >= 0) & (c <= 1))
    assert len({tuple(row) for row in c.round(6)}) == 3  # distinct colours
    # groups equal to the suggestion's count keeps it.
    np.testing.assert_array_equal(np.asarray(default_palette(vol, groups=3).edges),
                                  np.float32(edges))


@pytest.mark.parametrize("background", [0.05, 0.3])
@pytest.mark.parametrize("m", [1, 3, 9])
def test_default_palette_quantiles(m, background):
    vol = foreground_volume(m, background)
    pal = default_palette(vol, groups=m)
    e = np.asarray(pal.edges, np.float64)
    assert e.shape == (m + 1,)
    assert np.all(np.diff(e) > 0)
    assert e[0] == np.float32(background) and e[-1] == 1.0
    data = np.asarray(vol.data, np.float64)
    fg = data[data >= np.float32(background)]
    counts = np.bincount(np.clip(np.searchsorted(e, fg, side="right"), 1, m) - 1,
                         minlength=m)
    assert counts.sum() == fg.size
    np.testing.assert_allclose(counts / fg.size, 1.0 / m, atol=0.01)


def test_default_palette_groups_override_and_default_count():
    vol = foreground_volume(3, 0.05, palette_edges=(0.05, 0.5, 1.0))
    pal = default_palette(vol, groups=4)  # differs from the suggestion's 2 groups
    assert pal.num_groups == 4
    assert float(pal.edges[0]) == np.float32(0.05)
    plain = foreground_volume(3, 0.05)
    assert default_palette(plain).num_groups == 9  # no suggestion: 9 groups (paper)
    with pytest.raises(ValueError, match="groups"):
        default_palette(plain, groups=0)


def test_default_palette_rejects_bad_suggestion():
    vol = foreground_volume(4, 0.1, palette_edges=(0.1, 0.6, 0.4, 1.0))
    with pytest.raises(ValueError, match=r"vol4.*increasing"):
        default_palette(vol)


def test_default_palette_ties_stay_increasing():
    # Mostly one value: quantiles tie, yet every edge must stay strictly increasing.
    data = np.zeros((6, 6, 6))
    data[3:] = 0.5
    data[0, 0, 0] = 1.0
    vol = volume_from_array(data, background=0.25)
    pal = default_palette(vol, groups=5)
    e = np.asarray(pal.edges, np.float64)
    assert np.all(np.diff(e) > 0) and e[0] == np.float32(0.25) and e[-1] <= 1.0
    validate_edges(e)


# --------------------------------------------------------------------------- validation

@pytest.mark.parametrize("edges, match", [
    ([0.0, 0.5, 0.5, 1.0], "strictly increasing"),
    ([0.0, 0.7, 0.4, 1.0], "strictly increasing"),
    ([1.0, 0.0], "strictly increasing"),
    ([-0.1, 0.5, 1.0], r"\[0, 1\]"),
    ([0.0, 0.5, 1.2], r"\[0, 1\]"),
    ([0.0, float("nan"), 1.0], "finite"),
    ([0.0, float("inf")], "finite"),
    ([0.5], "at least 2"),
    ([], "at least 2"),
    ([[0.0, 0.5], [0.6, 1.0]], "1-D"),
])
def test_validate_edges_errors(edges, match):
    with pytest.raises(ValueError, match=match) as err:
        validate_edges(edges, what="my edges")
    assert "my edges" in str(err.value)


def test_validate_edges_accepts_and_returns_float64():
    e = validate_edges([0.0, 0.25, 1.0])
    assert e.dtype == np.float64
    np.testing.assert_array_equal(e, [0.0, 0.25, 1.0])


def good_fields(m: int = 3, k: int = 4) -> dict:
    rng = np.random.default_rng(0)
    return {
        "edges": np.linspace(0.1, 1.0, m + 1),
        "colors": rng.random((m, 3)),
        "alpha_range": np.sort(rng.random((m, 2)), -1),
        "control": rng.random((m, k)),
    }


def tf_of(fields: dict) -> TransferFunction:
    return TransferFunction(**{k: jnp.asarray(np.asarray(v), jnp.float32)
                               for k, v in fields.items()})


BAD_TF_CASES = [
    ("edges", np.array([0.1, 0.5, 0.5, 1.0]), "strictly increasing"),
    ("edges", np.array([0.1, 0.4, 0.7, 1.3]), r"\[0, 1\]"),
    ("edges", np.array([0.1, np.nan, 0.7, 1.0]), "finite"),
    ("edges", np.linspace(0.1, 1.0, 5), "3 colours need 4 edges"),
    ("colors", np.full((3, 4), 0.5), r"colors must have shape \[m, 3\]"),
    ("colors", np.full((3,), 0.5), r"colors must have shape \[m, 3\]"),
    ("colors", np.full((3, 3), 1.5), "colors must be finite and within"),
    ("colors", np.full((3, 3), -0.01), "colors must be finite and within"),
    ("colors", np.full((3, 3), np.nan), "colors must be finite and within"),
    ("alpha_range", np.full((3, 3), 0.5), r"alpha_range must have shape \[3, 2\]"),
    ("alpha_range", np.full((2, 2), 0.5), r"alpha_range must have shape \[3, 2\]"),
    ("alpha_range", np.array([[0.1, 0.2], [0.3, 1.01], [0, 1]]), "alpha_range must be"),
    ("control", np.full((3, 1), 0.5), r"control must have shape \[3, K>=2\]"),
    ("control", np.full((4, 4), 0.5), r"control must have shape \[3, K>=2\]"),
    ("control", np.full((3,), 0.5), r"control must have shape \[3, K>=2\]"),
    ("control", np.full((3, 4), -0.2), "control must be finite and within"),
    ("control", np.full((3, 4), np.inf), "control must be finite and within"),
]


@pytest.mark.parametrize("field, value, match", BAD_TF_CASES)
def test_check_tf_errors(field, value, match):
    fields = good_fields()
    check_tf(tf_of(fields))  # the unmodified TF is valid
    fields[field] = value
    with pytest.raises(ValueError, match=match) as err:
        check_tf(tf_of(fields), what="TF under test")
    assert "TF under test" in str(err.value)


def test_make_tf_errors():
    pal = random_palette(0, 3)
    with pytest.raises(ValueError, match="alpha_range"):
        make_tf(pal, alpha_range=np.full((3, 2), 1.2))
    with pytest.raises(ValueError, match="alpha_range"):
        make_tf(pal, alpha_range=np.full((2, 2), 0.5))
    with pytest.raises(ValueError, match="control"):
        make_tf(pal, control=np.full((3, 4), -1.0))
    with pytest.raises(ValueError, match="control"):
        make_tf(pal, control_points=1)
    bad_colors = Palette(edges=pal.edges, colors=jnp.full((3, 3), 2.0))
    with pytest.raises(ValueError, match="colors"):
        make_tf(bad_colors)
    bad_edges = Palette(edges=jnp.asarray([0.0, 0.5, 0.3, 1.0]), colors=pal.colors)
    with pytest.raises(ValueError, match="strictly increasing"):
        make_tf(bad_edges)


# --------------------------------------------------------------------------- JSON I/O

def assert_tf_equal(a: TransferFunction, b: TransferFunction):
    for name in ("edges", "colors", "alpha_range", "control"):
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        assert x.dtype == y.dtype == np.float32, name
        np.testing.assert_array_equal(x, y, err_msg=name)


@pytest.mark.parametrize("k", [2, 7])
@pytest.mark.parametrize("m", [1, 9])
def test_save_load_round_trip_exact(tmp_path, m, k):
    tf = rtf(m + k, random_palette(m, m), k)
    path = tmp_path / "tf.json"
    out = save_tf(tf, path)
    assert out == path
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tf.json"]  # no leftover .tmp
    doc = json.loads(path.read_text())
    assert doc["format"] == TF_FORMAT == "pixorjax-tf"
    assert doc["version"] == TF_VERSION
    assert np.asarray(doc["control"]).shape == (m, k)
    back = load_tf(path)
    assert_tf_equal(tf, back)
    # Saving again over an existing file works and still leaves no temp file.
    save_tf(back, str(path))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tf.json"]
    assert_tf_equal(tf, load_tf(str(path)))


def test_load_tf_missing_file(tmp_path):
    path = tmp_path / "nope.json"
    with pytest.raises(FileNotFoundError, match="nope.json"):
        load_tf(path)
    with pytest.raises(FileNotFoundError, match="sub"):
        load_tf(tmp_path / "sub")  # nothing there
    (tmp_path / "sub").mkdir()
    with pytest.raises(ValueError, match="sub: is a directory"):
        load_tf(tmp_path / "sub")


def _valid_doc() -> dict:
    """A valid TF document written by hand (no JAX at import time)."""
    f = good_fields(3, 4)
    return {"format": "pixorjax-tf", "version": 1, **{k: v.tolist() for k, v in f.items()}}


def test_valid_doc_loads_and_matches_tf_to_dict(tmp_path):
    doc = _valid_doc()
    path = tmp_path / "ok.json"
    path.write_text(json.dumps(doc))
    tf = load_tf(path)
    for k in ("edges", "colors", "alpha_range", "control"):
        np.testing.assert_array_equal(np.asarray(getattr(tf, k)), np.float32(doc[k]))
    again = tf_files.tf_to_dict(tf)
    assert again["format"] == doc["format"] and again["version"] == doc["version"]
    assert set(again) == set(doc) | {"reference_step"}  # older files have none: 1 voxel
    assert again["reference_step"] == core_tf.REFERENCE_STEP == 1.0
    path.write_text(json.dumps(again))
    np.testing.assert_array_equal(np.asarray(load_tf(path).control), np.asarray(tf.control))
    path.write_text(json.dumps({**again, "reference_step": 0.5}))
    with pytest.raises(ValueError, match="reference step"):
        load_tf(path)


def _bad_docs():
    def edit(**changes):
        d = _valid_doc()
        for k, v in changes.items():
            if v is _DROP:
                d.pop(k)
            else:
                d[k] = v
        return d

    return {
        "wrong_format": (edit(format="other-tf"), "format"),
        "no_format": (edit(format=_DROP), "format"),
        "wrong_version": (edit(version=2), "version"),
        "no_version": (edit(version=_DROP), "version"),
        "string_version": (edit(version="1"), "version"),
        "missing_control": (edit(control=_DROP), "missing fields"),
        "missing_edges_colors": (edit(edges=_DROP, colors=_DROP), "missing fields"),
        "colors_shape": (edit(colors=[[0.1, 0.2]] * 3), "colors"),
        "edges_count": (edit(edges=[0.0, 0.5, 1.0]), "edges"),
        "control_shape": (edit(control=[[0.5]] * 3), "control"),
        "alpha_shape": (edit(alpha_range=[0.1, 0.2, 0.3]), "alpha_range"),
        "ragged": (edit(control=[[0.1, 0.2], [0.3]]), "malformed"),
        "strings": (edit(colors=[["a", "b", "c"]] * 3), "malformed"),
        "out_of_range": (edit(alpha_range=[[0.1, 2.0]] * 3), "alpha_range"),
        "top_level_list": ([_valid_doc()], "format"),
    }


_DROP = object()
BAD_DOCS = _bad_docs()


@pytest.mark.parametrize("case", sorted(BAD_DOCS))
def test_load_tf_bad_documents(tmp_path, case):
    doc, match = BAD_DOCS[case]
    path = tmp_path / f"bad_{case}.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=match) as err:
        load_tf(path)
    assert str(path) in str(err.value)


@pytest.mark.parametrize("content", [b"{not json", b"", b'{"format": "pixorjax-tf",',
                                     b"\xff\xfe\x00garbage"])
def test_load_tf_invalid_json(tmp_path, content):
    path = tmp_path / "broken.json"
    path.write_bytes(content)
    with pytest.raises(ValueError, match="not valid JSON") as err:
        load_tf(path)
    assert str(path) in str(err.value)


# --------------------------------------------------------------------------- ParaView

def write_paraview(path, rgb_points, **extra):
    entry = {"ColorSpace": "RGB", "Name": "Test map", "RGBPoints": rgb_points, **extra}
    path.write_text(json.dumps([entry]))
    return path


@pytest.mark.parametrize("m", [1, 3, 9])
def test_load_paraview_colors_interpolates_group_centres(tmp_path, m):
    rng = np.random.default_rng(m)
    xs = np.array([-1000.0, -200.0, 400.0, 1800.0, 3000.0])
    rgb = rng.random((5, 3))
    pts = np.concatenate([xs[:, None], rgb], -1)
    path = write_paraview(tmp_path / "map.json", pts.reshape(-1).tolist())
    pal = random_palette(m, m, lo=0.1, hi=0.9)
    out = load_paraview_colors(path, pal)
    np.testing.assert_array_equal(np.asarray(out.edges), np.asarray(pal.edges))
    assert out.colors.shape == (m, 3) and out.colors.dtype == jnp.float32
    # Documented mapping: [edges[0], edges[m]] -> [x_first, x_last], sample at group centres.
    e = np.asarray(pal.edges, np.float64)
    centres = 0.5 * (e[:-1] + e[1:])
    x = -1000.0 + (centres - e[0]) / (e[-1] - e[0]) * 4000.0
    expect = np.stack([np.interp(x, xs, rgb[:, c]) for c in range(3)], -1)
    np.testing.assert_allclose(np.asarray(out.colors), expect, rtol=0, atol=1e-6)
    # Unsorted points give the same colours; a non-list (single dict) file works too.
    shuffled = pts[rng.permutation(5)]
    path2 = write_paraview(tmp_path / "shuffled.json", shuffled.reshape(-1).tolist())
    np.testing.assert_allclose(np.asarray(load_paraview_colors(path2, pal).colors), expect,
                               atol=1e-6)
    path3 = tmp_path / "dict.json"
    path3.write_text(json.dumps({"Name": "x", "RGBPoints": pts.reshape(-1).tolist()}))
    np.testing.assert_allclose(np.asarray(load_paraview_colors(path3, pal).colors), expect,
                               atol=1e-6)


def test_load_paraview_colors_two_points_closed_form(tmp_path):
    # Black at -1000, white-ish at 3000: colour = linear in the group centre's position.
    path = write_paraview(tmp_path / "bw.json", [-1000, 0, 0, 0, 3000, 1, 0.5, 0.25])
    pal = Palette(edges=jnp.asarray([0.2, 0.4, 0.6, 1.0], jnp.float32),
                  colors=jnp.zeros((3, 3)))
    out = np.asarray(load_paraview_colors(path, pal).colors)
    e = np.asarray(pal.edges, np.float64)
    t = (0.5 * (e[:-1] + e[1:]) - 0.2) / 0.8  # 0.125, 0.375, 0.75
    np.testing.assert_allclose(out, t[:, None] * [1.0, 0.5, 0.25], atol=1e-6)
    # Out-of-gamut colours are clipped into [0, 1].
    path2 = write_paraview(tmp_path / "hot.json", [0, -0.5, 0.5, 2.0, 1, -0.5, 0.5, 2.0])
    np.testing.assert_allclose(np.asarray(load_paraview_colors(path2, pal).colors),
                               np.tile([0.0, 0.5, 1.0], (3, 1)), atol=1e-6)


@pytest.mark.parametrize("name, content, match", [
    ("no_points.json", [{"ColorSpace": "RGB", "Name": "x"}], "RGBPoints"),
    ("empty_list.json", [], "RGBPoints"),
    ("odd.json", [{"RGBPoints": [0, 0, 0, 0, 1, 1, 1, 1, 0.5]}], "quadruples"),
    ("seven.json", [{"RGBPoints": [0, 0, 0, 0, 1, 1, 1]}], "quadruples"),
    ("one_point.json", [{"RGBPoints": [0, 0, 0, 0]}], "quadruples"),
    ("nested.json", [{"RGBPoints": [[0, 0, 0, 0], [1, 1, 1, 1]]}], "quadruples"),
    ("nan.json", [{"RGBPoints": [0, 0, 0, 0, float("nan"), 1, 1, 1]}], "non-finite"),
    ("strings.json", [{"RGBPoints": ["a", 0, 0, 0, 1, 1, 1, 1]}], "RGBPoints"),
])
def test_load_paraview_colors_bad_files(tmp_path, name, content, match):
    path = tmp_path / name
    path.write_text(json.dumps(content))
    with pytest.raises(ValueError, match=match) as err:
        load_paraview_colors(path, random_palette(0, 3))
    assert str(path) in str(err.value)


def test_load_paraview_colors_missing_and_invalid(tmp_path):
    pal = random_palette(0, 3)
    with pytest.raises(FileNotFoundError, match="absent.json"):
        load_paraview_colors(tmp_path / "absent.json", pal)
    bad = tmp_path / "broken.json"
    bad.write_text("[{")
    with pytest.raises(ValueError, match="not valid JSON") as err:
        load_paraview_colors(bad, pal)
    assert str(bad) in str(err.value)


# --------------------------------------------------------------------------- gradients

def grad_values(tf: TransferFunction, n: int, seed: int, margin: float = 5e-3) -> np.ndarray:
    """float32 values inside the palette, farther than ``margin`` from every edge and knot."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(float(tf.edges[0]), float(tf.edges[-1]), 20 * n)
    v = v[away_from(v, knots_of(tf), margin)][:n]
    assert v.size == n
    return v.astype(np.float32)


def central_fd(f, x: np.ndarray, eps: float) -> np.ndarray:
    """Central finite differences of scalar f at every entry of x (float32)."""
    g = np.zeros(x.shape, np.float64)
    for idx in np.ndindex(x.shape):
        xp, xm = x.copy(), x.copy()
        xp[idx] += eps
        xm[idx] -= eps
        g[idx] = (f(xp) - f(xm)) / (np.float64(xp[idx]) - np.float64(xm[idx]))
    return g


GRAD_MK = [(1, 2), (3, 7)]


@pytest.mark.parametrize("m, k", GRAD_MK)
def test_grad_wrt_alpha_range_and_control(m, k):
    tf = rtf(7 * m + k, random_palette(m + 20, m, min_gap=0.5), k)
    v = jnp.asarray(grad_values(tf, 40, m + k))

    def loss(ar, ctrl):
        return jnp.sum(classify(v, tf.replace(alpha_range=ar, control=ctrl))[1])

    loss_jit = jax.jit(loss)
    g_ar, g_ctrl = jax.jit(jax.grad(loss, argnums=(0, 1)))(tf.alpha_range, tf.control)
    assert g_ar.shape == (m, 2) and g_ctrl.shape == (m, k)
    ar0, c0 = np.asarray(tf.alpha_range), np.asarray(tf.control)
    fd_ar = central_fd(lambda a: float(loss_jit(jnp.asarray(a), tf.control)), ar0, 1e-3)
    fd_c = central_fd(lambda c: float(loss_jit(tf.alpha_range, jnp.asarray(c))), c0, 1e-3)
    np.testing.assert_allclose(np.asarray(g_ar), fd_ar, rtol=1e-2, atol=1e-2)
    np.testing.assert_allclose(np.asarray(g_ctrl), fd_c, rtol=1e-2, atol=1e-2)
    # Closed form: d alpha / d a = 1 - shape, d alpha / d b = shape (summed per group).
    _, _, _, ctrl = np_tf(tf)
    edges = np.asarray(tf.edges, np.float64)
    vv = np.asarray(v, np.float64)
    g_idx = np.searchsorted(edges, vv, side="right") - 1
    expect = np.zeros((m, 2))
    for val, g in zip(vv, g_idx, strict=True):
        knots = edges[g] + (edges[g + 1] - edges[g]) * np.linspace(0, 1, k)
        s = np.interp(val, knots, ctrl[g])
        expect[g] += [1.0 - s, s]
    np.testing.assert_allclose(np.asarray(g_ar), expect, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("m, k", GRAD_MK)
def test_grad_wrt_values(m, k):
    tf = rtf(3 * m + k, random_palette(m + 30, m, min_gap=0.5), k)
    v0 = grad_values(tf, 24, 5 * m + k, margin=4e-3)

    def alpha_sum(v):
        return jnp.sum(classify(v, tf)[1])

    grad_fn = jax.jit(jax.grad(alpha_sum))
    g = np.asarray(grad_fn(jnp.asarray(v0)))
    # Each alpha depends only on its own value: the per-entry FD of the sum is d alpha_i/dv_i.
    eps = np.float32(1e-3)
    hi_v, lo_v = v0 + eps, v0 - eps
    f = jax.jit(lambda v: classify(v, tf)[1])
    fd = ((np.asarray(f(jnp.asarray(hi_v)), np.float64) - np.asarray(f(jnp.asarray(lo_v))))
          / (hi_v.astype(np.float64) - lo_v.astype(np.float64)))
    np.testing.assert_allclose(g, fd, rtol=1e-2, atol=1e-2)
    # Closed form: (b - a) * (c_{j+1} - c_j) * (K - 1) / (e_g - e_{g-1}).
    edges, _, ar, ctrl = np_tf(tf)
    vv = v0.astype(np.float64)
    gi = np.searchsorted(edges, vv, side="right") - 1
    width = edges[gi + 1] - edges[gi]
    pos = (vv - edges[gi]) / width * (k - 1)
    j = np.minimum(np.floor(pos).astype(int), k - 2)
    slope = (ar[gi, 1] - ar[gi, 0]) * (ctrl[gi, j + 1] - ctrl[gi, j]) * (k - 1) / width
    np.testing.assert_allclose(g, slope, rtol=1e-4, atol=1e-4)
    # And below edges[0] (no sample) the gradient is exactly 0.
    g_pad = grad_fn(jnp.asarray([PAD, 0.5 * float(tf.edges[0])] * 12, jnp.float32))
    np.testing.assert_array_equal(np.asarray(g_pad), 0.0)
    assert math.isfinite(float(jnp.sum(g_pad)))


# --------------------------------------------------------------------------- refinement

@pytest.mark.parametrize("factor", [1, 2, 5])
def test_refine_palette_splits_every_group_equally(factor):
    pal = random_palette(3, 4)
    fine = core_tf.refine_palette(pal, factor)
    e, fe = np.asarray(pal.edges, np.float64), np.asarray(fine.edges, np.float64)
    assert fine.num_groups == 4 * factor and fe.shape == (4 * factor + 1,)
    np.testing.assert_allclose(fe[::factor], e, atol=1e-7)  # every edge is kept
    want = np.concatenate([np.linspace(e[g], e[g + 1], factor + 1)[:-1] for g in range(4)]
                          + [e[-1:]])
    np.testing.assert_allclose(fe, want, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(fine.colors),
                                  np.repeat(np.asarray(pal.colors), factor, axis=0))
    # a value's refined group lies inside its colour group
    x = np.random.default_rng(0).uniform(e[0], 1.0, 500).astype(np.float32)
    g = np.asarray(core_tf.group_ids(x, pal.edges))
    gf = np.asarray(core_tf.group_ids(x, fine.edges))
    np.testing.assert_array_equal((gf - 1) // factor + 1, g)
    with pytest.raises(ValueError, match="refine"):
        core_tf.refine_palette(pal, 0)
