"""Cameras, ray generation and ray-box intersection.

Batching convention: arrays are "dtype, meaning, [shape]"; R is the number of rays.
Rays are generated in row-major pixel order (ray ``r`` is pixel ``(r // W, r % W)``),
row 0 at the top of the image.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import operator

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from pixorjax.core import limits

FRAME = ("eye", "forward", "right", "up")  # a camera's pytree leaves
STATIC = ("width", "height", "fov", "orthographic", "ortho_height")  # its static fields


@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole (perspective) or orthographic camera.

    A pytree of its four vectors (the static fields are not leaves). Building one checks
    every field (:meth:`__post_init__`); JAX rebuilding one from its leaves (jit, vmap,
    grad, ``jax.tree.map``) does not, so that tracers, gradients and zeros are leaves too.

    Attributes:
      eye: float32, camera position in world space, [3].
      forward, right, up: float32, orthonormal camera frame (right-handed: ``right =
        forward x world_up``), [3] each.
      width, height: static, image size in pixels.
      fov: static, vertical field of view in degrees (perspective).
      orthographic: static, parallel rays if True.
      ortho_height: static, world-space height of the orthographic image plane.
    """

    eye: jnp.ndarray
    forward: jnp.ndarray
    right: jnp.ndarray
    up: jnp.ndarray
    width: int = 256
    height: int = 256
    fov: float = 30.0
    orthographic: bool = False
    ortho_height: float = 2.0

    def __post_init__(self):
        """Refuse, in one line naming the field, a size that is not positive integers
        within int32 ray indices and the memory free, a fov outside (0, 180) degrees
        (perspective), an ortho_height that is not > 0, or vectors that are not finite
        3-vectors ([3], or a stack [..., 3]) with non-zero forward, right and up (ValueError;
        TypeError for a value of the wrong type). Traced vectors are not checked; lists
        and tuples become float32 arrays."""
        for name in ("width", "height"):
            object.__setattr__(self, name, _size(name, getattr(self, name)))
        rays = limits.image_rays(self.width, self.height, "width x height")
        limits.check_memory(limits.render_bytes(rays),
                            f"camera {self.width}x{self.height} ({rays} rays)", device=True)
        if not isinstance(self.orthographic, (bool, np.bool_)):
            raise TypeError(f"orthographic must be a bool, got "
                            f"{type(self.orthographic).__name__}")
        object.__setattr__(self, "orthographic", bool(self.orthographic))
        fov, height = _real("fov", self.fov), _real("ortho_height", self.ortho_height)
        if not self.orthographic and not 0.0 < fov < 180.0:
            raise ValueError(f"fov must be in (0, 180) degrees, got {self.fov!r}")
        if not height > 0:
            raise ValueError(f"ortho_height must be > 0, got {self.ortho_height!r}")
        object.__setattr__(self, "fov", fov)
        object.__setattr__(self, "ortho_height", height)
        for name in FRAME:
            object.__setattr__(self, name,
                               _frame_vector(name, getattr(self, name), basis=name != "eye"))

    def replace(self, **updates) -> Camera:
        """A copy with some fields replaced (checked as a new camera)."""
        return dataclasses.replace(self, **updates)

    @property
    def num_rays(self) -> int:
        return self.width * self.height

    @staticmethod
    def orbit(
        azimuth: float = 30.0,
        elevation: float = 20.0,
        distance: float = 4.0,
        *,
        fov: float = 35.0,
        size: tuple[int, int] = (256, 256),
        orthographic: bool = False,
        ortho_height: float | None = None,
        target=(0.0, 0.0, 0.0),
    ) -> Camera:
        """A camera on a sphere around ``target``, looking at it, z up.

        Args:
          azimuth: degrees around the z axis, measured from +x towards +y.
          elevation: degrees above the xy plane, in (-90, 90).
          distance: world units from ``target`` (> 0); a distance below ~1.7 puts the
            camera inside the [-1, 1]^3 box, which works (rays start at the eye).
          fov: vertical field of view in degrees, in (0, 180) (perspective only).
          size: (width, height) in pixels.
          orthographic: parallel projection.
          ortho_height: world height of the orthographic view; default covers the box
            diagonal (2 sqrt 3).

        Every number must be finite (NaN or Inf: ValueError), and the image must fit
        int32 ray indices and the memory available (:mod:`pixorjax.core.limits`).
        """
        try:
            w, h = size
        except (TypeError, ValueError):
            raise ValueError(f"size must be (width, height), got {size!r}") from None
        if not all(float(v).is_integer() and v >= 1 for v in (w, h)):
            raise ValueError(f"size must be two positive integers (width, height), got {size}")
        w, h = int(w), int(h)
        rays = limits.image_rays(w, h)
        limits.check_memory(limits.render_bytes(rays), f"size {w}x{h} ({rays} rays)",
                            device=True)
        limits.check_finite("Camera.orbit", azimuth=azimuth, elevation=elevation,
                            distance=distance, fov=fov, target=target)
        if ortho_height is not None and not (ortho_height > 0 and math.isfinite(ortho_height)):
            raise ValueError(f"ortho_height must be > 0, got {ortho_height}")
        if not distance > 0:
            raise ValueError(f"distance must be > 0, got {distance}")
        if not -90.0 < elevation < 90.0:
            raise ValueError(f"elevation must be in (-90, 90) degrees, got {elevation}")
        if not orthographic and not 0.0 < fov < 180.0:
            raise ValueError(f"fov must be in (0, 180) degrees, got {fov}")
        az, el = math.radians(azimuth), math.radians(elevation)
        direction = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az),
                              math.sin(el)])
        tgt = np.asarray(target, np.float64)
        eye = tgt + distance * direction
        with np.errstate(over="ignore"):
            eye32 = eye.astype(np.float32)
        if not np.isfinite(eye32).all():
            raise ValueError(f"Camera.orbit: distance {distance:g} from target {tuple(tgt)} "
                             "puts the camera beyond float32's range")
        forward = -direction
        world_up = np.array([0.0, 0.0, 1.0])
        right = np.cross(forward, world_up)
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        return Camera(
            eye=jnp.asarray(eye, jnp.float32),
            forward=jnp.asarray(forward, jnp.float32),
            right=jnp.asarray(right, jnp.float32),
            up=jnp.asarray(up, jnp.float32),
            width=w,
            height=h,
            fov=float(fov),
            orthographic=bool(orthographic),
            ortho_height=float(ortho_height if ortho_height is not None else 2 * math.sqrt(3)),
        )


def _size(name: str, value) -> int:
    """A width or height: a positive int (TypeError for a non-integer type)."""
    if isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be an integer number of pixels, got bool")
    try:
        v = operator.index(value)
    except TypeError:
        raise TypeError(f"{name} must be an integer number of pixels, got "
                        f"{type(value).__name__} {value!r}") from None
    if v < 1:
        raise ValueError(f"{name} must be >= 1 pixel, got {v}")
    return int(v)


def _real(name: str, value) -> float:
    """A finite real number as a float (TypeError for another type)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return float(value)


def _frame_vector(name: str, value, basis: bool):
    """A frame vector checked to be a finite [..., 3] array (and, for a ``basis`` vector,
    non-zero), a list or tuple made a float32 array; a traced or abstract one unchecked."""
    if isinstance(value, (list, tuple)):
        try:
            value = jnp.asarray(value, jnp.float32)
        except (TypeError, ValueError):
            raise TypeError(f"{name} must be a float 3-vector, got a {type(value).__name__} "
                            "of non-numbers") from None
    if isinstance(value, (jax.core.Tracer, jax.ShapeDtypeStruct)):
        return value
    try:
        if not isinstance(value, (np.ndarray, jax.Array)):
            raise TypeError
        v = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a float 3-vector, got {type(value).__name__}") from None
    if v.ndim < 1 or v.shape[-1] != 3:
        raise ValueError(f"{name} must be a 3-vector, shape [3], got shape {v.shape}")
    shown = v.tolist() if v.size <= 3 else f"a stack of shape {v.shape}"
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be finite, got {shown}")
    if basis and not np.all(np.any(v != 0, axis=-1)):
        raise ValueError(f"{name} must be a non-zero vector, got {shown}")
    return value


def _flatten_with_keys(camera: Camera):
    return ([(jax.tree_util.GetAttrKey(n), getattr(camera, n)) for n in FRAME],
            tuple(getattr(camera, n) for n in STATIC))


def _flatten(camera: Camera):
    return [getattr(camera, n) for n in FRAME], tuple(getattr(camera, n) for n in STATIC)


def _unflatten(static, leaves) -> Camera:
    """A camera from its leaves, unchecked: inside JAX's transformations the leaves are
    tracers, gradients or placeholders (None, object()), not a camera's vectors."""
    camera = object.__new__(Camera)
    for name, value in zip(FRAME + STATIC, (*leaves, *static), strict=True):
        object.__setattr__(camera, name, value)
    return camera


jax.tree_util.register_pytree_with_keys(Camera, _flatten_with_keys, _unflatten, _flatten)


@struct.dataclass
class Rays:
    """A batch of rays and their chord through the volume box.

    Attributes:
      origins: float32, ray origins, [R, 3].
      directions: float32, unit directions, [R, 3].
      t_near: float32, entry distance (>= 0; 0 when the origin is inside the box), [R].
      t_far: float32, exit distance, [R].
      hit: bool, the ray meets the box, [R].
    """

    origins: jnp.ndarray
    directions: jnp.ndarray
    t_near: jnp.ndarray
    t_far: jnp.ndarray
    hit: jnp.ndarray


def generate_rays(camera: Camera, box_min, box_max) -> Rays:
    """Rays through every pixel centre of ``camera`` and their box chords.

    Args:
      camera: the camera (W x H pixels).
      box_min, box_max: float, world box corners (x, y, z), [3] each.

    Returns:
      Rays with R = W * H, row-major from the top-left pixel.
    """
    w, h = camera.width, camera.height
    # Pixel centres in normalized image-plane coordinates, y pointing up.
    px = (jnp.arange(w, dtype=jnp.float32) + 0.5) / w * 2.0 - 1.0
    py = 1.0 - (jnp.arange(h, dtype=jnp.float32) + 0.5) / h * 2.0
    aspect = w / h
    gx, gy = jnp.meshgrid(px, py)  # [H, W]
    gx, gy = gx.reshape(-1, 1), gy.reshape(-1, 1)
    if camera.orthographic:
        half_h = 0.5 * camera.ortho_height
        origins = camera.eye + gx * (half_h * aspect) * camera.right + gy * half_h * camera.up
        directions = jnp.broadcast_to(camera.forward, origins.shape)
    else:
        tan_half = math.tan(math.radians(camera.fov) / 2)
        d = camera.forward + gx * (tan_half * aspect) * camera.right + gy * tan_half * camera.up
        directions = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
        origins = jnp.broadcast_to(camera.eye, directions.shape)
    t_near, t_far, hit = intersect_box(origins, directions, box_min, box_max)
    return Rays(origins=origins, directions=directions, t_near=t_near, t_far=t_far, hit=hit)


def intersect_box(origins, directions, box_min, box_max):
    """Slab-method ray/box intersection.

    Args:
      origins: float32, [..., 3].
      directions: float32, [..., 3] (need not be unit; zero components are handled).
      box_min, box_max: float, box corners, [3].

    Returns:
      t_near: float32, entry parameter clamped to >= 0 (origin inside -> 0), [...].
      t_far: float32, exit parameter, [...] (equal to t_near where there is no hit).
      hit: bool, the ray meets the box in front of the origin, [...].
    """
    bmin = jnp.asarray(box_min, jnp.float32)
    bmax = jnp.asarray(box_max, jnp.float32)
    tiny = jnp.float32(1e-12)
    safe = jnp.where(jnp.abs(directions) < tiny, jnp.where(directions < 0, -tiny, tiny),
                     directions)
    inv = 1.0 / safe
    t0 = (bmin - origins) * inv
    t1 = (bmax - origins) * inv
    tmin = jnp.max(jnp.minimum(t0, t1), axis=-1)
    tmax = jnp.min(jnp.maximum(t0, t1), axis=-1)
    t_near = jnp.maximum(tmin, 0.0)
    hit = tmax > t_near
    t_far = jnp.where(hit, tmax, t_near)
    return t_near, t_far, hit


def sphere_views(n: int, *, seed_offset: float = 0.5) -> np.ndarray:
    """``n`` view directions spread evenly over the sphere (Fibonacci lattice).

    Returns:
      float64, (azimuth, elevation) in degrees, [n, 2]; elevations stay strictly inside
      (-90, 90) so :meth:`Camera.orbit` accepts them.

    ValueError, naming ``n``, unless it is an integer in [1, int32 max] whose views fit
    in memory (:func:`pixorjax.core.limits.check_count`).
    """
    n = limits.check_count(n, "n", limits.VIEW_BYTES, "views")  # int32, and memory
    i = np.arange(n, dtype=np.float64) + seed_offset
    z = 1.0 - 2.0 * i / n
    el = np.degrees(np.arcsin(np.clip(z, -1 + 1e-9, 1 - 1e-9)))
    el = np.clip(el, -89.0, 89.0)
    az = np.degrees((np.pi * (3.0 - np.sqrt(5.0)) * i) % (2 * np.pi))
    return np.stack([az, el], axis=-1)

