"""Band-limited fractal noise on a world grid: the random texture of the procedural scenes.

Pure numpy, deterministic in the generator it is given. :class:`Noise` is multi-octave
(fBm) cubic B-spline noise whose lattices are anchored in world space, so a scene of
:mod:`pixorjax.io.scenes` looks the same at every resolution, only sharper; it is
evaluated a slab of rows at a time (:meth:`Noise.rows`), and slabs join exactly.
:func:`fractal_noise` is the same noise on a whole grid at once.

World coordinates as in :mod:`pixorjax.core.volume` (:func:`world_axes`): arrays are
indexed ``[z, y, x]``, the longest side spans [-1, 1] and grid points are node-centred.
"""

from __future__ import annotations

import math

import numpy as np


def world_axes(shape: tuple[int, ...]) -> list[np.ndarray]:
    """World coordinates (float32, 1-D) of each array axis, in array order.

    The longest axis spans [-1, 1]; shorter ones keep unit voxel spacing and are centred,
    matching :attr:`Volume.box_max` for spacing (1, 1, 1).
    """
    longest = max(shape) - 1
    return [np.linspace(-(n - 1) / longest, (n - 1) / longest, n, dtype=np.float32)
            for n in shape]


def _bspline_matrix(coords: np.ndarray, cells: float) -> np.ndarray:
    """float32 [n, ncoef]: cubic B-spline weights of each coordinate on a lattice.

    The lattice has ``cells`` cells per 2 world units and is centred on world 0, so the
    same lattice (and the same coefficients) serve every resolution.
    """
    half = int(math.ceil(float(np.abs(coords).max()) * cells / 2.0)) + 2
    u = coords.astype(np.float64) * (cells / 2.0) + half
    t = np.abs(u[:, None] - np.arange(2 * half + 1)[None, :])
    w = np.where(t < 1.0, (4.0 - 6.0 * t**2 + 3.0 * t**3) / 6.0,
                 np.where(t < 2.0, (2.0 - t) ** 3 / 6.0, 0.0))
    return w.astype(np.float32)


class Noise:
    """Band-limited multi-octave (fBm) noise on the world grid of ``shape``, evaluated a
    slab of rows (first axis) at a time.

    Each octave is a cubic B-spline field with i.i.d. normal coefficients on a lattice of
    ``base_cells * 2**o`` cells per 2 world units (isotropic), weighted by ``gain**o``
    over its standard deviation on the grid. Octaves with cells under 2 voxels are
    dropped (the first is coarsened instead), so the field stays smooth under trilinear
    sampling. The sum is shifted and scaled to mean 0 and standard deviation 1 over the
    whole grid: the grid means and inner products of the octaves are computed in closed
    form from the coefficients and the B-spline matrices (float64, no grid), so every
    slab uses the same constants and a volume built slab by slab equals one built
    whole. Construction takes one draw from ``rng`` to seed its own stream, so later
    draws and the resolved octaves do not depend on the resolution: a scene looks the
    same at 64^3 and 128^3, only sharper.

    Args:
      rng: the generator (advanced by exactly one draw).
      shape: grid shape, any number of axes, in array order.
    """

    def __init__(self, rng: np.random.Generator, shape: tuple[int, ...],
                 base_cells: float = 2.0, octaves: int = 4, gain: float = 0.5):
        sub = np.random.default_rng(int(rng.integers(2**63)))
        self.shape = tuple(int(n) for n in shape)
        coords = world_axes(self.shape)
        max_cells = (max(self.shape) - 1) / 2.0  # 2 voxels per cell
        self.terms = []  # (matrices [n_a, c_a] per axis, coefficients [c_0, c_1, ...])
        for o in range(octaves):
            cells = base_cells * 2.0**o
            if cells > max_cells:
                if o > 0:
                    break
                cells = max_cells
            mats = [_bspline_matrix(c, cells) for c in coords]
            coef = sub.standard_normal(tuple(m.shape[1] for m in mats), dtype=np.float32)
            self.terms.append((mats, coef))
        n = math.prod(self.shape)
        mean = [_contract(c, [m.sum(0, dtype=np.float64) for m in ms]) / n
                for ms, c in self.terms]
        gram = [[_inner(a, b, [m.T.astype(np.float64) @ q for m, q in zip(ma, mb, strict=True)])
                 / n for mb, b in self.terms] for ma, a in self.terms]
        w = [gain**o / max(math.sqrt(max(gram[o][o] - mean[o] ** 2, 0.0)), 1e-12)
             for o in range(len(self.terms))]
        mu = sum(wo * mo for wo, mo in zip(w, mean, strict=True))
        ms = sum(w[o] * w[q] * gram[o][q] for o in range(len(w)) for q in range(len(w)))
        std = max(math.sqrt(max(ms - mu * mu, 0.0)), 1e-12)
        self.weights = [np.float32(wo / std) for wo in w]
        self.offset = np.float32(mu / std)

    def rows(self, z0: int = 0, z1: int | None = None) -> np.ndarray:
        """float32, the noise on the grid rows [z0, z1) of the first axis, [z1 - z0, ...]."""
        out = np.zeros((len(range(self.shape[0])[z0:z1]),) + self.shape[1:], np.float32)
        for (mats, coef), wo in zip(self.terms, self.weights, strict=True):
            field = coef
            for i, m in enumerate(mats):  # contract the leading axis, append the output axis
                field = np.tensordot(field, m[z0:z1] if i == 0 else m, axes=([0], [1]))
            out += wo * field
        out -= self.offset
        return out


def _contract(coef: np.ndarray, vecs) -> float:
    """sum over the lattice of coef[a, b, ...] vecs[0][a] vecs[1][b] ... (float64)."""
    t = coef.astype(np.float64)
    for v in vecs:
        t = np.tensordot(t, v, axes=([0], [0]))
    return float(t)


def _inner(a: np.ndarray, b: np.ndarray, grams) -> float:
    """The grid inner product of two B-spline fields from their coefficients and the
    per-axis Gram matrices M_a^T M_b (float64)."""
    t = a.astype(np.float64)
    for g in grams:
        t = np.tensordot(t, g, axes=([0], [0]))
    return float(np.sum(t * b))


def fractal_noise(rng: np.random.Generator, shape: tuple[int, ...], base_cells: float = 2.0,
                  octaves: int = 4, gain: float = 0.5) -> np.ndarray:
    """float32 :class:`Noise` on the whole grid of ``shape`` (mean 0, standard deviation
    1); ``rng`` advanced by exactly one draw."""
    return Noise(rng, shape, base_cells, octaves, gain).rows()
