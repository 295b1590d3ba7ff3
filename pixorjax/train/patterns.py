"""Training data for PixOrNet+OpNet: ray patterns from many views, and test cases.

A *ray pattern* is the colour-group id of every sample along a ray (paper Sec. 3.2), int8
[n] with 0 for "no sample" and as padding. A *test case* (Sec. 4.1) is a pattern drawn
from the pool plus alphas: each colour group draws a range [a, b] in [0, 1], and every
occurrence of the group gets an alpha drawn uniformly in [a, b]. Its targets are the
exact per-group alpha contributions (Eq. 2) and 1 - alpha_acc, computed with the
renderer's own maths (:func:`pixorjax.core.dvr.group_contributions`).

Test cases are addressed by an integer id and generated on the fly from
``fold_in(key, id)``, so millions of them never sit in memory and the same (key, id)
always gives the same case. Ids are split 4:1:1 into train / validation / test.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from pixorjax.core import dvr
from pixorjax.core.camera import Camera, sphere_views
from pixorjax.core.tf import Palette
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.exact import cached_fn
from pixorjax.renderer.samples import make_sample_fn
from pixorjax.renderer.skipping import SpaceGrids


@dataclasses.dataclass(frozen=True)
class PatternConfig:
    """How ray patterns are collected.

    Attributes:
      views: camera positions spread evenly over the sphere (Fibonacci lattice).
      size: image side in pixels for each view (one ray per pixel).
      distance: camera distance from the centre, world units.
      step: sample step in voxel units (fixes n with the scene).
      align: "first" shifts each pattern to start at its first sample of any group
        (leading no-sample samples carry nothing: alpha 0 under every TF), "entry" keeps
        samples indexed from the box entry as the paper does.
    """

    views: int = 24
    size: int = 128
    distance: float = 3.5
    step: float = 1.0
    align: str = "first"

    def __post_init__(self):
        if self.views < 1 or self.size < 1:
            raise ValueError(f"views and size must be >= 1, got {self.views}, {self.size}")
        if self.align not in ("first", "entry"):
            raise ValueError(f"align must be 'first' or 'entry', got {self.align!r}")


def align_first(pattern: np.ndarray) -> np.ndarray:
    """Shift each row so that it starts at its first non-zero id (zero-padded), [P, n]."""
    p = np.asarray(pattern)
    nz = p != 0
    first = np.where(nz.any(1), nz.argmax(1), 0)
    cols = first[:, None] + np.arange(p.shape[1])[None, :]
    out = np.take_along_axis(p, np.minimum(cols, p.shape[1] - 1), axis=1)
    return np.where(cols < p.shape[1], out, 0).astype(p.dtype)


def collect_patterns(volume, palette: Palette, cfg: PatternConfig = PatternConfig(), *,
                     progress=None, return_counts: bool = False):
    """The unique non-background ray patterns seen from ``cfg.views`` views.

    Args:
      volume: the scene.
      palette: the colour-group partition (its edges define the ids).
      cfg: views, image size, step, alignment.
      progress: optional callable ``progress(done, total)`` after each view.
      return_counts: also return how many rays of all the views have each pattern.

    Returns:
      int8, unique patterns (rows sorted lexicographically), [P, n] with
      n = ``volume.max_samples(cfg.step)``; with ``return_counts`` also int64 [P].
    """
    m = palette.num_groups
    if m > 127:
        raise ValueError(f"at most 127 colour groups fit int8 patterns, got {m}")
    rcfg = RenderConfig(step=cfg.step)
    sample, grids = cached_fn(make_sample_fn, rcfg), SpaceGrids(rcfg)
    edges = palette.edges
    found = []
    views = sphere_views(cfg.views)
    for i, (az, el) in enumerate(views):
        cam = Camera.orbit(float(az), float(el), cfg.distance, size=(cfg.size, cfg.size))
        samples = sample(volume, cam, edges, grids(volume, edges[0]))
        pat = np.asarray(samples.pattern(edges), np.int8)
        pat = pat[(pat != 0).any(axis=1)]  # background rays carry no pattern
        if cfg.align == "first":
            pat = align_first(pat)
        found.append(np.unique(pat, axis=0, return_counts=True))
        if progress is not None:
            progress(i + 1, len(views))
    n = volume.max_samples(cfg.step)
    if not found or sum(f.shape[0] for f, _ in found) == 0:
        empty = np.zeros((0, n), np.int8)
        return (empty, np.zeros(0, np.int64)) if return_counts else empty
    pool, inverse = np.unique(np.concatenate([f for f, _ in found]), axis=0,
                              return_inverse=True)
    if not return_counts:
        return pool
    counts = np.bincount(inverse.reshape(-1), weights=np.concatenate([c for _, c in found]))
    return pool, counts.astype(np.int64)


def trim(pool: np.ndarray) -> np.ndarray:
    """The pool cut after its last column holding any non-zero id (at least one column).

    Every dropped column is id 0 ("no sample", alpha 0), so test cases and model outputs
    are unchanged (the networks accept [..., k] inputs with k <= n); only the work shrinks.
    """
    pool = np.asarray(pool)
    cols = np.flatnonzero((pool != 0).any(axis=0))
    return pool[:, : (int(cols[-1]) + 1 if cols.size else 1)]


def subsample_patterns(pool: np.ndarray, k: int, key: jax.Array) -> np.ndarray:
    """``k`` rows of ``pool`` drawn without replacement, fixed by ``key`` (the unique-
    pattern sweep of the paper's Fig. 5b).

    The draws of one key are nested: the rows for a smaller ``k`` are among those for a
    larger one (the first ``k`` of one permutation), so a sweep over ``k`` adds patterns
    rather than swapping them. The rows keep the pool's order.

    Args:
      pool: unique patterns, [P, n].
      k: how many to keep, >= 1; ``k >= P`` keeps the whole pool.
      key: fixes the draw.

    Returns:
      the kept rows, [min(k, P), n], same dtype.
    """
    pool = np.asarray(pool)
    if isinstance(k, bool) or int(k) != k or k < 1:
        raise ValueError(f"k must be a positive integer, got {k!r}")
    if pool.ndim != 2:
        raise ValueError(f"pool must be [P, n], got shape {pool.shape}")
    if k >= pool.shape[0]:
        return pool.copy()
    order = np.asarray(jax.random.permutation(key, pool.shape[0]))
    return pool[np.sort(order[: int(k)])]


def angle_to_views(view, cfg: PatternConfig = PatternConfig()) -> float:
    """Degrees between the direction of ``view`` (azimuth, elevation, degrees) and the
    nearest of the views ``cfg`` collects its patterns from: how far an evaluation view
    is from every training view (0 for a training view)."""

    def unit(az, el):
        az, el = np.radians(az), np.radians(el)
        return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)

    v = unit(*np.asarray(view, np.float64))
    train_dirs = unit(*sphere_views(cfg.views).T)
    return float(np.degrees(np.arccos(np.clip(train_dirs @ v, -1.0, 1.0)).min()))


# --------------------------------------------------------------------------- test cases

SPLITS = ("train", "validation", "test")


def split_ids(num_cases: int, split: str) -> np.ndarray:
    """Case ids of a split, 4:1:1 over ``0 .. num_cases - 1``, int64 [N_split]."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if num_cases < 6:
        raise ValueError(f"need at least 6 test cases for a 4:1:1 split, got {num_cases}")
    a, b = (4 * num_cases) // 6, (5 * num_cases) // 6
    lo, hi = {"train": (0, a), "validation": (a, b), "test": (b, num_cases)}[split]
    return np.arange(lo, hi)


def test_case(key: jax.Array, case_id, pool, m: int):
    """One test case, for vmap.

    Args:
      key: base key of the data set.
      case_id: int, the case's id.
      pool: int8, unique patterns, [P, n].
      m: static, number of groups.

    Returns:
      pattern: int32, [n]; alphas: float32, [n]; target: float32, m contributions then
      1 - alpha_acc, [m + 1]; ranges: float32, each group's [a, b], [m, 2].
    """
    k = jax.random.fold_in(key, case_id)
    kp, kr, ka = jax.random.split(k, 3)
    pattern = pool[jax.random.randint(kp, (), 0, pool.shape[0])].astype(jnp.int32)
    ranges = jnp.sort(jax.random.uniform(kr, (m, 2)), axis=-1)
    lo = jnp.concatenate([jnp.zeros(1), ranges[:, 0]])[pattern]
    hi = jnp.concatenate([jnp.zeros(1), ranges[:, 1]])[pattern]
    alphas = lo + (hi - lo) * jax.random.uniform(ka, pattern.shape)
    alphas = jnp.where(pattern > 0, alphas, 0.0)
    contrib, trans = dvr.group_contributions(pattern, alphas, m)
    return pattern, alphas, jnp.concatenate([contrib, trans[None]]), ranges


def cases(key: jax.Array, case_ids, pool, m: int):
    """:func:`test_case` for a batch of ids (vmapped, not jitted: for use inside a jitted
    function such as the training step). Returns (patterns, alphas, targets, ranges)."""
    return jax.vmap(lambda i: test_case(key, i, pool, m))(case_ids)


@functools.lru_cache(maxsize=8)
def make_batch_fn(m: int):
    """``fn(key, case_ids [B], pool [P, n]) -> (patterns, alphas, targets, ranges)``,
    the jitted :func:`cases`, built once per m."""
    return jax.jit(lambda key, ids, pool: cases(key, ids, pool, m))


def batch_ids(num_cases: int, split: str, batch: int, *, shuffle_key: jax.Array | None = None):
    """Yield the case ids of a split in batches (the last may be smaller), int32 [B].

    With ``shuffle_key`` the ids come in a permutation drawn from it (a new key per epoch
    gives a new order); otherwise in order.
    """
    ids = split_ids(num_cases, split)
    if shuffle_key is not None:
        ids = np.asarray(jax.random.permutation(shuffle_key, ids))
    for s in range(0, ids.size, batch):
        yield jnp.asarray(ids[s:s + batch], jnp.int32)


def batches(key: jax.Array, pool, m: int, num_cases: int, split: str, batch: int, *,
            shuffle_key: jax.Array | None = None):
    """Yield (patterns, alphas, targets) batches of a split, generated on the fly.

    Args:
      key: base key of the data set (fixes every case).
      pool: int8, unique patterns, [P, n].
      m: number of colour groups.
      num_cases: total test cases across the three splits.
      split: "train", "validation" or "test".
      batch: cases per batch (the last batch may be smaller).
      shuffle_key: see :func:`batch_ids`.
    """
    if pool.shape[0] == 0:
        raise ValueError("the pattern pool is empty")
    fn = make_batch_fn(m)
    pool_j = jnp.asarray(pool)
    for ids in batch_ids(num_cases, split, batch, shuffle_key=shuffle_key):
        p, a, t, _ = fn(key, ids, pool_j)
        yield p, a, t
