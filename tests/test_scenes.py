"""Tests for pixorjax.io.scenes, scene_fields and scene_noise: procedural stand-ins for
Tooth, Vertebra, Miranda, Richtmyer and the Marschner-Lobb signal (shape, determinism,
palettes, structure, speed, slabs, noise)."""

from __future__ import annotations

import functools
import math
import time

import numpy as np
import pytest

import pixorjax as pj
from pixorjax.io import scenes
from pixorjax.io.scene_noise import fractal_noise
from pixorjax.io.scenes import (
    DEFAULT_RESOLUTION,
    DEFAULT_SCENE,
    SCENE_NAMES,
    make_scene,
    scene_description,
    scene_shape,
)

RES = 32
AIR_SCENES = ("tooth", "vertebra", "richtmyer")


@functools.cache
def _data(name: str, res: int = RES, seed: int = 0) -> np.ndarray:
    """float32 [Z, Y, X] normalized data of a scene (cached: scenes are pure)."""
    return np.asarray(make_scene(name, res, seed).data)


def _group_fractions(data: np.ndarray, edges) -> np.ndarray:
    """Fraction of voxels in each [e_i, e_{i+1}) interval (the last one closed)."""
    e = np.asarray(edges)
    fr = [np.mean((data >= e[i]) & (data < e[i + 1])) for i in range(len(e) - 2)]
    fr.append(np.mean((data >= e[-2]) & (data <= e[-1])))
    return np.asarray(fr)


def test_constants():
    assert SCENE_NAMES == ("tooth", "vertebra", "miranda", "richtmyer", "marschner_lobb")
    assert DEFAULT_SCENE in SCENE_NAMES
    assert set(DEFAULT_RESOLUTION) == set(SCENE_NAMES)
    assert all(isinstance(r, int) and 64 <= r <= 128 for r in DEFAULT_RESOLUTION.values())


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_basic_properties(name):
    vol = make_scene(name, RES, seed=0)
    data = np.asarray(vol.data)
    assert vol.name == f"scene:{name}"
    assert data.dtype == np.float32
    assert data.shape == scene_shape(name, RES)
    assert max(data.shape) == RES
    assert np.isfinite(data).all()
    assert data.min() >= 0.0 and data.max() <= 1.0
    assert data.max() - data.min() > 0.5  # not a flat volume
    assert isinstance(scene_description(name), str) and scene_description(name)


def test_documented_shapes():
    assert scene_shape("tooth", 32) == (32, 24, 24)  # taller than wide
    assert scene_shape("richtmyer", 32) == (30, 32, 32)  # 2048 x 2048 x 1920 aspect
    for name in ("vertebra", "miranda", "marschner_lobb"):
        assert scene_shape(name, 32) == (32, 32, 32)
    for name in SCENE_NAMES:
        assert scene_shape(name) == scene_shape(name, DEFAULT_RESOLUTION[name])


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_deterministic_and_seeded(name):
    a = _data(name, RES, 0)
    b = np.asarray(make_scene(name, RES, seed=0).data)
    np.testing.assert_array_equal(a, b)
    c = _data(name, RES, 1)
    if name == "marschner_lobb":  # analytic: the seed is unused
        np.testing.assert_array_equal(a, c)
    else:
        assert np.abs(a - c).max() > 0.05


def test_no_global_rng_use():
    # The legacy global generator is what must stay untouched.
    np.random.seed(123)  # noqa: NPY002
    state = np.random.get_state()[1].copy()  # noqa: NPY002
    for name in SCENE_NAMES:
        make_scene(name, 16, seed=5)
    np.testing.assert_array_equal(np.random.get_state()[1], state)  # noqa: NPY002


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_palette_edges_valid(name):
    vol = make_scene(name, RES)
    edges = vol.palette_edges
    assert isinstance(edges, tuple) and len(edges) == 10
    assert all(isinstance(e, float) for e in edges)
    assert all(b > a for a, b in zip(edges, edges[1:], strict=False))
    assert edges[0] == vol.background
    assert edges[-1] == 1.0
    assert 0.0 <= edges[0] < 0.5


@pytest.mark.parametrize("name", SCENE_NAMES)
@pytest.mark.parametrize(("res", "seed"), [(24, 0), (32, 0), (32, 1), (40, 2)])
def test_every_colour_group_occurs(name, res, seed):
    vol = make_scene(name, res, seed)
    fr = _group_fractions(np.asarray(vol.data), vol.palette_edges)
    assert (fr >= 1e-3).all(), f"{name} res={res} seed={seed}: group fractions {fr}"


@pytest.mark.parametrize("name", AIR_SCENES)
def test_air_scenes_have_background(name):
    vol = make_scene(name, RES)
    data = np.asarray(vol.data)
    below = np.mean(data < vol.background)
    assert 0.3 < below < 0.97
    # The box faces are air.
    for face in (data[0], data[-1], data[:, 0], data[:, -1], data[:, :, 0], data[:, :, -1]):
        assert np.mean(face < vol.background) > 0.5


def test_miranda_fills_box_light_fluid_is_no_sample():
    vol = make_scene("miranda", RES)
    data = np.asarray(vol.data)
    assert vol.value_range == (1.0, 3.0)  # raw densities 1 (light) .. 3 (heavy)
    # Light fluid at the bottom (below background), heavy at the top (last group).
    assert np.mean(data[0] < vol.background) > 0.9
    assert np.mean(data[-1] >= vol.palette_edges[-2]) > 0.9
    # The mixing layer holds intermediate values in a sizable fraction of the box.
    assert np.mean((data > 0.1) & (data < 0.9)) > 0.05


def _marschner_lobb_closed_form(x, y, z, f_m=6.0, alpha=0.25):
    r = math.sqrt(x * x + y * y)
    rho_r = math.cos(2.0 * math.pi * f_m * math.cos(math.pi * r / 2.0))
    return (1.0 - math.sin(math.pi * z / 2.0) + alpha * (1.0 + rho_r)) / (2.0 * (1.0 + alpha))


@pytest.mark.parametrize("res", [24, 41])
def test_marschner_lobb_matches_closed_form(res):
    vol = make_scene("marschner_lobb", res)
    assert vol.value_range == (0.0, 1.0)
    data = np.asarray(vol.data)
    n = res
    coord = lambda i: -1.0 + 2.0 * i / (n - 1)  # node-centred: 0 -> -1, n-1 -> +1
    idx = [(0, 0, 0), (n - 1, n - 1, n - 1), (n // 2, n // 3, n // 5), (3, n - 2, 7),
           (n - 1, 0, n // 2), (1, 2, 3)]
    for iz, iy, ix in idx:
        want = _marschner_lobb_closed_form(coord(ix), coord(iy), coord(iz))
        assert abs(float(data[iz, iy, ix]) - want) < 1e-6, (iz, iy, ix)
    # x varies along the last axis: the signal is symmetric in x <-> y.
    np.testing.assert_allclose(data, np.swapaxes(data, 1, 2), atol=1e-6)
    # z is the first axis: the z term makes the bottom denser than the top.
    assert data[0].mean() > data[-1].mean() + 0.5


@pytest.mark.parametrize(("res", "seed"), [(32, 0), (40, 1), (64, 2)])
def test_tooth_layers_along_central_axis(res, seed):
    vol = make_scene("tooth", res, seed)
    data = np.asarray(vol.data)
    z_n, y_n, x_n = data.shape
    prof = data[::-1, y_n // 2, x_n // 2]  # from the top of the box down
    upper = prof[: z_n // 2]
    assert upper[0] < vol.background  # air above the crown
    i_enamel = int(np.argmax(upper))
    assert upper[i_enamel] >= 0.8  # enamel
    assert (upper[:i_enamel] < upper[i_enamel]).all()
    after = np.arange(len(upper)) > i_enamel
    dentin = np.flatnonzero(after & (upper >= 0.45) & (upper <= 0.75))
    assert dentin.size, f"no dentin below the enamel: {np.round(upper, 2)}"
    i_dentin = int(dentin[0])
    pulp = np.flatnonzero((np.arange(len(upper)) > i_dentin) & (upper < 0.35)
                          & (upper >= vol.background))
    assert pulp.size, f"no pulp below the dentin: {np.round(upper, 2)}"


def test_tooth_is_taller_than_wide_and_has_roots():
    vol = make_scene("tooth", 40)
    data = np.asarray(vol.data)
    solid = data >= vol.background
    zs = np.flatnonzero(solid.any(axis=(1, 2)))
    xs = np.flatnonzero(solid.any(axis=(0, 1)))
    assert zs.size and (zs[-1] - zs[0]) > 1.3 * (xs[-1] - xs[0])
    # A low slice cuts two separate roots: two runs of solid along x on the centre line.
    low = solid[int(0.2 * data.shape[0]), data.shape[1] // 2]
    runs = np.count_nonzero(np.diff(low.astype(int)) == 1)
    assert runs == 2


def test_vertebra_is_porous():
    vol = make_scene("vertebra", 64)
    data = np.asarray(vol.data)
    z_n = data.shape[0]
    mid = data[z_n // 2]
    # Inside the body (anterior half) there are both marrow and bone values.
    body = mid[int(0.55 * z_n): int(0.75 * z_n), int(0.35 * z_n): int(0.65 * z_n)]
    assert np.mean(body < 0.35) > 0.2  # marrow pores
    assert np.mean(body > 0.45) > 0.05  # trabecular bone
    assert data.max() > 0.9  # dense cortical shell


def test_richtmyer_shell_denser_than_core():
    vol = make_scene("richtmyer", 40)
    data = np.asarray(vol.data)
    z_n, y_n, x_n = data.shape
    centre = data[z_n // 2 - 1: z_n // 2 + 2, y_n // 2 - 1: y_n // 2 + 2,
                  x_n // 2 - 1: x_n // 2 + 2]
    assert 0.15 < centre.mean() < 0.4  # light gas core
    assert data.max() > 0.9  # dense shell


def test_fractal_noise_properties():
    shape = (20, 24, 28)
    a = fractal_noise(np.random.default_rng(7), shape, base_cells=3.0, octaves=3)
    b = fractal_noise(np.random.default_rng(7), shape, base_cells=3.0, octaves=3)
    np.testing.assert_array_equal(a, b)
    assert a.dtype == np.float32 and a.shape == shape
    assert abs(float(a.mean())) < 1e-4 and abs(float(a.std()) - 1.0) < 1e-3
    # Smooth: neighbouring voxels differ much less than the field's spread.
    assert np.abs(np.diff(a, axis=2)).mean() < 0.35
    two_d = fractal_noise(np.random.default_rng(1), (16, 16))
    assert two_d.shape == (16, 16)


def test_same_seed_similar_across_resolutions():
    # Noise lattices are anchored in world space, so the coarse structure is shared.
    lo = _data("miranda", 33, 0)
    hi = _data("miranda", 65, 0)
    hi_sub = hi[::2, ::2, ::2]
    assert np.corrcoef(lo.ravel(), hi_sub.ravel())[0, 1] > 0.8


@pytest.mark.parametrize("bad", ["nope", "Tooth", "", None, 3])
def test_bad_name(bad):
    with pytest.raises(ValueError, match="valid names: tooth, vertebra"):
        make_scene(bad)
    with pytest.raises(ValueError, match="valid names"):
        scene_description(bad)


@pytest.mark.parametrize("bad", [7, 0, -16, 8.5, 32.0, "32", True])
def test_bad_resolution(bad):
    with pytest.raises(ValueError, match="resolution"):
        make_scene("tooth", bad)


def test_minimum_and_numpy_int_resolution():
    for name in SCENE_NAMES:
        vol = make_scene(name, 8)
        assert max(vol.data.shape) == 8 and min(vol.data.shape) >= 2
    assert make_scene("vertebra", np.int64(16)).data.shape == (16, 16, 16)


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_default_resolution_is_fast(name):
    make_scene(name, 16)  # warm up imports / BLAS
    t0 = time.perf_counter()
    vol = make_scene(name)
    elapsed = time.perf_counter() - t0
    assert max(vol.data.shape) == DEFAULT_RESOLUTION[name]
    # A loose guard (CI machines are shared and noisy): generation must stay interactive.
    assert elapsed < 15.0, f"{name}: {elapsed:.2f} s"


def test_default_scene_builds():
    vol = scenes.make_scene(DEFAULT_SCENE, 16)
    assert vol.name == f"scene:{DEFAULT_SCENE}"


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_slab_by_slab_equals_whole(name, monkeypatch):
    """A scene generated 3 rows at a time (the blur's halo crossing every slab edge)
    equals the one generated whole, in a fraction of its memory."""
    import tracemalloc

    from pixorjax.io import scenes

    def traced():
        tracemalloc.start()
        try:
            data = np.asarray(make_scene(name, 48, seed=2).data)  # not _data's cache
            return data, tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()

    whole, peak_whole = traced()
    monkeypatch.setattr(scenes, "SLAB_VOXELS", 3 * whole.shape[1] * whole.shape[2])
    slabs, peak_slabs = traced()
    # a few float32 ulps (4 on an AMD EPYC, whose numpy rounds its vector maths
    # differently): a halo a row short moves values by 1e-3 or more
    np.testing.assert_allclose(slabs, whole, rtol=0, atol=1e-6)
    # the temporaries follow the slab, not the grid (numpy allocations; the device
    # copy is XLA's)
    assert peak_slabs < 0.5 * peak_whole, (peak_slabs, peak_whole)


def test_noise_rows_join_and_normalize():
    from pixorjax.io.scene_noise import Noise

    shape = (21, 17, 19)
    noise = Noise(np.random.default_rng(3), shape, base_cells=3.0, octaves=3)
    full = noise.rows()
    parts = np.concatenate([noise.rows(z, min(z + 4, 21)) for z in range(0, 21, 4)])
    np.testing.assert_allclose(parts, full, rtol=0, atol=1e-6)
    assert abs(float(full.astype(np.float64).mean())) < 1e-5
    assert abs(float(full.astype(np.float64).std()) - 1.0) < 1e-5


def test_save_scene_raw_writes_the_quantized_scene(tmp_path):
    """The raw file a scene is written to slab by slab loads back as the scene's values
    quantized to 16 bits (half a code at most), with the scene's shape."""
    from pixorjax.io.scenes import save_scene_raw

    path = save_scene_raw("vertebra", tmp_path, resolution=20, seed=1)
    assert path.name == "scene_vertebra_20x20x20_uint16.raw"
    loaded = pj.load_volume(path, value_range=(0, 65535))
    want = _data("vertebra", 20, 1)
    np.testing.assert_allclose(np.asarray(loaded.values), want, rtol=0, atol=0.5 / 65535 + 1e-7)
    with pytest.raises(ValueError, match="dtype must be 'uint8' or 'uint16'"):
        save_scene_raw("vertebra", tmp_path, resolution=20, dtype="float32")
