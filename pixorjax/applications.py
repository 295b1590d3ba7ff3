"""Applications of ray classification (paper Sec. 3.5): the cluster-rendered image of a
view, ready for image compression (Sec. 3.5.2) and other uses.

:func:`cluster_view_for` runs the steps of :func:`pixorjax.pipeline.evaluate_view` that
make one view's clustering (sample the view once, keep its foreground rays, encode them
with PixOrNet, k-means at a ray budget, pack Algorithm 1's cluster view) and returns a
:class:`ClusteredView` that re-renders the view under any TF of the palette. Nothing
here is scored against DVR; that is the pipeline's job.

Pipeline layer: host-side glue around the jitted renderer and the scikit-learn
clustering.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from pixorjax import cluster
from pixorjax.camera import Camera
from pixorjax.evaluate import refine_factor
from pixorjax.renderer import RenderConfig, cached_fn, foreground, make_sample_fn
from pixorjax.tf import Palette, refine_palette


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


@dataclasses.dataclass(frozen=True)
class ClusteredView:
    """One view clustered once, re-rendered by Algorithm 1 under any TF.

    Attributes:
      view: the packed cluster view (representatives, labels, counts, pixel index).
      height, width: image size in pixels.
      num_clusters: k, clusters (rays ray-cast per re-render).
      setup_s: seconds of the sampling, the features and the clustering.
    """

    view: cluster.ClusterView
    height: int
    width: int
    num_clusters: int
    setup_s: dict
    _render: object = dataclasses.field(repr=False, compare=False, default=None)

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
    rcfg = RenderConfig(step=settings.step)
    edges = palette.edges
    cam = Camera.orbit(settings.view[0], settings.view[1], settings.distance,
                       size=(settings.size, settings.size))
    t0 = time.perf_counter()
    samples = cached_fn(make_sample_fn, rcfg)(volume, cam, edges)
    fg = foreground(samples, edges, shift=settings.align == "first")
    num_fg = int(fg.values.shape[0])
    if num_fg == 0:
        raise ValueError(f"view {settings.view} of {volume.name} shows no sample of any group")
    setup = {"sample": time.perf_counter() - t0}
    t0 = time.perf_counter()
    if features is None:
        model_palette = refine_palette(palette, refine_factor(model, palette.num_groups))
        feats = np.asarray(cluster.make_encode_fn(model)(fg, model_palette.edges))
    else:
        feats = np.asarray(features(fg, edges))
    setup["features"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    k = cluster.num_clusters_for(num_fg, settings.ratio)
    clustering = cluster.cluster_rays(feats, k, method=settings.kmeans, seed=settings.seed)
    setup["clustering"] = time.perf_counter() - t0
    view = cluster.cluster_view(fg, clustering, edges, volume.max_samples(settings.step))
    render, _, _ = cluster.make_cluster_render_fns(cluster.ClusterRenderConfig(render=rcfg))
    return ClusteredView(view=view, height=cam.height, width=cam.width,
                         num_clusters=clustering.num_clusters, setup_s=setup, _render=render)
