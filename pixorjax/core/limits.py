"""Bounds on what a call may ask for, checked before the work starts.

Every function here is a pure function of its arguments (only :func:`available_bytes`
reads how much memory is free, and :func:`disk_free` how much disk): it returns an
estimate or a checked value, or raises ValueError with one line naming the argument,
what is wrong and, for memory or disk, the estimate. The readers and scenes (volume
size), :class:`~pixorjax.core.camera.Camera` (image size),
:meth:`~pixorjax.core.volume.Volume.max_samples` (step) and the CLI (every command's
options, before any work) use them, so that nothing fails with a MemoryError, an
OverflowError or an XLA abort half-way.

The per-element byte counts are peak resident memory measured on the CPU (render,
sampling pass, volume loading, scene generation, ``compress``), rounded up; the
per-object ones (a TF, a camera, a report record) are the resident memory of 20 000 of
them, divided, rounded up.

Counts (views, TFs, test cases, layer widths) are bounded by what they cost: the
memory their results take (:func:`check_views`, :func:`check_tfs`,
:func:`check_widths`, :func:`check_image_grid`), the disk their files take, or the
integer type that indexes them (:func:`check_cases`); the command line and the API call
the same function, each with its own name for the count.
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
STREAM_SYMBOL_BYTES = 8  # one decoded symbol of a codec stream (int64; measured 8.0)
STREAM_PAYLOAD_BYTES = 32  # per payload byte of a stream decoded (its bit-position
# tables, int64 and int32; measured 27 with random 16-bit symbols)
UNCHECKED_BYTES = 1 << 28  # estimates below this always pass (no memory is read)

MIN_CASES = 6  # the 4:1:1 split's least: 4 training, 1 validation and 1 test case
MAX_CASES = INT32_MAX  # case ids are int32 (train.patterns.batch_ids)
MAX_PATTERN_GROUPS = 127  # ray patterns hold colour-group ids as int8 (train.patterns)
PATTERN_COUNT_BYTES = 8  # a pooled ray pattern's int64 ray count (its ids: 1 byte each)
VIEW_BYTES = 48  # one direction of sphere_views: float64 az, el and their temporaries
CAMERA_BYTES = 10_240  # one Camera held (its JAX arrays; measured 9.7 kB)
TF_BYTES = 8192  # one random TF held and its key (JAX arrays; measured 7.7 kB at 9 groups)
TF_FILE_BYTES = 512  # one TF's JSON file, + TF_GROUP_FILE_BYTES per colour group
TF_GROUP_FILE_BYTES = 260  # (measured: 16.5 kB at 64 groups)
RGBA_PIXEL_BYTES = 16  # one pixel of a float32 RGBA image (an exact image, a re-render)
IMAGE_RECORD_BYTES = 1024  # one image's entry in a report: the dict and its JSON text
PARAM_BYTES = 24  # one float32 parameter in training: value, gradient, Adam's two
# moments, the best model's copy and the checkpoint's host copy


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


def disk_free(path) -> int | None:
    """int, bytes free on the file system that holds ``path`` (or would: its nearest
    existing parent folder); None when nothing can be read."""
    import shutil  # (here: the module stays light for every reader and the CLI's start)
    from pathlib import Path

    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    try:
        return shutil.disk_usage(p).free
    except OSError:
        return None


def check_disk(need: float, what: str, path) -> None:
    """Refuse (ValueError) an estimate of ``need`` bytes of files under ``path`` that
    exceeds the disk free there (:func:`disk_free`); ``what`` says what writes them."""
    if need <= UNCHECKED_BYTES:
        return
    free = disk_free(path)
    if free is not None and need > free:
        raise ValueError(f"{what} writes about {fmt_bytes(need)} of files, more than the "
                         f"{fmt_bytes(free)} free on the disk of {path}")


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


def views_bytes(views: int, rays: int, samples: int) -> int:
    """int, bytes of collecting the ray patterns of ``views`` views of ``rays`` rays
    (``train.patterns.collect_patterns``): the view directions, one view's sampling pass
    at a time, and every view's unique patterns (at most one per ray: ``samples`` int8
    ids and an int64 count) kept, then joined into one pool (a second copy)."""
    pooled = views * rays * (samples + PATTERN_COUNT_BYTES)
    return views * VIEW_BYTES + sampling_bytes(rays, samples) + 2 * pooled


def tfs_bytes(tfs: int, rays: int, sets: int = 1) -> int:
    """int, bytes of scoring ``tfs`` TFs on a view of ``rays`` rays
    (``eval.scoring.evaluate_view``): ``sets`` TF sets (the main one, each further
    family or spread) of ``tfs`` TFs and their exact images kept, and one method's
    re-renders of a set."""
    return tfs * (sets * (TF_BYTES + rays * RGBA_PIXEL_BYTES) + rays * RGBA_PIXEL_BYTES)


def png_bytes(width: int, height: int) -> int:
    """int, the most bytes an 8-bit RGBA PNG of ``width`` x ``height`` takes: its rows
    with their filter bytes stored uncompressed (deflate's stored blocks add 5 bytes per
    64 kB), its chunk headers (under 1 kB)."""
    raw = int(height) * (4 * int(width) + 1)
    return raw + raw // 10_000 + 1024


def network_parameters(sizes) -> int:
    """int, parameters of fully connected layers of these sizes (input, widths...,
    output): a weight matrix and a bias per consecutive pair."""
    sizes = [int(s) for s in sizes]
    return sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:], strict=False))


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


def check_image_size(width: int, height: int, what: str, per_pixel: int = PIXEL_BYTES) -> int:
    """int, the pixels of a ``width`` x ``height`` image, checked (ValueError) to be at
    most :data:`MAX_RAYS` and to fit in memory at ``per_pixel`` bytes each; ``what``
    names the image (a file, a decoded stream)."""
    rays = image_rays(width, height, f"{what}: an image of")
    check_memory(rays * per_pixel, f"{what} ({width}x{height} pixels)")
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


def check_count(value, what: str, item_bytes: float, items: str = "items") -> int:
    """``value`` checked to be a positive integer (at most :data:`INT32_MAX`) whose
    ``value`` ``items`` of ``item_bytes`` bytes each fit in memory."""
    v = check_int(value, what, 1, INT32_MAX)
    check_memory(v * item_bytes, f"{what} {v} ({v} x {fmt_bytes(item_bytes)}: {items})")
    return v


def check_views(views, rays: int, samples: int, what: str, *, least: bool = False) -> int:
    """``views`` checked to be a positive integer whose pattern collection of ``rays``
    rays and ``samples`` samples per ray each (:func:`views_bytes`) fits in memory;
    ``least``: ``samples`` is a lower bound (the scene is not known yet)."""
    v = check_int(views, what, 1, INT32_MAX)
    per = f"{'at least ' if least else ''}{samples} sample{'s' if samples != 1 else ''}"
    check_memory(views_bytes(v, rays, samples),
                 f"{what} {v} ({v} views x {rays} rays x {per} per ray)")
    return v


def check_tfs(tfs, rays: int, what: str, *, sets: int = 1, least: bool = False) -> int:
    """``tfs`` checked to be a positive integer whose scoring on ``rays`` rays, ``sets``
    TF sets of them (:func:`tfs_bytes`), fits in memory; ``least``: ``rays`` is a lower
    bound (the image size is not known yet)."""
    t = check_int(tfs, what, 1, INT32_MAX)
    check_memory(tfs_bytes(t, rays, sets), f"{what} {t} ({t} TFs x "
                 f"{'at least ' if least else ''}{rays} rays"
                 + (f" x {sets} TF sets)" if sets > 1 else ")"))
    return t


def check_image_grid(views: int, tfs: int, size, what: str, *, out=None,
                     groups: int = 9) -> None:
    """Refuse a ``views`` x ``tfs`` grid of renders of ``size`` (W, H) whose cameras,
    TFs and report records (one per image) cannot fit in memory, or whose PNGs and TF
    files (written under ``out``, when given) cannot fit on its disk."""
    (w, h), views, tfs = (int(s) for s in size), int(views), int(tfs)
    images = views * tfs
    check_memory(views * (VIEW_BYTES + CAMERA_BYTES) + tfs * TF_BYTES
                 + images * IMAGE_RECORD_BYTES,
                 f"{what} ({images} images: the cameras, TFs and report records)")
    if out is not None:
        files = images * (png_bytes(w, h) + IMAGE_RECORD_BYTES) + tfs * (
            TF_FILE_BYTES + TF_GROUP_FILE_BYTES * int(groups))
        check_disk(files, f"{what} ({images} PNGs of {w}x{h} and {tfs} TF files)", out)


def check_cases(num_cases, what: str = "num_cases") -> int:
    """``num_cases`` checked to be an integer in [:data:`MIN_CASES`, :data:`MAX_CASES`]:
    enough for every split of the 4:1:1 split to hold a case, and int32 case ids."""
    return check_int(num_cases, what, MIN_CASES, MAX_CASES,
                     " (4:1:1 training, validation and test split; int32 case ids)")


def check_widths(widths, what: str, *, inputs: int, outputs: int = 0) -> tuple[int, ...]:
    """``widths`` checked to be positive integers whose fully connected layers (from
    ``inputs`` features, to ``outputs`` if > 0; :func:`network_parameters`) fit in
    memory while they train (:data:`PARAM_BYTES` per parameter)."""
    w = tuple(widths)
    if not w or not all(isinstance(x, int) and not isinstance(x, bool) and x >= 1 for x in w):
        raise ValueError(f"{what} must be positive integers, got {w!r}")
    sizes = (inputs, *w, *((outputs,) if outputs > 0 else ()))
    params = network_parameters(sizes)
    check_memory(params * PARAM_BYTES, f"{what} {','.join(map(str, w))} ({params} "
                 "parameters in training)")
    return w


def check_pattern_groups(groups, refine, what: str = "refine") -> int:
    """``groups`` x ``refine``, the colour groups of a model's ray patterns, checked to be
    at most :data:`MAX_PATTERN_GROUPS` (int8 pattern ids); ``what`` names ``refine``."""
    r = check_int(refine, what, 1, MAX_PATTERN_GROUPS, " (int8 ray patterns)")
    m = int(groups) * r
    if m > MAX_PATTERN_GROUPS:
        raise ValueError(f"{what} {r} with {groups} colour groups gives {m} groups, more "
                         f"than the {MAX_PATTERN_GROUPS} that int8 ray patterns hold")
    return m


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
