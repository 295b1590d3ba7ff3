"""The one sampling pass of a view and its foreground rays (sample_view)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import pixorjax as pj
from pixorjax.renderer.config import RenderConfig
from pixorjax.renderer.samples import (
    foreground,
    make_sample_fn,
    sample_view,
    view_foreground,
)
from pixorjax.renderer.skipping import SpaceGrids


@pytest.fixture(scope="module")
def view():
    vol = pj.make_scene("tooth", resolution=20, seed=1)
    return vol, pj.default_palette(vol, 4), pj.Camera.orbit(30.0, 20.0, 3.2, size=(12, 12))


@pytest.mark.parametrize("align", ["first", "entry"])
def test_sample_view_is_the_pass_and_its_foreground(view, align):
    vol, pal, cam = view
    cfg = RenderConfig(step=0.5)
    samples, fg = sample_view(vol, cam, pal.edges, cfg, align=align)
    want = make_sample_fn(RenderConfig(step=0.5, skip_empty=False))(vol, cam, pal.edges)
    keep = np.asarray(want.values) >= float(pal.edges[0])
    np.testing.assert_array_equal(np.asarray(samples.values)[keep],
                                  np.asarray(want.values)[keep])
    # (skipped empty space holds PAD: the foreground is that of the same pass)
    ref = foreground(make_sample_fn(cfg)(vol, cam, pal.edges), pal.edges,
                     shift=align == "first")
    for a, b in zip((fg.values, fg.length, fg.index), (ref.values, ref.length, ref.index),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert 0 < fg.values.shape[0] < cam.width * cam.height  # some rays, not every ray
    occ = SpaceGrids(cfg)(vol, pal.edges[0])
    _, with_grid = sample_view(vol, cam, pal.edges, cfg, align=align, occ=occ)
    np.testing.assert_array_equal(np.asarray(with_grid.values), np.asarray(fg.values))


def test_an_empty_view_is_refused_by_sample_view_only(view):
    vol, pal, cam = view
    above = jnp.asarray([2.0, 3.0], jnp.float32)  # no value reaches the first group
    _, fg = view_foreground(vol, cam, above)
    assert fg.values.shape[0] == 0 and fg.num_rays == cam.width * cam.height
    with pytest.raises(ValueError, match=r"view \(10, 20\) of .* shows no sample of any"):
        sample_view(vol, cam, above, label="(10, 20)")
    with pytest.raises(ValueError, match="view of this camera of"):
        sample_view(vol, cam, above)
    with pytest.raises(ValueError, match="align must be one of"):
        view_foreground(vol, cam, pal.edges, align="last")
