"""Tests for pixorjax.core.camera: orbit cameras, ray generation, ray/box slabs, view sampling.

Expected values come from an independent float64 numpy slab implementation and closed
forms of the pinhole / orthographic projections, never from pixorjax itself.
"""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

from pixorjax.core.camera import Camera, Rays, generate_rays, intersect_box, sphere_views

UNIT_BOX = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
FLAT_BOX = ((-1.0, -0.5, -0.8), (1.0, 0.5, 0.8))
WORLD_UP = np.array([0.0, 0.0, 1.0])

# Eager JAX compiles every primitive per shape; jit keeps the suite fast. Box corners are
# hashable tuples, so they are static. Perspective tests share FOV and sizes so that the
# jitted ray generator compiles once per image size.
FOV = 40.0
intersect_jit = jax.jit(intersect_box, static_argnums=(2, 3))
rays_jit = jax.jit(generate_rays, static_argnums=(1, 2))


# --------------------------------------------------------------------------- references

def ref_slab(origins, directions, box_min, box_max):
    """Independent float64 slab method; zero direction components handled explicitly."""
    o = np.asarray(origins, np.float64)
    d = np.asarray(directions, np.float64)
    bmin = np.asarray(box_min, np.float64)
    bmax = np.asarray(box_max, np.float64)
    zero = d == 0
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (bmin - o) / d
        t1 = (bmax - o) / d
    inside_slab = (o >= bmin) & (o <= bmax)
    lo = np.where(zero, np.where(inside_slab, -np.inf, np.inf), np.minimum(t0, t1))
    hi = np.where(zero, np.where(inside_slab, np.inf, -np.inf), np.maximum(t0, t1))
    tmin, tmax = lo.max(-1), hi.min(-1)
    t_near = np.maximum(tmin, 0.0)
    hit = tmax > t_near
    t_far = np.where(hit, tmax, t_near)
    return t_near, t_far, hit, tmin, tmax


def pixel_grid(w: int, h: int):
    """Normalized pixel-centre coordinates: gx (left -1 .. right +1), gy (top +1 .. bottom -1),
    each [H, W]."""
    gx = (2.0 * np.arange(w) + 1.0) / w - 1.0
    gy = 1.0 - (2.0 * np.arange(h) + 1.0) / h
    return np.meshgrid(gx, gy)


def frame(cam: Camera):
    return tuple(np.asarray(x, np.float64) for x in (cam.eye, cam.forward, cam.right, cam.up))


def random_rays(seed: int, n: int, box):
    """float32 origins / directions: outside and inside the box, zero components (+0 and
    -0), non-unit lengths; ambiguous rays (grazing, or on a slab plane while parallel to
    it) are dropped so that hit / miss is well defined."""
    rng = np.random.default_rng(seed)
    bmin, bmax = (np.asarray(b) for b in box)
    o_out = rng.uniform(-3.0, 3.0, (n, 3))
    o_in = rng.uniform(bmin + 0.05, bmax - 0.05, (n // 4, 3))
    o = np.concatenate([o_out, o_in])
    d = np.sign(rng.standard_normal(o.shape)) * rng.uniform(0.3, 1.0, o.shape)
    zero = rng.random(o.shape) < 0.3
    zero[zero.all(-1), 0] = False  # keep at least one non-zero component
    neg_zero = rng.random(o.shape) < 0.5
    d = np.where(zero, np.where(neg_zero, -0.0, 0.0), d)
    d *= rng.uniform(0.5, 2.0, (len(o), 1))  # need not be unit
    o, d = o.astype(np.float32), d.astype(np.float32)
    tn, _, _, tmin, tmax = ref_slab(o, d, bmin, bmax)
    near_plane = np.minimum(np.abs(o - bmin), np.abs(o - bmax)) < 1e-3
    ambiguous = (zero & near_plane).any(-1) | (np.abs(tmax - tn) < 1e-3)
    ambiguous |= np.abs(tmin) < 1e-3  # origin (almost) on the box surface
    return o[~ambiguous], d[~ambiguous], zero[~ambiguous]


# --------------------------------------------------------------------------- intersect_box

@pytest.mark.parametrize("box", [UNIT_BOX, FLAT_BOX], ids=["unit", "flat"])
@pytest.mark.parametrize("seed", [0, 1])
def test_intersect_box_matches_numpy_slabs(seed, box):
    o, d, zero = random_rays(seed, 1600, box)
    n = len(o)
    pad = 2048 - n  # one compile for every case
    assert pad >= 0
    o_p = np.concatenate([o, np.full((pad, 3), 5.0, np.float32)])
    d_p = np.concatenate([d, np.ones((pad, 3), np.float32)])
    t_near, t_far, hit = (np.asarray(x)[:n] for x in intersect_jit(o_p, d_p, *box))
    r_near, r_far, r_hit, _, _ = ref_slab(o, d, *box)
    assert hit.dtype == np.bool_ and t_near.dtype == np.float32
    # The sample is rich: hits and misses, inside origins, parallel components.
    assert 0.2 < r_hit.mean() < 0.8 and zero.any(-1).mean() > 0.3
    np.testing.assert_array_equal(hit, r_hit)
    np.testing.assert_allclose(t_near[r_hit], r_near[r_hit], rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(t_far[r_hit], r_far[r_hit], rtol=1e-6, atol=1e-5)
    assert np.all(t_near >= 0)
    assert np.all(t_far[hit] > t_near[hit])
    np.testing.assert_array_equal(t_far[~hit], t_near[~hit])  # documented for misses
    # A ray starting inside the box: t_near == 0 exactly and a hit.
    bmin, bmax = (np.asarray(b) for b in box)
    inside = np.all((o > bmin) & (o < bmax), -1)
    assert inside.sum() > 100
    assert np.all(hit[inside]) and np.all(t_near[inside] == 0.0)


S3 = math.sqrt(3.0)
SPECIAL_RAYS = [
    # origin, direction, (t_near, t_far, hit)
    ((3, 0, 0), (-1, 0, 0), (2.0, 4.0, True)),                # axis aligned, head on
    ((3, 0, 0), (1, 0, 0), (0.0, 0.0, False)),                # pointing away
    ((3, 3, 0), (-1, 0, 0), (0.0, 0.0, False)),               # parallel, beside the box
    ((0, 3, 0), (0, 0, 1), (0.0, 0.0, False)),                # parallel to a face, outside
    ((0, 0, 0), (0, 0, 1), (0.0, 1.0, True)),                 # from the centre
    ((0.5, 0.5, 0.5), (0, -1, 0), (0.0, 1.5, True)),          # inside, off-centre
    ((0.5, 0.5, 0.5), (0, -0.0, -1), (0.0, 1.5, True)),       # negative zero component
    ((-2, -2, -2), (1, 1, 1), (1.0, 3.0, True)),              # diagonal, non-unit
    ((-2, -2, -2), (1 / S3, 1 / S3, 1 / S3), (S3, 3 * S3, True)),
    ((0, 0, 5), (0, 0, -2), (2.0, 3.0, True)),                # t in units of |d|
    ((2, 0.5, -0.0), (-1, 0, 0), (1.0, 3.0, True)),
    ((3, 3, 0), (-1, 1, 0), (0.0, 0.0, False)),               # diagonal, away
    ((3, 0, 0), (-1, 2, 0), (0.0, 0.0, False)),               # misses past a corner
    ((3, 0, 0), (-1, 0.4, 0), (2.0, 2.5, True)),              # enters x=1, leaves y=1
    ((3, 0, 0), (-2, 0.25, 0), (1.0, 2.0, True)),             # enters x=1, leaves x=-1
]


def test_intersect_box_special_rays():
    o = np.array([r[0] for r in SPECIAL_RAYS], np.float32)
    d = np.array([r[1] for r in SPECIAL_RAYS], np.float32)
    expect = np.array([r[2] for r in SPECIAL_RAYS], np.float64)
    t_near, t_far, hit = (np.asarray(x) for x in intersect_box(o, d, *UNIT_BOX))
    h = expect[:, 2].astype(bool)
    np.testing.assert_array_equal(hit, h)
    np.testing.assert_allclose(t_near[h], expect[h, 0], atol=1e-5)
    np.testing.assert_allclose(t_far[h], expect[h, 1], atol=1e-5)
    assert np.all(t_near >= 0)
    np.testing.assert_array_equal(t_far[~h], t_near[~h])
    # The reference agrees on every special ray.
    r_near, r_far, r_hit, _, _ = ref_slab(o, d, *UNIT_BOX)
    np.testing.assert_array_equal(r_hit, hit)
    np.testing.assert_allclose(r_near[h], expect[h, 0], atol=1e-6)
    np.testing.assert_allclose(r_far[h], expect[h, 1], atol=1e-6)


@pytest.mark.parametrize("shape", [(7,), (4, 5)])
def test_intersect_box_batch_shapes(shape):
    rng = np.random.default_rng(3)
    o = rng.uniform(-2, 2, shape + (3,)).astype(np.float32)
    d = rng.standard_normal(shape + (3,)).astype(np.float32)
    t_near, t_far, hit = intersect_jit(o, d, *UNIT_BOX)
    assert t_near.shape == t_far.shape == hit.shape == shape
    r_near, r_far, r_hit, _, _ = ref_slab(o, d, *UNIT_BOX)
    np.testing.assert_array_equal(np.asarray(hit), r_hit)
    np.testing.assert_allclose(np.asarray(t_near)[r_hit], r_near[r_hit], atol=1e-5)
    np.testing.assert_allclose(np.asarray(t_far)[r_hit], r_far[r_hit], atol=1e-5)


# --------------------------------------------------------------------------- Camera.orbit

ORBITS = [
    # azimuth, elevation, distance, target
    (30.0, 20.0, 4.0, (0.0, 0.0, 0.0)),
    (0.0, 0.0, 2.5, (0.0, 0.0, 0.0)),
    (-135.0, -60.0, 1.0, (0.2, -0.3, 0.1)),
    (270.0, 89.0, 7.0, (1.0, 1.0, 1.0)),
    (400.0, -89.5, 0.5, (0.0, 0.0, 0.0)),
]


@pytest.mark.parametrize("az, el, dist, target", ORBITS)
def test_orbit_frame(az, el, dist, target):
    cam = Camera.orbit(az, el, dist, target=target, size=(6, 4))
    eye, fwd, right, up = frame(cam)
    for x in (cam.eye, cam.forward, cam.right, cam.up):
        assert x.shape == (3,) and x.dtype == np.float32
    tgt = np.asarray(target)
    a, e = math.radians(az), math.radians(el)
    # Documented placement: azimuth from +x towards +y, elevation above the xy plane.
    expect_eye = tgt + dist * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a),
                                        math.sin(e)])
    np.testing.assert_allclose(eye, expect_eye, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(eye - tgt), dist, rtol=1e-5)
    np.testing.assert_allclose(fwd, (tgt - eye) / np.linalg.norm(tgt - eye), atol=1e-5)
    # Orthonormal frame.
    basis = np.stack([right, up, fwd])
    np.testing.assert_allclose(basis @ basis.T, np.eye(3), atol=1e-5)
    # Documented handedness: right = forward x world_up (normalized), up = right x forward,
    # hence right x up = -forward and (right, up, -forward) is right-handed.
    r = np.cross(fwd, WORLD_UP)
    np.testing.assert_allclose(right, r / np.linalg.norm(r), atol=1e-4)
    np.testing.assert_allclose(up, np.cross(right, fwd), atol=1e-5)
    np.testing.assert_allclose(np.cross(right, up), -fwd, atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(np.stack([right, up, -fwd])), 1.0, atol=1e-5)
    # The horizon stays level and the image is upright (z up).
    assert abs(right[2]) < 1e-6
    assert up[2] > 0
    assert cam.width == 6 and cam.height == 4 and cam.num_rays == 24


def test_orbit_azimuth_zero_looks_down_minus_x():
    cam = Camera.orbit(0.0, 0.0, 4.0)
    eye, fwd, right, up = frame(cam)
    np.testing.assert_allclose(eye, [4, 0, 0], atol=1e-6)
    np.testing.assert_allclose(fwd, [-1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(right, [0, 1, 0], atol=1e-6)  # +y to the right
    np.testing.assert_allclose(up, [0, 0, 1], atol=1e-6)
    cam90 = Camera.orbit(90.0, 0.0, 2.0)
    np.testing.assert_allclose(np.asarray(cam90.eye), [0, 2, 0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(cam90.right), [-1, 0, 0], atol=1e-6)


def test_orbit_defaults_and_static_fields():
    cam = Camera.orbit()
    assert (cam.width, cam.height) == (256, 256)
    assert cam.fov == 35.0 and not cam.orthographic
    np.testing.assert_allclose(cam.ortho_height, 2 * math.sqrt(3))
    ortho = Camera.orbit(orthographic=True, ortho_height=3.0, size=(8, 5))
    assert ortho.orthographic and ortho.ortho_height == 3.0 and ortho.num_rays == 40
    # A camera is a pytree of its four vectors (static fields are not leaves).
    assert len(jax.tree.leaves(cam)) == 4


@pytest.mark.parametrize("kwargs, name", [
    ({"size": (0, 10)}, "size"),
    ({"size": (10, 0)}, "size"),
    ({"size": (-3, 4)}, "size"),
    ({"distance": 0.0}, "distance"),
    ({"distance": -1.0}, "distance"),
    ({"distance": float("nan")}, "distance"),
    ({"elevation": 90.0}, "elevation"),
    ({"elevation": -90.0}, "elevation"),
    ({"elevation": 135.0}, "elevation"),
    ({"elevation": float("nan")}, "elevation"),
    ({"fov": 0.0}, "fov"),
    ({"fov": 180.0}, "fov"),
    ({"fov": -10.0}, "fov"),
    ({"fov": 250.0}, "fov"),
])
def test_orbit_bad_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        Camera.orbit(**kwargs)


def test_orbit_orthographic_ignores_fov():
    cam = Camera.orbit(fov=0.0, orthographic=True)  # fov only matters for perspective
    assert cam.orthographic


# --------------------------------------------------------------------------- generate_rays

SIZES = [(1, 1), (4, 4), (5, 3), (8, 6)]


@pytest.mark.parametrize("w, h", SIZES)
def test_perspective_rays_closed_form(w, h):
    fov = FOV
    cam = Camera.orbit(30.0, 20.0, 4.0, fov=fov, size=(w, h))
    rays = rays_jit(cam, *UNIT_BOX)
    assert isinstance(rays, Rays)
    n = w * h
    assert rays.origins.shape == rays.directions.shape == (n, 3)
    assert rays.t_near.shape == rays.t_far.shape == rays.hit.shape == (n,)
    eye, fwd, right, up = frame(cam)
    d = np.asarray(rays.directions, np.float64)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(rays.origins), np.broadcast_to(eye, (n, 3)),
                               atol=1e-6)
    # Row-major: ray r is pixel (r // W, r % W); pinhole projection of its direction.
    gx, gy = pixel_grid(w, h)
    tan_half = math.tan(math.radians(fov) / 2)
    r = np.arange(n)
    row, col = r // w, r % w
    x = (d @ right) / (d @ fwd)
    y = (d @ up) / (d @ fwd)
    assert np.all(d @ fwd > 0)  # every ray looks forward
    np.testing.assert_allclose(x, gx[row, col] * tan_half * w / h, atol=1e-5)
    np.testing.assert_allclose(y, gy[row, col] * tan_half, atol=1e-5)
    # Box chords agree with the independent slabs.
    r_near, r_far, r_hit, _, _ = ref_slab(np.asarray(rays.origins), d, *UNIT_BOX)
    np.testing.assert_array_equal(np.asarray(rays.hit), r_hit)
    np.testing.assert_allclose(np.asarray(rays.t_near)[r_hit], r_near[r_hit], atol=1e-5)
    np.testing.assert_allclose(np.asarray(rays.t_far)[r_hit], r_far[r_hit], atol=1e-5)


@pytest.mark.parametrize("w, h", [(4, 4), (8, 6), (5, 3)])
def test_perspective_orientation(w, h):
    # az = el = 0: eye on +x looking at -x; image right is +y, image up is +z.
    cam = Camera.orbit(0.0, 0.0, 4.0, fov=FOV, size=(w, h))
    rays = rays_jit(cam, *UNIT_BOX)
    _, fwd, right, up = frame(cam)
    d = np.asarray(rays.directions, np.float64).reshape(h, w, 3)
    du, dr = d @ up, d @ right
    # Top row points up, bottom row down; left column left, right column right.
    assert np.all(du[0] > 0) and np.all(du[-1] < 0)
    assert np.all(dr[:, 0] < 0) and np.all(dr[:, -1] > 0)
    # Strictly monotone across the image.
    assert np.all(np.diff(dr, axis=1) > 0) and np.all(np.diff(du, axis=0) < 0)
    # In world terms: top-left is +z / -y, bottom-right is -z / +y.
    assert d[0, 0, 2] > 0 and d[0, 0, 1] < 0
    assert d[-1, -1, 2] < 0 and d[-1, -1, 1] > 0
    # By symmetry the mean ray is the forward vector.
    mean = d.reshape(-1, 3).mean(0)
    np.testing.assert_allclose(mean / np.linalg.norm(mean), fwd, atol=1e-6)
    # Vertical field of view: the top row sits at atan((1 - 1/H) tan(fov / 2)) above forward.
    top = math.degrees(math.atan2(du[0, 0], d[0, 0] @ fwd))
    expect = math.degrees(math.atan((1 - 1 / h) * math.tan(math.radians(FOV / 2))))
    np.testing.assert_allclose(top, expect, atol=1e-4)


@pytest.mark.parametrize("w, h", [(4, 4), (8, 6), (5, 3), (1, 1)])
def test_centre_ray_near_forward(w, h):
    fov = FOV
    cam = Camera.orbit(-20.0, 35.0, 3.0, fov=fov, size=(w, h))
    d = np.asarray(rays_jit(cam, *UNIT_BOX).directions, np.float64).reshape(h, w, 3)
    fwd = frame(cam)[1]
    c = d[h // 2, w // 2]
    angle = math.acos(min(1.0, float(c @ fwd)))
    if w % 2 and h % 2:
        assert angle < 1e-3  # odd size: the centre pixel looks straight ahead
    else:
        # Half a pixel off-centre at most (in each direction that has an even size).
        t = math.tan(math.radians(fov) / 2)
        bound = math.atan(t * math.hypot((w % 2 == 0) * w / h / w, (h % 2 == 0) / h))
        assert 0 < angle <= bound + 1e-5
        assert angle < math.radians(fov) / 2 / min(w, h) * 2


@pytest.mark.parametrize("w, h, height", [(6, 3, None), (5, 5, 1.0)])
def test_orthographic_rays(w, h, height):
    cam = Camera.orbit(0.0, 0.0, 4.0, size=(w, h), orthographic=True, ortho_height=height)
    rays = rays_jit(cam, *UNIT_BOX)
    eye, fwd, right, up = frame(cam)
    ortho_h = 2 * math.sqrt(3) if height is None else height
    d = np.asarray(rays.directions, np.float64)
    o = np.asarray(rays.origins, np.float64)
    np.testing.assert_allclose(d, np.broadcast_to(fwd, d.shape), atol=1e-6)  # all parallel
    rel = o - eye
    np.testing.assert_allclose(rel @ fwd, 0.0, atol=1e-6)  # origins on the image plane
    gx, gy = pixel_grid(w, h)
    np.testing.assert_allclose((rel @ up).reshape(h, w), gy * ortho_h / 2, atol=1e-5)
    np.testing.assert_allclose((rel @ right).reshape(h, w), gx * ortho_h * w / h / 2,
                               atol=1e-5)
    # The pixel centres span ortho_height (1 - 1/H) vertically.
    span = (rel @ up).max() - (rel @ up).min()
    np.testing.assert_allclose(span, ortho_h * (1 - 1 / h), atol=1e-5)
    # Closed form chord: parallel to -x, a ray hits iff its (y, z) lies inside the face,
    # entering at x = 1 (t = 3) and leaving at x = -1 (t = 5).
    face = (np.abs(o[:, 1]) < 1) & (np.abs(o[:, 2]) < 1)
    np.testing.assert_array_equal(np.asarray(rays.hit), face)
    np.testing.assert_allclose(np.asarray(rays.t_near)[face], 3.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(rays.t_far)[face], 5.0, atol=1e-5)


@pytest.mark.parametrize("orthographic", [False, True], ids=["perspective", "ortho"])
def test_camera_inside_box_hits_everywhere(orthographic):
    # Sizes / settings shared with other tests (one compile each).
    size = (5, 5) if orthographic else (8, 6)
    cam = Camera.orbit(30.0, 20.0, 0.5, size=size, orthographic=orthographic,
                       ortho_height=1.0, fov=FOV)
    rays = rays_jit(cam, *UNIT_BOX)
    assert np.all(np.asarray(rays.hit))
    np.testing.assert_array_equal(np.asarray(rays.t_near), 0.0)
    t_far = np.asarray(rays.t_far)
    assert np.all(t_far > 0)
    _, r_far, _, _, _ = ref_slab(np.asarray(rays.origins), np.asarray(rays.directions),
                                 *UNIT_BOX)
    np.testing.assert_allclose(t_far, r_far, atol=1e-5)


def test_generate_rays_far_camera_sees_box_in_the_middle():
    # From far away the box fills the middle of the view only: the corners miss.
    cam = Camera.orbit(10.0, 5.0, 6.0, fov=FOV, size=(8, 6))
    rays = rays_jit(cam, *UNIT_BOX)
    hit = np.asarray(rays.hit).reshape(6, 8)
    assert not hit[0, 0] and not hit[0, -1] and not hit[-1, 0] and not hit[-1, -1]
    assert hit[2:4, 3:5].all()
    np.testing.assert_allclose(np.asarray(rays.t_near).reshape(6, 8)[2:4, 3:5], 5.0, atol=0.2)


def test_generate_rays_traced_box_matches_static_box():
    # The box may also be a traced array (e.g. a volume's box inside a jitted renderer).
    cam = Camera.orbit(10.0, 5.0, 6.0, fov=FOV, size=(4, 4))
    traced = jax.jit(generate_rays)(cam, np.array(FLAT_BOX[0]), np.array(FLAT_BOX[1]))
    static = rays_jit(cam, *FLAT_BOX)
    for name in ("origins", "directions", "t_near", "t_far"):
        np.testing.assert_allclose(np.asarray(getattr(traced, name)),
                                   np.asarray(getattr(static, name)), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(traced.hit), np.asarray(static.hit))
    assert np.asarray(static.hit).any()


# --------------------------------------------------------------------------- sphere_views

def unit_vectors(views: np.ndarray) -> np.ndarray:
    az, el = np.radians(views[:, 0]), np.radians(views[:, 1])
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)


@pytest.mark.parametrize("n", [1, 2, 7, 100, 500, 5000])
def test_sphere_views_shape_and_ranges(n):
    v = sphere_views(n)
    assert v.shape == (n, 2) and v.dtype == np.float64
    assert np.all(np.isfinite(v))
    assert np.all((v[:, 1] > -90) & (v[:, 1] < 90))
    assert np.all((v[:, 0] >= 0) & (v[:, 0] < 360))
    if n <= 7:
        for az, el in v:  # every view is a valid orbit
            Camera.orbit(float(az), float(el), 3.0, size=(2, 2))


@pytest.mark.parametrize("n", [500, 2000])
def test_sphere_views_roughly_uniform(n):
    u = unit_vectors(sphere_views(n))
    assert np.linalg.norm(u.mean(0)) < 0.02
    for axis in range(3):
        assert abs((u[:, axis] > 0).mean() - 0.5) <= 0.02, axis
    # Equal-area: z is uniform in [-1, 1] (every 10% slab of z holds about n / 10 views).
    counts, _ = np.histogram(u[:, 2], bins=10, range=(-1, 1))
    np.testing.assert_allclose(counts / n, 0.1, atol=0.01)
    # No two views coincide and every direction is near some view (covering).
    cos = u @ u.T
    np.fill_diagonal(cos, -1.0)
    spacing = math.sqrt(4 * math.pi / n)  # radians per view
    assert np.arccos(np.clip(cos.max(1), -1, 1)).min() > 0.3 * spacing
    probe = np.random.default_rng(0).standard_normal((2000, 3))
    probe /= np.linalg.norm(probe, axis=1, keepdims=True)
    gap = np.arccos(np.clip((probe @ u.T).max(1), -1, 1)).max()
    assert gap < 1.0 * spacing


def test_sphere_views_deterministic():
    np.testing.assert_array_equal(sphere_views(64), sphere_views(64))


@pytest.mark.parametrize("n", [0, -1, -100])
def test_sphere_views_bad_n(n):
    with pytest.raises(ValueError, match=r"^n must be an integer in \[1, "):
        sphere_views(n)


@pytest.mark.parametrize("kw,match", [({"size": (10.5, 10)}, "size"), ({"size": 5}, "size"),
                                      ({"orthographic": True, "ortho_height": 0.0},
                                       "ortho_height")])
def test_orbit_rejects_fractional_size_and_bad_ortho_height(kw, match):
    with pytest.raises(ValueError, match=match):
        Camera.orbit(0.0, 0.0, 4.0, **kw)
