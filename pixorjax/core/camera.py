"""Cameras, ray generation and ray-box intersection.

Batching convention: arrays are "dtype, meaning, [shape]"; R is the number of rays.
Rays are generated in row-major pixel order (ray ``r`` is pixel ``(r // W, r % W)``),
row 0 at the top of the image.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
from flax import struct

from pixorjax.core import limits


@struct.dataclass
class Camera:
    """A pinhole (perspective) or orthographic camera.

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
    width: int = struct.field(pytree_node=False, default=256)
    height: int = struct.field(pytree_node=False, default=256)
    fov: float = struct.field(pytree_node=False, default=30.0)
    orthographic: bool = struct.field(pytree_node=False, default=False)
    ortho_height: float = struct.field(pytree_node=False, default=2.0)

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
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    i = np.arange(n, dtype=np.float64) + seed_offset
    z = 1.0 - 2.0 * i / n
    el = np.degrees(np.arcsin(np.clip(z, -1 + 1e-9, 1 - 1e-9)))
    el = np.clip(el, -89.0, 89.0)
    az = np.degrees((np.pi * (3.0 - np.sqrt(5.0)) * i) % (2 * np.pi))
    return np.stack([az, el], axis=-1)
