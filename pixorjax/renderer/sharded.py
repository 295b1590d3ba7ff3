"""The exact renderer on many devices with JAX's own sharding.

Two ways to split one frame over the devices of a 1-D mesh (:func:`device_mesh`):

- :func:`make_sharded_render_fn`: the **rays** are sharded, the volume replicated (every
  device holds the whole volume). Ray i goes to device i mod D, so every device gets
  rays from the whole image and about the same work.
- :func:`make_bricked_render_fn`: the **volume** is split along z into one slab per
  device (:func:`shard_volume`; no device holds the whole volume). Every device marches
  every ray over the samples that lie in its slab, composites them front to back into a
  premultiplied (colour, transmittance) pair, and the pairs are combined in each ray's
  depth order with the associative "over" operator, in a tree reduction over the devices
  (log2 D rounds of ``ppermute``; never a gather of samples).

Both give the image of :func:`pixorjax.renderer.exact.make_render_fn` up to float rounding
(tested on 8 simulated CPU devices), and every device ends with the whole image, so the
same call works across processes (``jax.distributed.initialize``).

Jit boundary: factories close over the static settings and the mesh; the per-device
work is the single-device renderer's (:func:`pixorjax.renderer.exact.march_rays`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from pixorjax.core import dvr as R
from pixorjax.core.camera import Camera
from pixorjax.core.tf import TransferFunction
from pixorjax.core.volume import Volume
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.exact import map_chunks, march_rays, sampler_of, view_geometry
from pixorjax.renderer.mesh import AXIS, device_mesh
from pixorjax.renderer.mesh import mesh_size as _axis_size
from pixorjax.renderer.samples import (
    ForegroundSamples,
    ViewSamples,
    make_contributions_fn,
    recomposite_rows,
)
from pixorjax.renderer.skipping import ranges_of, space_ranges


def _interleave(x, d: int):
    """Rows [R', ...] (R' a multiple of d) reordered so that the i-th of d equal blocks
    holds rows i, i + d, i + 2d, ...: [R', ...]."""
    return x.reshape((-1, d) + x.shape[1:]).swapaxes(0, 1).reshape(x.shape)


def _deinterleave(x, d: int):
    return x.reshape((d, -1) + x.shape[1:]).swapaxes(0, 1).reshape(x.shape)


def make_sharded_render_fn(cfg: RenderConfig | None = None, mesh: Mesh | None = None):
    """Exact DVR with the rays sharded over ``mesh`` (default :func:`device_mesh`) and the
    volume replicated: ``fn(volume, camera, tf) -> float32 premultiplied RGBA
    [H, W, 4]``, jitted, the image on every device. The empty-space grid is built on
    every device in every call (no cache across calls here)."""
    cfg = RenderConfig() if cfg is None else cfg
    mesh = device_mesh() if mesh is None else mesh
    d = _axis_size(mesh)

    def local(volume, start, delta, n_valid, tf):
        geom, n_max, first, last = _local_rays(volume, start, delta, n_valid, tf.edges[0], cfg)
        rgba = march_rays(sampler_of(volume), geom, first, last, tf, n_max, cfg)
        return jax.lax.all_gather(rgba, AXIS, tiled=True)  # every device: every ray

    def fn(volume: Volume, camera: Camera, tf: TransferFunction):
        _, geom, _ = view_geometry(volume, camera, cfg)
        r = geom.n_valid.shape[0]
        rows = [_interleave(_pad_rows(x, r + (-r) % d), d)  # padding rays: no samples
                for x in (geom.start, geom.delta, geom.n_valid)]
        out = jax.shard_map(local, mesh=mesh, in_specs=(P(), P(AXIS), P(AXIS), P(AXIS), P()),
                            out_specs=P(), check_vma=False)(volume, *rows, tf)
        return _deinterleave(out, d)[:r].reshape(camera.height, camera.width, 4)

    return jax.jit(fn)


def _pad_rows(x, rows: int, value=0):
    return jnp.pad(x, ((0, rows - x.shape[0]),) + ((0, 0),) * (x.ndim - 1),
                   constant_values=value)


def _local_rays(volume, start, delta, n_valid, threshold, cfg: RenderConfig):
    """(geometry, n, first, last) of a device's rays: their sample ranges that skip the
    empty space (the grid built on this device)."""
    geom = R.RayGeometry(start=start, delta=delta, n_valid=n_valid)
    n_max = volume.max_samples(cfg.step)
    first, last = ranges_of(volume, threshold, geom, n_max, cfg)
    return geom, n_max, first, last


def make_sharded_sample_fn(cfg: RenderConfig | None = None, mesh: Mesh | None = None):
    """The sampling pass with the rays sharded over ``mesh`` (the volume replicated):
    ``fn(volume, camera, edges) -> ViewSamples``, jitted; its ``values`` stay split over
    the devices by rows (contiguous blocks of the image's rows, no gather), the same
    values as :func:`pixorjax.renderer.samples.make_sample_fn`'s."""
    cfg = RenderConfig() if cfg is None else cfg
    mesh = device_mesh() if mesh is None else mesh
    d = _axis_size(mesh)

    def local(volume, start, delta, n_valid, edges):
        _, n_max, first, last = _local_rays(volume, start, delta, n_valid, edges[0], cfg)
        sampler = sampler_of(volume)

        def one(xs):
            g = R.RayGeometry(start=xs[0], delta=xs[1], n_valid=xs[2])
            return R.collect_samples(sampler, g, n_max, block=cfg.block, first=xs[3],
                                     last=xs[4])

        return map_chunks(one, (start, delta, n_valid, first, last), max(1, cfg.chunk // 4),
                          (0.0, 0.0, 0, 0, 0))

    def fn(volume: Volume, camera: Camera, edges):
        rays, geom, _ = view_geometry(volume, camera, cfg)
        r = geom.n_valid.shape[0]
        rows = [_pad_rows(x, r + (-r) % d) for x in (geom.start, geom.delta, geom.n_valid)]
        values = jax.shard_map(local, mesh=mesh, in_specs=(P(), P(AXIS), P(AXIS), P(AXIS), P()),
                               out_specs=P(AXIS), check_vma=False)(volume, *rows, edges)
        return ViewSamples(values=values[:r], hit=rays.hit, width=camera.width,
                           height=camera.height)

    return jax.jit(fn)


def make_sharded_contributions_fn(cfg: RenderConfig | None = None, mesh: Mesh | None = None):
    """Eq. 2's terms from cached samples with the rays split over ``mesh``:
    ``fn(values [R, n], tf) -> (contrib [R, m], trans [R], counts [R, m])``, jitted, each
    split over the devices by rows like ``values`` (contiguous blocks); the one-device
    :func:`pixorjax.renderer.samples.make_contributions_fn`'s terms."""
    mesh = device_mesh() if mesh is None else mesh
    d = _axis_size(mesh)
    inner = make_contributions_fn(RenderConfig() if cfg is None else cfg)

    def fn(values, tf: TransferFunction):
        r = values.shape[0]
        out = jax.shard_map(inner, mesh=mesh, in_specs=(P(AXIS), P()), out_specs=P(AXIS),
                            check_vma=False)(_pad_rows(values, r + (-r) % d, R.PAD), tf)
        return tuple(x[:r] for x in out)

    return jax.jit(fn)


def make_sharded_recomposite_fn(cfg: RenderConfig | None = None, mesh: Mesh | None = None):
    """The exact re-render from cached samples with the foreground rays split over
    ``mesh`` (row i on device i mod D, so every device gets short and long rays):
    ``fn(fg, tf) -> float32 RGBA [R, 4]``, jitted, on every device (each device
    scatters its rays into the image, then one ``psum``); the same image as
    :func:`pixorjax.renderer.samples.make_recomposite_fn`'s."""
    cfg = RenderConfig() if cfg is None else cfg
    mesh = device_mesh() if mesh is None else mesh
    d = _axis_size(mesh)

    def fn(fg: ForegroundSamples, tf: TransferFunction):
        f = fg.values.shape[0]
        rows = f + (-f) % d  # padding rows: no samples, an index past the image (dropped)
        parts = (_pad_rows(fg.values, rows, R.PAD), _pad_rows(fg.length, rows),
                 _pad_rows(fg.index, rows, fg.num_rays))

        def local(values, length, index, tf):
            rgba = recomposite_rows(values, length, tf, cfg)
            img = jnp.zeros((fg.num_rays, 4), jnp.float32).at[index].set(rgba, mode="drop")
            return jax.lax.psum(img, AXIS)

        return jax.shard_map(local, mesh=mesh, in_specs=(P(AXIS), P(AXIS), P(AXIS), P()),
                             out_specs=P(), check_vma=False)(
            *(_interleave(x, d) for x in parts), tf)

    return jax.jit(fn)


# --------------------------------------------------------------------------- bricks

@struct.dataclass
class BrickedVolume:
    """A volume split along z over the devices of a mesh (:func:`shard_volume`).

    Attributes:
      slabs: the voxels (float32 values or a compact volume's codes), [D * Zs, Y, X],
        sharded along axis 0 over the mesh: device i holds slices [i Zs, (i + 1) Zs) of
        the volume (the last slab padded with copies of the last slice).
      meta: static, the volume without its voxels (``data`` a ``jax.ShapeDtypeStruct`` of
        the full [Z, Y, X]): its box, spacing, value scale and name.
    """

    slabs: jax.Array
    meta: Volume = struct.field(pytree_node=False)

    @property
    def slab(self) -> int:
        """Zs, slices per device."""
        return int(self.slabs.shape[0]) // int(self.slabs.sharding.mesh.devices.size)


def shard_volume(volume: Volume, mesh: Mesh | None = None) -> BrickedVolume:
    """``volume`` split along z into one slab per device of ``mesh`` (default
    :func:`device_mesh`), each device's slab read from the host array on its own, so no
    device ever holds the whole volume (a ``np.memmap`` is read slab by slab)."""
    mesh = device_mesh() if mesh is None else mesh
    d = _axis_size(mesh)
    data = volume.data  # numpy, a memory map or a jax array: sliced per device
    nz = int(data.shape[0])
    zs = -(-nz // d)

    def piece(index):  # index: the slices of the global [D * Zs, Y, X] this device holds
        z = index[0]
        lo, hi = z.start or 0, z.stop if z.stop is not None else d * zs
        rows = np.minimum(np.arange(lo, hi), nz - 1)  # past the end: the last slice
        return np.ascontiguousarray(np.asarray(data[rows[0]:rows[-1] + 1])[rows - rows[0]])

    shape = (d * zs,) + tuple(int(n) for n in data.shape[1:])
    slabs = jax.make_array_from_callback(shape, NamedSharding(mesh, P(AXIS)), piece)
    meta = volume.replace(data=jax.ShapeDtypeStruct(tuple(data.shape), slabs.dtype), lut=None)
    return BrickedVolume(slabs=slabs, meta=meta)


def _slab_range(geom: R.RayGeometry, lo, hi):
    """[k0, k1) int32 [R]: a superset of the samples k whose z index lies in [lo, hi)
    (one sample of margin each side; rays parallel to the slabs keep the whole chord)."""
    sz, dz = geom.start[:, 2], geom.delta[:, 2]
    flat = jnp.abs(dz) < 1e-12
    safe = jnp.where(flat, 1.0, dz)
    ka, kb = (lo - sz) / safe, (hi - sz) / safe
    k0 = jnp.floor(jnp.clip(jnp.minimum(ka, kb), -1.0, 2.0 ** 30)) - 1
    k1 = jnp.ceil(jnp.clip(jnp.maximum(ka, kb), -1.0, 2.0 ** 30)) + 2
    k0 = jnp.where(flat, 0, jnp.clip(k0, 0, geom.n_valid)).astype(jnp.int32)
    k1 = jnp.where(flat, geom.n_valid, jnp.clip(k1, 0, geom.n_valid)).astype(jnp.int32)
    return k0, k1


def _over_tree(c, t, front_low, d: int):
    """Combine per-device segments (premultiplied colour c [R, 3], transmittance t [R]) in
    depth order with the "over" operator, in a tree over the mesh axis: after round s
    device i (i % 2s == 0) holds the composite of devices [i, i + 2s); ``front_low``
    (bool [R]): the lower device index is in front (the ray goes towards +z). Returns
    the full composite on every device."""
    i = jax.lax.axis_index(AXIS)
    s = 1
    while s < d:
        perm = [(j, j - s) for j in range(d) if j % (2 * s) == s]
        rc, rt = jax.lax.ppermute((c, t), AXIS, perm)
        recv = (i % (2 * s) == 0) & (i + s < d)
        fl = front_low[:, None]
        nc = jnp.where(fl, c + t[:, None] * rc, rc + rt[:, None] * c)
        c, t = jnp.where(recv, nc, c), jnp.where(recv, t * rt, t)
        s *= 2
    root = i == 0  # the result leaves device 0 by one all-reduce of it and zeros
    return jax.lax.psum((jnp.where(root, c, 0.0), jnp.where(root, t, 0.0)), AXIS)


def make_bricked_render_fn(cfg: RenderConfig | None = None, mesh: Mesh | None = None):
    """Exact DVR of a :class:`BrickedVolume` (split along z over ``mesh``'s devices):
    ``fn(bricked, camera, tf) -> float32 premultiplied RGBA [H, W, 4]``, jitted, the
    image on every device. Each sample is taken by exactly one device (the one whose
    slab holds its z index), so the result is the one-device image up to rounding.
    The slab boundary costs one slice of halo per device (``ppermute``)."""
    cfg = RenderConfig() if cfg is None else cfg
    if cfg.early_stop > 0:
        raise ValueError("early_stop must be 0 for the bricked render (each slab would "
                         "stop on its own transmittance, not the ray's)")
    mesh = device_mesh() if mesh is None else mesh
    d = _axis_size(mesh)

    def local(slab, start, delta, n_valid, tf, meta):
        zs = slab.shape[0]
        i = jax.lax.axis_index(AXIS)
        nxt = jax.lax.ppermute(slab[:1], AXIS, [(j, j - 1) for j in range(1, d)])
        halo = jnp.where(i == d - 1, slab[-1:], nxt)  # the next slab's first slice
        block = jnp.concatenate([slab, halo], axis=0)  # [Zs + 1, Y, X]
        z0 = (i * zs).astype(jnp.float32)
        nz = meta.data.shape[0]
        lo = jnp.where(i == 0, -jnp.inf, z0)
        hi = jnp.where(i == d - 1, jnp.inf, z0 + zs)
        scale = meta.code_scale

        def sampler(idx):  # the sample's z (clamped as trilinear clamps) picks its slab
            z = jnp.clip(idx[..., 2], 0.0, nz - 1.0)
            own = (z >= lo) & (z < hi)
            v = R.trilinear(block, idx.at[..., 2].set(z - z0))  # z - z0 is exact
            return jnp.where(own, v * scale if scale != 1.0 else v, R.PAD)

        geom = R.RayGeometry(start=start, delta=delta, n_valid=n_valid)
        n_max = meta.max_samples(cfg.step)
        k0, k1 = _slab_range(geom, lo, hi)
        if cfg.skip_empty:  # the slab's own grid, in its own index space
            shifted = geom.replace(start=start - jnp.stack([0.0, 0.0, z0]))
            first, last = space_ranges(block, tf.edges[0], shifted, n_max, cfg,
                                       scale=scale)
            k0, k1 = jnp.maximum(k0, first), jnp.minimum(k1, last)
        k1 = jnp.maximum(k1, k0)
        rgba = march_rays(sampler, geom, k0, k1, tf, n_max, cfg)
        c, t = _over_tree(rgba[:, :3], 1.0 - rgba[:, 3], delta[:, 2] >= 0, d)
        return jnp.concatenate([c, (1.0 - t)[:, None]], axis=-1)

    def fn(bricked: BrickedVolume, camera: Camera, tf: TransferFunction):
        meta = bricked.meta
        _, geom, _ = view_geometry(meta, camera, cfg)

        def run(slab, start, delta, n_valid, tf):
            return local(slab, start, delta, n_valid, tf, meta)

        out = jax.shard_map(run, mesh=mesh, in_specs=(P(AXIS), P(), P(), P(), P()),
                            out_specs=P(), check_vma=False)(
            bricked.slabs, geom.start, geom.delta, geom.n_valid, tf)
        return out.reshape(camera.height, camera.width, 4)

    return jax.jit(fn)
