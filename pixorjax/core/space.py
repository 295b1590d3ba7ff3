"""Empty-space skipping: which samples of a ray can hold no sample of any colour group.

Everything here is exact: a sample is skipped only when it is proved to lie below the
palette's first edge (``threshold``), so an image with skipping equals the one without
(up to the float rounding of sample positions, which the one-brick dilation absorbs).
Two ways to find each ray's range [first, last) of samples that may matter, each a grid
built once per volume and threshold (:mod:`pixorjax.renderer.exact` caches it) and a pass
over the rays:

* ``leap`` (the default): a Chebyshev distance grid of bricks (:func:`leap_grid`); a ray
  leaps from each end over the empty cube around its brick (:func:`leap_ranges`), a few
  steps per ray, as "proximity clouds" do.
* ``probe``: the occupancy grid dilated to the probe spacing (:func:`probe_grid`), probed
  at fixed strides along the whole chord (:func:`probe_ranges`).

Pure jnp, undecorated; "dtype, meaning, [shape]" as in :mod:`pixorjax.core.dvr`.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from pixorjax.core.dvr import RayGeometry

LEAP_EPS = 1e-3  # voxels: margin of a leap inside its empty cube (positions round by ~1e-5)


# --------------------------------------------------------------------------- bricks

def _dilate(occ, d: int):
    """bool grid dilated by ``d`` bricks in every direction (Chebyshev), separably."""
    for axis, size in enumerate(occ.shape):
        pad = [(0, 0)] * 3
        pad[axis] = (d, d)
        o = jnp.pad(occ, pad)
        occ = functools.reduce(jnp.logical_or, [jax.lax.slice_in_dim(o, i, i + size, axis=axis)
                                                for i in range(2 * d + 1)])
    return occ


def occupancy(data, threshold, brick: int, dilation: int = 1, scale: float = 1.0):
    """Bricks that may hold a sample at or above ``threshold``, dilated by ``dilation``
    bricks. ``data`` may be a compact volume's codes: a value is ``code * scale``, a
    map that keeps the order, so the map of the brick's largest code bounds every sample
    in it.

    A trilinear sample inside brick b only reads voxels in [b B, (b + 1) B] per axis, so
    the max over that range bounds it; the grid takes the max over the brick and the
    next one ([b B, (b + 2) B), which holds the shared face (b + 1) B, clipped at the
    edge): looser, one reduction. The dilation covers samples between two probes of
    :func:`probe_ranges`, or positions that round into the next brick
    (:func:`leap_grid`).

    Returns:
      bool, [ceil(Z / B), ceil(Y / B), ceil(X / B)].
    """
    nz, ny, nx = data.shape
    b = brick
    gz, gy, gx = (-(-n // b) for n in (nz, ny, nx))
    # the max over each brick, read in place (a padded copy of a 1024^3 volume would cost
    # its bytes again); the part of a brick past the edge holds no voxel
    low = jnp.array(-jnp.inf if jnp.issubdtype(data.dtype, jnp.floating) else 0, data.dtype)
    blocks = jax.lax.reduce_window(jax.lax.stop_gradient(data), low, jax.lax.max,
                                   (b, b, b), (b, b, b),
                                   [(0, g * b - n) for g, n in zip((gz, gy, gx), (nz, ny, nx),
                                                                   strict=True)])  # no grad
    # include the shared face (voxel (b + 1) B) of the next brick: an OR of the bricks'
    # tests (x -> x * scale is monotone, so this is the test of their max), on bools, a
    # quarter of a float32 grid's bytes
    hit = blocks.astype(jnp.float32) * scale >= threshold
    nxt = jnp.pad(hit, ((0, 1), (0, 1), (0, 1)), mode="edge")
    occ = hit
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                occ = occ | nxt[dz:dz + gz, dy:dy + gy, dx:dx + gx]
    return _dilate(occ, dilation)  # by ``dilation`` bricks in every direction


def chebyshev_distance(occ, cap: int):
    """uint8, Chebyshev distance in bricks from each brick to the nearest occupied one
    (0 on occupied bricks), capped at ``cap`` (static, 1..255; also where none is
    occupied), [gz, gy, gx]: every brick closer than d to a brick of distance d is empty.
    ``cap - 1`` one-brick dilations, in a loop that holds two grids at a time (unrolled,
    XLA kept every step's grids: 1.9 GiB more for a 512^3 grid of bricks)."""
    if not 1 <= cap <= 255:
        raise ValueError(f"cap must be in 1..255 bricks, got {cap}")

    def step(k, state):
        dist, cur = state
        cur = _dilate(cur, 1)
        return jnp.where(cur & (dist == cap), k.astype(jnp.uint8), dist), cur

    dist = jnp.where(occ, 0, cap).astype(jnp.uint8)
    return jax.lax.fori_loop(1, cap, step, (dist, occ))[0]


# --------------------------------------------------------------------------- leaping

def leap_grid(data, threshold, brick: int, cap: int, scale: float = 1.0):
    """The grid of :func:`leap_ranges`: :func:`chebyshev_distance` (capped at ``cap``
    bricks) of the :func:`occupancy` grid dilated by one brick, uint8 [gz, gy, gx]. The
    dilation covers a sample whose position rounds differently in the marcher than here
    (one float ulp can move it into the next brick)."""
    return chebyshev_distance(occupancy(data, threshold, brick, dilation=1, scale=scale), cap)


def _leap(grid, brick: int, geom: RayGeometry, k, sign: int, iters: int):
    """March every ray from sample ``k`` (int32 [R]) in direction ``sign`` (+1 or -1) by
    leaps over empty bricks, until it stands in a brick of distance 0, leaves
    [0, n_valid), or ``iters`` leaps were taken (a while loop that ends once every ray
    has stopped). Every sample passed over is in an empty brick.

    At distance d >= 1 the cube of bricks within d - 1 of the ray's brick c is empty.
    It spans voxels [(c - d + 1) B, (c + d) B) per axis, and the position lies in
    [c B, (c + 1) B), so every point within (d - 1) B of it along each axis is inside:
    the samples k .. k + j with j = floor(((d - 1) B - eps) / max_axis |delta|) are
    empty, and the ray goes on from k + j + 1 (at least one sample: its own brick is
    empty). Returns int32 [R]: where each ray stopped."""
    gz, gy, gx = grid.shape
    flat = grid.reshape(-1)
    top = jnp.array([gx - 1, gy - 1, gz - 1], jnp.int32)
    # samples per voxel along the limiting axis (padding rays have no delta, and no samples)
    inv = 1.0 / jnp.maximum(jnp.max(jnp.abs(geom.delta), axis=-1), 1e-30)
    n = geom.n_valid

    def body(state):
        i, k, done = state
        idx = geom.start + k[:, None].astype(jnp.float32) * geom.delta
        cell = jnp.clip(jnp.floor(idx * (1.0 / brick)).astype(jnp.int32), 0, top)
        d = flat.at[(cell[:, 2] * gy + cell[:, 1]) * gx + cell[:, 0]].get(
            mode="promise_in_bounds").astype(jnp.float32)
        done = done | (k < 0) | (k >= n) | (d == 0)
        j = jnp.maximum(jnp.floor(((d - 1.0) * brick - LEAP_EPS) * inv), 0.0).astype(jnp.int32)
        return i + 1, jnp.where(done, k, k + sign * (j + 1)), done

    def cond(state):
        return (state[0] < iters) & ~jnp.all(state[2])

    _, k, _ = jax.lax.while_loop(cond, body, (jnp.int32(0), k, jnp.zeros(k.shape, bool)))
    return k


def leap_ranges(grid, geom: RayGeometry, brick: int, iters: int):
    """Per-ray sample range [first, last) that holds every sample at or above the
    threshold of ``grid`` (:func:`leap_grid`): each ray leaps in from its front and from
    its back (:func:`_leap`, at most ``iters`` leaps each; a ray that has not arrived
    keeps where it got to, still a bound).

    Returns:
      first, last: int32, [R] (first == last == 0 for a ray that meets nothing).
    """
    n = geom.n_valid
    first = jnp.minimum(_leap(grid, brick, geom, jnp.zeros_like(n), 1, iters), n)
    last = jnp.clip(_leap(grid, brick, geom, n - 1, -1, iters) + 1, 0, n)
    empty = first >= last
    return jnp.where(empty, 0, first).astype(jnp.int32), jnp.where(empty, 0, last).astype(jnp.int32)


# --------------------------------------------------------------------------- probing

def _probe(occ, brick: int, geom: RayGeometry, base, stride: int, count: int):
    """Probe the dilated occupancy grid at samples ``base + i * stride``, i < count.

    Returns the first and last occupied probe number (count / -1 where none), int32 [R].
    One fori_loop step per probe, vectorized over the rays (contiguous, cheap)."""
    gz, gy, gx = occ.shape
    flat = occ.reshape(-1)
    r = geom.n_valid.shape[0]

    def step(i, state):
        first, last = state
        k = base + i * stride
        idx = geom.start + k[:, None].astype(jnp.float32) * geom.delta
        cell = jnp.floor(idx * (1.0 / brick)).astype(jnp.int32)
        cx = jnp.clip(cell[:, 0], 0, gx - 1)
        cy = jnp.clip(cell[:, 1], 0, gy - 1)
        cz = jnp.clip(cell[:, 2], 0, gz - 1)
        hit = flat.at[(cz * gy + cy) * gx + cx].get(mode="promise_in_bounds")
        hit = hit & (k < geom.n_valid)
        return jnp.where(hit, jnp.minimum(first, i), first), jnp.where(hit, i, last)

    init = (jnp.full((r,), count, jnp.int32), jnp.full((r,), -1, jnp.int32))
    return jax.lax.fori_loop(0, count, step, init)


def probe_spacing(brick: int, step: float, probe: int) -> tuple[int, int]:
    """(stride, dilation) of :func:`ray_ranges`: samples between two probes, and the
    bricks the :func:`occupancy` grid must be dilated by to cover them."""
    stride = max(1, int(math.floor(probe * brick / step)))
    return stride, max(1, math.ceil(stride * step / brick))


def probe_grid(data, threshold, brick: int, step: float, probe: int, scale: float = 1.0):
    """The grid of :func:`probe_ranges`: :func:`occupancy` dilated to cover the samples
    between two probes (:func:`probe_spacing`), bool [gz, gy, gx]."""
    _, dilation = probe_spacing(brick, step, probe)
    return occupancy(data, threshold, brick, dilation=dilation, scale=scale)


def probe_ranges(occ, geom: RayGeometry, brick: int, step: float, n_max: int, probe: int = 1):
    """Per-ray sample range [first, last) that holds every sample at or above the
    threshold of ``occ`` (:func:`probe_grid` of the same brick, step and probe).

    Probes of the grid spaced ``stride = floor(probe * brick / step)`` samples apart
    bound the samples: index-space moves per sample are <= step per axis, so a sample
    between two probes lies within ``ceil(stride * step / brick)`` bricks of the earlier
    probe's, which is the grid's dilation. (A two-level variant with coarse bricks first
    probed less but bounded the ranges more loosely, and was slower overall.)

    Args:
      occ: bool, :func:`probe_grid`, [gz, gy, gx].
      geom: R rays.
      brick, step, n_max: brick size (voxels), sample step (voxel units), n.
      probe: probe spacing in bricks (fewer probes, a more dilated grid).

    Returns:
      first, last: int32, [R] (first == last == 0 for a ray that meets nothing).
    """
    stride, _ = probe_spacing(brick, step, probe)
    fp, lp = _probe(occ, brick, geom, jnp.zeros_like(geom.n_valid), stride,
                    -(-n_max // stride) + 1)
    any_hit = lp >= 0
    first = jnp.where(any_hit, fp * stride, 0)
    last = jnp.where(any_hit, jnp.minimum((lp + 1) * stride + 1, geom.n_valid), 0)
    return first.astype(jnp.int32), last.astype(jnp.int32)
