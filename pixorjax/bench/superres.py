"""Super-resolution from partial images, measured (paper Sec. 5.5, Fig. 6-7):
:func:`evaluate_superres` times the partial images (a) and (b), the network and the
bicubic upsampling, and scores them against the full-resolution exact DVR;
:func:`plot_latency` and :func:`plot_comparison` draw Fig. 6 and Fig. 7.

Pipelines layer: the experiment script only orchestrates.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from pixorjax.cluster.algorithm1 import ClusterRenderConfig
from pixorjax.cluster.partial import cached_cluster_fn, partial_cluster_view
from pixorjax.core.camera import Camera
from pixorjax.core.tf import Palette
from pixorjax.core.tf_families import random_tf
from pixorjax.methods.settings import ClusterSettings
from pixorjax.nets.sr import make_sr_fn, upsample
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.exact import cached_fn, make_render_fn
from pixorjax.renderer.partial import (
    cached_partial_exact_fn,
    check_scale,
    pattern_foreground,
    view_aux,
)
from pixorjax.renderer.samples import make_recomposite_fn, make_sample_fn
from pixorjax.renderer.skipping import SpaceGrids


def sr_scores(ref, img) -> dict:
    from pixorjax.core.image import psnr, ssim

    return {"psnr": psnr(ref, img), "ssim": ssim(ref, img)}


def spectrum(ref, scale: int, **upsampled) -> dict:
    """What a 1-in-``scale`` subsampling of ``ref`` (float [H, W, 4]) leaves out:
    ``band_limited_psnr``, the PSNR of ``ref``'s best band-limited approximation (the
    bound of any linear shift-invariant upsampler; a network can only pass it by
    predicting the detail above the Nyquist frequency from the image's content), and for
    each ``upsampled`` image (name=array [H, W, 4]) ``<name>_error_above``, the fraction of
    its error's energy above that frequency (NaN for no error)."""
    from pixorjax.core.image import energy_above_nyquist, psnr_of_mse

    ref = np.asarray(ref, np.float64)
    out = {"band_limited_psnr": psnr_of_mse(energy_above_nyquist(ref, scale))}
    for name, img in upsampled.items():
        err = np.asarray(img, np.float64) - ref
        mse = float(np.mean(err * err))
        out[f"{name}_error_above"] = (energy_above_nyquist(err, scale) / mse if mse > 0
                                      else float("nan"))
    return out


def held_out_tfs(views, tfs_per_view: int, palette: Palette, seed: int = 0,
                 alpha_max: float = 1.0):
    """The evaluation pairs every super-resolution table shares: for each view
    ((azimuth, elevation) in degrees, [V, 2]) yields (azimuth, elevation, [its
    ``tfs_per_view`` random TFs]), TF ``t`` of view ``v`` drawn from key ``v *
    tfs_per_view + t`` of ``seed``."""
    keys = jax.random.split(jax.random.key(seed), len(views) * tfs_per_view)
    for v, (az, el) in enumerate(np.asarray(views, np.float64)):
        yield float(az), float(el), [
            random_tf(keys[v * tfs_per_view + t], palette, alpha_max=alpha_max)
            for t in range(tfs_per_view)]


def _bicubic(x, scale: int):
    return jnp.clip(upsample(jnp.asarray(x)[None], scale)[0], 0.0, 1.0)


bicubic_fn = jax.jit(_bicubic, static_argnums=1)


_OWN = ("tfs_per_view", "repeats", "method")


@dataclasses.dataclass(frozen=True)
class SREvalConfig:
    """The held-out evaluation of super-resolution (paper Sec. 5.5): the views' images,
    their random TFs, the clustering of input (b) and the timing.

    Attributes:
      cluster: ClusterSettings, the image side ``size``, camera ``distance``, sample
        ``step``, pattern ``align``, ray budget ``ratio``, ``kmeans``, ``seed`` (of the
        TFs, the k-means and the probe TFs) and ``alpha_max`` of the scored TFs'
        opacities; its ``view`` is each evaluated view's, so it stays at its default.
        The clustering's own random TFs (the probe TFs, SLIC's initial one) keep the
        default opacity bound, 1.
      tfs_per_view: int, random TFs per view (:func:`held_out_tfs`).
      repeats: int, round-robin rounds of each timing
        (:func:`pixorjax.eval.timing.time_round_robin`).
      method: str, the ray classifier of input (b) without baseline features (a
        registered name, ``pixorjax.methods.base.names()``; "probe" needs no model).
    """

    cluster: ClusterSettings = ClusterSettings()
    tfs_per_view: int = 2
    repeats: int = 3
    method: str = "pixornet"

    def __post_init__(self):
        from pixorjax import methods as classifiers

        if not isinstance(self.cluster, ClusterSettings):
            raise ValueError(f"cluster must be a ClusterSettings, got "
                             f"{type(self.cluster).__name__}")
        for name in ("tfs_per_view", "repeats"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if self.method not in classifiers.names():
            raise ValueError(f"method must be one of {classifiers.names()}, got {self.method!r}")

    @classmethod
    def of(cls, **flat) -> SREvalConfig:
        """A config from flat names: ``tfs_per_view``, ``repeats``, ``method``, a whole
        ``cluster``, or the flat names of :meth:`ClusterSettings.of` (``size``,
        ``kmeans``, ...); ValueError naming an unknown one."""
        return cls().updated(**flat)

    def updated(self, **flat) -> SREvalConfig:
        """This config with some settings changed, by the flat names of :meth:`of`."""
        own = {k: flat.pop(k) for k in _OWN + ("cluster",) if k in flat}
        cluster = own.pop("cluster", self.cluster)
        return dataclasses.replace(self, cluster=cluster.updated(**flat), **own)

    def record(self) -> dict:
        """The flat names and values of :meth:`of` (JSON-ready)."""
        return {**{k: getattr(self, k) for k in _OWN}, **self.cluster.record()}

    def refuse_unused(self, reads: tuple[str, ...], where: str) -> None:
        """ValueError naming every setting that ``where`` does not read (not in
        ``reads``: names of this class's and ClusterSettings' fields) and that differs
        from its default, so that no setting is ignored unseen."""
        base = SREvalConfig()
        mine = {**{k: getattr(self, k) for k in _OWN},
                **{f.name: getattr(self.cluster, f.name)
                   for f in dataclasses.fields(ClusterSettings)}}
        unused = [k for k, v in mine.items() if k not in reads
                  and v != (getattr(base, k) if k in _OWN else getattr(base.cluster, k))]
        if unused:
            raise ValueError(f"{where} does not read {', '.join(unused)}: leave "
                             f"{'it' if len(unused) == 1 else 'them'} at the default")

    def render_config(self) -> RenderConfig:
        """The exact renderer's settings of every view (its step)."""
        return self.cluster.render_config()

    def camera(self, az: float, el: float) -> Camera:
        """The orbit camera of view (``az``, ``el``) in degrees, at the config's distance
        and size."""
        return dataclasses.replace(self.cluster, view=(az, el)).camera()


SPECTRUM_READS = ("size", "distance", "step", "seed", "tfs_per_view")


def spectrum_report(volume, palette: Palette, views, cfg: SREvalConfig = SREvalConfig(), *,
                    scales=(2, 4), log=None) -> dict:
    """Why super-resolution can or cannot pay on a scene's images, without any network:
    for each view ((azimuth, elevation) in degrees, [V, 2]) and ``cfg.tfs_per_view``
    random TFs (keys as :func:`evaluate_superres`'s, opacities in [0, 1]), the full-res
    exact image's :func:`spectrum` at each scale beside the PSNR of bicubic from its
    pattern pixels (paper Sec. 5.5).

    ``cfg`` is read for :data:`SPECTRUM_READS` only; ValueError when another of its
    settings is not at its default.

    Returns:
      dict with ``pairs`` (view, tf, per scale: bicubic PSNR and the spectrum),
      ``summary`` (per scale, medians over the pairs) and ``config``.
    """
    from pixorjax.core.image import psnr
    from pixorjax.renderer.partial import lowres_image

    cfg.refuse_unused(SPECTRUM_READS, "spectrum_report")
    say = log or (lambda s: None)
    rcfg = cfg.render_config()
    render, grids = cached_fn(make_render_fn, rcfg), SpaceGrids(rcfg)
    pairs = []
    for az, el, tfs in held_out_tfs(views, cfg.tfs_per_view, palette, cfg.cluster.seed):
        cam = cfg.camera(az, el)
        for t, tf in enumerate(tfs):
            ref = np.asarray(render(volume, cam, tf, grids(volume, tf.edges[0])))
            pair = {"view": [float(az), float(el)], "tf": t, "scales": {}}
            for s in scales:
                bic = np.asarray(bicubic_fn(lowres_image(ref, s), s))
                pair["scales"][str(s)] = {"bicubic_psnr": psnr(ref, bic),
                                          **spectrum(ref, s, bicubic=bic)}
            pairs.append(pair)
            say(f"  view ({az:6.1f}, {el:5.1f}) tf {t}: " + ", ".join(
                f"x{s} bicubic {e['bicubic_psnr']:.2f} dB, band-limited "
                f"{e['band_limited_psnr']:.2f} dB" for s, e in pair["scales"].items()))
    summary = {}
    for s in map(str, scales):
        rows = [p["scales"][s] for p in pairs]
        summary[s] = {k: float(np.nanmedian([r[k] for r in rows])) for k in rows[0]}
        summary[s]["pairs"] = len(rows)
    c = cfg.cluster
    return {"pairs": pairs, "summary": summary,
            "config": {"scales": list(scales), "tfs_per_view": cfg.tfs_per_view,
                       "size": c.size, "distance": c.distance, "step": c.step,
                       "seed": c.seed}}


EVALUATION_READS = (*_OWN, *(f.name for f in dataclasses.fields(ClusterSettings)
                             if f.name != "view"))


@dataclasses.dataclass(frozen=True)
class _Run:
    """What every view and TF of one :func:`evaluate_superres` shares: the scene, the
    networks, the settings and the jitted calls."""

    model: object
    volume: object
    palette: Palette
    features: object
    sr_models: dict
    cfg: SREvalConfig
    say: object
    scales: list = dataclasses.field(init=False)
    calls: dict = dataclasses.field(init=False)

    def __post_init__(self):
        rcfg, scales = self.cfg.render_config(), sorted(self.sr_models)
        object.__setattr__(self, "scales", scales)
        object.__setattr__(self, "calls", {
            "rcfg": rcfg, "full": cached_fn(make_render_fn, rcfg),
            "grids": SpaceGrids(rcfg),  # the volume's empty-space grids, for every view
            "exact": {s: cached_partial_exact_fn(s, rcfg) for s in scales},
            "recomposite": cached_fn(make_recomposite_fn, rcfg),
            "cluster": cached_cluster_fn(ClusterRenderConfig(render=rcfg)),
            "sr": {s: make_sr_fn(self.sr_models[s]) for s in scales}})


@dataclasses.dataclass(frozen=True)
class _View:
    """One view's TF-independent state: its camera, per scale the partial cluster view
    of input (b) and the pattern's cached samples, the auxiliary maps (None when no
    network takes them) and the setup timings."""

    az: float
    el: float
    cam: Camera
    per_scale: dict
    aux: dict | None
    setup: dict


def _check_evaluation(model, sr_models: dict, cfg: SREvalConfig, features) -> None:
    from pixorjax import methods as classifiers

    cfg.refuse_unused(EVALUATION_READS, "evaluate_superres")
    if model is None and features is None and classifiers.get(cfg.method).needs:
        raise ValueError(f"the clustering of input (b) by {cfg.method!r} needs a trained model "
                         "(or baseline features, or a method that needs none); none was given")
    if not sr_models:
        raise ValueError("sr_models is empty: no super-resolution model to evaluate")
    for s in sorted(sr_models):
        check_scale(cfg.cluster.size, cfg.cluster.size, s)


def _setup_view(run: _Run, az: float, el: float) -> _View | None:
    """Cluster view (``az``, ``el``) once, cut its partial views and pattern samples per
    scale and draw its auxiliary maps, timing each; None for an empty view."""
    from pixorjax.apps.clustered import cluster_view_for

    c, vol, edges, grids = run.cfg.cluster, run.volume, run.palette.edges, run.calls["grids"]
    # the clustering's own random TFs at the default opacity bound (SREvalConfig)
    settings = dataclasses.replace(c, view=(az, el), alpha_max=ClusterSettings().alpha_max)
    cam = run.cfg.camera(az, el)
    try:
        cv = cluster_view_for(run.model, vol, run.palette, settings, features=run.features,
                              method=run.cfg.method, grids=grids)
    except ValueError as err:  # an empty view
        run.say(f"  view ({az:.1f}, {el:.1f}) skipped: {err}")
        return None
    setup = {"view": [float(az), float(el)], **cv.setup_s,
             "foreground_rays": int(cv.index.size), "clusters": cv.num_clusters}
    per_scale = {}
    for s in run.scales:
        t0 = time.perf_counter()
        pv = partial_cluster_view(cv, s)
        setup[f"partial_view_x{s}"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        fgp = pattern_foreground(vol, cam, edges, s, run.calls["rcfg"], align=c.align,
                                 occ=grids(vol, edges[0]))
        setup[f"pattern_samples_x{s}"] = time.perf_counter() - t0
        per_scale[s] = (pv, fgp)
    aux = None
    if any(run.sr_models[s].cfg.aux for s in run.scales):  # TF-independent: once a view
        t0 = time.perf_counter()
        aux = view_aux(cached_fn(make_sample_fn, run.calls["rcfg"])(
            vol, cam, edges, grids(vol, edges[0])), edges)
        setup["aux_maps"] = time.perf_counter() - t0
    return _View(az, el, cam, per_scale, aux, setup)


def _time_scale(run: _Run, view: _View, tf, occ, s: int, a, extra) -> dict:
    """Median seconds of every call of scale ``s``, round-robin with the full DVR (so
    that every ratio is of one moment), and the totals partial image + SR."""
    from pixorjax.eval.timing import time_round_robin

    k, vol, cam = run.calls, run.volume, view.cam
    pv, fgp = view.per_scale[s]
    times = time_round_robin({
        "full_dvr": (k["full"], (vol, cam, tf, occ)),
        "partial_a_dvr": (k["exact"][s], (vol, cam, tf)),
        "partial_a_cached": (k["recomposite"], (fgp, tf)),
        "partial_b_cluster": (k["cluster"], (pv, tf)),
        "sr": (k["sr"][s], (a, extra)), "bicubic": (bicubic_fn, (a, s))},
        repeats=run.cfg.repeats)
    for key in ("partial_a_dvr", "partial_a_cached", "partial_b_cluster"):
        times[f"total_{key.removeprefix('partial_')}"] = times[key] + times["sr"]
    return times


def _score_scale(run: _Run, view: _View, tf, occ, ref, s: int) -> tuple[dict, dict]:
    """Scale ``s`` of one view/TF pair: its entry (``time_s``, ``scores``, ``rays``,
    ``spectrum``, the cached input (a)'s check) and its images for Fig. 7."""
    k, (pv, fgp), size = run.calls, view.per_scale[s], run.cfg.cluster.size
    h, w = size // s, size // s
    a = k["exact"][s](run.volume, view.cam, tf)
    a_cached = k["recomposite"](fgp, tf).reshape(h, w, 4)
    b = k["cluster"](pv, tf)
    net_aux = run.sr_models[s].cfg.aux
    extra = view.aux if net_aux else None
    sr_a, sr_b = k["sr"][s](a, extra), k["sr"][s](b, extra)
    bic_a, bic_b = bicubic_fn(a, s), bicubic_fn(b, s)
    times = _time_scale(run, view, tf, occ, s, a, extra)
    scores = {"sr_a": sr_scores(ref, sr_a), "sr_b": sr_scores(ref, sr_b),
              "bicubic_a": sr_scores(ref, bic_a), "bicubic_b": sr_scores(ref, bic_b),
              "input_b_vs_a": sr_scores(np.asarray(a), np.asarray(b))}
    if extra is not None and "mask" in net_aux:
        # what the full-res mask alone gives, with nothing learned
        scores["bicubic_masked_a"] = sr_scores(ref, np.asarray(bic_a) * view.aux["mask"])
    rays = {"pattern": h * w, "pattern_foreground": int(pv.pixel.shape[0]),
            "cast_a": h * w, "cast_a_cached": int(fgp.values.shape[0]), "cast_b": pv.num_cast}
    entry = {"time_s": times, "scores": scores, "rays": rays,
             "spectrum": spectrum(ref, s, bicubic_a=bic_a, sr_a=sr_a, sr_b=sr_b),
             # the same input (a), composited from cached samples: a check, not a score
             "input_a_cached_max_abs_diff": float(np.max(np.abs(np.asarray(a)
                                                                - np.asarray(a_cached))))}
    images = {"exact": ref, "input_a": np.asarray(a), "input_b": np.asarray(b),
              "bicubic_a": np.asarray(bic_a), "sr_a": np.asarray(sr_a),
              "sr_b": np.asarray(sr_b), "scores": scores}
    return entry, images


def _score_pair(run: _Run, view: _View, t: int, tf) -> tuple[dict, dict]:
    """TF ``t`` of a view at every scale: the pair's entry and, per scale, its images."""
    occ = run.calls["grids"](run.volume, tf.edges[0])
    ref = np.asarray(run.calls["full"](run.volume, view.cam, tf, occ))
    pair, images = {"view": [view.az, view.el], "tf": t, "scales": {}}, {}
    for s in run.scales:
        entry, images[str(s)] = _score_scale(run, view, tf, occ, ref, s)
        pair["scales"][str(s)] = entry
        ms, sc = {k: v * 1e3 for k, v in entry["time_s"].items()}, entry["scores"]
        run.say(f"  view ({view.az:6.1f}, {view.el:5.1f}) tf {t} x{s}: (a) "
                f"{ms['partial_a_dvr']:7.2f} ms, (b) {ms['partial_b_cluster']:7.2f} ms "
                f"({entry['rays']['cast_b']} rays), SR {ms['sr']:7.2f} ms; PSNR SR(a) "
                f"{sc['sr_a']['psnr']:.2f}, SR(b) {sc['sr_b']['psnr']:.2f}, "
                f"bicubic(a) {sc['bicubic_a']['psnr']:.2f} dB")
    return pair, images


def evaluate_superres(model, volume, palette: Palette, sr_models: dict, views,
                      cfg: SREvalConfig = SREvalConfig(), *, features=None,
                      log=None) -> dict:
    """Latency and quality of super-resolution from inputs (a) and (b) (paper Sec. 5.5).

    For each view, the clustering is fitted once (setup, reported apart); then for each
    of ``cfg.tfs_per_view`` random TFs and each scale of ``sr_models``: the median time,
    round-robin in ``cfg.repeats`` rounds (:func:`pixorjax.eval.timing.time_round_robin`),
    of the full-res exact DVR, of input (a) by DVR of the pattern's rays and by
    recompositing their cached samples, of input (b), of the SR network and of the
    bicubic upsampling; and PSNR/SSIM against the full-res exact image of SR(a), SR(b),
    bicubic(a), bicubic(b) and, for a network that takes the full-res mask,
    bicubic(a) times that mask (``bicubic_masked_a``: what the mask gives unlearned).

    Args:
      model: a trained PixOrOpNet of ``volume`` (None with ``features`` or a method that
        needs none).
      volume, palette: the scene and its colour groups.
      sr_models: {scale: trained SRNet}.
      views: float, (azimuth, elevation) in degrees, [V, 2].
      cfg: the views' images, TFs, clustering and timing (its ``cluster.view`` at the
        default: the views are ``views``).
      features: optional baseline features for the clustering (see
        :func:`pixorjax.apps.clustered.cluster_view_for`).
      log: optional ``log(str)``.

    Returns:
      dict with ``pairs`` (one per view and TF: view, per-scale timings ``time_s`` and
      ``scores``, rays cast), ``summary`` (per scale, medians), ``setup_s`` (per view),
      ``config`` and ``images`` (numpy arrays of the first pair, per scale, for Fig. 7;
      not JSON).
    """
    _check_evaluation(model, sr_models, cfg, features)
    run = _Run(model, volume, palette, features, sr_models, cfg, log or (lambda s: None))
    c = cfg.cluster
    pairs, setups, images = [], [], {}
    for az, el, tfs in held_out_tfs(views, cfg.tfs_per_view, palette, c.seed, c.alpha_max):
        view = _setup_view(run, az, el)
        if view is None:
            continue
        setups.append(view.setup)
        for t, tf in enumerate(tfs):
            pair, imgs = _score_pair(run, view, t, tf)
            if not pairs:  # the first pair's images, for Fig. 7
                images = imgs
            pairs.append(pair)
    return {"pairs": pairs, "summary": summarize(pairs), "setup_s": setups,
            "config": {"tfs_per_view": cfg.tfs_per_view, "size": c.size,
                       "distance": c.distance, "step": c.step, "align": c.align,
                       "ratio": c.ratio, "kmeans": c.kmeans.method, "seed": c.seed,
                       "repeats": cfg.repeats, "scales": run.scales,
                       "alpha_max": c.alpha_max},
            "images": images}


def summarize(pairs) -> dict:
    """Per scale: median of every timing and score over the pairs (and the count), and
    ``median_ratio``: the medians of the pairs' total (b) and SR times over their full
    DVR's."""
    out = {}
    for s in sorted({s for p in pairs for s in p["scales"]}, key=int):
        rows = [p["scales"][s] for p in pairs if s in p["scales"]]
        t = {k: float(np.median([r["time_s"][k] for r in rows])) for k in rows[0]["time_s"]}
        if "full_dvr" not in t:  # reports before the round-robin: once a view
            t["full_dvr"] = float(np.median([p["full_dvr_s"] for p in pairs]))
        ratio = {f"{k}_over_full_dvr": float(np.median([r["time_s"][k] / r["time_s"]["full_dvr"]
                                                        for r in rows]))
                 for k in ("total_b_cluster", "sr") if "full_dvr" in rows[0]["time_s"]}
        sc = {m: {k: float(np.median([r["scores"][m][k] for r in rows]))
                  for k in ("psnr", "ssim")} for m in rows[0]["scores"]}
        rays = {k: float(np.median([r["rays"][k] for r in rows])) for k in rows[0]["rays"]}
        out[s] = {"pairs": len(rows), "median_time_s": t, "median_scores": sc,
                  "median_rays": rays, "median_ratio": ratio}
        if all("spectrum" in r for r in rows):  # (reports before the spectrum have none)
            out[s]["median_spectrum"] = {k: float(np.nanmedian([r["spectrum"][k] for r in rows]))
                                         for k in rows[0]["spectrum"]}
    return out
