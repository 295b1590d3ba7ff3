"""The composed settings of a view and of an evaluation: flat names in and out."""

from __future__ import annotations

import dataclasses

import pytest

from pixorjax.cluster.algorithm1 import MemberSettings
from pixorjax.cluster.clustering import KMeansSettings
from pixorjax.eval.scoring import EVAL_CLUSTER, EvalConfig
from pixorjax.methods.settings import ClusterSettings, FeatureSettings


def test_flat_names_reach_their_part_and_come_back():
    s = ClusterSettings.of(ratio=0.2, kmeans="jax", kmeans_iter=3, kmeans_seed_batch=8,
                           candidates=4, alpha_bins=2, rgb_neighbours=3, probe_tfs=5,
                           fit_views=6, view=(10, 20))
    assert s.kmeans == KMeansSettings("jax", max_iter=3, seed_batch=8, candidates=4)
    assert s.members == MemberSettings(alpha_bins=2, rgb_neighbours=3)
    assert s.features == dataclasses.replace(FeatureSettings(), probe_tfs=5, fit_views=6)
    assert s.view == (10.0, 20.0) and s.ratio == 0.2
    rec = s.record()
    assert (rec["kmeans"], rec["kmeans_iter"], rec["alpha_bins"], rec["fit_views"]) == (
        "jax", 3, 2, 6)
    assert ClusterSettings.of(**rec) == s  # the record is a complete description
    assert len(rec) == len(ClusterSettings().record())  # every field, always


def test_an_evaluation_composes_a_view_and_keeps_its_defaults():
    e = EvalConfig.of(tfs=3, ratio=0.5, kmeans="minibatch", ratios=(0.1,), family="gaussian")
    assert e.cluster == EVAL_CLUSTER.updated(ratio=0.5, kmeans="minibatch")
    assert e.cluster.size == 512 and EvalConfig().cluster.kmeans.method == "kmeans"
    assert (e.tfs, e.ratios, e.family) == (3, (0.1,), "gaussian")
    assert EvalConfig.of(**e.record()) == e
    assert e.updated(alpha_bins=4).cluster.members.alpha_bins == 4
    with pytest.raises(ValueError, match=r"unknown settings \['ratioo'\]"):
        EvalConfig.of(ratioo=0.1)
    with pytest.raises(ValueError, match="kmeans must be a KMeansSettings"):
        ClusterSettings(kmeans="jax")
