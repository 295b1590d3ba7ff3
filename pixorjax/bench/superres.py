"""Super-resolution from partial images, measured (paper Sec. 5.5, Fig. 6-7):
:func:`evaluate_superres` times the partial images (a) and (b), the network and the
bicubic upsampling, and scores them against the full-resolution exact DVR;
:func:`plot_latency` and :func:`plot_comparison` draw Fig. 6 and Fig. 7.

Pipelines layer: the experiment script only orchestrates.
"""

from __future__ import annotations

import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from pixorjax.cluster.algorithm1 import ClusterRenderConfig
from pixorjax.cluster.partial import cached_cluster_fn, partial_cluster_view
from pixorjax.core.camera import Camera
from pixorjax.core.tf import Palette
from pixorjax.core.tf_families import random_tf
from pixorjax.nets.sr import make_sr_fn, upsample
from pixorjax.renderer.exact import (
    RenderConfig,
    cached_fn,
    make_recomposite_fn,
    make_render_fn,
    make_sample_fn,
)
from pixorjax.renderer.partial import (
    cached_partial_exact_fn,
    check_scale,
    pattern_foreground,
    view_aux,
)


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


def spectrum_report(volume, palette: Palette, views, *, scales=(2, 4), tfs_per_view: int = 2,
                    size: int = 256, distance: float = 3.5, step: float = 1.0, seed: int = 0,
                    log=None) -> dict:
    """Why super-resolution can or cannot pay on a scene's images, without any network:
    for each view ((azimuth, elevation) in degrees, [V, 2]) and ``tfs_per_view`` random TFs
    (keys as :func:`evaluate_superres`'s), the full-res exact image's :func:`spectrum` at
    each scale beside the PSNR of bicubic from its pattern pixels.

    Returns:
      dict with ``pairs`` (view, tf, per scale: bicubic PSNR and the spectrum) and
      ``summary`` (per scale, medians over the pairs).
    """
    from pixorjax.core.image import psnr
    from pixorjax.renderer.partial import lowres_image

    say = log or (lambda s: None)
    render = cached_fn(make_render_fn, RenderConfig(step=step))
    pairs = []
    for az, el, tfs in held_out_tfs(views, tfs_per_view, palette, seed):
        cam = Camera.orbit(az, el, distance, size=(size, size))
        for t, tf in enumerate(tfs):
            ref = np.asarray(render(volume, cam, tf))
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
    return {"pairs": pairs, "summary": summary,
            "config": {"scales": list(scales), "tfs_per_view": tfs_per_view, "size": size,
                       "distance": distance, "step": step, "seed": seed}}


def evaluate_superres(model, volume, palette: Palette, sr_models: dict, views, *,
                      tfs_per_view: int = 2, size: int = 256, distance: float = 3.5,
                      step: float = 1.0, align: str = "first", ratio: float = 0.085,
                      kmeans: str = "minibatch", seed: int = 0, repeats: int = 3,
                      features=None, method: str = "pixornet", alpha_max: float = 1.0,
                      log=None) -> dict:
    """Latency and quality of super-resolution from inputs (a) and (b) (paper Sec. 5.5).

    For each view, the clustering is fitted once (setup, reported apart); then for each
    of ``tfs_per_view`` random TFs and each scale of ``sr_models``: the median time,
    round-robin in ``repeats`` rounds (:func:`pixorjax.eval.timing.time_round_robin`), of the
    full-res exact DVR, of input (a) by DVR of the pattern's rays and by recompositing
    their cached samples, of input (b), of the SR network and of the bicubic
    upsampling; and PSNR/SSIM against the full-res exact image of SR(a), SR(b),
    bicubic(a), bicubic(b) and, for a network that takes the full-res mask,
    bicubic(a) times that mask (``bicubic_masked_a``: what the mask gives unlearned).

    Args:
      model: a trained PixOrOpNet of ``volume`` (None with ``features``).
      volume, palette: the scene and its colour groups.
      sr_models: {scale: trained SRNet}.
      views: float, (azimuth, elevation) in degrees, [V, 2].
      features: optional baseline features for the clustering (see
        :func:`pixorjax.apps.clustered.cluster_view_for`).
      method: the ray classifier of input (b) without ``features`` (a registered name,
        ``pixorjax.methods.base.names()``; "probe" needs no model).
      alpha_max: the test TFs' opacities are drawn in [0, alpha_max].
      log: optional ``log(str)``.

    Returns:
      dict with ``pairs`` (one per view and TF: view, per-scale timings ``time_s`` and
      ``scores``, rays cast), ``summary`` (per scale, medians), ``setup_s`` (per view)
      and ``images`` (numpy arrays of the first pair, per scale, for Fig. 7; not JSON).
    """
    from pixorjax.apps.clustered import ClusterSettings, cluster_view_for
    from pixorjax.eval.timing import time_round_robin

    say = log or (lambda s: None)
    from pixorjax import methods as classifiers

    if model is None and features is None and classifiers.get(method).needs:
        raise ValueError(f"the clustering of input (b) by {method!r} needs a trained model "
                         "(or baseline features, or a method that needs none); none was given")
    if not sr_models:
        raise ValueError("sr_models is empty: no super-resolution model to evaluate")
    scales = sorted(sr_models)
    for s in scales:
        check_scale(size, size, s)
    rcfg = RenderConfig(step=step)
    full_fn = cached_fn(make_render_fn, rcfg)
    exact_fns = {s: cached_partial_exact_fn(s, rcfg) for s in scales}
    recomposite = cached_fn(make_recomposite_fn, rcfg)
    cluster_fn = cached_cluster_fn(ClusterRenderConfig(render=rcfg))
    sr_fns = {s: make_sr_fn(sr_models[s]) for s in scales}

    up_fn = bicubic_fn
    pairs, setups, images = [], [], {}
    for az, el, tfs in held_out_tfs(views, tfs_per_view, palette, seed, alpha_max):
        settings = ClusterSettings(ratio=ratio, size=size, view=(az, el), distance=distance,
                                   step=step, align=align, kmeans=kmeans, seed=seed)
        cam = Camera.orbit(az, el, distance, size=(size, size))
        try:
            cv = cluster_view_for(model, volume, palette, settings, features=features,
                                  method=method)
        except ValueError as err:  # an empty view
            say(f"  view ({az:.1f}, {el:.1f}) skipped: {err}")
            continue
        setup = {"view": [float(az), float(el)], **cv.setup_s,
                 "foreground_rays": int(cv.index.size), "clusters": cv.num_clusters}
        per_scale = {}
        for s in scales:
            t0 = time.perf_counter()
            pv = partial_cluster_view(cv, s)
            setup[f"partial_view_x{s}"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            fgp = pattern_foreground(volume, cam, palette.edges, s, rcfg, align=align)
            setup[f"pattern_samples_x{s}"] = time.perf_counter() - t0
            per_scale[s] = (pv, fgp)
        aux = None
        if any(sr_models[s].cfg.aux for s in scales):  # TF-independent: once a view
            t0 = time.perf_counter()
            aux = view_aux(cached_fn(make_sample_fn, rcfg)(volume, cam, palette.edges),
                           palette.edges)
            setup["aux_maps"] = time.perf_counter() - t0
        setups.append(setup)
        for t, tf in enumerate(tfs):
            ref = np.asarray(full_fn(volume, cam, tf))
            pair = {"view": [az, el], "tf": t, "scales": {}}
            for s in scales:
                pv, fgp = per_scale[s]
                h, w = size // s, size // s
                a = exact_fns[s](volume, cam, tf)
                a_cached = recomposite(fgp, tf).reshape(h, w, 4)
                b = cluster_fn(pv, tf)
                extra = aux if sr_models[s].cfg.aux else None
                sr_a, sr_b = sr_fns[s](a, extra), sr_fns[s](b, extra)
                bic_a, bic_b = up_fn(a, s), up_fn(b, s)
                # round-robin with the full DVR, so that every ratio is of one moment
                times = time_round_robin({
                    "full_dvr": (full_fn, (volume, cam, tf)),
                    "partial_a_dvr": (exact_fns[s], (volume, cam, tf)),
                    "partial_a_cached": (recomposite, (fgp, tf)),
                    "partial_b_cluster": (cluster_fn, (pv, tf)),
                    "sr": (sr_fns[s], (a, extra)), "bicubic": (up_fn, (a, s))},
                    repeats=repeats)
                for k in ("partial_a_dvr", "partial_a_cached", "partial_b_cluster"):
                    times[f"total_{k.removeprefix('partial_')}"] = times[k] + times["sr"]
                scores = {"sr_a": sr_scores(ref, sr_a), "sr_b": sr_scores(ref, sr_b),
                          "bicubic_a": sr_scores(ref, bic_a), "bicubic_b": sr_scores(ref, bic_b),
                          "input_b_vs_a": sr_scores(np.asarray(a), np.asarray(b))}
                if extra is not None and "mask" in sr_models[s].cfg.aux:
                    # what the full-res mask alone gives, with nothing learned
                    scores["bicubic_masked_a"] = sr_scores(ref, np.asarray(bic_a) * aux["mask"])
                spec = spectrum(ref, s, bicubic_a=bic_a, sr_a=sr_a, sr_b=sr_b)
                # the same input (a), composited from cached samples: a check, not a score
                pair_check = float(np.max(np.abs(np.asarray(a) - np.asarray(a_cached))))
                rays = {"pattern": h * w, "pattern_foreground": int(pv.pixel.shape[0]),
                        "cast_a": h * w, "cast_a_cached": int(fgp.values.shape[0]),
                        "cast_b": pv.num_cast}
                pair["scales"][str(s)] = {"time_s": times, "scores": scores, "rays": rays,
                                          "spectrum": spec,
                                          "input_a_cached_max_abs_diff": pair_check}
                ms = {k: v * 1e3 for k, v in times.items()}
                say(f"  view ({az:6.1f}, {el:5.1f}) tf {t} x{s}: (a) "
                    f"{ms['partial_a_dvr']:7.2f} ms, (b) {ms['partial_b_cluster']:7.2f} ms "
                    f"({pv.num_cast} rays), SR {ms['sr']:7.2f} ms; PSNR SR(a) "
                    f"{scores['sr_a']['psnr']:.2f}, SR(b) {scores['sr_b']['psnr']:.2f}, "
                    f"bicubic(a) {scores['bicubic_a']['psnr']:.2f} dB")
                if not pairs:  # the first pair's images, for Fig. 7
                    images[str(s)] = {
                        "exact": ref, "input_a": np.asarray(a), "input_b": np.asarray(b),
                        "bicubic_a": np.asarray(bic_a), "sr_a": np.asarray(sr_a),
                        "sr_b": np.asarray(sr_b), "scores": scores}
            pairs.append(pair)
    return {"pairs": pairs, "summary": summarize(pairs), "setup_s": setups,
            "config": {"tfs_per_view": tfs_per_view, "size": size, "distance": distance,
                       "step": step, "align": align, "ratio": ratio, "kmeans": kmeans,
                       "seed": seed, "repeats": repeats, "scales": scales,
                       "alpha_max": alpha_max},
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


def plot_latency(summary: dict, path, title: str = "") -> Path:
    """Fig. 6: median latency per scale, stacked partial image + SR, next to full DVR."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pixorjax.io.safe_io import save_figure

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    bars = [("(a) ray-cast", "partial_a_dvr"), ("(a) cached", "partial_a_cached"),
            ("(b) cluster", "partial_b_cluster")]
    scales = list(summary)
    fig, ax = plt.subplots(figsize=(2.2 + 2.4 * len(scales), 3.6))
    width = 0.2
    for i, s in enumerate(scales):
        t = summary[s]["median_time_s"]
        ax.bar(i - 1.5 * width, t["full_dvr"] * 1e3, width, color="0.6",
               label="full-res DVR" if i == 0 else None)
        for j, (name, key) in enumerate(bars):
            x = i + (j - 0.5) * width
            ax.bar(x, t[key] * 1e3, width, color=f"C{j}", label=name if i == 0 else None)
            ax.bar(x, t["sr"] * 1e3, width, bottom=t[key] * 1e3, color=f"C{j}", alpha=0.4,
                   hatch="//", label="+ SR network" if i == 0 and j == 2 else None)
    ax.set_xticks(range(len(scales)), [f"x{s}" for s in scales])
    ax.set_ylabel("median latency (ms)")
    ax.set_title(title or "partial image + super-resolution")
    ax.legend(fontsize=7)
    fig.tight_layout()
    out = save_figure(fig, path)
    plt.close("all")
    return out


def plot_comparison(images: dict, path, title: str = "") -> Path:
    """Fig. 7: per scale, exact | input (a) | bicubic(a) | SR(a) | input (b) | SR(b)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pixorjax.core.image import over_background
    from pixorjax.io.safe_io import save_figure

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cols = [("exact", "exact DVR", None), ("input_a", "input (a)", None),
            ("bicubic_a", "bicubic (a)", "bicubic_a"), ("sr_a", "SR (a)", "sr_a"),
            ("input_b", "input (b)", "input_b_vs_a"), ("sr_b", "SR (b)", "sr_b")]
    scales = list(images)
    fig, axes = plt.subplots(len(scales), len(cols), figsize=(2.0 * len(cols),
                                                               2.5 * len(scales)),
                             squeeze=False)
    for r, s in enumerate(scales):
        im = images[s]
        for c, (key, name, score) in enumerate(cols):
            ax = axes[r, c]
            ax.imshow(np.clip(over_background(im[key]), 0, 1), interpolation="nearest")
            label = f"{name} x{s}" if key != "exact" else name
            if score is not None:
                sc = im["scores"][score]
                label += f"\n{sc['psnr']:.2f} dB" + (" vs (a)" if key == "input_b" else "")
            ax.set_title(label, fontsize=7)
            ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    out = save_figure(fig, path)
    plt.close("all")
    return out
