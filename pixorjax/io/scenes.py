"""Procedural stand-ins for the paper's datasets (Sec. 4.1) plus the Marschner-Lobb signal.

The paper renders Tooth (10x94x161, uint8), Vertebra (256^3), Miranda (1024^3, float32) and
Richtmyer (2048x2048x1920). Those files are not bundled, so :func:`make_scene` builds small
look-alikes with the same kind of structure (layered solid, porous bone, mixing layer,
turbulent shell) that a 512x512 render can show. Every scene is pure numpy, vectorized,
and deterministic in ``(seed, resolution)``: all randomness comes from
``np.random.default_rng(seed)``.

Conventions (as in :mod:`pixorjax.core.volume`): arrays are indexed ``[z, y, x]``, world
coordinates are ``(x, y, z)`` with the longest side spanning [-1, 1], and grid points are
node-centred (index 0 at the box minimum, ``N - 1`` at the maximum). ``z`` is "up".

Every scene is built by :func:`pixorjax.core.volume.volume_from_array` with
``name=f"scene:{name}"``, an explicit ``background`` ("no sample" level) and an explicit
``palette_edges`` (10 increasing edges = 9 colour groups, first edge == background, last
== 1.0), each group matching a material band of the scene and populated by the volume.
Raw values are built in a fixed range and normalized with a fixed ``value_range`` (not
the data's min/max), so the edges keep their meaning for every seed and resolution. On
coarse grids the thin dense layers (enamel, cortex, shell) are kept 2.5-3 voxels thick so
that every colour group still occurs.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
from scipy import ndimage

from pixorjax.core import limits
from pixorjax.core.volume import Volume, device_rows

SCENE_NAMES = ("tooth", "vertebra", "miranda", "richtmyer", "marschner_lobb")
DEFAULT_SCENE = "tooth"
# Largest grid side per scene. 128 keeps generation well under a second; the classic
# Marschner-Lobb sampling is 41^3, 64 is a little finer so the signal is still visible.
DEFAULT_RESOLUTION = {
    "tooth": 128,
    "vertebra": 128,
    "miranda": 128,
    "richtmyer": 128,
    "marschner_lobb": 64,
}

_DESCRIPTIONS = {
    "tooth": "molar-like solid: enamel shell over the crown, dentin body, pulp chamber and "
    "root canals, two roots; air outside (grid X = Y = 0.75 res, Z = res)",
    "vertebra": "vertebra-like bone: cortical shell around a porous trabecular body, "
    "posterior arch ring with spinous and transverse processes; air outside",
    "miranda": "Rayleigh-Taylor mixing layer: heavy fluid (density 3) over light (1) with a "
    "fractal interface and a noisy mixing band; fills the box (light fluid = no sample)",
    "richtmyer": "Richtmyer-Meshkov-like shocked shell: thin dense wrinkled spherical shell "
    "with spiky inner mixing zone around a light gas core; air outside (Z = 15/16 res)",
    "marschner_lobb": "Marschner-Lobb test signal (f_M = 6, alpha = 0.25) sampled on "
    "[-1, 1]^3; analytic, seed unused",
}

# Colour-group edges per scene (see the scene functions for the material bands).
_PALETTES = {
    "tooth": (0.08, 0.18, 0.32, 0.45, 0.55, 0.62, 0.72, 0.84, 0.93, 1.0),
    "vertebra": (0.1, 0.2, 0.3, 0.42, 0.54, 0.66, 0.76, 0.86, 0.94, 1.0),
    "miranda": (0.02, 0.1, 0.2, 0.32, 0.44, 0.56, 0.68, 0.8, 0.92, 1.0),
    "richtmyer": (0.1, 0.22, 0.3, 0.42, 0.56, 0.68, 0.78, 0.86, 0.93, 1.0),
    "marschner_lobb": (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0),
}


def scene_description(name: str) -> str:
    """One-line description of scene ``name``."""
    return _DESCRIPTIONS[_check_name(name)]


def scene_shape(name: str, resolution: int | None = None) -> tuple[int, int, int]:
    """Grid shape ``(Z, Y, X)`` of scene ``name`` at ``resolution`` (its largest side)."""
    name = _check_name(name)
    res = _check_resolution(name, resolution)
    if name == "tooth":  # taller than wide, like the paper's tooth
        side = max(2, round(0.75 * res))
        return (res, side, side)
    if name == "richtmyer":  # 2048 x 2048 x 1920 in the paper
        return (max(2, round(res * 15 / 16)), res, res)
    return (res, res, res)


def make_scene(name: str, resolution: int | None = None, seed: int = 0) -> Volume:
    """Generate the procedural scene ``name`` as a :class:`Volume`.

    Args:
      name: one of :data:`SCENE_NAMES`.
      resolution: int >= 8, the largest grid side; None uses :data:`DEFAULT_RESOLUTION`.
      seed: int >= 0, seed of ``np.random.default_rng``; same (seed, resolution) gives
        the same volume. Unused by ``marschner_lobb``.

    Raises ValueError for a grid of more than ``limits.MAX_VOXELS`` voxels or one whose
    generation cannot fit in the memory available (the message gives the estimate).

    Returns:
      A Volume whose ``data`` is float32 in [0, 1], shape :func:`scene_shape`, with
      ``name == f"scene:{name}"``, an explicit ``background`` and 10 ``palette_edges``.
    """
    build, shape = _scene(name, resolution, seed, per_voxel=limits.SCENE_VOXEL_BYTES)
    edges = _PALETTES[_check_name(name)]
    return Volume(data=device_rows(_slabs(build, shape), shape, np.float32),
                  name=f"scene:{name}",
                  value_range=build.value_range, dtype="float32", background=edges[0],
                  palette_edges=edges)


# --------------------------------------------------------------------------- checks


def _check_name(name) -> str:
    if not isinstance(name, str) or name not in SCENE_NAMES:
        raise ValueError(f"unknown scene {name!r}; valid names: {', '.join(SCENE_NAMES)}")
    return name


def _check_resolution(name: str, resolution) -> int:
    if resolution is None:
        return DEFAULT_RESOLUTION[name]
    if isinstance(resolution, bool) or not isinstance(resolution, int | np.integer):
        raise ValueError(f"resolution must be an int >= 8, got {resolution!r}")
    if resolution < 8:
        raise ValueError(f"resolution must be an int >= 8, got {resolution!r}")
    return int(resolution)


# --------------------------------------------------------------------------- helpers


def _axes(shape: tuple[int, ...]) -> list[np.ndarray]:
    """World coordinates (float32, 1-D) of each array axis, in array order.

    The longest axis spans [-1, 1]; shorter ones keep unit voxel spacing and are centred,
    matching :attr:`Volume.box_max` for spacing (1, 1, 1).
    """
    longest = max(shape) - 1
    return [np.linspace(-(n - 1) / longest, (n - 1) / longest, n, dtype=np.float32)
            for n in shape]


def _grid(shape: tuple[int, int, int], z0: int = 0, z1: int | None = None
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Broadcastable world coordinates ``x`` [1,1,X], ``y`` [1,Y,1], ``z`` [z1-z0,1,1] of
    the grid rows [z0, z1) (default all)."""
    z, y, x = _axes(shape)
    return x[None, None, :], y[None, :, None], z[z0:z1, None, None]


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
        coords = _axes(self.shape)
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


def _sample(field: np.ndarray, x, y, z) -> np.ndarray:
    """Trilinear samples (float32) of a grid ``field`` [Z, Y, X] at world points."""
    idx = [(c + float(a[-1])) / (2.0 * float(a[-1])) * (n - 1)
           for c, a, n in zip((z, y, x), _axes(field.shape), field.shape, strict=True)]
    pts = np.stack(np.broadcast_arrays(*idx)).reshape(3, -1)
    out = ndimage.map_coordinates(field, pts, order=1, mode="nearest")
    return out.reshape(np.broadcast_shapes(x.shape, y.shape, z.shape)).astype(np.float32)


def _soft(d: np.ndarray, width: float) -> np.ndarray:
    """float32 inside-mask of a signed distance ``d`` (negative inside): 1 inside, 0
    outside, linear ramp of ``width`` across the surface (anti-aliasing)."""
    return np.clip(0.5 - d / width, 0.0, 1.0)


def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum (smooth union of two signed distances), blend ``k``."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def _ellipsoid(x, y, z, centre, radii) -> np.ndarray:
    """Approximate signed distance to an axis-aligned ellipsoid (Quilez's bound)."""
    px, py, pz = x - centre[0], y - centre[1], z - centre[2]
    k0 = np.sqrt((px / radii[0]) ** 2 + (py / radii[1]) ** 2 + (pz / radii[2]) ** 2)
    k1 = np.sqrt((px / radii[0] ** 2) ** 2 + (py / radii[1] ** 2) ** 2
                 + (pz / radii[2] ** 2) ** 2)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-6)


def _capsule(x, y, z, a, b, r) -> np.ndarray:
    """Signed distance to the capsule (rounded segment) from ``a`` to ``b``, radius ``r``."""
    ab = np.subtract(b, a, dtype=np.float32)
    px, py, pz = x - a[0], y - a[1], z - a[2]
    h = np.clip((px * ab[0] + py * ab[1] + pz * ab[2]) / float(ab @ ab), 0.0, 1.0)
    return np.sqrt((px - h * ab[0]) ** 2 + (py - h * ab[1]) ** 2 + (pz - h * ab[2]) ** 2) - r


def _blur(v: np.ndarray, sigma: float = 0.6) -> np.ndarray:
    """Light Gaussian blur (``sigma`` in voxels) to band-limit hard material edges."""
    return ndimage.gaussian_filter(v, sigma, mode="nearest", truncate=3.0)


# --------------------------------------------------------------------------- scenes
# Each builder draws its random fields and returns a _Build: raw float32 values of any
# slab of rows [z0, z1) (before the blur), and the value_range that normalizes them.


@dataclasses.dataclass(frozen=True)
class _Build:
    rows: Callable[[int, int], np.ndarray]
    value_range: tuple[float, float]
    blur: bool = True
    after_blur: Callable[[np.ndarray], np.ndarray] | None = None


BLUR_HALO = 2  # rows of context the blur reads each side (int(truncate * sigma + 0.5))
SLAB_VOXELS = 1 << 23  # voxels per generated slab: the builders' temporaries (about 25
# float32 arrays of a slab) stay under 1 GiB at any resolution


def scene_slabs(name: str, resolution: int | None = None, seed: int = 0):
    """The procedural scene ``name`` a slab of rows at a time: yields (z0, float32
    normalized values of rows [z0, z0 + n), [n, Y, X]) in order, each slab about
    SLAB_VOXELS voxels, so that generating any resolution stays in bounded memory
    (:func:`make_scene` assembles them; :func:`save_scene_raw` writes them to a file)."""
    return _slabs(*_scene(name, resolution, seed, per_voxel=0))


def _scene(name, resolution, seed, per_voxel: int) -> tuple[_Build, tuple[int, int, int]]:
    """The scene's builder with its random fields drawn, and its shape; refuses a grid
    too large for the memory (``per_voxel`` bytes a voxel plus one slab's temporaries)."""
    name = _check_name(name)
    shape = scene_shape(name, resolution)
    limits.check_volume_shape(shape, 0, f"resolution {max(shape)}", per_voxel=per_voxel,
                              extra=min(math.prod(shape), SLAB_VOXELS)
                              * limits.SCENE_SLAB_VOXEL_BYTES)
    rng = np.random.default_rng(limits.check_int(seed, "seed", 0, 2**63 - 1))
    return _BUILDERS[name](shape, rng), shape


def _slabs(build: _Build, shape):
    """(z0, float32 rows) of the scene normalized by its value_range, slab by slab (each
    slab's blur reads BLUR_HALO more rows each side, so slabs join seamlessly)."""
    nz = shape[0]
    step = max(1, SLAB_VOXELS // (shape[1] * shape[2]))
    lo, hi = build.value_range
    halo = BLUR_HALO if build.blur else 0
    for z0 in range(0, nz, step):
        z1 = min(nz, z0 + step)
        a, b = max(0, z0 - halo), min(nz, z1 + halo)
        raw = build.rows(a, b)
        if build.blur:
            raw = _blur(raw)
        if build.after_blur is not None:
            raw = build.after_blur(raw).astype(np.float32)
        work = raw[z0 - a:z1 - a].astype(np.float64)
        yield z0, np.clip((work - lo) / (hi - lo), 0.0, 1.0).astype(np.float32)


def save_scene_raw(name: str, directory, *, resolution: int | None = None, seed: int = 0,
                   dtype: str = "uint16"):
    """Write the scene as an Open SciVis ``.raw`` file of ``dtype`` ("uint8" or
    "uint16": its normalized values quantized to the dtype's range, rounded), slab by
    slab (bounded memory at any resolution), atomically: a large volume for the loaders'
    tests and the scale benchmark. Returns the path
    (``DIRECTORY/scene_NAME_XxYxZ_DTYPE.raw``)."""
    from pixorjax.io import safe_io

    if dtype not in ("uint8", "uint16"):
        raise ValueError(f"dtype must be 'uint8' or 'uint16', got {dtype!r}")
    shape = scene_shape(_check_name(name), resolution)
    top = float(np.iinfo(dtype).max)
    nz, ny, nx = shape
    path = Path(directory) / f"scene_{name}_{nx}x{ny}x{nz}_{dtype}.raw"
    path.parent.mkdir(parents=True, exist_ok=True)
    def write(tmp):
        with open(tmp, "wb") as f:
            for _, rows in scene_slabs(name, resolution, seed):
                np.rint(rows.astype(np.float64) * top).astype(dtype).tofile(f)

    return safe_io.write_atomic(path, write, what="raw volume")


def _tooth(shape, rng):
    """Molar-like tooth, crown up (+z). Raw density in [0, 1]: air 0, pulp ~0.24, dentin
    0.5-0.68 (denser away from the pulp), enamel 0.88-1.0 (saturated at the surface).

    Palette (background 0.08, below = air): [0.08, 0.18) air/tissue boundary,
    [0.18, 0.32) pulp, [0.32, 0.45) pulp-dentin transition, [0.45, 0.55) inner dentin,
    [0.55, 0.62) dentin, [0.62, 0.72) outer dentin / root surface, [0.72, 0.84)
    dentin-enamel junction, [0.84, 0.93) inner enamel, [0.93, 1] outer enamel.
    """
    tex_n = Noise(rng, shape, base_cells=4.0, octaves=3)
    surf_n = Noise(rng, shape, base_cells=3.0, octaves=2)
    return _Build(functools.partial(_tooth_rows, shape, tex_n, surf_n), (0.0, 1.0))


def _tooth_rows(shape, tex_n, surf_n, z0, z1):
    x, y, z = _grid(shape, z0, z1)
    vox = 2.0 / (max(shape) - 1)
    tex, surf = tex_n.rows(z0, z1), surf_n.rows(z0, z1)
    # Crown: ellipsoid with four cusps and a central fissure on the occlusal surface.
    crown = _ellipsoid(x, y, z, (0.0, 0.0, 0.36), (0.6, 0.52, 0.5))
    top = np.clip((z - 0.55) / 0.3, 0.0, 1.0)
    cusps = sum(np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / 0.03)
                for cx in (-0.27, 0.27) for cy in (-0.22, 0.22))
    crown = crown - 0.07 * top * cusps + 0.05 * top * np.exp(-(x**2 + y**2) / 0.02)
    # Two slightly diverging roots with rounded tips; canals are thin copies inside.
    roots, canals = [], []
    for side in (-1.0, 1.0):
        frac = np.clip((z + 0.92) / 1.12, 0.0, 1.0)  # 0 at the tip, 1 at the root top
        cx = side * (0.18 + 0.1 * (1.0 - frac))
        rho = np.sqrt((x - cx) ** 2 + (y / 0.9) ** 2)
        # Capped below the tip and inside the crown (so they do not run through the box).
        roots.append(np.maximum(rho - 0.25 * np.sqrt(frac) - 0.01,
                                np.maximum(-0.93 - z, z - 0.35)))
        canal = rho - 0.06 * np.sqrt(np.clip((z + 0.8) / 1.0, 0.0, 1.0)) - 0.005
        canals.append(np.maximum(canal, np.maximum(-0.8 - z, z - 0.3)))
    sdf = _smin(crown, _smin(roots[0], roots[1], 0.08), 0.15) + 0.012 * surf
    pulp = _smin(_ellipsoid(x, y, z, (0.0, 0.0, 0.3), (0.25, 0.2, 0.2)),
                 np.minimum(canals[0], canals[1]), 0.08)
    # Enamel covers the crown above the (scalloped) cemento-enamel junction.
    cej = 0.02 + 0.05 * np.cos(2.0 * np.arctan2(y, x))
    # Thin layers keep >= ~2 voxels so coarse grids still resolve them.
    t_enamel = max(0.11, 2.5 * vox) * np.clip((z - cej) / 0.3, 0.0, 1.0)
    depth = np.clip(-sdf / np.maximum(t_enamel, 1e-3), 0.0, 1.0)  # 0 surface, 1 junction
    enamel = 1.12 - 0.24 * depth + 0.02 * tex  # saturates at 1 near the surface
    dentin = 0.5 + 0.16 * np.clip(pulp / 0.25, 0.0, 1.0) + 0.03 * tex
    pulp_v = 0.24 + 0.03 * tex
    m_enamel = _soft(-(sdf + t_enamel), vox) * np.clip(t_enamel / vox, 0.0, 1.0)
    m_pulp = _soft(pulp, vox)
    inside = dentin + m_enamel * (enamel - dentin) + m_pulp * (pulp_v - dentin)
    raw = _soft(sdf, vox) * inside
    return np.clip(raw, 0.0, 1.0).astype(np.float32)


def _vertebra(shape, rng):
    """Vertebra-like bone. Raw density in [0, 1]: air 0, marrow ~0.2, trabecular plates
    ~0.62, cortical shell 0.9-1.0, partial-volume mixtures in between.

    Palette (background 0.1, below = air): [0.1, 0.2) soft boundary, [0.2, 0.3) marrow,
    [0.3, 0.42) marrow-rich mix, [0.42, 0.54) thin trabeculae, [0.54, 0.66) trabecular
    plates, [0.66, 0.76) dense trabeculae, [0.76, 0.86) cortical transition,
    [0.86, 0.94) cortical bone, [0.94, 1] dense cortical bone.
    """
    # Trabecular pores ~0.08 world units across, but at least ~4 voxels per lattice cell.
    pore_cells = min(24.0, (max(shape) - 1) / 4.0)
    pores_n = Noise(rng, shape, base_cells=pore_cells, octaves=2, gain=0.5)
    var_n = Noise(rng, shape, base_cells=3.0, octaves=3)
    return _Build(functools.partial(_vertebra_rows, shape, pores_n, var_n), (0.0, 1.0))


def _vertebra_rows(shape, pores_n, var_n, z0, z1):
    x, y, z = _grid(shape, z0, z1)
    vox = 2.0 / (max(shape) - 1)
    pores, var = pores_n.rows(z0, z1), var_n.rows(z0, z1)
    # Vertebral body: elliptic cylinder with a concave waist and concave end plates.
    cy, a, b = 0.25, 0.52, 0.4
    waist = 1.0 - 0.08 * (1.0 - (z / 0.45) ** 2)
    q = np.sqrt((x / a) ** 2 + ((y - cy) / b) ** 2)
    body2d = (q / waist - 1.0) * b
    half_h = 0.45 - 0.05 * np.clip(1.0 - q**2, 0.0, 1.0)
    body = np.maximum(body2d, np.abs(z) - half_h)
    # Posterior arch (pedicles + lamina) around the spinal canal, plus processes.
    ring_c, ring_r = (0.0, -0.35, 0.05), 0.3
    rho = np.sqrt((x - ring_c[0]) ** 2 + (y - ring_c[1]) ** 2)
    arch = np.sqrt(((rho - ring_r) / 1.0) ** 2 + ((z - ring_c[2]) / 1.6) ** 2) - 0.075
    spinous = _capsule(x, y, z, (0.0, -0.63, 0.02), (0.0, -0.88, -0.25), 0.065)
    trans_l = _capsule(x, y, z, (-0.26, -0.37, 0.05), (-0.8, -0.45, 0.14), 0.06)
    trans_r = _capsule(x, y, z, (0.26, -0.37, 0.05), (0.8, -0.45, 0.14), 0.06)
    post = _smin(_smin(arch, spinous, 0.05), np.minimum(trans_l, trans_r), 0.05)
    sdf = _smin(body, post, 0.08)
    # Trabecular plates: thin bands around the zero set of band-limited noise.
    # The posterior elements are solid (dense trabecular) under their cortex.
    plates = np.maximum(_soft(np.abs(pores) - 0.3, 0.25), _soft(post, 2.0 * vox))
    marrow = 0.2 + 0.03 * var
    trab = 0.62 + 0.08 * var
    t_cort = max(0.045, 2.5 * vox)
    cortical = 1.08 + 0.06 * var  # saturates at 1 (dense cortex)
    interior = marrow + plates * (trab - marrow)
    shell = _soft(-(sdf + t_cort), 1.5 * vox)
    raw = _soft(sdf, vox) * (interior + shell * (cortical - interior))
    return np.clip(raw, 0.0, 1.0).astype(np.float32)


def _miranda(shape, rng):
    """Rayleigh-Taylor mixing layer. Raw density 1 + 2 c in [1, 3] (Atwood 0.5), c the
    heavy-fluid fraction: 0 in the light fluid below, 1 in the heavy fluid on top.

    The whole box is filled. Background 0.02 deliberately makes the pure light fluid
    "no sample" (rays only see the mixing layer and the heavy fluid); groups are bands of
    c: [0.02, 0.1) light-side wisps, then 0.1-0.92 in ~0.12 steps across the mixing band
    (bubbles and spikes), [0.92, 1] heavy fluid.
    """
    _, y_n, x_n = shape
    height = fractal_noise(rng, (y_n, x_n), base_cells=2.0, octaves=5, gain=0.55)
    thick = fractal_noise(rng, (y_n, x_n), base_cells=3.0, octaves=3)
    fine_n = Noise(rng, shape, base_cells=4.0, octaves=4, gain=0.6)
    mix_n = Noise(rng, shape, base_cells=8.0, octaves=4, gain=0.6)
    rows = functools.partial(_miranda_rows, shape, height, thick, fine_n, mix_n)
    return _Build(rows, (1.0, 3.0), after_blur=lambda c: 1.0 + 2.0 * c)


def _miranda_rows(shape, height, thick, fine_n, mix_n, z0, z1):
    _, _, z = _grid(shape, z0, z1)
    fine, mix = fine_n.rows(z0, z1), mix_n.rows(z0, z1)
    h = 0.1 * height[None]  # mean interface height z = h(x, y)
    w = 0.3 * np.clip(1.0 + 0.3 * thick[None], 0.4, None)  # mixing half-thickness
    zeta = (z - h) / w
    # Bubbles/spikes: 3-D fractal displacement, strongest in the middle of the band.
    zeta = zeta + 1.1 * fine * np.exp(-0.5 * (zeta / 1.3) ** 2)
    c = np.clip(0.5 * (zeta + 1.0), 0.0, 1.0)
    c = c * c * (3.0 - 2.0 * c)
    # Fine-scale molecular mixing: fluctuations vanishing in the pure fluids.
    return np.clip(c + 0.9 * mix * c * (1.0 - c), 0.0, 1.0).astype(np.float32)


def _richtmyer(shape, rng):
    """Richtmyer-Meshkov-like shocked shell. Raw density in [0, 1]: air 0 outside, light
    gas core ~0.26, spikes of shell material reaching inward (diluting with depth), dense
    wrinkled shell 0.6-1.0.

    The wrinkles and spikes are noise sampled on the sphere (projected radially), so they
    run radially like shock-driven fingers. Palette (background 0.1, below = air):
    [0.1, 0.22) outer boundary, [0.22, 0.3) core gas, [0.3, 0.42) gas with spike tips,
    [0.42, 0.56) mixing zone, [0.56, 0.68) light shell / spikes, [0.68, 0.78),
    [0.78, 0.86), [0.86, 0.93) shell bands, [0.93, 1] densest shell.
    """
    # The two fields sampled on the sphere are kept whole, on a grid of at most
    # FIELD_RESOLUTION per side (band-limited: 4+ voxels per lattice cell there).
    fs = shape if max(shape) <= FIELD_RESOLUTION else scene_shape("richtmyer",
                                                                    FIELD_RESOLUTION)
    big = fractal_noise(rng, fs, base_cells=4.0, octaves=4, gain=0.6)
    spikes = fractal_noise(rng, fs, base_cells=14.0, octaves=2, gain=0.5)
    dens_n = Noise(rng, shape, base_cells=5.0, octaves=3)
    gas_n = Noise(rng, shape, base_cells=6.0, octaves=3)
    rows = functools.partial(_richtmyer_rows, shape, big, spikes, dens_n, gas_n)
    return _Build(rows, (0.0, 1.0))


FIELD_RESOLUTION = 256


def _richtmyer_rows(shape, big, spikes, dens_n, gas_n, z0, z1):
    x, y, z = _grid(shape, z0, z1)
    vox = 2.0 / (max(shape) - 1)
    dens, gas = dens_n.rows(z0, z1), gas_n.rows(z0, z1)
    r0, amp, spike_len = 0.55, 0.07, 0.25
    t = max(0.05, 3.0 * vox)  # shell thickness (>= 3 voxels on coarse grids)
    r = np.sqrt(x**2 + y**2 + z**2)
    # Noise projected radially onto the sphere of radius r0, only where it matters: the
    # band the shell and spikes can reach (noise clipped to +-3 so the band is exact).
    margin = max(0.03, vox)
    band = (r > r0 - 3 * amp - t - spike_len - margin) & (r < r0 + 3 * amp + margin)
    pts = [np.broadcast_to(c, r.shape)[band] for c in (x, y, z)]
    s = r0 / np.maximum(r[band], 1e-6)
    big_s = np.zeros(r.shape, np.float32)
    spk_s = np.zeros(r.shape, np.float32)
    big_s[band] = np.clip(_sample(big, pts[0] * s, pts[1] * s, pts[2] * s), -3.0, 3.0)
    spk = _sample(spikes, pts[0] * s, pts[1] * s, pts[2] * s)
    spk_s[band] = np.clip(spk - 0.2, 0.0, 1.0)  # sparse, narrow spikes
    outer = r - (r0 + amp * big_s)  # wrinkled outer surface of the shell
    depth = -outer
    reach = t + spike_len * spk_s**2  # spikes reach further in
    heavy = _soft(depth - reach, margin)
    dilute = 1.0 - 0.45 * np.clip((depth - t) / spike_len, 0.0, 1.0)  # spikes thin out
    shell = np.clip(0.99 + 0.15 * dens, 0.6, 1.0) * dilute
    core = 0.26 + 0.04 * gas
    raw = _soft(outer, vox) * (core + heavy * (shell - core))
    return np.clip(raw, 0.0, 1.0).astype(np.float32)


def _marschner_lobb(shape, rng):
    """Marschner & Lobb (1994) test signal on [-1, 1]^3, f_M = 6, alpha = 0.25:
    rho = (1 - sin(pi z / 2) + alpha (1 + cos(2 pi f_M cos(pi r / 2)))) / (2 (1 + alpha)),
    r = sqrt(x^2 + y^2); values in [0, 1], normalized with value_range (0, 1) so they stay
    analytic. ``rng`` is unused. Palette: 9 equal bands from background 0.1 (below it:
    the near-zero top of the box) to 1.
    """
    del rng
    return _Build(functools.partial(_marschner_lobb_rows, shape), (0.0, 1.0), blur=False)


def _marschner_lobb_rows(shape, z0, z1):
    f_m, alpha = 6.0, 0.25
    zs, y1, x1 = (np.linspace(-1.0, 1.0, n) for n in shape)
    x, y, z = x1[None, None, :], y1[None, :, None], zs[z0:z1, None, None]
    rr = np.sqrt(x**2 + y**2)
    rho_r = np.cos(2.0 * np.pi * f_m * np.cos(np.pi * rr / 2.0))
    rho = (1.0 - np.sin(np.pi * z / 2.0) + alpha * (1.0 + rho_r)) / (2.0 * (1.0 + alpha))
    return rho.astype(np.float32)


_BUILDERS = {
    "tooth": _tooth,
    "vertebra": _vertebra,
    "miranda": _miranda,
    "richtmyer": _richtmyer,
    "marschner_lobb": _marschner_lobb,
}
