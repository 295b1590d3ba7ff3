"""How one view is clustered: the settings every ray classifier reads, composed of the
k-means (:class:`~pixorjax.cluster.clustering.KMeansSettings`), Algorithm 1's rendering of
the members (:class:`~pixorjax.cluster.algorithm1.MemberSettings`) and the per-view
features (:class:`FeatureSettings`), each validated once where it is defined.

:meth:`ClusterSettings.of` builds one from the flat names the command line and the
reports use (``kmeans``, ``kmeans_iter``, ``alpha_bins``, ...), and
:meth:`ClusterSettings.record` gives them back, so that a report's ``config`` keeps one
flat schema.
"""

from __future__ import annotations

import dataclasses

from pixorjax.cluster.algorithm1 import MemberSettings
from pixorjax.cluster.clustering import KMeansSettings
from pixorjax.core import limits
from pixorjax.core.camera import Camera
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.samples import ALIGNS
from pixorjax.train.patterns import PatternConfig

_PATTERNS = PatternConfig()


@dataclasses.dataclass(frozen=True)
class FeatureSettings:
    """The per-view features of the non-learned and view-independent methods.

    Attributes:
      probe_tfs: K, random TFs of the probe-TF features (their Eq. 2 contributions).
      hist_bins: depth bins of the histogram features.
      fit_views, fit_size: "pixornet_views" (the paper's view-independent mode) fits its
        centroids on the ray patterns of this many views over the sphere at this image
        side, each pattern weighted by its ray count; the defaults are the views the
        training collects its patterns from (:class:`~pixorjax.train.patterns.PatternConfig`).
        Their patterns must fit in memory (:meth:`check_fit_views`: an evaluation checks
        at least one sample per ray, the method the scene's samples per ray, before any
        work).
    """

    probe_tfs: int = 8
    hist_bins: int = 8
    fit_views: int = _PATTERNS.views
    fit_size: int = _PATTERNS.size

    def __post_init__(self):
        for name in ("probe_tfs", "hist_bins", "fit_views", "fit_size"):
            limits.check_int(getattr(self, name), name, 1, limits.INT32_MAX)
        limits.image_rays(self.fit_size, self.fit_size, "fit_size")

    def check_fit_views(self, samples: int, *, least: bool = False) -> None:
        """Refuse (ValueError naming ``fit_views``) a view-independent fit whose ray
        patterns, ``samples`` per ray, cannot fit in memory (``limits.check_views``)."""
        limits.check_views(self.fit_views, self.fit_size ** 2, samples, "fit_views",
                           least=least)


_PARTS = {"kmeans": (KMeansSettings, {"kmeans": "method", "kmeans_iter": "max_iter",
                                      "kmeans_seed_batch": "seed_batch",
                                      "candidates": "candidates"}),
          "members": (MemberSettings, {f.name: f.name
                                       for f in dataclasses.fields(MemberSettings)}),
          "features": (FeatureSettings, {f.name: f.name
                                         for f in dataclasses.fields(FeatureSettings)})}


@dataclasses.dataclass(frozen=True)
class ClusterSettings:
    """How one view is clustered and re-rendered at a ray budget.

    Attributes:
      ratio: rays ray-cast per re-render / foreground rays (paper 8.5%).
      size: image side in pixels.
      view: (azimuth, elevation) of the orbit camera, in degrees.
      distance: camera distance.
      step: sample spacing in voxel units (must match a model's).
      align: a model's pattern alignment ("first" or "entry").
      seed: fixes the k-means, the probe TFs and SLIC's initial TF.
      alpha_max: upper bound of the random TFs' opacities (SLIC's initial TF, and the TFs
        an evaluation scores).
      kmeans: which k-means and how (default scikit-learn's ``MiniBatchKMeans``).
      members: Algorithm 1's rendering of the members (default the paper's).
      features: the per-view features of the baselines.
    """

    ratio: float = 0.085
    size: int = 256
    view: tuple[float, float] = (30.0, 20.0)
    distance: float = 3.5
    step: float = 1.0
    align: str = "first"
    seed: int = 0
    alpha_max: float = 1.0
    kmeans: KMeansSettings = KMeansSettings("minibatch")
    members: MemberSettings = MemberSettings()
    features: FeatureSettings = FeatureSettings()

    def __post_init__(self):
        if not 0 < self.ratio <= 1:
            raise ValueError(f"ratio must be in (0, 1], got {self.ratio}")
        if not isinstance(self.size, int) or self.size < 1:
            raise ValueError(f"size must be an integer >= 1, got {self.size!r}")
        if self.align not in ALIGNS:
            raise ValueError(f"align must be one of {ALIGNS}, got {self.align!r}")
        if not 0 < self.alpha_max <= 1:
            raise ValueError(f"alpha_max must be in (0, 1], got {self.alpha_max}")
        for name, (kind, _) in _PARTS.items():
            if not isinstance(getattr(self, name), kind):
                raise ValueError(f"{name} must be a {kind.__name__}, got "
                                 f"{type(getattr(self, name)).__name__}")
        object.__setattr__(self, "view", tuple(float(x) for x in self.view))
        limits.image_rays(self.size, self.size, "size")

    @classmethod
    def of(cls, **flat) -> ClusterSettings:
        """Settings from flat names: this class's fields, and those of its parts by their
        report names (``kmeans`` the method, ``kmeans_iter``, ``kmeans_seed_batch``,
        ``candidates``, ``alpha_bins``, ``rgb_*``, ``probe_tfs``, ``hist_bins``,
        ``fit_views``, ``fit_size``), or a whole part (``kmeans=KMeansSettings(...)``);
        ValueError naming an unknown one."""
        return cls().updated(**flat)

    def updated(self, **flat) -> ClusterSettings:
        """These settings with some changed, by the flat names of :meth:`of`."""
        own = {f.name for f in dataclasses.fields(self)} - set(_PARTS)
        args = {k: flat.pop(k) for k in list(flat) if k in own}
        for part, (kind, _) in _PARTS.items():  # a whole part given as such
            if isinstance(flat.get(part), kind):
                args[part] = flat.pop(part)
        for part, (_, names) in _PARTS.items():
            given = {names[k]: flat.pop(k) for k in list(flat) if k in names}
            if given:
                args[part] = dataclasses.replace(getattr(self, part), **given)
        if flat:
            raise ValueError(f"unknown settings {sorted(flat)}")
        return dataclasses.replace(self, **args)

    def record(self) -> dict:
        """The flat names and values of :meth:`of` (JSON-ready: a report's ``config``)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
               if f.name not in _PARTS}
        out["view"] = list(self.view)
        for part, (_, names) in _PARTS.items():
            out.update({flat: getattr(getattr(self, part), name)
                        for flat, name in names.items()})
        return out

    @classmethod
    def interactive(cls, **overrides) -> ClusterSettings:
        """The settings of the interactive loop (:class:`~pixorjax.apps.viewer.Viewer`):
        the JAX k-means of :data:`pixorjax.cluster.clustering.INTERACTIVE` (Lloyd
        iterations, seeding rounds and candidate centres from
        ``experiments/kmeans_iters.py``: within 0.3 dB of scikit-learn's ``KMeans`` at a
        fraction of its time) and the main rendering settings (value-binned Eq. 4, 4
        interpolating representatives with the ridge correction); ``overrides`` are
        flat names as :meth:`of` takes them."""
        k = KMeansSettings.named("interactive")
        return cls.of(**{"kmeans": k.method, "kmeans_iter": k.max_iter,
                         "kmeans_seed_batch": k.seed_batch, "candidates": k.candidates,
                         "alpha_bins": 8, "rgb_neighbours": 4, "rgb_regression": True,
                         **overrides})

    def camera(self) -> Camera:
        """The orbit camera of the view (``view``, ``distance``, size x size)."""
        return Camera.orbit(self.view[0], self.view[1], self.distance,
                            size=(self.size, self.size))

    def render_config(self) -> RenderConfig:
        """The exact renderer's settings of the view (its step)."""
        return RenderConfig(step=self.step)
