"""The progressive benchmark (pixorjax.bench.progressive, experiments/progressive_bench.py)
on a tiny view: its JSON holds every field, times are positive fractions of the exact
frame, every refinement ends at the exact image and its curve grows in rays."""

from __future__ import annotations

import itertools
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from pixorjax.bench import progressive as bench
from pixorjax.bench import progressive_summary as summary

EXPERIMENTS = Path(__file__).resolve().parent.parent / "experiments"
VOLUME = "scene:tooth?resolution=32"
ESTIMATORS = ("bound", "check", "random", "spread")


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    sys.path.insert(0, str(EXPERIMENTS))
    import cluster_eval
    import progressive_bench

    out = tmp_path_factory.mktemp("results")
    # the view of tests/test_progressive.py: a run of the suite has compiled it already
    with pytest.MonkeyPatch.context() as mp:  # the script sets the results root: undone
        for name in ("RESULTS", "RUNS", "VOLUMES"):
            mp.setattr(cluster_eval, name, getattr(cluster_eval, name))
        progressive_bench.main(["--volumes", VOLUME, "--sizes", "24", "--tfs", "2",
                                "--steps", "5", "--distance", "4", "--results", str(out)])
    path = out / "progressive" / "scene_tooth_resolution_32_24.json"
    assert path.with_suffix(".png").stat().st_size > 0
    return json.loads(path.read_text())


def test_the_report_holds_every_field(report):
    assert {"config", "machine", "settings", "rays", "clusters", "setup_s"} <= set(report)
    assert report["config"]["tfs"] == 2 and "cpu" in report["machine"]
    assert set(report["families"]) == {"random", "gaussian"}
    for fam in report["families"].values():
        assert len(fam["tfs"]) == 2 and not fam["errors"]
        assert all(not r["errors"] for r in fam["tfs"])
        s = fam["summary"]
        methods = {"cluster", *ESTIMATORS, "recomposite", "exact"}
        assert set(s["time_to_db"]) == set(s["psnr_at"]) == methods
        assert set(s["rays_to_db"]) == set(s["estimator_spearman"]) == set(ESTIMATORS)
        assert set(s["time_to_db"]["check"]) == {"35", "40"}
        assert set(s["psnr_at"]["check"]) == {"1/12", "1/6", "1/3"}
        assert set(s["psnr_at"]["check"]["1/6"]) == {"median", "p5", "min"}
        assert s["estimator_spearman"]["random"] is None
        rho = s["estimator_spearman"]["check"]
        assert rho is None or -1 <= rho <= 1
        assert set(fam["cold"]) == methods and set(s["estimate_error_db"]) == set(ESTIMATORS)
        # VTK's frame on the same view where it is installed (its version), else why not
        assert isinstance(report["vtk"], str)
        if s["vtk_frames"] is not None:
            assert s["vtk_frames"] > 0 and all(r["vtk_s"] > 0 for r in fam["tfs"])


def test_times_are_positive_fractions_of_the_exact_frame(report):
    for fam in report["families"].values():
        s = fam["summary"]
        times = [s["time_to_exact"][m] for m in (*ESTIMATORS, "recomposite")]
        times += [t for m in ESTIMATORS for t in s["time_to_db"][m].values()]
        times += [r["cluster"]["time_s"] / r["exact_s"] for r in fam["tfs"]]
        assert all(0 < t < math.inf for t in times), times
        assert s["time_to_exact"]["exact"] == 1.0 and s["time_to_exact"]["cluster"] is None


def test_refinements_end_exact_and_grow_in_rays(report):
    for fam in report["families"].values():
        for rec in fam["tfs"]:
            assert rec["recomposite"]["psnr"] > 90  # the cache's exact image
            assert rec["cluster"]["psnr"] < 90
            for est in ESTIMATORS:
                run = rec["progressive"][est]
                rays, t = run["rays_refined"], run["elapsed_s"]
                known = np.add(rays, run["rays_bounded"])
                assert rays[0] == 0 and known[-1] == run["rays"] == report["rays"]
                assert all(a < b for a, b in itertools.pairwise(known))
                assert all(a <= b for a, b in itertools.pairwise(t))
                assert run["psnr"][-1] > 90 and run["estimated_psnr"][-1] == math.inf
                assert run["psnr"][0] == pytest.approx(rec["cluster"]["psnr"])


def test_psnr_at_a_time_is_the_last_image_shown():
    curve = {"t": np.array([0.1, 0.3, 0.6]), "psnr": np.array([20.0, 30.0, np.inf]),
             "rays": np.array([0.0, 0.5, 1.0])}
    assert summary.psnr_at(curve, 0.05) == -math.inf
    assert summary.psnr_at(curve, 0.3) == 30.0 and summary.psnr_at(curve, 1.0) == math.inf
    assert summary.first_reaching(curve, 25.0) == 0.3
    assert summary.first_reaching(curve, 25.0, "rays") == 0.5
    assert summary.first_reaching({"t": curve["t"], "psnr": curve["psnr"][:2]}, 35) == math.inf
    assert bench.rank_correlation([1, 2, 3, 4], [10, 30, 20, 40]) == pytest.approx(0.8)
    assert bench.rank_correlation([1, 1, 1], [1, 2, 3]) is None
