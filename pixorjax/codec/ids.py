"""The id form of a cluster-rendered image, the input of the codec (paper Sec. 3.5.2).

Pure numpy. A cluster-rendered image (Algorithm 1) gives every member of a cluster its
representative's RGB, so the 8-bit RGBA image is held as

* a colour table, uint8 [n, 3]: row 0 is the background (black), row c the 8-bit RGB of
  id c;
* the id of each pixel, uint16 [H, W] (0 = background);
* the alpha of each pixel, uint8 [H, W] (``round(255 * alpha)``).

:func:`cluster_ids` builds this form from the cluster renderer's output and its labels,
:func:`rgba_to_ids` from any 8-bit RGBA image; both number the ids in colour order, so
that the colour table is sorted (:mod:`~pixorjax.codec.pxjc` codes it as row
differences). :func:`check_image` checks the form and :func:`to_rgba` gives back the
8-bit image. Input that does not fit raises :class:`~pixorjax.codec.bitio.CodecError`.
"""

from __future__ import annotations

import numpy as np

from pixorjax.codec.bitio import CodecError


def check_image(ids, alpha, colors):
    """The id form (ids, alpha, colors) checked, with the ids as int64; CodecError
    saying what is wrong otherwise: ids not a 2-D integer array, alpha not uint8 of
    their shape, colors not uint8 [n, 3] with 1 <= n <= 65536, a side of 2**32 or
    more (the PXJC header's uint32 fields), ids outside the colour table."""
    ids = np.asarray(ids)
    alpha = np.asarray(alpha)
    colors = np.asarray(colors)
    if ids.ndim != 2 or ids.dtype.kind not in "ui":
        raise CodecError(f"ids must be a 2-D integer array [H, W], got {ids.dtype} "
                         f"{ids.shape}")
    if alpha.shape != ids.shape or alpha.dtype != np.uint8:
        raise CodecError(f"alpha must be uint8 of the ids' shape {ids.shape}, got "
                         f"{alpha.dtype} {alpha.shape}")
    if colors.ndim != 2 or colors.shape[1] != 3 or colors.dtype != np.uint8 or \
            not 1 <= colors.shape[0] <= 65536:
        raise CodecError(f"colors must be uint8 [n, 3] with 1 <= n <= 65536, got "
                         f"{colors.dtype} {colors.shape}")
    if max(ids.shape) >= 1 << 32:  # the header's uint32 height and width
        raise CodecError(f"image too large: {ids.shape}")
    if ids.size and (int(ids.min()) < 0 or int(ids.max()) >= colors.shape[0]):
        raise CodecError(f"ids must be in [0, {colors.shape[0]}) (the colour table), got "
                         f"{int(ids.min())}..{int(ids.max())}")
    return ids.astype(np.int64), alpha, colors


def to_rgba(ids, alpha, colors) -> np.ndarray:
    """uint8, the 8-bit RGBA image: ``colors[ids]`` and ``alpha``, [H, W, 4]."""
    ids, alpha, colors = check_image(ids, alpha, colors)
    return np.concatenate([colors[ids], alpha[..., None]], axis=-1)


# --------------------------------------------------------------------------- building ids

def _key(rgb) -> np.ndarray:
    rgb = np.asarray(rgb, np.int64)
    return (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]


def _unkey(key) -> np.ndarray:
    key = np.asarray(key, np.int64)
    return np.stack([(key >> 16) & 255, (key >> 8) & 255, key & 255], -1).astype(np.uint8)


def rgba_to_ids(rgba8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ids, alpha and colour table of any 8-bit RGBA image with at most 65535 distinct
    non-black RGB colours: id 0 is RGB (0, 0, 0) and the other ids number the distinct
    colours in lexicographic (R, G, B) order, so that the sorted colour table codes
    compactly as row differences.

    Args:
      rgba8: uint8, [H, W, 4].

    Returns:
      (ids uint16 [H, W], alpha uint8 [H, W], colors uint8 [n, 3]) with
      ``to_rgba(ids, alpha, colors) == rgba8``.
    """
    img = np.asarray(rgba8)
    if img.ndim != 3 or img.shape[2] != 4 or img.dtype != np.uint8:
        raise CodecError(f"expected a uint8 RGBA image [H, W, 4], got {img.dtype} "
                         f"{img.shape}")
    h, w, _ = img.shape
    uniq, inverse = np.unique(_key(img[..., :3]).reshape(-1), return_inverse=True)
    shift = 0 if uniq.size and uniq[0] == 0 else 1  # id 0 stays black, used or not
    if uniq.size + shift > 65536:
        raise CodecError(f"{uniq.size + shift - 1} distinct non-black colours: ids are "
                         f"uint16 (at most 65535)")
    ids = (inverse.reshape(h, w) + shift).astype(np.uint16)
    colors = _unkey(np.concatenate([np.zeros(shift, np.int64), uniq]))
    return ids, img[..., 3].copy(), colors


def cluster_ids(rgba, index, labels, *, merge: bool = True):
    """Ids, alpha and colour table of a cluster-rendered image (Algorithm 1 output).

    Args:
      rgba: float32, the cluster renderer's premultiplied RGBA in [0, 1], [H, W, 4].
      index: int, pixel (row-major) of each foreground ray, [F].
      labels: int, cluster (0..k-1) of each foreground ray, [F].
      merge: True (default): the id of a pixel is its 8-bit RGB's (:func:`rgba_to_ids`),
        which merges clusters whose 8-bit colours agree and gives black pixels id 0;
        False: id = the cluster + 1 on foreground pixels, 0 elsewhere (the paper's ids),
        clusters numbered by colour (then by first pixel).

    Returns:
      (ids uint16 [H, W], alpha uint8 [H, W], colors uint8 [n, 3]) whose
      :func:`to_rgba` is the 8-bit image ``pixorjax.core.image.to_uint8(rgba)``. Raises
      CodecError when members of one cluster have different 8-bit RGB (then ``rgba`` is
      not the cluster image of these labels).
    """
    from pixorjax.core.image import to_uint8

    img = np.asarray(rgba, np.float32)
    if img.ndim != 3 or img.shape[2] != 4:
        raise CodecError(f"expected an RGBA image [H, W, 4], got {img.shape}")
    h, w, _ = img.shape
    rgba8 = to_uint8(img)
    flat = rgba8.reshape(-1, 4)
    index = np.asarray(index, np.int64).reshape(-1)
    labels = np.asarray(labels, np.int64).reshape(-1)
    if index.shape != labels.shape or (index.size and (
            index.min() < 0 or index.max() >= flat.shape[0] or labels.min() < 0)):
        raise CodecError("index and labels must have one entry per foreground ray, the "
                         "index inside the image and labels >= 0")
    if np.any(np.bincount(index, minlength=flat.shape[0]) > 1):
        raise CodecError("index names a pixel twice")
    k = int(labels.max()) + 1 if labels.size else 0
    col = np.zeros((k, 3), np.uint8)
    col[labels] = flat[index, :3]
    if np.any(col[labels] != flat[index, :3]):
        raise CodecError("members of one cluster have different 8-bit RGB: not the "
                         "cluster-rendered image of these labels")
    background = np.ones(flat.shape[0], bool)
    background[index] = False
    if np.any(flat[background] != 0):
        raise CodecError("pixels of no foreground ray are not transparent black")
    if merge:
        return rgba_to_ids(rgba8)
    if k > 65535:
        raise CodecError(f"{k} clusters: ids are uint16 (at most 65535)")
    first = np.full(k, index.size, np.int64)
    np.minimum.at(first, labels, np.arange(index.size))
    used = np.flatnonzero(first < index.size)  # clusters with a member
    order = used[np.lexsort((first[used], _key(col[used])))]
    rank = np.zeros(k, np.int64)
    rank[order] = np.arange(1, order.size + 1)
    ids = np.zeros(flat.shape[0], np.uint16)
    ids[index] = rank[labels]
    colors = np.concatenate([np.zeros((1, 3), np.uint8), col[order]])
    return ids.reshape(h, w), rgba8[..., 3].copy(), colors
