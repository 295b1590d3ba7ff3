"""Super-resolution from partially rendered images (paper Sec. 3.5.3, Sec. 5.5, Fig. 6-7):
one namespace for its layers.

- :mod:`pixorjax.render.partial`: the partial images, (a) exact DVR of the sampling
  pattern's rays and (b) the cluster renderer restricted to the pattern;
- :mod:`pixorjax.learn.sr_net`: the network (:class:`SRNet`, bicubic plus a residual);
- :mod:`pixorjax.learn.sr_pairs`: training pairs from one sampling pass a view, the loss;
- :mod:`pixorjax.learn.sr_train`: training and orbax checkpoints;
- :mod:`pixorjax.apps.superres`: latency and quality against the exact DVR, Fig. 6-7;
- :mod:`pixorjax.apps.sr_size`: the network size a scene needs (quality and latency of
  several networks in one run).
"""

from pixorjax.apps.sr_size import (  # noqa: F401
    kept_across,
    plot_size_sweep,
    score_sr_models,
    smallest_at_plateau,
)
from pixorjax.apps.superres import (  # noqa: F401
    evaluate_superres,
    plot_comparison,
    plot_latency,
    spectrum,
    spectrum_report,
    summarize,
)
from pixorjax.learn.sr_net import (  # noqa: F401
    AUX_INPUTS,
    SRConfig,
    SRNet,
    conv_flops,
    create_sr,
    depth_to_space,
    make_sr_fn,
    param_count,
    space_to_depth,
    sr_input,
    upsample,
)
from pixorjax.learn.sr_pairs import (  # noqa: F401
    masked_loss,
    pair_images,
    ssim,
    view_pair_images,
)
from pixorjax.learn.sr_train import (  # noqa: F401
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    LOSSES,
    SSIM_WEIGHT,
    SRTrainConfig,
    aux_index,
    load_sr,
    make_sr_train_step,
    random_views,
    read_sr_config,
    render_training_images,
    save_sr,
    sr_metadata,
    train_sr,
)
from pixorjax.render.partial import (  # noqa: F401
    DEFAULT_CLUSTER,
    DEFAULT_RENDER,
    PartialClusterView,
    cached_partial_exact_fn,
    check_scale,
    lowres_image,
    lowres_pixels,
    make_partial_cluster_fn,
    make_partial_exact_fn,
    partial_cluster,
    partial_cluster_view,
    partial_exact,
    pattern_foreground,
    view_aux,
)
