"""Independent plain-numpy (float64) reference for the renderer's maths.

Written from the paper's equations, not from the JAX code: per-ray Python loops for
Eq. 1 and Eq. 2, the exact product for Eq. 3, ``np.power`` for Eq. 4.
"""

from __future__ import annotations

import numpy as np


def trilinear(data, idx):
    """data [Z, Y, X]; idx (x, y, z) [..., 3] clamped to the grid; float64 [...]."""
    data = np.asarray(data, np.float64)
    nz, ny, nx = data.shape
    p = np.clip(np.asarray(idx, np.float64), 0, [nx - 1, ny - 1, nz - 1])
    out = np.zeros(p.shape[:-1])
    i0 = np.minimum(np.floor(p).astype(int), [nx - 2, ny - 2, nz - 2])
    f = p - i0
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                w = ((f[..., 0] if dx else 1 - f[..., 0]) * (f[..., 1] if dy else 1 - f[..., 1])
                     * (f[..., 2] if dz else 1 - f[..., 2]))
                out += w * data[i0[..., 2] + dz, i0[..., 1] + dy, i0[..., 0] + dx]
    return out


def classify(values, edges, alpha_range, control):
    """Group id (0 = no sample) and alpha of each value, via searchsorted and np.interp."""
    v = np.asarray(values, np.float64)
    e = np.asarray(edges, np.float64)
    m = len(e) - 1
    ids = np.searchsorted(e[:-1], v, side="right")  # number of lower edges <= v
    alpha = np.zeros_like(v)
    k = np.asarray(control).shape[1]
    for g in range(1, m + 1):
        sel = ids == g
        lo, hi = e[g - 1], e[g]
        xs = lo + (hi - lo) * np.linspace(0, 1, k)
        shape = np.interp(np.clip(v[sel], lo, hi), xs, np.asarray(control, np.float64)[g - 1])
        a, b = np.asarray(alpha_range, np.float64)[g - 1]
        alpha[sel] = a + (b - a) * shape
    return ids, alpha


def slab(origin, direction, bmin, bmax):
    """(t_near >= 0, t_far, hit) for one ray, float64."""
    t0, t1 = -np.inf, np.inf
    for a in range(3):
        if abs(direction[a]) < 1e-15:
            if origin[a] < bmin[a] or origin[a] > bmax[a]:
                return 0.0, 0.0, False
            continue
        ta = (bmin[a] - origin[a]) / direction[a]
        tb = (bmax[a] - origin[a]) / direction[a]
        t0, t1 = max(t0, min(ta, tb)), min(t1, max(ta, tb))
    t0 = max(t0, 0.0)
    return t0, t1, bool(t1 > t0)


def ray_values(data, box_min, box_max, origin, direction, dt, n_max):
    """Sample values along one ray at t_near + i dt inside the chord, float64 [n_valid]."""
    t0, t1, hit = slab(origin, direction, box_min, box_max)
    if not hit:
        return np.zeros(0)
    n = min(int(np.floor((t1 - t0) / dt * (1 + 1e-6))) + 1, n_max)
    nz, ny, nx = np.shape(data)
    scale = np.array([nx - 1, ny - 1, nz - 1]) / (np.asarray(box_max) - np.asarray(box_min))
    pts = origin + direction * (t0 + dt * np.arange(n))[:, None]
    return trilinear(data, (pts - np.asarray(box_min)) * scale)


def composite_ray(colors_per_sample, alpha):
    """Eq. 1 by a front-to-back loop: (rgb [3], alpha_acc)."""
    c = np.zeros(3)
    t = 1.0
    for col, a in zip(colors_per_sample, alpha, strict=True):
        c += np.asarray(col) * a * t
        t *= 1 - a
    return c, 1 - t


def contributions_ray(ids, alpha, m):
    """Eq. 2 by a loop: each group's sum of alpha_i prod_{j<i}(1 - alpha_j), [m]."""
    w = np.zeros(m)
    t = 1.0
    for g, a in zip(ids, alpha, strict=True):
        if g > 0:
            w[g - 1] += a * t
        t *= 1 - a
    return w


def render_ray(data, box_min, box_max, origin, direction, dt, n_max, edges, colors,
               alpha_range, control, step=1.0):
    """Premultiplied RGBA of one ray, float64 [4], and its sample values; the TF's
    opacities (per 1 voxel) corrected to the sample spacing ``step`` (voxels)."""
    v = ray_values(data, box_min, box_max, origin, direction, dt, n_max)
    ids, alpha = classify(v, edges, alpha_range, control)
    alpha = 1.0 - (1.0 - alpha) ** step
    table = np.concatenate([np.zeros((1, 3)), np.asarray(colors, np.float64)])
    rgb, acc = composite_ray(table[ids], alpha)
    return np.concatenate([rgb, [acc]]), v


def group_counts(ids, m):
    """Samples of each group 1..m on one ray, int [m]."""
    return np.bincount(np.asarray(ids, np.int64), minlength=m + 1)[1:m + 1]


def eq4_alpha(counts, alpha_range, control):
    """Eq. 4 with the paper's per-group alpha (the midrange of the group's opacity):
    1 - prod_g (1 - a_g) ** n_g by ``np.power``, float64 [...]."""
    c = np.asarray(control, np.float64)
    a, b = np.asarray(alpha_range, np.float64).T
    x1, x2 = a + (b - a) * c.min(-1), a + (b - a) * c.max(-1)
    mid = 0.5 * (np.minimum(x1, x2) + np.maximum(x1, x2))
    return 1.0 - np.prod(np.power(1.0 - mid, np.asarray(counts, np.float64)), axis=-1)


def keys_cubic(x):
    """Keys' cubic convolution kernel (a = -0.5) of |x|."""
    x = np.abs(x)
    near = ((1.5 * x - 2.5) * x) * x + 1.0
    far = ((-0.5 * x + 2.5) * x - 4.0) * x + 2.0
    return np.where(x < 1, near, np.where(x < 2, far, 0.0))


def resize_weights(n_in, n_out):
    """[n_out, n_in] bicubic weights on pixel centres (output pixel j samples input
    position (j + 0.5) n_in / n_out - 0.5), each row normalised to sum 1 over the input
    pixels (no padding at the borders)."""
    s = (np.arange(n_out) + 0.5) * n_in / n_out - 0.5
    w = keys_cubic(s[:, None] - np.arange(n_in)[None, :])
    return w / w.sum(axis=1, keepdims=True)


def bicubic(image, height, width):
    """Separable bicubic resize of [h, w, C] to [height, width, C], clipped to [0, 1]."""
    img = np.asarray(image, np.float64)
    wy, wx = resize_weights(img.shape[0], height), resize_weights(img.shape[1], width)
    return np.clip(np.einsum("yi,xj,ijc->yxc", wy, wx, img), 0.0, 1.0)


def psnr(reference, image):
    """10 log10(1 / MSE) over every channel of every pixel (data range 1), dB."""
    mse = np.mean((np.asarray(reference, np.float64) - np.asarray(image, np.float64)) ** 2)
    return 10.0 * np.log10(1.0 / mse)
