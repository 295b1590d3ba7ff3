"""Applications of ray classification (paper Sec. 3.5): the cluster-rendered image of a
view, ready for image compression (Sec. 3.5.2) and other uses.

:func:`cluster_view_for` runs the steps of :func:`pixorjax.eval.scoring.evaluate_view` that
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

import jax
import numpy as np

from pixorjax import methods as classifiers
from pixorjax.cluster import algorithm1, clustering
from pixorjax.cluster.kmeans import KMeansConfig, check_settings
from pixorjax.core.camera import Camera
from pixorjax.core.image import psnr
from pixorjax.core.tf import Palette, TransferFunction, check_tf, group_tf
from pixorjax.eval.scoring import EvalConfig
from pixorjax.methods.builtin import Slic
from pixorjax.renderer.exact import (
    RenderConfig,
    cached_fn,
    foreground,
    make_render_fn,
    make_sample_fn,
)

# experiments/kmeans_iters.py (README, "The interactive loop"): at most 5 Lloyd
# iterations, each row's assignment among the 16 centres nearest its own, after a seeding
# of 64 centres per round (results/candidates)
INTERACTIVE_KMEANS = {"kmeans_iter": 5, "kmeans_seed_batch": 64, "candidates": 16}
KMEANS_CHOICES = (*clustering.METHODS, "interactive")


def kmeans_fields(choice: str) -> dict:
    """The ClusterSettings / EvalConfig k-means fields of a choice of KMEANS_CHOICES: a
    method of :data:`pixorjax.cluster.clustering.METHODS` with its defaults, or "interactive" (the
    JAX k-means as the Viewer runs it)."""
    if choice == "interactive":
        return {"kmeans": "jax", **INTERACTIVE_KMEANS}
    if choice not in clustering.METHODS:
        raise ValueError(f"kmeans must be one of {KMEANS_CHOICES}, got {choice!r}")
    return {"kmeans": choice}


@dataclasses.dataclass(frozen=True)
class ClusterSettings:
    """How one view is clustered (the :class:`~pixorjax.eval.scoring.EvalConfig` fields that
    matter for one cluster-rendered image).

    Attributes:
      ratio: rays ray-cast per re-render / foreground rays (paper 8.5%).
      size: image side in pixels.
      view: (azimuth, elevation) in degrees.
      distance: camera distance.
      step: sample spacing in voxel units (must match the model's).
      align: the model's pattern alignment ("first" or "entry").
      kmeans: "kmeans" or "minibatch" (scikit-learn), or "jax" (:mod:`pixorjax.cluster.kmeans`).
      kmeans_iter, kmeans_seed_batch: "jax" only: Lloyd iterations at most (0: the
        seeds are the centres) and k-means++ centres per seeding round.
      candidates: the nearest-centre searches after the seeding look only at this many
        centres near each ray's own cluster (0: all; :class:`~pixorjax.eval.scoring.EvalConfig`).
      seed: the k-means seed.
      alpha_bins: Algorithm 1's alpha, Eq. 4 over this many value bins per colour group
        (1: the paper's; :func:`pixorjax.cluster.algorithm1.ray_alpha`).
      rgb_neighbours, rgb_regression: members' RGB from this many nearest representatives
        in feature space, and the ridge correction fitted on them per TF
        (:func:`pixorjax.cluster.interpolation.interpolation`; 1 and False: the paper's copy rule).
    """

    ratio: float = 0.085
    size: int = 256
    view: tuple[float, float] = (30.0, 20.0)
    distance: float = 3.5
    step: float = 1.0
    align: str = "first"
    kmeans: str = "minibatch"
    kmeans_iter: int = KMeansConfig.max_iter
    kmeans_seed_batch: int = 1
    candidates: int = 0
    seed: int = 0
    alpha_bins: int = 1
    rgb_neighbours: int = 1
    rgb_regression: bool = False

    def __post_init__(self):
        if self.rgb_neighbours < 1:
            raise ValueError(f"rgb_neighbours must be >= 1, got {self.rgb_neighbours}")
        if self.alpha_bins < 1:
            raise ValueError(f"alpha_bins must be >= 1, got {self.alpha_bins}")
        if not 0 < self.ratio <= 1:
            raise ValueError(f"ratio must be in (0, 1], got {self.ratio}")
        if self.size < 1:
            raise ValueError(f"size must be >= 1, got {self.size}")
        if self.align not in ("first", "entry"):
            raise ValueError(f"align must be 'first' or 'entry', got {self.align!r}")
        if self.kmeans not in clustering.METHODS:
            raise ValueError(f"kmeans must be one of {clustering.METHODS}, got {self.kmeans!r}")
        check_settings(self.kmeans_iter, self.kmeans_seed_batch, self.candidates)

    @classmethod
    def interactive(cls, **overrides) -> ClusterSettings:
        """The settings of the interactive loop (:class:`~pixorjax.apps.viewer.Viewer`):
        the JAX k-means with ``INTERACTIVE_KMEANS`` (Lloyd iterations, seeding rounds and
        candidate centres from ``experiments/kmeans_iters.py``: within 0.3 dB of
        scikit-learn's ``KMeans`` at a fraction of its time) and the main rendering
        settings (value-binned Eq. 4, 4 interpolating representatives with the ridge
        correction); ``overrides`` are fields."""
        return cls(**{**kmeans_fields("interactive"), "alpha_bins": 8,
                      "rgb_neighbours": 4, "rgb_regression": True, **overrides})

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
      render_view: the view :meth:`image` renders (None: ``view``; :meth:`bucketed` sets
        it to ``view`` padded to buckets).
    """

    view: algorithm1.ClusterView
    height: int
    width: int
    num_clusters: int
    setup_s: dict
    _render: object = dataclasses.field(repr=False, compare=False, default=None)
    camera: Camera | None = dataclasses.field(repr=False, compare=False, default=None)
    render_config: RenderConfig = RenderConfig()
    render_view: algorithm1.ClusterView | None = dataclasses.field(repr=False, compare=False,
                                                                default=None)

    def bucketed(self) -> ClusteredView:
        """The same view, re-rendered from arrays padded to buckets
        (:func:`pixorjax.cluster.algorithm1.pad_view`): views of similar sizes then share one
        compilation of the re-render, so a camera move costs no compile. Padded on the
        host, then put on the device once: a view of numpy arrays would be copied in at
        every re-render (19 of 70 ms at 512x512 on the CPU, measured)."""
        return dataclasses.replace(self, render_view=jax.device_put(algorithm1.pad_view(self.view)))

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
        view = self.view if self.render_view is None else self.render_view
        return np.asarray(self._render(view, tf)).reshape(self.height, self.width, 4)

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
    colours and opacities (:func:`pixorjax.core.tf.group_tf`), re-rendered by Algorithm 1 and by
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


class _Features(classifiers.Classifier):
    """A classifier from a ``features(fg, edges) -> float [F, D]`` callback."""

    name = "features"

    def __init__(self, fn):
        self.fn = fn

    def features(self, view):
        return self.fn(view.fg, view.palette.edges)


def _clustered(method, models: dict, volume, palette: Palette, settings: ClusterSettings,
               keys: dict | None = None, camera: Camera | None = None) -> ClusteredView:
    """Sample the view of ``settings`` (or ``camera``) once and cluster it with ``method``
    (a registered name or a :class:`~pixorjax.methods.base.Classifier`)."""
    method = classifiers.get(method) if isinstance(method, str) else method
    if not isinstance(method, classifiers.Classifier):
        raise ValueError(f"method {method.name!r} is not a ray classifier (it makes no "
                         "clusters to re-render)")
    rcfg = RenderConfig(step=settings.step)
    cam = camera if camera is not None else settings.camera()
    t0 = time.perf_counter()
    samples = cached_fn(make_sample_fn, rcfg)(volume, cam, palette.edges)
    fg = foreground(samples, palette.edges, shift=settings.align == "first")
    if int(fg.values.shape[0]) == 0:
        where = settings.view if camera is None else "of this camera"
        raise ValueError(f"view {where} of {volume.name} shows no sample of any group")
    sample_s = time.perf_counter() - t0
    ecfg = EvalConfig(ratio=settings.ratio, size=cam.width, view=settings.view,
                      distance=settings.distance, step=settings.step, align=settings.align,
                      kmeans=settings.kmeans, kmeans_iter=settings.kmeans_iter,
                      kmeans_seed_batch=settings.kmeans_seed_batch,
                      candidates=settings.candidates, seed=settings.seed,
                      methods=("probe",),
                      alpha_bins=settings.alpha_bins, rgb_neighbours=settings.rgb_neighbours,
                      rgb_regression=settings.rgb_regression)
    view = classifiers.View(volume=volume, palette=palette, camera=cam, fg=fg, render_config=rcfg,
                         settings=ecfg, models=models,
                         keys=keys or classifiers.view_keys(settings.seed)[1])
    k = clustering.num_clusters_for(view.num_fg, settings.ratio)
    prepared = method.prepare(view, k)
    render, _, _ = view.cluster_fns()
    return ClusteredView(view=prepared.cluster_view, height=cam.height, width=cam.width,
                         num_clusters=prepared.clustering.num_clusters,
                         setup_s={"sample": sample_s, **view.setup_s}, _render=render,
                         camera=cam, render_config=rcfg)


def cluster_view_for(model, volume, palette: Palette,
                     settings: ClusterSettings = ClusterSettings(), *, features=None,
                     method="pixornet", camera: Camera | None = None) -> ClusteredView:
    """Cluster one view's foreground rays (Algorithm 1's setup) with a ray classifier.

    Args:
      model: a trained PixOrOpNet of ``volume`` (the "pixornet" model), a dict of trained
        models by kind, or None for a method that needs none.
      volume, palette: the scene and its colour groups (the model's, unrefined).
      settings: view, ray budget and k-means settings.
      features: optional ``features(fg, edges) -> float [F, D]`` replacing the method's
        features (tests use it to avoid training a model).
      method: a registered classifier's name (``pixorjax.methods.base.names()``; default
        the paper's "pixornet" latents) or a :class:`~pixorjax.methods.base.Classifier`.
      camera: the view's camera (default ``settings.camera()``, the orbit of
        ``settings.view``).

    Raises ValueError when the view shows no sample of any group, or when the method needs
    a model that was not given.
    """
    if features is not None:
        method = _Features(features)
    models = model if isinstance(model, dict) else ({} if model is None else
                                                    {"pixornet": model})
    needs = classifiers.get(method).needs if isinstance(method, str) else method.needs
    for kind in needs:
        if models.get(kind) is None:
            raise ValueError(f"model: a trained {kind} model is needed by method "
                             f"{method if isinstance(method, str) else method.name!r} "
                             "unless features= is given")
    if camera is not None and not isinstance(camera, Camera):
        raise ValueError(f"camera must be a pixorjax Camera, got {type(camera).__name__}")
    return _clustered(method, models, volume, palette, settings, camera=camera)


def slic_view_for(volume, palette: Palette, initial_tf: TransferFunction,
                  settings: ClusterSettings = ClusterSettings()) -> ClusteredView:
    """The SLIC baseline's clustering of one view
    (:func:`pixorjax.methods.baselines.slic_clustering`):
    superpixels of the exact image under ``initial_tf``, at the same ray budget as
    :func:`cluster_view_for`, re-rendered by the same Algorithm 1.

    Args:
      volume, palette: the scene and its colour groups.
      initial_tf: the TF of the image SLIC segments (the user's first TF).
      settings: view and ray budget (``kmeans`` and ``seed`` are not used).

    Raises ValueError when the view shows no sample of any group.
    """
    check_tf(initial_tf, what="initial_tf")
    return _clustered(Slic(initial_tf), {}, volume, palette, settings)
