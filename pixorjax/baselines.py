"""Baselines for ray classification at the same ray budget (no network).

Feature baselines feed :func:`pixorjax.cluster.cluster_rays` and the same Algorithm 1
re-render as PixOrNet's latents:

* :func:`histogram_features`: counts of each colour group in depth bins of the ray;
* :func:`probe_features`: the ray's exact Eq. 2 contributions and 1 - alpha_acc under K
  fixed random "probe" TFs (:func:`pca_reduce` shortens many of them);
* :func:`unit_variance`: one block of features scaled so that blocks can be concatenated.

Image-space baselines:

* :func:`slic_clustering`: SLIC superpixels (scikit-image) of the image under the initial
  TF, restricted to the foreground (pixels SLIC leaves out join the nearest superpixel);
  each superpixel's pixel nearest to its centre is the representative;
* :func:`lowres_size` and :func:`upsample`: an exact render with the same number of rays
  on a coarser grid, upsampled bicubically (Keys cubic convolution).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from pixorjax import limits
from pixorjax.cluster import Clustering, nearest_members
from pixorjax.renderer import ForegroundSamples, RenderConfig, contributions_under
from pixorjax.tf import Palette, group_ids, random_tf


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
    :func:`~pixorjax.renderer.contributions_under`)."""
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


def slic_clustering(image_rgb, fg: ForegroundSamples, num_segments: int, *,
                    compactness: float = 1.0, tries: int = 10) -> Clustering:
    """SLIC superpixels of the foreground of an image, as a clustering of its rays.

    Args:
      image_rgb: float, the view under the initial TF (e.g. premultiplied RGB), [H, W, 3].
      fg: the view's foreground rays (``fg.index`` are the pixels to segment).
      num_segments: the superpixel budget (the cluster count of the other methods); SLIC's
        request is rescaled up to ``tries`` times so the count comes close to it.
      compactness: SLIC's compactness (1: colour matters most).

    Returns:
      Clustering over the rows of ``fg``: labels, representatives (the member pixel
      nearest to each superpixel's centre of mass) and centres (pixel coordinates). Every
      foreground pixel has a superpixel: the ones SLIC leaves out join the nearest
      superpixel (:func:`fill_unlabelled`).
    """
    from skimage.segmentation import slic

    img = np.asarray(image_rgb, np.float64)
    h, w = img.shape[:2]
    index = np.asarray(fg.index)
    if index.size == 0:
        raise ValueError("the view has no foreground pixel to segment")
    mask = np.zeros(h * w, bool)
    mask[index] = True
    mask = mask.reshape(h, w)
    # SLIC with a mask does not make the number of superpixels asked for, and not even
    # monotonically (on a 256^2 tooth view: 481 for 1632 asked, 12839 for 6000), so the
    # request is bisected (in log space) for the largest count within the budget.
    want, best = int(num_segments), None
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
        if got <= want and (best is None or got > best[0]):
            best = (got, labels)
        if want * 0.95 <= got <= want:
            break
        lo, hi = (request, hi) if got < want else (lo, request)
        request = math.sqrt(lo * hi)
    if best is None:  # every try overshot: the smallest budget SLIC can make
        best = (got, labels)
    labels = best[1]
    used, labels = np.unique(labels, return_inverse=True)
    yx = np.stack([index // w, index % w], axis=1).astype(np.float64)
    counts = np.bincount(labels, minlength=used.size)[:, None]
    centers = np.stack([np.bincount(labels, yx[:, j], used.size) for j in range(2)], 1) / counts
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
    ``resize`` (throwaway timing), which had made the baseline's time mostly upsampling."""
    x = jnp.asarray(rgba, jnp.float32)
    return np.asarray(_resize_fn(tuple(x.shape), int(height), int(width))(x))
