"""One small interface for every ray classifier and baseline (paper Sec. 3.5.1, 4.4).

Every method that :func:`pixorjax.eval.scoring.evaluate_view` compares implements
:class:`Method`: ``prepare(view, k) -> Prepared`` turns one sampled view and a ray budget
k into something that renders the view under any TF. Ray classifiers
(:class:`Classifier`) only say how they describe a view's foreground rays
(:meth:`Classifier.features`) or, where they must, how they group them
(:meth:`Classifier.clustering`); the shared k-means and Algorithm 1 do the rest.
Methods are registered by name (:func:`register`, :func:`get`), so the pipeline, the
demo, :func:`~pixorjax.apps.clustered.cluster_view_for` and the CLI take any of them
without per-method branches.

Pipeline layer: host-side glue over the jitted renderer, the models and scikit-learn.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import jax
import numpy as np

from pixorjax.cluster import algorithm1, interpolation
from pixorjax.cluster import clustering as cluster_clustering
from pixorjax.core.camera import Camera
from pixorjax.core.tf import Palette, TransferFunction
from pixorjax.methods.settings import ClusterSettings
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.exact import cached_fn
from pixorjax.renderer.samples import ForegroundSamples
from pixorjax.renderer.skipping import SpaceGrids


@dataclasses.dataclass
class View:
    """One view of a scene, sampled once: everything a method may use.

    Attributes:
      volume, palette: the scene and its colour groups (the TFs' partition).
      camera: the view's camera.
      fg: the view's foreground rays (cached samples, aligned as ``settings.align``).
      render_config: the exact renderer's settings (the step).
      settings: how the view is clustered and re-rendered
        (:class:`~pixorjax.methods.settings.ClusterSettings`); each method reads the parts
        it needs.
      models: trained models by kind (``"pixornet"``: a PixOrOpNet, ``"metric"``: a
        :class:`~pixorjax.nets.metric.MetricNet`, ...).
      keys: named PRNG keys of the view's random choices (``"init"``: SLIC's initial TF,
        ``"probe"``: the probe TFs).
      setup_s: seconds of every per-view step, by name (the sampling pass, features,
        clusterings, fits).
      log: optional ``log(str)`` for progress lines.
      trace: None, or a list to which :meth:`once` appends every step's name it is asked
        for, computed or kept (what one method's preparation uses).
      grids: the volume's empty-space grids (:meth:`occ`), kept for the view's lifetime
        (None: made on first use).
    """

    volume: object
    palette: Palette
    camera: Camera
    fg: ForegroundSamples
    render_config: RenderConfig
    settings: ClusterSettings
    models: dict = dataclasses.field(default_factory=dict)
    keys: dict = dataclasses.field(default_factory=dict)
    setup_s: dict = dataclasses.field(default_factory=dict)
    log: Callable | None = None
    trace: list | None = None
    grids: SpaceGrids | None = None
    _memo: dict = dataclasses.field(default_factory=dict, repr=False)
    _nested_s: float = dataclasses.field(default=0.0, repr=False)

    @property
    def height(self) -> int:
        return self.camera.height

    def occ(self, edges):
        """The volume's empty-space grid at ``edges[0]`` (a TF's or a palette's edges),
        for the ``occ`` argument of the render functions."""
        if self.grids is None:
            self.grids = SpaceGrids(self.render_config)
        return self.grids(self.volume, edges[0])

    @property
    def width(self) -> int:
        return self.camera.width

    @property
    def num_fg(self) -> int:
        """F, the view's foreground rays."""
        return int(self.fg.values.shape[0])

    @property
    def max_samples(self) -> int:
        """The scene's n at the view's step (bounds Eq. 4's exponents)."""
        return self.volume.max_samples(self.render_config.step)

    def pack_key(self, name: str, k: int) -> str:
        """The ``setup_s`` / cache name of packing ``name``'s k clusters with the current
        rendering settings."""
        s = self.settings
        cand = f"_c{m}" if (m := s.kmeans.candidates) else ""
        return f"{name}_pack_k{k}_{s.members.key()}{cand}"

    def pack(self, clustering: cluster_clustering.Clustering,
             features=None) -> algorithm1.ClusterView:
        """Algorithm 1's view of a clustering with the settings' members rule
        (:class:`~pixorjax.cluster.algorithm1.MemberSettings`): Eq. 4 over its
        ``alpha_bins`` value bins per group; members' RGB copied from their representative
        (the paper), or, given the rays' ``features`` [F, D] and a rule that
        interpolates, from the representatives nearest in feature space
        (:func:`pixorjax.cluster.interpolation.interpolation`; searched among the k-means'
        ``candidates`` of them when it is > 0)."""
        mem, interp = self.settings.members, None
        if features is not None and mem.interpolates:
            interp = interpolation.interpolation(
                features, clustering, neighbours=mem.rgb_neighbours,
                ridge=mem.rgb_ridge if mem.rgb_regression else None,
                candidates=self.settings.kmeans.candidates)
        return algorithm1.cluster_view(self.fg, clustering, self.palette.edges,
                                       self.max_samples, alpha_bins=mem.alpha_bins,
                                       interp=interp)

    def say(self, line: str) -> None:
        if self.log is not None:
            self.log(line)

    def model(self, kind: str):
        """The trained model of ``kind``; ValueError when none was given."""
        model = self.models.get(kind)
        if model is None:
            raise ValueError(f"a trained {kind} model is needed (none was given)")
        return model

    def once(self, name: str, fn: Callable, *, timed: bool = True):
        """``fn()`` computed once per view and kept; its own seconds (less those of the
        timed steps it computed inside) go to ``setup_s[name]`` (unless ``timed`` is
        False)."""
        if self.trace is not None:
            self.trace.append(name)
        if name not in self._memo:
            outer, self._nested_s = self._nested_s, 0.0
            t0 = time.perf_counter()
            try:
                self._memo[name] = fn()
            finally:
                dt, inner = time.perf_counter() - t0, self._nested_s
                # a step's own seconds leave out the timed steps it computed on the way
                # (features inside a clustering), so that the steps add up to the setup
                self._nested_s = outer + (dt if timed else inner)
            if timed:
                self.setup_s[name] = dt - inner
        return self._memo[name]

    def cluster_fns(self):
        """Algorithm 1's jitted (render, rgb, alpha) for this view's settings, built once."""
        # cached across views too: a new view reuses the compiled re-render (pad_view)
        return cached_fn(algorithm1.make_cluster_render_fns,
                         algorithm1.ClusterRenderConfig(render=self.render_config))

    def kmeans(self, name: str, features, k: int, **kwargs) -> cluster_clustering.Clustering:
        """``cluster.cluster_rays`` with the view's k-means settings and a progress line
        when a run goes on for more than a few seconds."""
        t0 = time.perf_counter()

        def report(iterations, inertia):
            if (dt := time.perf_counter() - t0) > 5:
                self.say(f"      k-means ({name}): {iterations} iterations in {dt:.0f} s, "
                         f"inertia {inertia:.4g}")

        s = self.settings
        return cluster_clustering.cluster_rays(features, k, s.kmeans, seed=s.seed,
                                               progress=report, **kwargs)


@dataclasses.dataclass(frozen=True)
class Prepared:
    """A method made ready for one view and one ray budget.

    Attributes:
      image: ``image(tf) -> float32 premultiplied RGBA [H, W, 4]``, the re-render.
      rays_cast: rays ray-cast (or sent through a network) per re-render.
      calls: ``calls(tf) -> {name: (fn, args)}``, what the timing rounds call for this
        method (``{}``: not timed, e.g. a reference that is no method).
      clustering: the clustering of the view's foreground rays (classifiers only).
      cluster_view: Algorithm 1's packed view (classifiers only).
      info: JSON-ready facts about how the method was made ready (e.g. how SLIC reached
        its budget), reported with its scores; empty for most methods.
    """

    image: Callable[[TransferFunction], np.ndarray]
    rays_cast: int
    calls: Callable[[TransferFunction], dict] = lambda tf: {}
    clustering: cluster_clustering.Clustering | None = None
    cluster_view: algorithm1.ClusterView | None = None
    info: dict = dataclasses.field(default_factory=dict)


class Method:
    """A way to re-render one view under a new TF at a ray budget.

    Class attributes:
      name: the registry name (``evaluate --methods``).
      needs: kinds of trained model it needs (keys of :attr:`View.models`).
      reference: a ceiling rather than a method (it knows the test TF before it
        clusters): scored, never timed, never a competitor in the target checks.
      every_ray: its cost does not depend on the budget (the network as the renderer):
        timed once per view, not per budget.
      per_tf_cost: a reference whose every image costs a clustering (the oracle): left
        out of budget sweeps and rendering variants.
    """

    name: str = ""
    needs: tuple[str, ...] = ()
    reference: bool = False
    every_ray: bool = False
    per_tf_cost: bool = False

    def prepare(self, view: View, k: int) -> Prepared:
        raise NotImplementedError

    def check(self, volume, palette: Palette, settings: ClusterSettings) -> None:
        """Refuse (ValueError), before any work on the view, what this method cannot do
        with ``settings`` on ``volume`` and ``palette`` (e.g. memory its features would
        take); default: nothing."""


class Classifier(Method):
    """A ray classifier: Algorithm 1 on a clustering of the view's foreground rays.

    Subclasses give :meth:`features` (one vector per foreground ray, clustered by the
    shared k-means) or override :meth:`clustering`. ``time_alpha`` also times the Eq. 4
    alpha update on its own (Table 4's parenthesis).
    """

    time_alpha: bool = False

    def features(self, view: View) -> np.ndarray:
        """float32, one feature vector per foreground ray of ``view``, [F, D]."""
        raise NotImplementedError

    def view_features(self, view: View) -> np.ndarray:
        """:meth:`features`, computed once per view (``setup_s[NAME_features]``)."""
        return view.once(f"{self.name}_features", lambda: np.asarray(self.features(view)))

    def ray_features(self, view: View) -> np.ndarray:
        """float, the per-ray features in which members interpolate their representatives'
        RGB, [F, D] (default: the clustering features)."""
        return self.view_features(view)

    def clustering(self, view: View, k: int) -> cluster_clustering.Clustering:
        """At most k clusters of the view's foreground rays (default: k-means on the
        features)."""
        return view.kmeans(self.name, self.view_features(view), k)

    def clustering_info(self, view: View, k: int) -> dict:
        """JSON-ready facts about the clustering at budget k (:attr:`Prepared.info`;
        default none)."""
        return {}

    def prepare(self, view: View, k: int) -> Prepared:
        name = self.name
        clustering = view.once(f"{name}_clustering_k{k}", lambda: self.clustering(view, k))
        cv = view.once(view.pack_key(name, k),
                       lambda: view.pack(clustering, self.ray_features(view)))
        render, _, alpha = view.cluster_fns()
        h, w = view.height, view.width

        def calls(tf):
            out = {name: (render, (cv, tf))}
            if self.time_alpha:
                out[f"{name}_alpha_update"] = (alpha, (cv, tf))
            return out

        return Prepared(image=lambda tf: np.asarray(render(cv, tf)).reshape(h, w, 4),
                        rays_cast=clustering.num_clusters, calls=calls,
                        clustering=clustering, cluster_view=cv,
                        info=self.clustering_info(view, k))


_REGISTRY: dict[str, Method] = {}


def register(method: Method) -> Method:
    """Add ``method`` to the registry under ``method.name`` (a new name only)."""
    if not method.name or method.name in _REGISTRY:
        raise ValueError(f"method name {method.name!r} is empty or taken")
    _REGISTRY[method.name] = method
    return method


def names() -> tuple[str, ...]:
    """Every registered method, in registration order."""
    return tuple(_REGISTRY)


def get(name: str) -> Method:
    """The registered method ``name``; ValueError listing the known ones otherwise."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown method {name!r}; known: {', '.join(_REGISTRY)}") from None


def check_names(methods) -> tuple[str, ...]:
    """``methods`` as a tuple of registered names; ValueError naming the unknown ones
    (and the known ones), those given twice, or an empty list."""
    methods = tuple(methods)
    if not methods:
        raise ValueError(f"methods: give at least one of {', '.join(_REGISTRY)}")
    bad = [m for m in methods if m not in _REGISTRY]
    if bad:
        raise ValueError(f"unknown methods {bad}; known: {', '.join(_REGISTRY)}")
    twice = sorted({m for m in methods if methods.count(m) > 1})
    if twice:
        raise ValueError(f"methods: {', '.join(twice)} given more than once (each is scored "
                         "once)")
    return methods


def view_keys(seed: int) -> tuple[jax.Array, dict]:
    """The evaluation's keys from one seed: (the test TFs' key, the view's named keys);
    the split the pipeline has always used, so that results reproduce."""
    k_tfs, k_init, k_probe = jax.random.split(jax.random.key(seed), 3)
    return k_tfs, {"init": k_init, "probe": k_probe}
