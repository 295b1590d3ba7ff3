"""Shared fixtures: one tiny procedural view for the clustering and baseline tests."""

from __future__ import annotations

import pytest

import pixorjax as pj
from pixorjax.renderer import RenderConfig, cached_fn, foreground, make_sample_fn


@pytest.fixture(scope="module")
def view():
    """(volume, palette, camera, foreground samples) of a 16-voxel tooth, 16x14 pixels."""
    vol = pj.make_scene("tooth", resolution=16, seed=0)
    pal = pj.default_palette(vol)
    cam = pj.Camera.orbit(25.0, 15.0, 3.5, size=(16, 14))
    fg = foreground(cached_fn(make_sample_fn, RenderConfig())(vol, cam, pal.edges), pal.edges)
    return vol, pal, cam, fg
