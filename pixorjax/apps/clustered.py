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
import functools
import time

import jax
import numpy as np

from pixorjax import methods as classifiers
from pixorjax.apps.progressive import RefineInputs
from pixorjax.cluster import algorithm1, clustering
from pixorjax.core.camera import Camera
from pixorjax.core.image import psnr
from pixorjax.core.tf import Palette, TransferFunction, check_tf, group_tf
from pixorjax.methods.builtin import Slic
from pixorjax.methods.settings import ClusterSettings
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.exact import cached_fn, make_render_fn
from pixorjax.renderer.samples import ForegroundSamples, pad_foreground, sample_view
from pixorjax.renderer.skipping import SpaceGrids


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
      grids: the empty-space grids :meth:`exact` renders with (those of the caller that
        owns the volume, e.g. a Viewer's; None: built at every exact render).
      samples: the view's cached foreground samples (padded to buckets, on the device),
        which :meth:`refine_inputs` recomposites exactly; None when not kept.
      representatives: int64, the foreground row of each cluster's representative, [k]
        (None when not kept).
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
    grids: SpaceGrids | None = dataclasses.field(repr=False, compare=False, default=None)
    samples: ForegroundSamples | None = dataclasses.field(repr=False, compare=False,
                                                          default=None)
    representatives: np.ndarray | None = dataclasses.field(repr=False, compare=False,
                                                           default=None)

    def refine_inputs(self) -> RefineInputs:
        """What :func:`pixorjax.apps.progressive.refine` needs of this view (ValueError
        when its samples or representatives were not kept)."""
        if self.samples is None or self.representatives is None:
            raise ValueError("this ClusteredView keeps no samples to refine from")
        view = self.view if self.render_view is None else self.render_view
        if view.interp is None:
            neighbours = np.asarray(view.labels, np.int32)[:, None]
            weights = np.ones(neighbours.shape, np.float32)
        else:
            neighbours, weights = view.interp.neighbours, view.interp.weights
        return RefineInputs(samples=self.samples, rays=int(self.view.labels.shape[0]),
                            labels=self.labels, num_clusters=self.num_clusters,
                            pixels=self.index, shape=(self.height, self.width),
                            render_config=self.render_config,
                            counts=self._bound_counts,
                            representatives=self.representatives, neighbours=neighbours,
                            weights=weights,
                            clusters_padded=int(view.representatives.values.shape[0]))

    @functools.cached_property
    def _bound_counts(self):
        """float32, the render view's Eq. 4 counts on the device, for the error bounds of
        refinement: converted on the first refinement of the view, then kept (the
        conversion costs about as much as the bounds themselves, per TF; a view that is
        never refined keeps no copy)."""
        view = self.view if self.render_view is None else self.render_view
        return jax.device_put(np.asarray(view.counts, np.float32))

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

    def image_and_representatives(self, tf) -> tuple[np.ndarray, np.ndarray]:
        """The cluster image under ``tf`` (:meth:`image`) and the exact premultiplied RGBA
        of each cluster's representative, which it composites anyway: (float32 [H, W,
        4], float32 [k, 4])."""
        view = self.view if self.render_view is None else self.render_view
        image, reps = self._render(view, tf, representatives=True)
        return (np.asarray(image).reshape(self.height, self.width, 4),
                np.asarray(reps)[:self.num_clusters])

    def exact(self, volume, tf) -> np.ndarray:
        """float32, the exact DVR image of the same view under ``tf``, [H, W, 4]."""
        if self.camera is None:
            raise ValueError("this ClusteredView has no camera: build it with "
                             "cluster_view_for or slic_view_for, or pass camera=")
        check_tf(tf, what="tf")
        occ = None if self.grids is None else self.grids(volume, tf.edges[0])
        render = cached_fn(make_render_fn, self.render_config)
        return np.asarray(render(volume, self.camera, tf, occ))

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
               camera: Camera | None = None, grids: SpaceGrids | None = None) -> ClusteredView:
    """Sample the view of ``settings`` (or ``camera``) once and cluster it with ``method``
    (a registered name or a :class:`~pixorjax.methods.base.Classifier`); ``grids``: the
    volume's empty-space grids (a new :class:`SpaceGrids` when None)."""
    method = classifiers.get(method) if isinstance(method, str) else method
    if not isinstance(method, classifiers.Classifier):
        raise ValueError(f"method {method.name!r} is not a ray classifier (it makes no "
                         "clusters to re-render)")
    rcfg = settings.render_config()
    cam = camera if camera is not None else settings.camera()
    grids = SpaceGrids(rcfg) if grids is None else grids
    t0 = time.perf_counter()
    _, fg = sample_view(volume, cam, palette.edges, rcfg, align=settings.align,
                        occ=grids(volume, palette.edges[0]),
                        label=str(settings.view) if camera is None else None)
    sample_s = time.perf_counter() - t0
    view = classifiers.View(volume=volume, palette=palette, camera=cam, fg=fg,
                            render_config=rcfg, settings=settings, models=models,
                            grids=grids, keys=classifiers.view_keys(settings.seed)[1])
    k = clustering.num_clusters_for(view.num_fg, settings.ratio)
    prepared = method.prepare(view, k)
    render, _, _ = view.cluster_fns()
    return ClusteredView(view=prepared.cluster_view, height=cam.height, width=cam.width,
                         num_clusters=prepared.clustering.num_clusters,
                         setup_s={"sample": sample_s, **view.setup_s}, _render=render,
                         camera=cam, render_config=rcfg, grids=grids,
                         samples=jax.device_put(pad_foreground(fg)),
                         representatives=np.asarray(prepared.clustering.representative,
                                                    np.int64))


def cluster_view_for(model, volume, palette: Palette,
                     settings: ClusterSettings = ClusterSettings(), *, features=None,
                     method="pixornet", camera: Camera | None = None,
                     grids: SpaceGrids | None = None) -> ClusteredView:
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
      grids: the volume's empty-space grids, kept by the caller that owns the volume
        (:class:`~pixorjax.renderer.skipping.SpaceGrids`; a Viewer passes its own);
        None: new ones for this view.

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
    return _clustered(method, models, volume, palette, settings, camera=camera, grids=grids)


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
