"""pixorjax: exact, differentiable direct volume rendering with colour groups in JAX,
and fast transfer-function re-rendering by ray classification (PixOrNet+OpNet)."""

from pixorjax.applications import (
    ClusteredView,
    ClusterSettings,
    cluster_view_for,
    explore_tf,
    slic_view_for,
)
from pixorjax.apps import Viewer
from pixorjax.camera import Camera, Rays, generate_rays, intersect_box, sphere_views
from pixorjax.cluster import cluster_rays, make_cluster_render_fns
from pixorjax.compress import (
    CodecError,
    cluster_ids,
    decode_image,
    decode_stream,
    encode_image,
    encode_stream,
    rgba_to_ids,
    to_rgba,
)
from pixorjax.data import PatternConfig, collect_patterns
from pixorjax.dvr import (
    composite,
    eq4_transmittance,
    fast_pow,
    group_contributions,
    group_counts,
    recolor,
    trilinear,
)
from pixorjax.evaluate import make_network_render_fn
from pixorjax.fit import FitFns, fit_tf, make_fit_fns
from pixorjax.image import over_background, psnr, save_png, ssim
from pixorjax.learn import MetricConfig, MetricNet, train_metric
from pixorjax.models import ModelConfig, PixOrOpNet, create_model
from pixorjax.pipeline import EvalConfig, evaluate_view
from pixorjax.readers import load_volume
from pixorjax.render import (
    BrickedVolume,
    device_mesh,
    make_bricked_render_fn,
    make_sharded_render_fn,
    shard_volume,
)
from pixorjax.renderer import (
    ForegroundSamples,
    RenderConfig,
    ViewSamples,
    foreground,
    make_contributions_fn,
    make_recomposite_fn,
    make_render_fn,
    make_render_rays_fn,
    make_sample_fn,
    render,
)
from pixorjax.scenes import SCENE_NAMES, make_scene
from pixorjax.superres import (
    SRConfig,
    SRNet,
    SRTrainConfig,
    create_sr,
    load_sr,
    make_partial_cluster_fn,
    make_partial_exact_fn,
    train_sr,
)
from pixorjax.tf import (
    Palette,
    TransferFunction,
    classify,
    default_palette,
    family_tf,
    gaussian_tf,
    group_mean_alpha,
    group_tf,
    load_paraview_colors,
    load_tf,
    make_tf,
    random_gaussian_tf,
    random_tf,
    save_tf,
)
from pixorjax.train import TrainConfig, load_checkpoint, load_run, train_volume
from pixorjax.volume import Volume, VolumeError, volume_from_array

__version__ = "0.1.0"

__all__ = [
    "BrickedVolume", "Camera", "ClusterSettings", "ClusteredView", "CodecError", "EvalConfig",
    "FitFns",
    "ForegroundSamples", "MetricConfig", "MetricNet", "ModelConfig", "Palette",
    "PatternConfig", "PixOrOpNet",
    "Rays", "RenderConfig", "SCENE_NAMES", "SRConfig", "SRNet", "SRTrainConfig", "TrainConfig",
    "TransferFunction", "ViewSamples",
    "Viewer", "Volume", "VolumeError", "classify", "cluster_ids", "cluster_rays",
    "cluster_view_for",
    "collect_patterns",
    "composite",
    "create_model", "create_sr", "decode_image", "decode_stream", "encode_image",
    "encode_stream",
    "evaluate_view", "explore_tf",
    "default_palette", "device_mesh", "eq4_transmittance", "family_tf", "fast_pow", "fit_tf",
    "foreground",
    "gaussian_tf",
    "generate_rays", "group_contributions", "group_counts", "group_mean_alpha", "group_tf",
    "intersect_box",
    "load_checkpoint", "load_paraview_colors", "load_run", "load_sr", "load_tf", "load_volume",
    "make_bricked_render_fn", "make_contributions_fn",
    "make_cluster_render_fns", "make_fit_fns", "make_network_render_fn",
    "make_partial_cluster_fn",
    "make_partial_exact_fn",
    "make_recomposite_fn", "make_render_fn", "make_render_rays_fn", "make_sample_fn", "make_scene",
    "make_sharded_render_fn",
    "make_tf", "over_background", "psnr", "random_gaussian_tf", "random_tf", "recolor",
    "render", "rgba_to_ids",
    "save_png", "save_tf", "shard_volume", "slic_view_for",
    "sphere_views", "ssim", "to_rgba", "train_metric", "train_sr", "train_volume", "trilinear",
    "volume_from_array",
]
