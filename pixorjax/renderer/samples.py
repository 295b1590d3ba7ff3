"""The one sampling pass of a view (:func:`make_sample_fn`) and what is computed from its
cached samples without touching the volume again: the foreground rays packed for
re-rendering, exact recompositing (Eq. 1) and the Eq. 2 group contributions.

Arrays are "dtype, meaning, [shape]"; R rays, n samples per ray, m groups.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from pixorjax.core import dvr as R
from pixorjax.core.buckets import geometric
from pixorjax.core.camera import Camera
from pixorjax.core.tf import TransferFunction, classify, group_ids
from pixorjax.core.volume import Volume
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.exact import cached_fn, map_chunks, sampler_of, view_geometry
from pixorjax.renderer.skipping import ranges_of


@struct.dataclass
class ViewSamples:
    """One sampling pass of a view: everything later stages read (DESIGN.md).

    Attributes:
      values: float32, sample values along each ray, ``dvr.PAD`` past the chord and in
        skipped empty space, [R, n].
      hit: bool, the ray meets the box, [R].
      width, height: static image size (R = width * height).
    """

    values: jnp.ndarray
    hit: jnp.ndarray
    width: int = struct.field(pytree_node=False, default=0)
    height: int = struct.field(pytree_node=False, default=0)

    def pattern(self, tf_or_edges) -> jnp.ndarray:
        """int32, colour-group id of every sample (the ray pattern), [R, n]."""
        return group_ids(self.values, getattr(tf_or_edges, "edges", tf_or_edges))

    def background(self, tf_or_edges) -> jnp.ndarray:
        """bool, rays that miss the box or meet no sample of any group, [R]."""
        edges = getattr(tf_or_edges, "edges", tf_or_edges)
        return ~jnp.any(self.values >= edges[0], axis=-1)


def make_sample_fn(cfg: RenderConfig = RenderConfig()):
    """The one sampling pass: ``fn(volume, camera, edges, occ=None) -> ViewSamples``,
    jitted.

    ``edges`` (the palette partition, [m + 1]) is only used to skip empty space; values
    in skipped space are stored as ``dvr.PAD`` (below ``edges[0]``, so no sample).
    ``occ``: the volume's empty-space grid at ``edges[0]``
    (:class:`~pixorjax.renderer.skipping.SpaceGrids`), built inside when None.
    """

    def fn(volume: Volume, camera: Camera, edges, occ=None):
        rays, geom, n_max = view_geometry(volume, camera, cfg)
        first, last = ranges_of(volume, edges[0], geom, n_max, cfg, occ)
        sampler = sampler_of(volume)

        def one(xs):
            start, delta, n_valid, f, la = xs
            g = R.RayGeometry(start=start, delta=delta, n_valid=n_valid)
            return R.collect_samples(sampler, g, n_max, block=cfg.block, first=f, last=la)

        values = map_chunks(one, (geom.start, geom.delta, geom.n_valid, first, last),
                            max(1, cfg.chunk // 4), (0.0, 0.0, 0, 0, 0))
        return ViewSamples(values=values, hit=rays.hit, width=camera.width,
                           height=camera.height)

    return jax.jit(fn)


@struct.dataclass
class ForegroundSamples:
    """The cached samples of a view's non-background rays, packed for re-rendering.

    Background rays are memoized (they stay transparent under every TF of the same
    partition). Each kept ray's samples are shifted (unless ``shift=False``) to start at
    its first sample of any group (what precedes it has alpha 0 under every TF, so
    compositing is unchanged) and rays are ordered by their number of samples, so chunks
    of rays end together.

    Attributes:
      values: float32, shifted sample values (``dvr.PAD`` after each ray's end), [F, L].
      length: int32, samples from the first to the last sample of any group, [F].
      index: int32, the ray (pixel) index of each row in the view, [F].
      num_rays: static, R, rays of the whole view.
    """

    values: jnp.ndarray
    length: jnp.ndarray
    index: jnp.ndarray
    num_rays: int = struct.field(pytree_node=False, default=0)


def foreground(samples: ViewSamples, edges, *, shift: bool = True) -> ForegroundSamples:
    """Pack the rays of ``samples`` that meet at least one sample (host-side, numpy).

    ``shift=False`` keeps each ray's samples indexed from the box entry (the paper's
    pattern alignment); ``length`` is then the index of the last sample plus one.
    """
    values = np.asarray(samples.values)
    is_sample = values >= float(np.asarray(edges)[0])
    keep = np.flatnonzero(is_sample.any(axis=1))
    is_sample = is_sample[keep]
    n = values.shape[1]
    first = is_sample.argmax(axis=1) if shift else np.zeros(keep.size, np.int64)
    length = n - is_sample[:, ::-1].argmax(axis=1) - first
    order = np.argsort(length, kind="stable")
    keep, first, length = keep[order], first[order], length[order]
    width = int(length.max()) if keep.size else 0
    cols = first[:, None] + np.arange(width)[None, :]
    shifted = np.take_along_axis(values[keep], np.minimum(cols, n - 1), axis=1)
    shifted = np.where(np.arange(width)[None, :] < length[:, None], shifted, R.PAD)
    return ForegroundSamples(values=jnp.asarray(shifted, jnp.float32),
                             length=jnp.asarray(length, jnp.int32),
                             index=jnp.asarray(keep, jnp.int32), num_rays=int(values.shape[0]))


ALIGNS = ("first", "entry")  # a ray's samples from its first of any group, or its entry


def view_foreground(volume: Volume, camera: Camera, edges, cfg: RenderConfig = RenderConfig(),
                    *, align: str = "first", occ=None
                    ) -> tuple[ViewSamples, ForegroundSamples]:
    """The view's one sampling pass and its foreground rays (none when the view shows no
    sample of any group): (:class:`ViewSamples`, :class:`ForegroundSamples`).

    ``edges``: float32, the palette's partition, [m + 1]; ``align``: ``"first"`` shifts
    each ray to its first sample of any group, ``"entry"`` keeps the box entry (the
    paper's patterns); ``occ``: the volume's empty-space grid at ``edges[0]``, or None.
    """
    if align not in ALIGNS:
        raise ValueError(f"align must be one of {ALIGNS}, got {align!r}")
    samples = cached_fn(make_sample_fn, cfg)(volume, camera, edges, occ)
    return samples, foreground(samples, edges, shift=align == "first")


def sample_view(volume: Volume, camera: Camera, edges, cfg: RenderConfig = RenderConfig(),
                *, align: str = "first", occ=None, label: str | None = None
                ) -> tuple[ViewSamples, ForegroundSamples]:
    """:func:`view_foreground`, refusing a view that shows no sample of any group
    (ValueError naming the view: ``label``, e.g. its orbit angles, and the volume)."""
    samples, fg = view_foreground(volume, camera, edges, cfg, align=align, occ=occ)
    if int(fg.values.shape[0]) == 0:
        where = label if label is not None else "of this camera"
        raise ValueError(f"view {where} of {volume.name} shows no sample of any group")
    return samples, fg


def pad_foreground(fg: ForegroundSamples) -> ForegroundSamples:
    """``fg`` with rays and samples padded to geometric buckets
    (:func:`pixorjax.core.buckets.geometric`: at most 25% more), so that a jitted per-view
    function compiles once for views of similar sizes (a camera move costs no compile).
    Padded rows hold no sample (length 0, values ``dvr.PAD``) and index ``num_rays``
    (past the view: they write no pixel); the first F rows are ``fg``'s."""
    f, width = (int(d) for d in fg.values.shape)
    fp, wp = geometric(f), geometric(width)
    if (fp, wp) == (f, width):
        return fg
    # padded on the host: an eager device op would compile for every new shape
    return ForegroundSamples(
        values=np.pad(np.asarray(fg.values), ((0, fp - f), (0, wp - width)),
                      constant_values=R.PAD),
        length=np.pad(np.asarray(fg.length), (0, fp - f)),
        index=np.pad(np.asarray(fg.index), (0, fp - f), constant_values=fg.num_rays),
        num_rays=fg.num_rays)


def make_recomposite_fn(cfg: RenderConfig = RenderConfig()):
    """Exact re-render from cached samples (no volume access), jitted:
    ``fn(fg: ForegroundSamples, tf) -> float32 RGBA [R, 4]`` (background rays stay 0).

    The honest time reference for every later speed claim: the same Eq. 1 result as a
    full render, at the cost of classifying and compositing the foreground rays' samples
    (each chunk stops at its longest ray, or once every ray terminated with early_stop).
    """

    def fn(fg: ForegroundSamples, tf: TransferFunction):
        rgba = recomposite_rows(fg.values, fg.length, tf, cfg)
        return jnp.zeros((fg.num_rays, 4), jnp.float32).at[fg.index].set(rgba)

    return jax.jit(fn)


def make_rows_fn(cfg: RenderConfig = RenderConfig()):
    """Exact RGBA of the first ``n`` of chosen rows of cached samples, jitted:
    ``fn(values [F, L], length int32 [F], rows int32 [B], n int32, tf) -> float32 [B, 4]``
    (rows past ``n`` are not composited and read 0).

    The rows are gathered inside the function, so the cached samples stay on the device,
    and ``n`` is a traced count: a fixed ``B`` per view (the caller pads ``rows``) keeps
    one compilation for every batch size, and a batch costs its ``ceil(n / chunk)``
    chunks only. Give the rows in ascending order (rows of :class:`ForegroundSamples`
    are sorted by length, so each chunk then stops at its own longest ray).
    """

    def fn(values, length, rows, n, tf: TransferFunction):
        b = rows.shape[0]
        c = min(cfg.chunk, b)
        padded = jnp.pad(rows, (0, -b % c), mode="edge")

        def body(i, out):
            r = jax.lax.dynamic_slice_in_dim(padded, i * c, c)
            rgba = recomposite_rows(values[r], length[r], tf, cfg)
            return jax.lax.dynamic_update_slice_in_dim(out, rgba, i * c, axis=0)

        out = jnp.zeros((padded.shape[0], 4), jnp.float32)
        out = jax.lax.fori_loop(0, (n + c - 1) // c, body, out)
        return jnp.where((jnp.arange(b) < n)[:, None], out[:b], 0.0)

    return jax.jit(fn)


def recomposite_rows(values, length, tf: TransferFunction, cfg: RenderConfig):
    """float32, premultiplied RGBA of each row of cached samples (``values`` [F, L],
    ``length`` int32 [F], rows sorted by length), [F, 4]: Eq. 1 in chunks, each chunk
    stopping at its longest ray (or once every ray terminated with early_stop)."""
    width = values.shape[-1]
    pad = (-width) % cfg.block + cfg.block  # room for a last dynamic slice
    vals = jnp.pad(values, ((0, 0), (0, pad)), constant_values=R.PAD)

    def one(xs):
        v, length = xs
        c = v.shape[0]
        init = (jnp.int32(0), jnp.zeros((c, 3), jnp.float32), jnp.ones((c,), jnp.float32))
        end = jnp.max(length)

        def cond(state):
            j0, _, trans = state
            go = j0 < end
            if cfg.early_stop > 0:
                go = go & jnp.any((trans >= cfg.early_stop) & (j0 < length))
            return go

        def body(state):
            j0, rgb, trans = state
            vb = jax.lax.dynamic_slice_in_dim(v, j0, cfg.block, axis=1)
            ids, alpha = classify(vb, tf, cfg.step)
            rgb, trans = R.composite_block(rgb, trans, ids, alpha, tf.colors, cfg.early_stop)
            return j0 + cfg.block, rgb, trans

        _, rgb, trans = jax.lax.while_loop(cond, body, init)
        return jnp.concatenate([rgb, (1.0 - trans)[:, None]], axis=-1)

    return map_chunks(one, (vals, length), cfg.chunk, (R.PAD, 0))


def make_contributions_fn(cfg: RenderConfig = RenderConfig()):
    """Eq. 2 terms from cached samples: ``fn(values, tf) -> (contrib [R, m], trans [R],
    counts [R, m])``, jitted. ``recolor(contrib, colors)`` then re-renders any palette."""

    def fn(values, tf: TransferFunction):
        m = tf.num_groups

        def one(v):
            ids, alpha = classify(v, tf, cfg.step)
            contrib, trans = R.group_contributions(ids, alpha, m, cfg.early_stop)
            return contrib, trans, R.group_counts(ids, m)

        return map_chunks(one, values, max(1, cfg.chunk // 4), R.PAD)

    return jax.jit(fn)


def make_multi_contributions_fn(cfg: RenderConfig = RenderConfig()):
    """Eq. 2 terms under many TFs at once: ``fn(values [R, L], tfs) -> float32
    [R, T, m + 1]`` (each TF's group contributions, then the transmittance), jitted;
    ``tfs`` is one TransferFunction whose arrays carry a leading axis T."""
    contributions = make_contributions_fn(cfg)

    def fn(values, tfs: TransferFunction):
        def one(tf):
            contrib, trans, _ = contributions(values, tf)
            return jnp.concatenate([contrib, trans[:, None]], axis=1)

        return jnp.moveaxis(jax.lax.map(one, tfs), 0, 1)

    return jax.jit(fn)


def contributions_under(values, tfs, cfg: RenderConfig | None = None) -> np.ndarray:
    """float32, every ray's Eq. 2 contributions and transmittance under each TF of the
    list ``tfs``, [R, T, m + 1], from samples ``values`` [R, L]: one jitted call on rows
    and samples padded to geometric buckets (on the host), so that new views reuse the
    compilation."""
    v = np.asarray(values, np.float32)
    r, width = v.shape
    v = np.pad(v, ((0, geometric(r) - r), (0, geometric(width) - width)),
               constant_values=R.PAD)
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *tfs)
    return np.asarray(cached_fn(make_multi_contributions_fn, cfg or RenderConfig())(
        v, stacked))[:r]
