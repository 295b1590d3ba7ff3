"""Rendering maths: trilinear sampling, Eq. 1 compositing, Eq. 2 contributions, Eq. 4.

Everything here is pure jnp and undecorated; jit happens at the boundary, in the
factories of :mod:`pixorjax.renderer.exact`.

Batching convention: "dtype, meaning, [shape]"; R rays, n samples per ray, m colour
groups. Functions broadcast over leading dimensions unless stated otherwise.

Sampling: sample i of a ray sits at ``t_near + i * dt`` for ``i < n_valid``, with
``dt = step * volume.voxel_size``; positions past the chord are padding, stored as the
value ``PAD`` (below every group, so "no sample", alpha 0).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from pixorjax.core.camera import Rays
from pixorjax.core.tf import TransferFunction, classify, sample_colors

PAD = -1.0  # sample value past the end of a ray: below every colour group


# --------------------------------------------------------------------------- sampling

def trilinear(data, idx):
    """Trilinear interpolation at fractional voxel indices (clamped to the grid).

    Args:
      data: float32 (or integer codes, read as float32), volume, [Z, Y, X].
      idx: float32, (x, y, z) voxel-index coordinates, [..., 3].

    Returns:
      float32, interpolated values, [...].
    """
    nz, ny, nx = data.shape
    hi = jnp.array([nx - 1, ny - 1, nz - 1], jnp.float32)
    p = jnp.clip(idx, 0.0, hi)
    i0 = jnp.minimum(jnp.floor(p), jnp.maximum(hi - 1, 0)).astype(jnp.int32)
    f = p - i0
    x0, y0, z0 = i0[..., 0], i0[..., 1], i0[..., 2]
    fx, fy, fz = f[..., 0], f[..., 1], f[..., 2]
    flat = data.reshape(-1)
    # unsigned: JAX wraps no negative index, one select less per gather (faster when
    # timed, no script); limits.MAX_VOXELS keeps it in range
    base = ((z0 * ny + y0) * nx + x0).astype(jnp.uint32)
    sx, sy, sz = (1 if nx > 1 else 0), (nx if ny > 1 else 0), (nx * ny if nz > 1 else 0)

    def at(o):  # compact codes move 1 or 2 bytes, then become float32
        return flat[base + jnp.uint32(o)].astype(jnp.float32)

    def lerp(a, b, f):  # a + (b - a) f: exactly a where a == b (a plateau stays its value)
        return a + (b - a) * f

    c00, c10 = lerp(at(0), at(sx), fx), lerp(at(sy), at(sy + sx), fx)
    c01, c11 = lerp(at(sz), at(sz + sx), fx), lerp(at(sz + sy), at(sz + sy + sx), fx)
    return lerp(lerp(c00, c10, fy), lerp(c01, c11, fy), fz)


@struct.dataclass
class RayGeometry:
    """Per-ray sampling set-up in voxel-index space (derived from :class:`Rays`).

    Attributes:
      start: float32, index coordinates of sample 0, [R, 3].
      delta: float32, index-space increment per sample, [R, 3].
      n_valid: int32, samples inside the chord (0 for rays missing the box), [R].
    """

    start: jnp.ndarray
    delta: jnp.ndarray
    n_valid: jnp.ndarray


def ray_geometry(rays: Rays, data_shape, box_min, box_max, dt: float, n_max: int) -> RayGeometry:
    """Convert world rays into index-space sample positions.

    Args:
      rays: R rays with their box chords.
      data_shape: (Z, Y, X) of the volume.
      box_min, box_max: world box corners (x, y, z).
      dt: world distance between samples.
      n_max: the scene's maximum samples per ray (caps n_valid).
    """
    nz, ny, nx = data_shape
    bmin = jnp.asarray(box_min, jnp.float32)
    bmax = jnp.asarray(box_max, jnp.float32)
    scale = jnp.array([nx - 1, ny - 1, nz - 1], jnp.float32) / (bmax - bmin)
    p0 = rays.origins + rays.directions * rays.t_near[:, None]
    start = (p0 - bmin) * scale
    delta = rays.directions * (dt * scale)
    chord = jnp.maximum(rays.t_far - rays.t_near, 0.0)
    n = jnp.floor(chord / dt * (1 + 1e-6)).astype(jnp.int32) + 1
    n_valid = jnp.where(rays.hit, jnp.minimum(n, n_max), 0)
    return RayGeometry(start=start, delta=delta, n_valid=n_valid)


# --------------------------------------------------------------------------- compositing

def exclusive_transmittance(alpha, early_stop: float = 0.0):
    """T_i = prod_{j<i} (1 - alpha_j) along the last axis (Eq. 1), float32 [..., n].

    With ``early_stop > 0`` a sample whose incoming transmittance is already below
    ``early_stop`` gets T_i = 0 (early ray termination: that sample and all behind it are
    dropped). The error this adds to any channel is < early_stop.
    """
    t = jnp.cumprod(1.0 - alpha, axis=-1)
    t = jnp.concatenate([jnp.ones_like(t[..., :1]), t[..., :-1]], axis=-1)
    if early_stop > 0:
        t = jnp.where(t < early_stop, 0.0, t)
    return t


def composite(rgb, alpha, early_stop: float = 0.0):
    """Front-to-back compositing, Eq. 1.

    Args:
      rgb: float32, sample colours, [..., n, 3].
      alpha: float32, sample opacities, [..., n].
      early_stop: transmittance threshold for early ray termination (0 disables).

    Returns:
      float32, premultiplied RGBA, [..., 4].
    """
    w = alpha * exclusive_transmittance(alpha, early_stop)
    color = jnp.sum(w[..., None] * rgb, axis=-2)
    return jnp.concatenate([color, jnp.sum(w, axis=-1, keepdims=True)], axis=-1)


def group_contributions(ids, alpha, m: int, early_stop: float = 0.0):
    """Each group's alpha contribution along a ray, Eq. 2.

    Args:
      ids: int32, colour-group ids 0..m, [..., n].
      alpha: float32, opacities, [..., n].
      m: number of groups.

    Returns:
      contrib: float32, sum over the group's samples of alpha_i T_i, [..., m].
      transmittance: float32, 1 - alpha_acc of the ray, [...].
    """
    w = alpha * exclusive_transmittance(alpha, early_stop)
    contrib = jnp.stack([jnp.sum(jnp.where(ids == g, w, 0.0), axis=-1)
                         for g in range(1, m + 1)], axis=-1)
    return contrib, 1.0 - jnp.sum(w, axis=-1)


def recolor(contrib, colors):
    """Pixel RGB from group contributions and group colours, Eq. 2: float32 [..., 3].

    Args:
      contrib: float32, group contributions, [..., m].
      colors: float32, group colours, [m, 3].
    """
    # An unrolled sum over the m groups: one fused elementwise pass, about twice as fast
    # on CPU as the skinny [R, m] x [m, 3] matrix product.
    out = contrib[..., 0:1] * colors[0]
    for g in range(1, colors.shape[-2]):
        out = out + contrib[..., g:g + 1] * colors[g]
    return out


def group_counts(ids, m: int):
    """Samples of each group on each ray, int32 [..., m] (the n_i of Eq. 4)."""
    return jnp.stack([jnp.sum(ids == g, axis=-1, dtype=jnp.int32) for g in range(1, m + 1)],
                     axis=-1)


# --------------------------------------------------------------------------- Eq. 4

def num_bits(n: int) -> int:
    """Bits needed to write the integer n >= 0 (at least 1; exact for any n, where a
    float log2 is one short from 2^49 on)."""
    return max(1, int(n).bit_length())


def fast_pow(base, exponent, max_exponent: int):
    """base ** exponent by exponentiation by squaring: O(log max_exponent) multiplies.

    Args:
      base: float32, [...].
      exponent: int32, 0 <= exponent <= max_exponent, [...] (broadcast with base).
      max_exponent: static bound (the scene's samples per ray) fixing the loop length.

    Only products of values in [0, 1] occur, so the result is finite for base in [0, 1]
    (it underflows to 0 gracefully) and so is its gradient.
    """
    e = jnp.asarray(exponent, jnp.int32)
    result = jnp.ones(jnp.broadcast_shapes(jnp.shape(base), e.shape), jnp.float32)
    b = jnp.asarray(base, jnp.float32)
    for bit in range(num_bits(max_exponent)):
        result = jnp.where((e >> bit) & 1, result * b, result)
        if bit + 1 < num_bits(max_exponent):
            b = b * b
    return result


def eq4_transmittance(counts, group_alpha, max_samples: int):
    """Approximate 1 - alpha_acc of a ray from its group counts, Eq. 4.

    ``prod_g (1 - alpha_g) ** n_g`` with O(m log n) multiplies.

    Args:
      counts: int32, samples per group on each ray, [..., m].
      group_alpha: float32, one alpha per group (e.g. :func:`group_mean_alpha`), [..., m].
      max_samples: static, the scene's maximum samples per ray.

    Returns:
      float32, approximate transmittance 1 - alpha_acc, [...].
    """
    return jnp.prod(fast_pow(1.0 - group_alpha, counts, max_samples), axis=-1)


# --------------------------------------------------------------------------- ray order

def bucket_positions(keys, num_buckets: int):
    """Stable counting sort: the position of each item when sorted by an integer key.

    Args:
      keys: int32, bucket of each item in 0..num_buckets-1, [R].
      num_buckets: static.

    Returns:
      int32, position of each item in the sorted order (a permutation of 0..R-1), [R].
      Much cheaper than ``argsort`` on CPU for a few dozen buckets.
    """
    onehot = keys[:, None] == jnp.arange(num_buckets, dtype=keys.dtype)[None, :]  # [R, B]
    counts = onehot.sum(0, dtype=jnp.int32)
    offsets = jnp.cumsum(counts) - counts
    rank = jnp.cumsum(onehot, axis=0, dtype=jnp.int32) - 1  # rank within own bucket
    return offsets[keys] + jnp.take_along_axis(rank, keys[:, None], axis=1)[:, 0]


# --------------------------------------------------------------------------- marching

def composite_block(rgb, trans, ids, alpha, colors, early_stop: float = 0.0):
    """Front-to-back compositing (Eq. 1) of S consecutive samples per ray, unrolled.

    Args:
      rgb: float32, accumulated premultiplied colour, [R, 3].
      trans: float32, transmittance before the block, [R].
      ids: int32, group ids of the block's samples, [R, S].
      alpha: float32, their opacities (0 for samples to skip), [R, S].
      colors: float32, group colours, [m, 3].
      early_stop: rays whose transmittance fell below it take no more samples.

    Returns:
      (rgb, trans) after the block.
    """
    col = sample_colors(ids, colors)  # [R, S, 3]
    for s in range(ids.shape[-1]):
        a = alpha[:, s]
        if early_stop > 0:
            a = jnp.where(trans >= early_stop, a, 0.0)
        rgb = rgb + (trans * a)[:, None] * col[:, s]
        trans = trans * (1.0 - a)
    return rgb, trans


def sample_block(sampler, geom: RayGeometry, k, first, last):
    """Values of samples ``k`` (absolute indices, int32 [R, S]) on each ray, PAD outside
    [first, last): float32 [R, S]. The one place sample positions are computed, shared by
    the streaming render and the cached sampling pass.

    The two are compiled separately, so XLA may contract a multiply-add differently and
    a position can differ by one float ulp; a sample that lies within ~1e-6 of a group
    edge can then land in the neighbouring group (about 1 pixel in 10^4-10^5 here)."""
    idx = geom.start[:, None, :] + k[..., None].astype(jnp.float32) * geom.delta[:, None, :]
    keep = (k >= first[:, None]) & (k < last[:, None])
    return jnp.where(keep, sampler(idx), PAD)


def collect_samples(sampler, geom: RayGeometry, n_max: int, *, block: int = 16, first=None,
                    last=None):
    """All sample values of each ray, float32 [R, n_max] (PAD outside [first, last)); the
    blocks that no ray of the batch reaches are not sampled."""
    r = geom.n_valid.shape[0]
    first = jnp.zeros((r,), jnp.int32) if first is None else first
    last = geom.n_valid if last is None else last
    offs = jnp.arange(block, dtype=jnp.int32)
    n_blocks = -(-n_max // block)

    some = first < last  # rays with a range; the blocks outside every range stay PAD
    lo = jnp.min(jnp.where(some, first, n_max))
    hi = jnp.max(jnp.where(some, last, 0))

    def body(_, j0):
        k = jnp.broadcast_to(j0 + offs[None, :], (r, block))
        inside = (j0 + block > lo) & (j0 < hi)
        return None, jax.lax.cond(inside, lambda: sample_block(sampler, geom, k, first, last),
                                  lambda: jnp.full((r, block), PAD, jnp.float32))

    _, v = jax.lax.scan(body, None, jnp.arange(n_blocks, dtype=jnp.int32) * block)
    return v.transpose(1, 0, 2).reshape(r, n_blocks * block)[:, :n_max]


@dataclasses.dataclass(frozen=True)
class MarchConfig:
    """Static settings of :func:`march`.

    Attributes:
      block: S, samples per ray per loop iteration.
      early_stop: transmittance threshold for early ray termination (0 disables).
      differentiable: a fixed-length ``lax.scan`` over ceil(n_max / S) blocks (reverse-mode
        differentiable); otherwise a ``lax.while_loop`` that ends once every ray of the batch
        is done or terminated (faster, forward only).
      step: the sample spacing in voxels (the TF's opacities are corrected to it,
        :func:`pixorjax.core.tf.opacity_correction`).
    """

    block: int = 16
    early_stop: float = 0.0
    differentiable: bool = False
    step: float = 1.0


def march(sampler, tf: TransferFunction, geom: RayGeometry, n_max: int,
          cfg: MarchConfig = MarchConfig(), *, first=None, last=None):
    """Exact DVR (Eq. 1) of a batch of rays, marching front to back S samples at a time.

    Ray r takes samples ``first[r] + j`` for ``j = 0, 1, ...`` while below ``last[r]``
    (default the whole chord: 0 and ``n_valid``).

    Args:
      sampler: maps float32 index coordinates [R, S, 3] to values [R, S].
      tf: transfer function.
      geom: ray set-up for R rays.
      n_max: static, maximum samples per ray.
      cfg: static, the block, early stop, loop form and step (:class:`MarchConfig`).
      first, last: int32, each ray's sample range [first, last), [R] each.

    Returns:
      float32, premultiplied RGBA, [R, 4].
    """
    block, early_stop, step = cfg.block, cfg.early_stop, cfg.step
    r = geom.n_valid.shape[0]
    first = jnp.zeros((r,), jnp.int32) if first is None else first
    last = geom.n_valid if last is None else last
    offs = jnp.arange(block, dtype=jnp.int32)

    def body(carry, j0):
        rgb, trans = carry
        k = first[:, None] + j0 + offs[None, :]  # [R, S] absolute sample index
        v = sample_block(sampler, geom, k, first, last)
        ids, alpha = classify(v, tf, step)
        return composite_block(rgb, trans, ids, alpha, tf.colors, early_stop), None

    init = (jnp.zeros((r, 3), jnp.float32), jnp.ones((r,), jnp.float32))
    if cfg.differentiable:
        n_blocks = -(-n_max // block)
        (rgb, trans), _ = jax.lax.scan(body, init, jnp.arange(n_blocks, dtype=jnp.int32) * block)
    else:
        length = jnp.max(last - first)

        def cond(state):
            j0, (_, trans) = state
            go = j0 < length
            if early_stop > 0:
                go = go & jnp.any((trans >= early_stop) & (first + j0 < last))
            return go

        def loop(state):
            j0, carry = state
            carry, _ = body(carry, j0)
            return j0 + block, carry

        _, (rgb, trans) = jax.lax.while_loop(cond, loop, (jnp.int32(0), init))
    return jnp.concatenate([rgb, (1.0 - trans)[:, None]], axis=-1)
