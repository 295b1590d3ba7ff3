"""The registered ray classifiers and baselines (each an entry, not a branch).

PixOrNet (the paper's Algorithm 1, per view and view-independent), the feature baselines
(depth histograms, probe-TF contributions and their stronger variants), the image-space
baselines (SLIC, the low-resolution render), the network as the renderer (OpNet) and
the oracle ceiling. The learned metric embedding registers itself in
:mod:`pixorjax.methods.learned`.
"""

from __future__ import annotations

import hashlib

import numpy as np

from pixorjax.cluster import clustering as cluster
from pixorjax.core import limits
from pixorjax.core.tf import refine_palette
from pixorjax.core.tf_families import random_tf
from pixorjax.methods import baselines
from pixorjax.methods.base import Classifier, Method, Prepared, View, register
from pixorjax.renderer.exact import cached_fn, make_render_fn
from pixorjax.renderer.network import make_network_render_fn, refine_factor
from pixorjax.renderer.samples import make_recomposite_fn
from pixorjax.train.patterns import PatternConfig, collect_patterns, trim


def _model_palette(view: View):
    """The PixOrNet model's palette: the TF's groups, or their refinement."""
    model = view.model("pixornet")
    return refine_palette(view.palette, refine_factor(model, view.palette.num_groups))


class PixOrNet(Classifier):
    """Algorithm 1: k-means on this view's PixOrNet latents (paper Sec. 3.5.1)."""

    name, needs, time_alpha = "pixornet", ("pixornet",), True

    def features(self, view):
        model = view.model("pixornet")
        return cluster.make_encode_fn(model)(view.fg, _model_palette(view).edges)


class PixOrNetViews(Classifier):
    """The view-independent mode: centroids fitted once on the count-weighted patterns of
    ``settings.features.fit_views`` views over the sphere, this view's rays assigned to the nearest
    one (centroids no ray of the view picks cost nothing)."""

    name, needs = "pixornet_views", ("pixornet",)

    def clustering(self, view, k):
        latents = PIXORNET.view_features(view)
        fit = view.once("pixornet_views_fit_features", lambda: self._fit_data(view))
        centers = view.once(f"pixornet_views_fit_k{k}", lambda: view.kmeans(
            "pixornet_views fit", fit[0], min(k, fit[0].shape[0]), weights=fit[1]).centers)
        return cluster.clustering_from_centers(latents, centers)

    def ray_features(self, view):
        return PIXORNET.view_features(view)

    def check(self, volume, palette, settings):
        """The fit's ray patterns must fit in memory at the scene's samples per ray."""
        settings.features.check_fit_views(volume.max_samples(settings.step))

    def _fit_data(self, view):
        s = view.settings
        self.check(view.volume, view.palette, s)  # before any view is sampled
        pcfg = PatternConfig(views=s.features.fit_views, size=s.features.fit_size,
                             distance=s.distance, step=s.step, align=s.align)
        pats, counts = collect_patterns(view.volume, _model_palette(view), pcfg,
                                        return_counts=True)
        view.say(f"  view-independent fit: {pats.shape[0]} patterns of {int(counts.sum())} "
                 f"rays from {s.features.fit_views} views")
        return cluster.make_pattern_encode_fn(view.model("pixornet"))(trim(pats)), counts


class Histogram(Classifier):
    """k-means on each ray's group counts in ``settings.features.hist_bins`` depth bins."""

    name = "histogram"

    def check(self, volume, palette, settings):
        rays, m = settings.size ** 2, palette.num_groups  # float32 [F, m x bins], F <= rays
        limits.check_count(settings.features.hist_bins, "hist_bins", rays * m * 4,
                           f"depth bins of {m} group counts on {rays} rays")

    def features(self, view):
        return baselines.histogram_features(view.fg, view.palette.edges,
                                            view.settings.features.hist_bins)


class Probe(Classifier):
    """k-means on each ray's exact Eq. 2 contributions and transmittance under fixed
    random probe TFs (``settings.features.probe_tfs`` of them unless ``tfs`` is given), optionally
    reduced by PCA to ``pca`` dimensions (scikit-learn)."""

    def __init__(self, name: str, tfs: int | None = None, pca: int | None = None):
        self.name, self.tfs, self.pca = name, tfs, pca

    def check(self, volume, palette, settings):
        rays, m = settings.size ** 2, palette.num_groups  # float32 [F, K x (m + 1)]
        limits.check_count(self.tfs or settings.features.probe_tfs, "probe_tfs",
                           limits.TF_BYTES + rays * (m + 1) * 4,
                           f"probe TFs and their {m + 1} contributions on {rays} rays")

    def features(self, view):
        s = view.settings
        count = self.tfs or s.features.probe_tfs
        tfs = view.once(f"probe_tfs_{count}", lambda: baselines.probe_tfs(
            view.keys["probe"], view.palette, count, alpha_max=s.alpha_max), timed=False)
        feats = baselines.probe_features(view.fg, tfs, view.render_config)
        return baselines.pca_reduce(feats, self.pca, seed=s.seed) if self.pca else feats


class ProbeHistogram(Classifier):
    """``probe`` and ``histogram`` features side by side, each block scaled to unit total
    variance so that neither dominates the k-means distance."""

    name = "probe_histogram"

    def check(self, volume, palette, settings):
        PROBE.check(volume, palette, settings)
        HISTOGRAM.check(volume, palette, settings)

    def features(self, view):
        blocks = [PROBE.view_features(view), HISTOGRAM.view_features(view)]
        return np.concatenate([baselines.unit_variance(b) for b in blocks], axis=1)


class Slic(Classifier):
    """Masked SLIC superpixels of the image under an initial TF (scikit-image): ``tf``,
    else a random TF from the view's ``"init"`` key (the user's first TF)."""

    name = "slic"

    def __init__(self, tf=None):
        self.tf = tf

    def features(self, view):
        tf = self.tf if self.tf is not None else random_tf(
            view.keys["init"], view.palette, alpha_max=view.settings.alpha_max)
        image = cached_fn(make_render_fn, view.render_config)(view.volume, view.camera, tf,
                                                              view.occ(tf.edges))
        return np.asarray(image)[..., :3]

    def clustering(self, view, k):
        """The superpixels of :func:`pixorjax.methods.baselines.slic_clustering` at budget k (its
        search, then splits of the largest up to k); how many came from each is kept for
        :meth:`clustering_info` and said in the log."""
        info = {}
        c = baselines.slic_clustering(self.view_features(view), view.fg, k, info=info)
        view.once(f"slic_info_k{k}", lambda: info, timed=False)
        view.say(f"    slic: {info['slic_superpixels']} superpixels from {len(info['counts'])} "
                 f"SLIC runs, {info['split']} more by splitting the largest: {k} clusters")
        return c

    def clustering_info(self, view, k):
        """``slic_superpixels``, ``split``, ``requests`` and ``counts`` of the clustering at
        budget k (:func:`pixorjax.methods.baselines.slic_clustering`)."""
        return view.once(f"slic_info_k{k}", dict, timed=False)

    def ray_features(self, view):
        """Image space: the ray's pixel (row, column), so members interpolate the
        superpixel representatives around them."""
        index = np.asarray(view.fg.index)
        return np.stack([index // view.width, index % view.width], axis=1).astype(np.float32)


class LowRes(Method):
    """An exact render with (at most) the same number of rays on a coarser grid,
    upsampled bicubically."""

    name = "lowres"

    def prepare(self, view, k):
        lw, lh = baselines.lowres_size(view.width, view.height, k)
        low = view.camera.replace(width=lw, height=lh)
        exact = cached_fn(make_render_fn, view.render_config)
        h, w = view.height, view.width

        def image(tf):
            return baselines.upsample(exact(view.volume, low, tf, view.occ(tf.edges)), h, w)

        return Prepared(image=image, rays_cast=lw * lh,
                        calls=lambda tf: {self.name: (image, (tf,))})


def _tf_key(tf) -> str:
    """A digest of a TF's arrays (its identity as a cache key)."""
    h = hashlib.sha1()
    for x in (tf.edges, tf.colors, tf.alpha_range, tf.control):
        h.update(np.asarray(x, np.float32).tobytes())
    return h.hexdigest()


class OpNet(Method):
    """Every foreground ray through PixOrNet+OpNet (the network as the renderer)."""

    name, needs, every_ray = "opnet", ("pixornet",), True

    def prepare(self, view, k):
        net = view.once("opnet_fn", lambda: make_network_render_fn(
            view.model("pixornet"), step=view.render_config.step), timed=False)
        images = view.once("opnet_images", dict, timed=False)  # per TF: budget-free
        h, w = view.height, view.width

        def image(tf):
            key = _tf_key(tf)
            if key not in images:
                images[key] = np.asarray(net(view.fg, tf)).reshape(h, w, 4)
            return images[key]

        return Prepared(image=image, rays_cast=view.num_fg,
                        calls=lambda tf: {self.name: (net, (view.fg, tf))})


class Oracle(Method):
    """The ceiling of any ray feature at this budget: k-means on each test TF's own exact
    per-ray RGBA (known only after rendering, so no method), then Algorithm 1 as usual
    (representative's RGB shared, Eq. 4 alpha per ray)."""

    name, reference, per_tf_cost = "oracle", True, True

    def prepare(self, view, k):
        recomposite = cached_fn(make_recomposite_fn, view.render_config)
        render, _, _ = view.cluster_fns()
        index, h, w = np.asarray(view.fg.index), view.height, view.width

        def image(tf):
            rgba = np.asarray(recomposite(view.fg, tf))[index]
            c = view.kmeans(self.name, rgba, k)
            return np.asarray(render(view.pack(c), tf)).reshape(h, w, 4)

        return Prepared(image=image, rays_cast=k)


class ExactRGB(Method):
    """Every ray's exact RGB with Algorithm 1's alpha (Eq. 4 at the view's settings): no
    method, the cap that the alpha approximation alone puts on any clustering."""

    name, reference = "exact_rgb", True

    def prepare(self, view, k):
        recomposite = cached_fn(make_recomposite_fn, view.render_config)
        _, _, alpha = view.cluster_fns()
        cv = view.once(view.pack_key("exact_rgb", 1), lambda: view.pack(cluster.Clustering(
            labels=np.zeros(view.num_fg, np.int32), representative=np.zeros(1, np.int32),
            centers=np.zeros((1, 1), np.float32))), timed=False)
        index, h, w = np.asarray(view.fg.index), view.height, view.width

        def image(tf):
            rgba = np.array(recomposite(view.fg, tf))  # a writable copy
            rgba[index, 3] = np.asarray(alpha(cv, tf))
            return rgba.reshape(h, w, 4)

        return Prepared(image=image, rays_cast=view.num_fg)


PIXORNET = register(PixOrNet())
register(PixOrNetViews())
SLIC = register(Slic())
register(LowRes())
HISTOGRAM = register(Histogram())
PROBE = register(Probe("probe"))
register(OpNet())
for _k in (16, 32, 64):  # the stronger non-learned bars: more probes, PCA to the latent's 64
    register(Probe(f"probe{_k}", tfs=_k, pca=64))
register(ProbeHistogram())
register(Oracle())
register(ExactRGB())
