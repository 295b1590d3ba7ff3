"""The learned ray embeddings beyond the paper's PixOrNet, as registered classifiers."""

from __future__ import annotations

from pixorjax.methods.base import Classifier, register


class Metric(Classifier):
    """k-means on the latent of a :class:`~pixorjax.nets.metric.MetricNet` (a latent
    trained so that its distances follow the rays' RGB differences under random TFs)."""

    name, needs = "metric", ("metric",)

    def features(self, view):
        return view.model("metric").embed(view.fg, view.render_config)


register(Metric())
