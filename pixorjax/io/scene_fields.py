"""The field builders of the procedural scenes (stand-ins for the data of paper Sec. 4.1).

One builder per scene of :mod:`pixorjax.io.scenes`: ``build_NAME(shape, rng)`` draws the
scene's random fields (:mod:`pixorjax.io.scene_noise`) and returns a
:class:`SceneBuild`, the raw float32 values of any slab of rows ``[z0, z1)`` (before the
blur) and the ``value_range`` that normalizes them. Each builder's docstring gives its
raw values and the material band of each colour group of its palette.

The solids are signed distances (ellipsoids, capsules, smooth unions), anti-aliased over
about one voxel; on coarse grids the thin dense layers (enamel, cortex, shell) are kept
2.5-3 voxels thick so that every colour group still occurs. Arrays are indexed
``[z, y, x]`` with world coordinates as in :mod:`pixorjax.core.volume`; ``z`` is "up".
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import numpy as np
from scipy import ndimage

from pixorjax.io.scene_noise import Noise, fractal_noise, world_axes

# the two fields of the Richtmyer shell sampled on the sphere are kept whole, on a grid
# of at most this many points per side
FIELD_RESOLUTION = 256


@dataclasses.dataclass(frozen=True)
class SceneBuild:
    """A scene with its random fields drawn: ``rows(z0, z1)`` gives the raw float32
    values of the grid rows [z0, z1), [z1 - z0, Y, X]; ``value_range`` (lo, hi)
    normalizes them to [0, 1] (clipped); ``blur``: whether a light Gaussian blur
    band-limits them first; ``after_blur``: a map of the blurred values (None: none)."""

    rows: Callable[[int, int], np.ndarray]
    value_range: tuple[float, float]
    blur: bool = True
    after_blur: Callable[[np.ndarray], np.ndarray] | None = None


def richtmyer_shape(resolution: int) -> tuple[int, int, int]:
    """Grid shape ``(Z, Y, X)`` of the Richtmyer shell's box with largest side
    ``resolution``: Z is 15/16 of the sides, as 1920 of 2048 in the paper."""
    return (max(2, round(resolution * 15 / 16)), resolution, resolution)


# --------------------------------------------------------------------------- helpers


def _grid(shape: tuple[int, int, int], z0: int = 0, z1: int | None = None
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Broadcastable world coordinates ``x`` [1,1,X], ``y`` [1,Y,1], ``z`` [z1-z0,1,1] of
    the grid rows [z0, z1) (default all)."""
    z, y, x = world_axes(shape)
    return x[None, None, :], y[None, :, None], z[z0:z1, None, None]


def _sample(field: np.ndarray, x, y, z) -> np.ndarray:
    """Trilinear samples (float32) of a grid ``field`` [Z, Y, X] at world points."""
    idx = [(c + float(a[-1])) / (2.0 * float(a[-1])) * (n - 1)
           for c, a, n in zip((z, y, x), world_axes(field.shape), field.shape, strict=True)]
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


# --------------------------------------------------------------------------- scenes


def build_tooth(shape, rng):
    """Molar-like tooth, crown up (+z). Raw density in [0, 1]: air 0, pulp ~0.24, dentin
    0.5-0.68 (denser away from the pulp), enamel 0.88-1.0 (saturated at the surface).

    Palette (background 0.08, below = air): [0.08, 0.18) air/tissue boundary,
    [0.18, 0.32) pulp, [0.32, 0.45) pulp-dentin transition, [0.45, 0.55) inner dentin,
    [0.55, 0.62) dentin, [0.62, 0.72) outer dentin / root surface, [0.72, 0.84)
    dentin-enamel junction, [0.84, 0.93) inner enamel, [0.93, 1] outer enamel.
    """
    tex_n = Noise(rng, shape, base_cells=4.0, octaves=3)
    surf_n = Noise(rng, shape, base_cells=3.0, octaves=2)
    return SceneBuild(functools.partial(_tooth_rows, shape, tex_n, surf_n), (0.0, 1.0))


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


def build_vertebra(shape, rng):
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
    return SceneBuild(functools.partial(_vertebra_rows, shape, pores_n, var_n), (0.0, 1.0))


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


def build_miranda(shape, rng):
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
    return SceneBuild(rows, (1.0, 3.0), after_blur=lambda c: 1.0 + 2.0 * c)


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


def build_richtmyer(shape, rng):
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
    fs = shape if max(shape) <= FIELD_RESOLUTION else richtmyer_shape(FIELD_RESOLUTION)
    big = fractal_noise(rng, fs, base_cells=4.0, octaves=4, gain=0.6)
    spikes = fractal_noise(rng, fs, base_cells=14.0, octaves=2, gain=0.5)
    dens_n = Noise(rng, shape, base_cells=5.0, octaves=3)
    gas_n = Noise(rng, shape, base_cells=6.0, octaves=3)
    rows = functools.partial(_richtmyer_rows, shape, big, spikes, dens_n, gas_n)
    return SceneBuild(rows, (0.0, 1.0))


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


def build_marschner_lobb(shape, rng):
    """Marschner & Lobb (1994) test signal on [-1, 1]^3, f_M = 6, alpha = 0.25:
    rho = (1 - sin(pi z / 2) + alpha (1 + cos(2 pi f_M cos(pi r / 2)))) / (2 (1 + alpha)),
    r = sqrt(x^2 + y^2); values in [0, 1], normalized with value_range (0, 1) so they stay
    analytic. ``rng`` is unused. Palette: 9 equal bands from background 0.1 (below it:
    the near-zero top of the box) to 1.
    """
    del rng
    return SceneBuild(functools.partial(_marschner_lobb_rows, shape), (0.0, 1.0), blur=False)


def _marschner_lobb_rows(shape, z0, z1):
    f_m, alpha = 6.0, 0.25
    zs, y1, x1 = (np.linspace(-1.0, 1.0, n) for n in shape)
    x, y, z = x1[None, None, :], y1[None, :, None], zs[z0:z1, None, None]
    rr = np.sqrt(x**2 + y**2)
    rho_r = np.cos(2.0 * np.pi * f_m * np.cos(np.pi * rr / 2.0))
    rho = (1.0 - np.sin(np.pi * z / 2.0) + alpha * (1.0 + rho_r)) / (2.0 * (1.0 + alpha))
    return rho.astype(np.float32)
