"""The interactive loop of ray classification: the user moves the camera now and
then and changes the TF often. :class:`Viewer` pays each camera's setup once (sampling,
features, clustering, Algorithm 1's cluster view; cached for the last few cameras) and
re-renders every TF change of the current view from its representatives, from arrays
padded to buckets so that a new view does not recompile the re-render.
:meth:`Viewer.move` shows the exact image of a new camera first and sets it up behind
that image, in a background thread that the Viewer owns.

Applications layer: built on :func:`pixorjax.apps.clustered.cluster_view_for`.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from pixorjax import methods as classifiers
from pixorjax.apps import progressive
from pixorjax.apps.clustered import ClusteredView, ClusterSettings, cluster_view_for
from pixorjax.apps.progressive import DEFAULT_STEPS, Budget, RefineStep
from pixorjax.core.camera import Camera
from pixorjax.core.tf import Palette, TransferFunction, check_tf, default_palette
from pixorjax.renderer.compile_cache import use_compilation_cache
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.exact import cached_fn, check_types, make_render_fn
from pixorjax.renderer.skipping import SpaceGrids


def camera_key(camera: Camera) -> tuple:
    """A hashable key of a camera: its frame (float32 bytes) and static fields."""
    arrays = tuple(np.asarray(a, np.float32).tobytes()
                   for a in (camera.eye, camera.forward, camera.right, camera.up))
    return (*arrays, camera.width, camera.height, camera.fov, camera.orthographic,
            camera.ortho_height)


class Viewer:
    """Cluster-rendered views of one volume, each camera's setup paid once.

    Args:
      volume: the scene.
      models: None, a trained model (the "pixornet" kind) or a dict of models by kind,
        as ``cluster_view_for`` takes them.
      palette: the colour groups (default the volume's default palette).
      method: a registered ray classifier (``pixorjax.methods.base.names()``).
      settings: ray budget, k-means and Algorithm 1's rendering settings (default
        ``ClusterSettings.interactive()``: the fast JAX k-means and the main rendering
        settings; its ``view`` and ``size`` are not used: the camera gives them).
      cache: how many cameras' setups are kept (least recently used dropped).
      compilation_cache: JAX's persistent compilation cache
        (:func:`pixorjax.renderer.compile_cache.use_compilation_cache`): True (default)
        in its default folder, a folder, or False to leave it off (one already set for
        JAX is kept).

    Attributes:
      log: one dict per :meth:`view` call: ``setup_s`` (0 when cached), ``cached``,
        ``rays`` (foreground) and ``clusters``.
    """

    def __init__(self, volume, models=None, *, palette: Palette | None = None,
                 method: str = "probe", settings: ClusterSettings | None = None,
                 cache: int = 8, compilation_cache=True):
        check_types(volume=volume)
        if palette is not None and not isinstance(palette, Palette):
            raise TypeError(f"palette must be a pixorjax Palette, got {type(palette).__name__}")
        classifiers.check_names((method,))
        if cache < 1:
            raise ValueError(f"cache must be >= 1, got {cache}")
        use_compilation_cache(compilation_cache)
        self.volume, self.models, self.method = volume, models, method
        self.palette = palette if palette is not None else default_palette(volume)
        self.settings, self.cache = settings or ClusterSettings.interactive(), cache
        self._views: collections.OrderedDict = collections.OrderedDict()
        # the volume's empty-space grids: built once, used by every view's sampling pass
        # and exact render
        self.grids = SpaceGrids(RenderConfig(step=self.settings.step))
        self._current: ClusteredView | None = None
        self._pending = None  # (key, future, start) of move's setup in the background
        self._executor: ThreadPoolExecutor | None = None
        self._frame_s: dict = {}
        self.log: list[dict] = []

    def view(self, camera: Camera) -> ClusteredView:
        """Make ``camera`` the current view, clustering it unless it is cached."""
        if not isinstance(camera, Camera):
            raise ValueError(f"camera must be a pixorjax Camera, got {type(camera).__name__}")
        self._settle()
        key = camera_key(camera)
        t0 = time.perf_counter()
        cached = key in self._views
        if cached:
            self._views.move_to_end(key)
        else:
            self._store(key, self._setup(camera))
        self._current = self._views[key]
        self._record(time.perf_counter() - t0, cached)
        return self._current

    def move(self, camera: Camera, tf: TransferFunction) -> np.ndarray:
        """A camera move as the user sees it: float32, the exact image of ``tf`` from
        ``camera``, [H, W, 4], after one exact frame; the camera's setup (:meth:`view`)
        then runs in the background while the user looks at it, and the camera becomes
        the current view. The next call that needs the view (:meth:`render`,
        :meth:`refine`, :attr:`current`, :meth:`view`, :meth:`move`) waits for its setup,
        and raises what the setup raised. A cached camera is current at once."""
        if not isinstance(camera, Camera):
            raise ValueError(f"camera must be a pixorjax Camera, got {type(camera).__name__}")
        self._settle()  # one setup at a time
        tf = self._checked_tf(tf)
        t0 = time.perf_counter()
        occ = self.grids(self.volume, tf.edges[0])
        render = cached_fn(make_render_fn, self.settings.render_config())
        image = np.asarray(render(self.volume, camera, tf, occ))
        key = camera_key(camera)
        if key in self._views:
            self.view(camera)
        else:
            if self._executor is None:
                self._executor = ThreadPoolExecutor(max_workers=1,
                                                    thread_name_prefix="pixorjax-setup")
            self._pending = (key, self._executor.submit(self._setup, camera), t0)
        return image

    def _setup(self, camera: Camera) -> ClusteredView:
        return cluster_view_for(self.models, self.volume, self.palette, self.settings,
                                method=self.method, camera=camera, grids=self.grids).bucketed()

    def _store(self, key, view: ClusteredView) -> None:
        self._views[key] = view
        while len(self._views) > self.cache:
            self._views.popitem(last=False)

    def _record(self, setup_s: float, cached: bool) -> None:
        self.log.append({"setup_s": 0.0 if cached else setup_s, "cached": cached,
                         "rays": int(self._current.labels.size),
                         "clusters": self._current.num_clusters})

    def _settle(self) -> None:
        """Wait for the setup :meth:`move` started, if any, and make its view current."""
        if self._pending is None:
            return
        key, future, t0 = self._pending
        self._pending = None
        self._store(key, future.result())
        self._current = self._views[key]
        self._record(time.perf_counter() - t0, False)

    @property
    def current(self) -> ClusteredView:
        """The current view's clustering (raises before the first :meth:`view`; waits for
        the setup of a :meth:`move`)."""
        self._settle()
        if self._current is None:
            raise ValueError("no view yet: call Viewer.view(camera) first")
        return self._current

    def render(self, tf: TransferFunction, budget: Budget | None = None, **refine):
        """The current view under ``tf``.

        Without ``budget``: float32, the cluster-rendered premultiplied RGBA image
        [H, W, 4] (Algorithm 1). With a :class:`~pixorjax.apps.progressive.Budget`: the
        last :class:`~pixorjax.apps.progressive.RefineStep` of :meth:`refine` within it
        (its ``image``, ``rays_refined``, ``estimated_psnr``, ``elapsed_s``).
        ``refine``: :meth:`refine`'s other options (``estimator``, ``steps``, ``seed``).
        """
        if budget is None:
            if refine:
                raise ValueError(f"{sorted(refine)}: refinement options need a budget")
            tf = self._checked(tf)
            return self.current.image(tf)
        return collections.deque(self.refine(tf, budget, **refine), maxlen=1)[0]

    def refine(self, tf: TransferFunction, budget: Budget | None = None, *,
               estimator="spread", steps: int | None = DEFAULT_STEPS, seed: int = 0
               ) -> Iterator[RefineStep]:
        """Stream improving images of the current view under ``tf``: the cluster image
        first, then its rays made exact in order of the estimator's error, until
        ``budget`` (:class:`~pixorjax.apps.progressive.Budget`; None: the exact image).
        See :func:`pixorjax.apps.progressive.refine`; every step's ``image`` is one
        buffer, written in place. A ``fraction`` budget is of this view's exact frame
        time, measured once per view (:meth:`frame_time`)."""
        tf = self._checked(tf)
        if budget is not None and not isinstance(budget, Budget):
            raise TypeError(f"budget must be a pixorjax Budget, got {type(budget).__name__}")
        view = self.current
        if budget is not None and budget.fraction is not None:
            budget = budget.with_frame(self.frame_time(tf))
        return progressive.refine(view.refine_inputs(), tf,
                                  lambda: view.image_and_representatives(tf),
                                  estimator=estimator, budget=budget, steps=steps, seed=seed)

    def frame_time(self, tf: TransferFunction) -> float:
        """Seconds of one exact frame of the current view (compiled; measured the first
        time it is asked for a view, then kept)."""
        key = camera_key(self.current.camera)
        if key not in self._frame_s:
            self.exact(tf)  # compiled and warm
            t0 = time.perf_counter()
            self.exact(tf)
            self._frame_s[key] = time.perf_counter() - t0
        return self._frame_s[key]

    def _checked(self, tf) -> TransferFunction:
        tf = self._checked_tf(tf)
        self.current  # noqa: B018 (raises before the first view)
        return tf

    def _checked_tf(self, tf) -> TransferFunction:
        check_types(tf=tf)
        check_tf(tf, what="tf")
        if tf.num_groups != self.palette.num_groups:
            raise ValueError(f"tf has {tf.num_groups} colour groups, the viewer's palette "
                             f"{self.palette.num_groups}")
        return tf

    def exact(self, tf: TransferFunction) -> np.ndarray:
        """float32, the exact DVR image of the current view under ``tf``, [H, W, 4]."""
        check_types(tf=tf)
        return self.current.exact(self.volume, tf)
