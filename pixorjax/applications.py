"""Applications of ray classification (paper Sec. 3.5): the cluster-rendered image of a
view, ready for image compression (Sec. 3.5.2) and other uses.

:func:`cluster_view_for` runs the steps of :func:`pixorjax.pipeline.evaluate_view` that
make one view's clustering (sample the view once, keep its foreground rays, encode them
with PixOrNet, k-means at a ray budget, pack Algorithm 1's cluster view) and returns a
:class:`ClusteredView` that re-renders the view under any TF of the palette;
:func:`slic_view_for` does the same with SLIC superpixels (the image-space baseline).
:meth:`ClusteredView.compare` and :func:`explore_tf` put one re-render beside the exact
DVR image of the same view (the TF explorer); scoring many TFs and methods is the
pipeline's job.

Pipeline layer: host-side glue around the jitted renderer and the scikit-learn
clustering.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from pixorjax import baselines, cluster
from pixorjax.camera import Camera
from pixorjax.evaluate import refine_factor
from pixorjax.image import psnr
from pixorjax.renderer import (
    RenderConfig,
    cached_fn,
    foreground,
    make_render_fn,
    make_sample_fn,
)
from pixorjax.tf import Palette, TransferFunction, check_tf, group_tf, refine_palette


@dataclasses.dataclass(frozen=True)
class ClusterSettings:
    """How one view is clustered (the :class:`~pixorjax.pipeline.EvalConfig` fields that
    matter for one cluster-rendered image).

    Attributes:
      ratio: rays ray-cast per re-render / foreground rays (paper 8.5%).
      size: image side in pixels.
      view: (azimuth, elevation) in degrees.
      distance: camera distance.
      step: sample spacing in voxel units (must match the model's).
      align: the model's pattern alignment ("first" or "entry").
      kmeans: "kmeans" or "minibatch" (scikit-learn).
      seed: the k-means seed.
    """

    ratio: float = 0.085
    size: int = 256
    view: tuple[float, float] = (30.0, 20.0)
    distance: float = 3.5
    step: float = 1.0
    align: str = "first"
    kmeans: str = "minibatch"
    seed: int = 0

    def __post_init__(self):
        if not 0 < self.ratio <= 1:
            raise ValueError(f"ratio must be in (0, 1], got {self.ratio}")
        if self.size < 1:
            raise ValueError(f"size must be >= 1, got {self.size}")
        if self.align not in ("first", "entry"):
            raise ValueError(f"align must be 'first' or 'entry', got {self.align!r}")

    def camera(self) -> Camera:
        """The camera of the clustered view (orbit at ``view``, ``distance``, size x size)."""
        return Camera.orbit(self.view[0], self.view[1], self.distance,
                            size=(self.size, self.size))


@dataclasses.dataclass(frozen=True)
class ClusteredView:
    """One view clustered once, re-rendered by Algorithm 1 under any TF.

    Attributes:
      view: the packed cluster view (representatives, labels, counts, pixel index).
      height, width: image size in pixels.
      num_clusters: k, clusters (rays ray-cast per re-render).
      setup_s: seconds of the sampling, the features and the clustering.
      camera: the view's camera (None when built by hand; :meth:`exact` needs it).
      render_config: the exact renderer's settings of the view (its step).
    """

    view: cluster.ClusterView
    height: int
    width: int
    num_clusters: int
    setup_s: dict
    _render: object = dataclasses.field(repr=False, compare=False, default=None)
    camera: Camera | None = dataclasses.field(repr=False, compare=False, default=None)
    render_config: RenderConfig = RenderConfig()

    @property
    def index(self) -> np.ndarray:
        """int64, pixel (row-major) of each foreground ray, [F]."""
        return np.asarray(self.view.index, np.int64)

    @property
    def labels(self) -> np.ndarray:
        """int64, cluster (0..k-1) of each foreground ray, [F]."""
        return np.asarray(self.view.labels, np.int64)

    def image(self, tf) -> np.ndarray:
        """float32, the cluster-rendered premultiplied RGBA image under ``tf``, [H, W, 4]."""
        return np.asarray(self._render(self.view, tf)).reshape(self.height, self.width, 4)

    def exact(self, volume, tf) -> np.ndarray:
        """float32, the exact DVR image of the same view under ``tf``, [H, W, 4]."""
        if self.camera is None:
            raise ValueError("this ClusteredView has no camera: build it with "
                             "cluster_view_for or slic_view_for, or pass camera=")
        check_tf(tf, what="tf")
        return np.asarray(cached_fn(make_render_fn, self.render_config)(volume, self.camera, tf))

    def compare(self, volume, tf) -> tuple[np.ndarray, np.ndarray, float]:
        """The cluster-rendered and the exact image under ``tf`` and the PSNR (dB) of the
        former against the latter: (float32 [H, W, 4], float32 [H, W, 4], float)."""
        approx = self.image(tf)
        ref = self.exact(volume, tf)
        return approx, ref, psnr(ref, approx)


def explore_tf(clustered: ClusteredView, volume, base, colors=None, opacities=None
               ) -> tuple[np.ndarray, np.ndarray, float]:
    """One step of interactive TF exploration: the TF of ``base`` with these per-group
    colours and opacities (:func:`pixorjax.tf.group_tf`), re-rendered by Algorithm 1 and by
    the exact DVR.

    Args:
      clustered: the clustered view (:func:`cluster_view_for` or :func:`slic_view_for`).
      volume: its scene.
      base: the palette or TF whose groups are being set.
      colors: RGB per group, [m, 3], or m colour strings; None keeps ``base``'s.
      opacities: float in [0, 1] per group, [m] or [m, 2]; None keeps ``base``'s.

    Returns:
      (cluster image, exact image, PSNR in dB of the former against the latter), the
      images float32 premultiplied RGBA [H, W, 4].
    """
    return clustered.compare(volume, group_tf(base, colors, opacities))


def _sample_view(volume, palette: Palette, settings: ClusterSettings):
    """The view's camera, render settings and foreground rays, timed."""
    rcfg = RenderConfig(step=settings.step)
    cam = settings.camera()
    t0 = time.perf_counter()
    samples = cached_fn(make_sample_fn, rcfg)(volume, cam, palette.edges)
    fg = foreground(samples, palette.edges, shift=settings.align == "first")
    if int(fg.values.shape[0]) == 0:
        raise ValueError(f"view {settings.view} of {volume.name} shows no sample of any group")
    return cam, rcfg, fg, {"sample": time.perf_counter() - t0}


def _packed(volume, palette, settings, cam, rcfg, fg, clustering, setup) -> ClusteredView:
    view = cluster.cluster_view(fg, clustering, palette.edges, volume.max_samples(settings.step))
    render, _, _ = cluster.make_cluster_render_fns(cluster.ClusterRenderConfig(render=rcfg))
    return ClusteredView(view=view, height=cam.height, width=cam.width,
                         num_clusters=clustering.num_clusters, setup_s=setup, _render=render,
                         camera=cam, render_config=rcfg)


def cluster_view_for(model, volume, palette: Palette,
                     settings: ClusterSettings = ClusterSettings(), *, features=None
                     ) -> ClusteredView:
    """Cluster one view's foreground rays by their PixOrNet latents (Algorithm 1's setup).

    Args:
      model: a trained PixOrOpNet of ``volume`` (may be None when ``features`` is given).
      volume, palette: the scene and its colour groups (the model's, unrefined).
      settings: view, ray budget and k-means settings.
      features: optional ``features(fg, edges) -> float [F, D]`` replacing the PixOrNet
        latents (a baseline's features; tests use it to avoid training a model).

    Raises ValueError when the view shows no sample of any group.
    """
    if model is None and features is None:
        raise ValueError("model: a trained PixOrOpNet is needed unless features= is given")
    cam, rcfg, fg, setup = _sample_view(volume, palette, settings)
    t0 = time.perf_counter()
    if features is None:
        model_palette = refine_palette(palette, refine_factor(model, palette.num_groups))
        feats = np.asarray(cluster.make_encode_fn(model)(fg, model_palette.edges))
    else:
        feats = np.asarray(features(fg, palette.edges))
    setup["features"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    k = cluster.num_clusters_for(int(fg.values.shape[0]), settings.ratio)
    clustering = cluster.cluster_rays(feats, k, method=settings.kmeans, seed=settings.seed)
    setup["clustering"] = time.perf_counter() - t0
    return _packed(volume, palette, settings, cam, rcfg, fg, clustering, setup)


def slic_view_for(volume, palette: Palette, initial_tf: TransferFunction,
                  settings: ClusterSettings = ClusterSettings()) -> ClusteredView:
    """The SLIC baseline's clustering of one view (:func:`pixorjax.baselines.slic_clustering`):
    superpixels of the exact image under ``initial_tf``, at the same ray budget as
    :func:`cluster_view_for`, re-rendered by the same Algorithm 1.

    Args:
      volume, palette: the scene and its colour groups.
      initial_tf: the TF of the image SLIC segments (the user's first TF).
      settings: view and ray budget (``kmeans`` and ``seed`` are not used).

    Raises ValueError when the view shows no sample of any group.
    """
    check_tf(initial_tf, what="initial_tf")
    cam, rcfg, fg, setup = _sample_view(volume, palette, settings)
    t0 = time.perf_counter()
    image = np.asarray(cached_fn(make_render_fn, rcfg)(volume, cam, initial_tf))[..., :3]
    setup["features"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    k = cluster.num_clusters_for(int(fg.values.shape[0]), settings.ratio)
    clustering = baselines.slic_clustering(image, fg, k)
    setup["clustering"] = time.perf_counter() - t0
    return _packed(volume, palette, settings, cam, rcfg, fg, clustering, setup)
