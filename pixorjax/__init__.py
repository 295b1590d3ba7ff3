"""pixorjax: exact, differentiable direct volume rendering with colour groups in JAX,
and fast transfer-function re-rendering by ray classification (PixOrNet+OpNet).

The names below are the small public API; each loads its module on first use, so that
``import pixorjax`` itself imports no JAX. Everything else lives in the layer that owns
it, from pure maths up to the command line (each folder one layer, imports downward only,
checked by the ``layers`` contract in ``pyproject.toml``):

``core`` (volume, camera, TFs, Eq. 1/2/4, metrics, limits) < ``codec`` (the lossless codec)
< ``io`` (files, scenes) < ``renderer`` (jitted DVR factories) < ``cluster`` (k-means,
Algorithm 1) < ``nets`` (PixOrNet/OpNet, MetricNet, SRNet) < ``train`` < ``methods`` (ray
classifiers) < ``eval`` (scoring, reports, timing) < ``apps`` (Viewer, TF fitting) <
``bench`` (benchmarks and experiments) < ``cli``. Subpackages load lazily too:
``pixorjax.renderer.exact`` and ``pixorjax.core.dvr`` import as usual.
"""

import importlib

__version__ = "0.1.0"

# public name -> the module that defines it
_EXPORTS = {
    # apps.clustered
    "cluster_view_for": "pixorjax.apps.clustered",
    "ClusterSettings": "pixorjax.methods.settings",
    "explore_tf": "pixorjax.apps.clustered",
    # apps.fit
    "fit_tf": "pixorjax.apps.fit",
    # apps.viewer
    "Viewer": "pixorjax.apps.viewer",
    # core.camera
    "Camera": "pixorjax.core.camera",
    # core.dvr
    "composite": "pixorjax.core.dvr",
    "recolor": "pixorjax.core.dvr",
    # core.image
    "over_background": "pixorjax.core.image",
    "psnr": "pixorjax.core.image",
    "ssim": "pixorjax.core.image",
    # core.tf
    "default_palette": "pixorjax.core.tf",
    "group_tf": "pixorjax.core.tf",
    "make_tf": "pixorjax.core.tf",
    "Palette": "pixorjax.core.tf",
    "TransferFunction": "pixorjax.core.tf",
    # core.tf_families
    "random_tf": "pixorjax.core.tf_families",
    # core.volume
    "Volume": "pixorjax.core.volume",
    "volume_from_array": "pixorjax.core.volume",
    # io.png
    "save_png": "pixorjax.io.png",
    # io.readers
    "load_volume": "pixorjax.io.readers",
    # io.scenes
    "make_scene": "pixorjax.io.scenes",
    # io.tf_files
    "load_tf": "pixorjax.io.tf_files",
    "save_tf": "pixorjax.io.tf_files",
    # renderer.exact
    "make_render_fn": "pixorjax.renderer.exact",
    "render": "pixorjax.renderer.exact",
    "RenderConfig": "pixorjax.renderer.exact",
    # train.metric
    "train_metric": "pixorjax.train.metric",
    # train.checkpoints
    "load_run": "pixorjax.train.checkpoints",
    # train.runs
    "train_volume": "pixorjax.train.runs",
}
_LAYERS = ("apps", "bench", "cli", "cluster", "codec", "core", "eval", "io", "methods",
           "nets", "renderer", "train")

__all__ = sorted(_EXPORTS, key=str.lower)


def __getattr__(name: str):
    """Load a public name (or a layer subpackage) on first use."""
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    if name in _LAYERS:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS, *_LAYERS})
