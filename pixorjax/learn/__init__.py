"""Learned ray embeddings beyond the paper's PixOrNet (issue 14): :mod:`.metric`, a latent
trained so that its distances follow the rays' pixel differences under random TFs."""

from pixorjax.learn.metric import MetricConfig, MetricNet, rgb_features, train_metric

__all__ = ["MetricConfig", "MetricNet", "rgb_features", "train_metric"]
