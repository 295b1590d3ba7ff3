"""Procedural stand-ins for the paper's datasets (Sec. 4.1) plus the Marschner-Lobb signal.

The paper renders Tooth (10x94x161, uint8), Vertebra (256^3), Miranda (1024^3, float32) and
Richtmyer (2048x2048x1920). Those files are not bundled, so :func:`make_scene` builds small
look-alikes with the same kind of structure (layered solid, porous bone, mixing layer,
turbulent shell) that a 512x512 render can show. Every scene is pure numpy, vectorized,
and deterministic in ``(seed, resolution)``: all randomness comes from
``np.random.default_rng(seed)``. This module holds the set of scenes (names,
descriptions, shapes, palettes, the builder of each) and their generation slab by slab;
the fields themselves are built by :mod:`pixorjax.io.scene_fields`.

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

import math
from pathlib import Path

import numpy as np
from scipy import ndimage

from pixorjax.core import limits
from pixorjax.core.volume import Volume, device_rows
from pixorjax.io.scene_fields import (
    SceneBuild,
    build_marschner_lobb,
    build_miranda,
    build_richtmyer,
    build_tooth,
    build_vertebra,
    richtmyer_shape,
)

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
    if name == "richtmyer":
        return richtmyer_shape(res)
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


# --------------------------------------------------------------------------- slabs


def _blur(v: np.ndarray, sigma: float = 0.6) -> np.ndarray:
    """Light Gaussian blur (``sigma`` in voxels) to band-limit hard material edges."""
    return ndimage.gaussian_filter(v, sigma, mode="nearest", truncate=3.0)


BLUR_HALO = 2  # rows of context the blur reads each side (int(truncate * sigma + 0.5))
SLAB_VOXELS = 1 << 23  # voxels per generated slab: the builders' temporaries (about 25
# float32 arrays of a slab) stay under 1 GiB at any resolution


def scene_slabs(name: str, resolution: int | None = None, seed: int = 0):
    """The procedural scene ``name`` a slab of rows at a time: yields (z0, float32
    normalized values of rows [z0, z0 + n), [n, Y, X]) in order, each slab about
    SLAB_VOXELS voxels, so that generating any resolution stays in bounded memory
    (:func:`make_scene` assembles them; :func:`save_scene_raw` writes them to a file)."""
    return _slabs(*_scene(name, resolution, seed, per_voxel=0))


def _scene(name, resolution, seed, per_voxel: int) -> tuple[SceneBuild, tuple[int, int, int]]:
    """The scene's builder with its random fields drawn, and its shape; refuses a grid
    too large for the memory (``per_voxel`` bytes a voxel plus one slab's temporaries)."""
    name = _check_name(name)
    shape = scene_shape(name, resolution)
    limits.check_volume_shape(shape, 0, f"resolution {max(shape)}", per_voxel=per_voxel,
                              extra=min(math.prod(shape), SLAB_VOXELS)
                              * limits.SCENE_SLAB_VOXEL_BYTES)
    rng = np.random.default_rng(limits.check_int(seed, "seed", 0, 2**63 - 1))
    return _BUILDERS[name](shape, rng), shape


def _slabs(build: SceneBuild, shape):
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


_BUILDERS = {
    "tooth": build_tooth,
    "vertebra": build_vertebra,
    "miranda": build_miranda,
    "richtmyer": build_richtmyer,
    "marschner_lobb": build_marschner_lobb,
}
