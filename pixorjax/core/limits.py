"""Bounds on what a call may ask for, checked before the work starts.

Every function here is a pure function of its arguments (only :func:`available_bytes`
reads how much memory is free): it returns an estimate or a checked value, or raises
ValueError with one line naming the argument, what is wrong and, for memory, the
estimate. The readers and scenes (volume size), :class:`~pixorjax.core.camera.Camera` (image
size), :meth:`~pixorjax.core.volume.Volume.max_samples` (step) and the CLI (every command's
options, before any work) use them, so that nothing fails with a MemoryError, an
OverflowError or an XLA abort half-way.

The per-element byte counts are peak resident memory measured on the CPU (render,
sampling pass, volume loading, scene generation, ``compress``), rounded up.
"""

from __future__ import annotations

import math
import operator
import os
import sys

INT32_MAX = 2**31 - 1
MAX_VOXELS = INT32_MAX  # the renderer indexes voxels with int32 (dvr.trilinear)
MAX_RAYS = INT32_MAX  # rays (pixels) are indexed with int32
MAX_SAMPLES = 1 << 20  # samples per ray, from the step and the finest voxel edge
MAX_GROUPS = 1024  # colour groups of a palette
MAX_SEED = 2**32 - 1  # JAX keys take seeds modulo 2**32 (and KMeans' random_state range)
MIN_SSIM_SIDE = 7  # SSIM's 7x7 window

VOLUME_VOXEL_BYTES = 8  # + the file's itemsize: the float32 result (or codes) and its
# device copy; the loader reads the file a slab at a time (volume.SLAB_VOXELS voxels,
# float64 work): one slab's more (check_volume_shape)
SCENE_VOXEL_BYTES = 8  # a procedural scene: its float32 values and their device copy
SCENE_SLAB_VOXEL_BYTES = 192  # + per voxel of one generated slab (tooth 183, others 32-85)
RENDER_RAY_BYTES = 128  # rays, chords, sample ranges, RGBA and the PNG of one pixel
SAMPLE_BYTES = 24  # one sample of a sampling pass: float32 value, ids, int8 pattern
ACTIVATION_BYTES = 2  # per sample and layer width of a training case (measured: 0.74)
PIXEL_BYTES = 128  # one pixel through 'compress' (RGBA, ids, filters, stream coder)
UNCHECKED_BYTES = 1 << 28  # estimates below this always pass (no memory is read)


# --------------------------------------------------------------------------- memory


def fmt_bytes(n: float) -> str:
    """str, ``n`` bytes in kB/MB/GB/TB/PB (powers of 1000, 3 significant digits)."""
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if abs(n) < 1000:
            return f"{n:.3g} {unit}"
        n /= 1000
    return f"{n:.3g} PB"


def _meminfo_available() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _cgroup_available() -> int | None:
    """Bytes left under a cgroup v2 memory limit, None without one."""
    try:
        with open("/sys/fs/cgroup/memory.max") as f:
            limit = f.read().strip()
        if limit == "max":
            return None
        with open("/sys/fs/cgroup/memory.current") as f:
            return int(limit) - int(f.read().strip())
    except (OSError, ValueError):
        return None


def _device_available() -> int | None:
    """Free bytes of JAX's default accelerator, None on the CPU (or before JAX loads)."""
    jax = sys.modules.get("jax")
    if jax is None:
        return None
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # no backend, or one without statistics
        return None
    if not stats or "bytes_limit" not in stats:
        return None
    return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))


def available_bytes(device: bool = False) -> int | None:
    """int, bytes free for the next allocation: the host's available memory (MemAvailable,
    capped by a cgroup limit), or with ``device`` that of JAX's accelerator when it has
    one; None when nothing can be read."""
    if device:
        free = _device_available()
        if free is not None:
            return free
    found = [v for v in (_meminfo_available(), _cgroup_available()) if v is not None]
    return min(found) if found else None


def check_memory(need: float, what: str, *, device: bool = False,
                 available: int | None = None) -> None:
    """Refuse (ValueError) an estimate of ``need`` bytes that exceeds the memory free
    (``available``, default :func:`available_bytes`); ``what`` says what needs it."""
    if need <= UNCHECKED_BYTES and available is None:
        return
    free = available_bytes(device) if available is None else available
    if free is not None and need > free:
        raise ValueError(f"{what} needs about {fmt_bytes(need)} of memory, more than the "
                         f"{fmt_bytes(free)} available")


# --------------------------------------------------------------------------- estimates


def volume_bytes(shape, itemsize: int, per_voxel: int = VOLUME_VOXEL_BYTES) -> int:
    """int, bytes to read and normalize a volume of ``shape`` (any order) whose samples
    take ``itemsize`` bytes."""
    return math.prod(int(s) for s in shape) * (int(itemsize) + per_voxel)


def render_bytes(rays: int, groups: int = 9, *, chunk: int = 8192, block: int = 16) -> int:
    """int, bytes of an exact render of ``rays`` rays over ``groups`` colour groups: the
    per-ray arrays plus one chunk's classification of ``block`` samples per ray."""
    return rays * RENDER_RAY_BYTES + min(rays, chunk) * block * (groups + 1) * 8


def sampling_bytes(rays: int, samples: int) -> int:
    """int, bytes of a sampling pass: ``samples`` values (and ids) on each of ``rays``."""
    return rays * samples * SAMPLE_BYTES


# --------------------------------------------------------------------------- checks


def check_volume_shape(shape, itemsize: int, what: str, *,
                       per_voxel: int = VOLUME_VOXEL_BYTES, extra: int | None = None) -> None:
    """Refuse a volume grid of more than :data:`MAX_VOXELS` voxels, or one whose loading
    (:func:`volume_bytes`, plus ``extra`` bytes: default one loader slab's float64 work)
    cannot fit in memory; ``what`` names it."""
    dims = " x ".join(str(int(s)) for s in shape)
    voxels = math.prod(int(s) for s in shape)
    if voxels > MAX_VOXELS:
        raise ValueError(f"{what}: a {dims} grid has {voxels} voxels, more than the "
                         f"{MAX_VOXELS} supported (int32 voxel indices)")
    extra = min(voxels, 1 << 22) * 32 if extra is None else extra  # one loader slab
    check_memory(volume_bytes(shape, itemsize, per_voxel) + extra, f"{what}: a {dims} volume")


def image_rays(width: int, height: int, what: str = "size") -> int:
    """int, rays of a ``width`` x ``height`` image; ValueError beyond :data:`MAX_RAYS`."""
    rays = int(width) * int(height)
    if rays > MAX_RAYS:
        raise ValueError(f"{what} {width}x{height}: {rays} rays, more than the {MAX_RAYS} "
                         "supported (int32 ray indices)")
    return rays


def samples_per_ray(volume, step: float, what: str = "step") -> int:
    """int, the most samples a ray of ``volume`` takes at ``step`` voxel units (longest
    chord / (step x finest voxel edge), + 1); ValueError for a step that is not a
    positive finite number or gives more than :data:`MAX_SAMPLES`."""
    try:
        s = float(step)
    except (TypeError, ValueError):
        s = math.nan
    if not (s > 0 and math.isfinite(s)):
        raise ValueError(f"{what} must be a positive number of voxel units, got {step!r}")
    ratio = volume.diagonal / (s * volume.voxel_size) * (1 + 1e-6)
    if not ratio < MAX_SAMPLES:
        sp = ", ".join(f"{s:g}" for s in volume.spacing)
        raise ValueError(f"{what} {s:g} gives {ratio:.4g} samples per ray on "
                         f"{volume.name} (finest voxel edge {volume.voxel_size:.3g} of a "
                         f"box diagonal {volume.diagonal:.3g}; spacing {sp}), more than "
                         f"the {MAX_SAMPLES} supported: use a larger step")
    return int(math.floor(ratio)) + 1


def check_int(value, what: str, lo: int, hi: int, why: str = "") -> int:
    """``value`` as an int, ValueError unless it is an integer in [lo, hi]."""
    try:
        v = None if isinstance(value, bool) else operator.index(value)
    except TypeError:
        v = None
    if v is None or not lo <= v <= hi:
        raise ValueError(f"{what} must be an integer in [{lo}, {hi}]{why}, got {value!r}")
    return v


def check_seed(seed, what: str = "seed") -> int:
    """``seed`` checked to lie in [0, :data:`MAX_SEED`]: larger or negative seeds would
    silently repeat others (JAX keys take them modulo 2**32)."""
    return check_int(seed, what, 0, MAX_SEED, " (32-bit seeds)")


def check_finite(what: str, **values) -> None:
    """Refuse (ValueError) any keyword value that is not a finite number (NaN, +-Inf);
    ``what`` names the call."""
    for name, v in values.items():
        try:
            ok = all(math.isfinite(float(x)) for x in (v if hasattr(v, "__len__") else [v]))
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ValueError(f"{what}: {name} must be finite, got {v!r}")
