"""Baselines for ray classification at the same ray budget (no network).

Feature baselines feed :func:`pixorjax.cluster.clustering.cluster_rays` and the same Algorithm 1
re-render as PixOrNet's latents:

* :func:`histogram_features`: counts of each colour group in depth bins of the ray;
* :func:`probe_features`: the ray's exact Eq. 2 contributions and 1 - alpha_acc under K
  fixed random "probe" TFs (:func:`pca_reduce` shortens many of them);
* :func:`unit_variance`: one block of features scaled so that blocks can be concatenated.

Image-space baselines:

* :func:`slic_clustering`: SLIC superpixels (scikit-image) of the image under the initial
  TF, restricted to the foreground (pixels SLIC leaves out join the nearest superpixel),
  the largest split by 2-means on pixel position until the count is the ray budget;
  each cluster's pixel nearest to its centre is the representative;
* :func:`lowres_size` and :func:`upsample`: an exact render with the same number of rays
  on a coarser grid, upsampled bicubically (Keys cubic convolution).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from pixorjax.cluster.clustering import Clustering, nearest_members
from pixorjax.core import limits
from pixorjax.core.tf import Palette, group_ids
from pixorjax.core.tf_families import random_tf
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.samples import ForegroundSamples, contributions_under


def histogram_features(fg: ForegroundSamples, edges, bins: int) -> np.ndarray:
    """Per-ray counts of each group in ``bins`` equal depth bins, float32 [F, m * bins].

    Depth is the sample index from the ray's first sample (``fg`` is aligned there), the
    bins split the longest foreground ray's length.
    """
    if bins < 1:
        raise ValueError(f"bins must be >= 1, got {bins}")
    edges = jnp.asarray(edges, jnp.float32)
    m = int(edges.shape[0]) - 1
    ids = np.asarray(group_ids(fg.values, edges))  # [F, L]
    f, length = ids.shape
    b = (np.arange(length) * bins) // max(length, 1)  # [L]
    flat = (ids - 1) * bins + b[None, :]  # id 0 -> negative, dropped
    rows = np.broadcast_to(np.arange(f)[:, None], ids.shape)
    keep = ids > 0
    out = np.zeros((f, m * bins), np.float32)
    np.add.at(out, (rows[keep], flat[keep]), 1.0)
    return out


def probe_tfs(key: jax.Array, palette: Palette, count: int, *, alpha_max: float = 1.0):
    """``count`` fixed random TFs (``random_tf`` of split keys)."""
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    return [random_tf(k, palette, alpha_max=alpha_max) for k in jax.random.split(key, count)]


def probe_features(fg: ForegroundSamples, tfs, cfg: RenderConfig | None = None
                   ) -> np.ndarray:
    """Exact group contributions and 1 - alpha_acc of each ray under each probe TF,
    float32 [F, len(tfs) * (m + 1)] (TF-major; one jitted call,
    :func:`~pixorjax.renderer.samples.contributions_under`)."""
    out = contributions_under(fg.values, tfs, cfg)
    return out.reshape(out.shape[0], -1)


def pca_reduce(features, dims: int, *, seed: int = 0) -> np.ndarray:
    """The features projected on their first ``dims`` principal components (scikit-learn
    PCA), float32 [F, min(dims, D, F)]; unchanged when they have at most ``dims`` columns.
    Euclidean distances, and so k-means, change only by what the dropped components held."""
    from sklearn.decomposition import PCA

    x = np.asarray(features, np.float32)
    if dims < 1:
        raise ValueError(f"dims must be >= 1, got {dims}")
    if x.shape[1] <= dims:
        return x
    d = min(dims, x.shape[0])
    return PCA(n_components=d, random_state=seed).fit_transform(x).astype(np.float32)


def unit_variance(features) -> np.ndarray:
    """float32 features scaled so that their total variance (the mean squared distance to
    the mean, summed over columns) is 1 (unchanged when it is 0), [F, D]."""
    x = np.asarray(features, np.float32)
    total = float(x.var(axis=0).sum())
    return x / np.float32(np.sqrt(total)) if total > 0 else x


def fill_unlabelled(segments, mask) -> np.ndarray:
    """Superpixel labels with every pixel of ``mask`` labelled, int [H, W].

    Masked SLIC leaves a pixel unlabelled (label <= 0) when no seed lies within about two
    seed spacings of it (a speck or the end of a thin line far from the rest; every pixel
    when it is asked for one superpixel). Each such pixel takes the label of the nearest
    labelled mask pixel (Euclidean, in pixels; scipy's ``distance_transform_edt``); when
    no mask pixel is labelled, the whole mask is superpixel 1. Pixels outside the mask
    are 0.

    Args:
      segments: int, SLIC's labels (>= 1 for a superpixel), [H, W].
      mask: bool, the pixels to label, [H, W].
    """
    from scipy.ndimage import distance_transform_edt

    seg = np.where(mask, np.asarray(segments), 0)
    labelled = mask & (seg > 0)
    missing = mask & ~labelled
    if not missing.any():
        return seg
    if not labelled.any():
        return mask.astype(seg.dtype)
    # the indices of the nearest zero of ~labelled, i.e. of the nearest labelled pixel
    near = distance_transform_edt(~labelled, return_distances=False, return_indices=True)
    seg[missing] = seg[near[0][missing], near[1][missing]]
    return seg


def _two_means(positions, iters: int = 10) -> np.ndarray:
    """bool, the second part of a 2-means split of ``positions`` (float [N, 2], N >= 2
    distinct points), [N]: first the points beyond the mean along the principal axis,
    then up to ``iters`` Lloyd steps (a point goes to the second part when it is strictly
    nearer its centroid); both parts stay non-empty."""
    q = positions - positions.mean(0)
    axis = np.linalg.eigh(q.T @ q)[1][:, -1]
    side = q @ axis > 0
    if side.all() or not side.any():  # no spread along any axis: halves in order
        return np.arange(len(positions)) >= len(positions) // 2
    for _ in range(iters):
        c0, c1 = positions[~side].mean(0), positions[side].mean(0)
        new = ((positions - c1) ** 2).sum(1) < ((positions - c0) ** 2).sum(1)
        if np.array_equal(new, side) or new.all() or not new.any():
            break
        side = new
    return side


def split_largest(labels, positions, count: int) -> np.ndarray:
    """Clusters split until there are ``count`` of them (or one per point), int64 [N].

    Repeatedly, the cluster with the most points (the lowest label among equals) is split
    in two by 2-means on its points' positions (:func:`_two_means`): the part beyond the
    mean along its principal axis, refined by Lloyd steps. The first part keeps the
    label, the second takes the next free one (k, k + 1, ...). A cluster of one point is
    never split, so the result has ``min(count, N)`` clusters when it started with fewer,
    and is ``labels`` unchanged when it started with ``count`` or more.

    Args:
      labels: int, cluster of each point, every one of 0..k-1 used, [N].
      positions: float, each point's position (pixel row and column), distinct, [N, 2].
      count: the number of clusters wanted.
    """
    import heapq

    out = np.asarray(labels, np.int64).copy()
    pos = np.asarray(positions, np.float64)
    order = np.argsort(out, kind="stable")
    k = int(out.max()) + 1 if out.size else 0
    members = np.split(order, np.flatnonzero(np.diff(out[order])) + 1) if out.size else []
    heap = [(-m.size, lab) for lab, m in enumerate(members)]
    heapq.heapify(heap)
    while k < count and heap and -heap[0][0] >= 2:
        _, lab = heapq.heappop(heap)
        m = members[lab]
        second = _two_means(pos[m])
        members[lab] = m[~second]
        members.append(m[second])
        out[m[second]] = k
        heapq.heappush(heap, (-members[lab].size, lab))
        heapq.heappush(heap, (-members[k].size, k))
        k += 1
    return out


def _slic_search(img, mask, index, want: int, compactness: float, tries: int, info: dict):
    """The masked SLIC labelling (every foreground pixel labelled, :func:`fill_unlabelled`)
    with the most superpixels at most ``want`` among up to ``tries`` requests, bisected
    in log space; int [F] over ``index``, or None when every request made more."""
    from skimage.segmentation import slic

    best = None
    lo, hi, request = 1.0, 16.0 * want, float(want)
    for _ in range(tries):
        n_seg = max(1, int(round(request)))
        # scikit-image's masked initialisation compares every masked pixel with every
        # seed in float64: refused up front when that cannot fit (the OOM killer would
        # end the whole evaluation, not just this method)
        limits.check_memory(8.0 * index.size * n_seg,
                            f"SLIC's masked initialisation ({index.size} pixels x {n_seg} "
                            "segments)")
        seg = slic(img, n_segments=n_seg, compactness=compactness,
                   mask=mask, start_label=1, channel_axis=-1)
        labels = fill_unlabelled(seg, mask).reshape(-1)[index]
        got = np.unique(labels).size
        info["requests"].append(n_seg)
        info["counts"].append(got)
        if got <= want and (best is None or got > best[0]):
            best = (got, labels)
        if want * 0.95 <= got <= want:
            break
        lo, hi = (request, hi) if got < want else (lo, request)
        request = math.sqrt(lo * hi)
    return None if best is None else best[1]


def slic_clustering(image_rgb, fg: ForegroundSamples, num_segments: int, *,
                    compactness: float = 1.0, tries: int = 10,
                    info: dict | None = None) -> Clustering:
    """SLIC superpixels of the foreground of an image, split to the ray budget, as a
    clustering of its rays.

    1. *Search.* Masked SLIC (scikit-image, ``enforce_connectivity`` on) does not make the
       number of superpixels it is asked for: with the mask its connectivity step merges
       every piece smaller than half the mean superpixel size into a neighbour, so the
       count is a step function of that size in whole pixels and barely depends on the
       request in between, and the steps can jump over the budget
       (``experiments/slic_counts.py`` measures them on a view). The request is bisected
       in log space, up to ``tries`` SLIC runs, for the largest count at most the budget;
       pixels SLIC leaves unlabelled join the nearest superpixel (:func:`fill_unlabelled`).
       When every run made more than the budget, the search result is one superpixel, the
       whole foreground.
    2. *Top-up.* While there are fewer clusters than the budget, the largest is split in
       two by 2-means on its pixels' positions (:func:`split_largest`), so the count is
       exactly ``min(num_segments, F)``; the split parts need not be connected.

    Args:
      image_rgb: float, the view under the initial TF (e.g. premultiplied RGB), [H, W, 3].
      fg: the view's foreground rays (``fg.index`` are the pixels to segment).
      num_segments: the ray budget (the cluster count of the other methods).
      compactness: SLIC's compactness (1: colour matters most).
      tries: SLIC runs of the search at most.
      info: optional dict, filled with ``requests`` and ``counts`` (each SLIC run's
        request and superpixel count), ``slic_superpixels`` (the search result's count)
        and ``split`` (clusters the top-up added).

    Returns:
      Clustering over the rows of ``fg``: labels, representatives (the member pixel
      nearest to each cluster's centre of mass) and centres (pixel coordinates).
    """
    img = np.asarray(image_rgb, np.float64)
    h, w = img.shape[:2]
    index = np.asarray(fg.index)
    if index.size == 0:
        raise ValueError("the view has no foreground pixel to segment")
    if num_segments < 1:
        raise ValueError(f"num_segments must be >= 1, got {num_segments}")
    info = {} if info is None else info
    info.update(requests=[], counts=[])
    mask = np.zeros(h * w, bool)
    mask[index] = True
    mask = mask.reshape(h, w)
    want = int(num_segments)
    labels = _slic_search(img, mask, index, want, compactness, tries, info)
    labels = np.zeros(index.size, np.int64) if labels is None else labels
    used, labels = np.unique(labels, return_inverse=True)
    yx = np.stack([index // w, index % w], axis=1).astype(np.float64)
    labels = split_largest(labels, yx, want)
    k = int(labels.max()) + 1
    info.update(slic_superpixels=int(used.size), split=k - int(used.size))
    counts = np.bincount(labels, minlength=k)[:, None]
    centers = np.stack([np.bincount(labels, yx[:, j], k) for j in range(2)], 1) / counts
    rep = nearest_members(yx, labels, centers)
    return Clustering(labels=jnp.asarray(labels, jnp.int32),
                      representative=jnp.asarray(rep, jnp.int32),
                      centers=jnp.asarray(centers, jnp.float32))


def lowres_size(width: int, height: int, rays: int) -> tuple[int, int]:
    """The coarse grid (w, h) with w * h <= ``rays`` closest to the image's aspect."""
    if rays < 1:
        raise ValueError(f"rays must be >= 1, got {rays}")
    s = math.sqrt(rays / (width * height))
    w = max(1, min(width, int(math.floor(width * s))))
    h = max(1, min(height, rays // w))
    return w, h


@functools.lru_cache(maxsize=16)
def _resize_fn(shape_in, height: int, width: int):
    return jax.jit(lambda x: jnp.clip(jax.image.resize(
        x, (height, width, shape_in[-1]), method="cubic", antialias=False), 0.0, 1.0))


def upsample(rgba, height: int, width: int) -> np.ndarray:
    """Bicubic upsampling (Keys cubic convolution, ``jax.image.resize``) of premultiplied
    RGBA, clipped to [0, 1], float32 [height, width, 4]. Jitted once per shape; for
    40^2 -> 256^2 it took 1.2 ms here against 132 ms for scikit-image's spline
    ``resize`` (one timing, no script), which would make the baseline's time mostly
    upsampling."""
    x = jnp.asarray(rgba, jnp.float32)
    return np.asarray(_resize_fn(tuple(x.shape), int(height), int(width))(x))
