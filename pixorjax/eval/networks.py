"""Evaluating a trained PixOrNet+OpNet (paper Sec. 5.1): the contribution errors of
Table 2 and the network as a renderer against exact DVR (Table 3).

Pipeline layer: it calls the models, the data and the jitted renderer below it.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from pixorjax.core.camera import Camera
from pixorjax.core.image import psnr, ssim
from pixorjax.core.tf import Palette
from pixorjax.core.tf_families import random_tf
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.exact import cached_fn, make_render_fn
from pixorjax.renderer.network import make_network_render_fn
from pixorjax.renderer.samples import view_foreground
from pixorjax.renderer.skipping import SpaceGrids
from pixorjax.train import patterns as data


def contribution_errors(model, pool, key: jax.Array, num_cases: int, *, split: str = "test",
                        batch: int = 2048) -> dict:
    """Absolute errors of the predicted group contributions on a split (paper Table 2).

    Args:
      model: a trained PixOrOpNet.
      pool: int8, the ray patterns it was trained on, [P, n].
      key: the data key of training (:func:`pixorjax.train.pixornet.data_key`), which fixes the
        cases of every split.
      num_cases: the training run's ``num_cases`` (fixes the split).

    Returns:
      dict: ``mean``, ``variance`` and ``sd`` of |error| over every group contribution of
      every case; ``sd_ranges`` (mean -/+ k sd for k = 1, 2, 3, the paper's columns) with
      the fraction of errors inside each; the 68.3/95.4/99.7 % quantiles of |error|;
      the same mean/quantiles for the 1 - alpha_acc output; ``cases``.
    """
    pool = data.trim(pool)
    m = model.cfg.groups
    fn = data.make_batch_fn(m)
    net = jax.jit(lambda p, a: model(p, a))
    ids, pool_j, errs = data.split_ids(num_cases, split), jnp.asarray(pool), []
    for s in range(0, ids.size, batch):
        p, a, t, _ = fn(key, jnp.asarray(ids[s:s + batch]), pool_j)
        errs.append(np.abs(np.asarray(net(p, a), np.float64) - np.asarray(t, np.float64)))
    e = np.concatenate(errs)
    contrib, trans = e[:, :m].ravel(), e[:, m]
    mean, sd = float(contrib.mean()), float(contrib.std())
    q = (0.683, 0.954, 0.997)
    return {
        "cases": int(e.shape[0]),
        "mean": mean,
        "variance": sd ** 2,
        "sd": sd,
        "sd_ranges": {f"{k}sd": [mean - k * sd, mean + k * sd] for k in (1, 2, 3)},
        "fraction_within_sd_range": {f"{k}sd": float(np.mean(contrib <= mean + k * sd))
                                     for k in (1, 2, 3)},
        "quantiles": {str(x): float(np.quantile(contrib, x)) for x in q},
        "max": float(contrib.max()),
        "transmittance_mean": float(trans.mean()),
        "transmittance_quantiles": {str(x): float(np.quantile(trans, x)) for x in q},
    }


@dataclasses.dataclass(frozen=True)
class QualityConfig:
    """Which images the network renderer is scored on (Table 3).

    Attributes:
      views: camera positions (azimuth, elevation) in degrees; the defaults sit between
        the training views' Fibonacci lattice points rather than on them.
      size: image side in pixels.
      distance: camera distance.
      tfs: random TFs per view (``random_tf`` with ``alpha_max``).
      seed: fixes the TFs.
      alpha_max: upper bound of the random TFs' opacities.
    """

    views: tuple[tuple[float, float], ...] = ((17.0, 23.0), (143.0, -31.0))
    size: int = 256
    distance: float = 3.5
    tfs: int = 20
    seed: int = 1234
    alpha_max: float = 1.0


def network_quality(model, volume, palette: Palette, cfg: QualityConfig = QualityConfig(), *,
                    step: float = 1.0, align: str = "first", progress=None) -> dict:
    """PSNR and SSIM (scikit-image) of the network renderer against exact DVR.

    The images are compared as premultiplied RGBA (4 channels, so the predicted
    1 - alpha_acc counts as well as the colours). Returns per-image scores and their
    median and minimum.
    """
    rcfg = RenderConfig(step=step)
    exact = cached_fn(make_render_fn, rcfg)
    grids = SpaceGrids(rcfg)  # the volume's empty-space grids, for every view
    net = make_network_render_fn(model, step=step)
    keys = jax.random.split(jax.random.key(cfg.seed), cfg.tfs)
    tfs = [random_tf(k, palette, alpha_max=cfg.alpha_max) for k in keys]
    scores = []
    total = len(cfg.views) * len(tfs)
    for az, el in cfg.views:
        cam = Camera.orbit(az, el, cfg.distance, size=(cfg.size, cfg.size))
        _, fg = view_foreground(volume, cam, palette.edges, rcfg, align=align,
                                occ=grids(volume, palette.edges[0]))
        for i, tf in enumerate(tfs):
            ref = np.asarray(exact(volume, cam, tf, grids(volume, tf.edges[0])))
            img = np.asarray(net(fg, tf)).reshape(cam.height, cam.width, 4)
            scores.append({"view": [az, el], "tf": i, "psnr": psnr(ref, img),
                           "ssim": ssim(ref, img)})
            if progress is not None:
                progress(len(scores), total)
    p = np.array([s["psnr"] for s in scores])
    s = np.array([s["ssim"] for s in scores])
    return {"psnr_median": float(np.median(p)), "psnr_min": float(p.min()),
            "ssim_median": float(np.median(s)), "ssim_min": float(s.min()),
            "images": scores, "config": dataclasses.asdict(cfg)}


def plateau(values, scores, tol_db: float = 0.5) -> dict:
    """Where a sweep's quality plateaus: the smallest of ``values`` whose score is at
    most ``tol_db`` below the best score (the rule of the Fig. 5 and model-size sweeps,
    with scores the median PSNR in dB and values the test cases, unique patterns or
    parameter counts). NaN scores are left out.

    Returns:
      dict with ``value`` and ``score`` (the plateau point), ``best_value`` and
      ``best_score`` (the best score, at its smallest value) and ``tol_db``.
    """
    v = np.asarray(values, np.float64)
    s = np.asarray(scores, np.float64)
    if v.shape != s.shape or v.ndim != 1:
        raise ValueError(f"values and scores must be 1-D and of one length, got {v.shape} "
                         f"and {s.shape}")
    if not tol_db >= 0:
        raise ValueError(f"tol_db must be >= 0, got {tol_db}")
    ok = ~np.isnan(s)
    if not ok.any():
        raise ValueError("no score to find a plateau in")
    idx = np.flatnonzero(ok)
    best = float(s[idx].max())
    at_best = idx[s[idx] == best]
    near = idx[s[idx] >= best - tol_db]
    i = near[np.argmin(v[near])]
    b = at_best[np.argmin(v[at_best])]
    given = np.asarray(values)  # the values as given (ints stay ints)
    return {"value": given[i].item(), "score": float(s[i]), "best_value": given[b].item(),
            "best_score": best, "tol_db": float(tol_db)}
