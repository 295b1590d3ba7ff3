"""experiments/run_all.py: its config, and that every call it makes parses in the script
it calls (so the driver cannot drift from the scripts). Nothing is run here: the scripts
are the benchmarks, ``run_all.py --quick`` their smoke run."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import pytest

EXPERIMENTS = Path(__file__).resolve().parent.parent / "experiments"
sys.path.insert(0, str(EXPERIMENTS))

import run_all  # noqa: E402

from pixorjax.cli.parser import build_parser as cli_parser  # noqa: E402


def _parser_of(fn):
    """The argparse parser behind a script's ``main`` (or the pixorjax CLI's)."""
    if fn is run_all.pixorjax_main:
        return cli_parser()
    return sys.modules[fn.__module__].build_parser()


def test_overrides_parse_each_field_type():
    cfg = run_all.apply_overrides(run_all.RunAllConfig(), [
        "tfs=7", "train_minutes=0.5", "volumes=scene:tooth", "smoke=true"])
    assert (cfg.tfs, cfg.train_minutes, cfg.volumes, cfg.smoke) == (7, 0.5, "scene:tooth", True)
    assert run_all.apply_overrides(cfg, ["smoke=0"]).smoke is False


@pytest.mark.parametrize("pair", ["tfs", "nope=3", "tfs=many", "smoke=maybe"])
def test_bad_override_names_it(pair):
    with pytest.raises(SystemExit, match="--set"):
        run_all.apply_overrides(run_all.RunAllConfig(), [pair])


@pytest.mark.parametrize("quick", [False, True])
@pytest.mark.parametrize("step", [s for s in run_all.STEPS if s != "train"])
def test_every_call_parses_in_its_script(step, quick, tmp_path):
    cfg = run_all.RunAllConfig(**run_all.QUICK) if quick else run_all.RunAllConfig()
    cfg = dataclasses.replace(cfg, runs=str(tmp_path / "runs"), results=str(tmp_path / "r"))
    calls = run_all.step_calls(step, cfg)
    assert calls
    for label, fn, argv in calls:
        args = _parser_of(fn).parse_args(argv)  # SystemExit(2) on any drift
        if "--results" in argv:
            assert str(args.results) == cfg.results, label
        if quick and "--size" in argv:
            assert args.size <= 64, label  # the smoke run stays small


def test_train_step_trains_only_volumes_without_a_run(tmp_path):
    runs = tmp_path / "runs"
    ckpt = runs / "scene_tooth" / "checkpoint"
    ckpt.mkdir(parents=True)
    (ckpt / "config.json").write_text("{}")
    cfg = dataclasses.replace(run_all.RunAllConfig(), runs=str(runs),
                              volumes="scene:tooth,scene:vertebra", train_minutes=2.0)
    calls = run_all.step_calls("train", cfg)
    assert [label for label, _, _ in calls] == ["pixorjax train scene:vertebra"]
    args = cli_parser().parse_args(calls[0][2])
    assert args.max_minutes == 2.0 and args.out == str(runs / "scene_vertebra")


def test_unknown_step_is_refused(capsys):
    with pytest.raises(SystemExit, match="--only"):
        run_all.main(["--only", "cluster,paint"])


def test_cluster_eval_model_free_runs_keep_the_main_results(tmp_path, monkeypatch):
    """A run of methods that need no model gets none; a run that leaves out methods of an
    existing results file is refused unless its --tag names another file."""
    import json

    import cluster_eval

    assert not cluster_eval.needs_model(("slic", "lowres", "histogram", "probe"))
    assert cluster_eval.needs_model(("slic", "pixornet"))
    monkeypatch.setattr(cluster_eval, "RESULTS", tmp_path)
    args = cluster_eval.build_parser().parse_args(
        ["run", "--methods", "slic", "--size", "256", "--tag", "slic_budget"])
    args.methods = ("slic",)
    assert cluster_eval.results_path("scene:tooth", args) == \
        tmp_path / "cluster" / "scene_tooth_256_slic_budget.json"
    main = tmp_path / "cluster" / "scene_tooth_256.json"
    main.parent.mkdir(parents=True)
    main.write_text(json.dumps({"methods": {"pixornet": {}, "slic": {}}}))
    cluster_eval.check_overwrite(cluster_eval.results_path("scene:tooth", args), ("slic",))
    args.tag = None
    with pytest.raises(SystemExit, match="pixornet"):
        cluster_eval.check_overwrite(cluster_eval.results_path("scene:tooth", args), ("slic",))
    cluster_eval.check_overwrite(main, ("pixornet", "slic", "probe"))  # a full re-run
    with pytest.raises(SystemExit):
        cluster_eval.main(["run", "--tag", "a/b", "--methods", "slic"])


def test_embedding_eval_tagged_runs_are_kept_apart_and_merged(tmp_path, monkeypatch):
    """A run that would drop methods of the main report is refused before any work; a
    --tag writes beside it, and report --merge puts the tagged methods into the tables."""
    import json

    import cluster_eval
    import embedding_eval

    monkeypatch.setattr(cluster_eval, "RESULTS", tmp_path)
    monkeypatch.setattr(cluster_eval, "RUNS", tmp_path / "runs")  # no PixOrNet run here
    args = embedding_eval.build_parser().parse_args(["run", "--size", "512", "--tag", "pix"])
    args.methods = ("probe",)
    assert embedding_eval._path("scene:tooth", args) == \
        tmp_path / "embedding" / "scene_tooth_512_pix.json"
    folder = tmp_path / "embedding"
    folder.mkdir()

    def rep(methods, psnr):
        return {"volume": "scene:tooth", "config": {"seed": 0}, "sweep": [], "errors": {},
                "rays": {"ratio": 0.085, "rendered": 10},
                "methods": {m: {"psnr": [psnr] * 3, "rays_cast": 10} for m in methods},
                "timing_s": {"dvr": 1.0, **{m: 0.1 for m in methods}}}

    (folder / "scene_tooth_512.json").write_text(json.dumps(rep(["probe", "metric"], 40.0)))
    with pytest.raises(SystemExit, match="metric"):
        embedding_eval.main(["run", "--size", "512", "--volumes", "scene:tooth",
                             "--methods", "probe", "--results", str(tmp_path)])
    (folder / "scene_tooth_512_pix.json").write_text(json.dumps(rep(["pixornet"], 30.0)))
    args = embedding_eval.build_parser().parse_args(
        ["report", "--size", "512", "--volumes", "scene:tooth", "--merge", "pix"])
    args.volumes = ["scene:tooth"]
    (merged,) = embedding_eval._reports(args)
    assert set(merged["methods"]) == {"probe", "metric", "pixornet"}
    assert merged["methods"]["pixornet"]["psnr"] == [30.0] * 3
    with pytest.raises(SystemExit):
        embedding_eval.main(["report", "--merge", "../x"])


def test_rerender_parts_writes_every_part_and_its_report(tmp_path, capsys):
    """The re-render's parts on a tiny view: every part timed, the images of a row agree,
    and --report turns the JSON into the README table."""
    import json

    import rerender_parts

    rerender_parts.main(["--volumes", "scene:tooth", "--size", "24", "--tfs", "1",
                         "--repeats", "1", "--results", str(tmp_path)])
    out = json.loads((tmp_path / "rerender_parts_24.json").read_text())
    assert out["errors"] == {}
    v = out["volumes"][0]
    assert set(v["parts"]) == set(rerender_parts.PARTS) and v["max_abs_diff"] < 1e-6
    assert v["eq4_bound"] <= v["scene_n"]
    capsys.readouterr()
    rerender_parts.main(["--report", str(tmp_path / "rerender_parts_24.json")])
    assert "| scene:tooth | 24 |" in capsys.readouterr().out


def test_bench_scale_writes_its_summary(tmp_path, monkeypatch, capsys):
    """Two tiny points, each in its own process (one device; the rays sharded over 2
    simulated devices): the JSON's summary keys, the sharded image against one device,
    the chart, and --report."""
    import json

    import bench_scale

    pts = [{"spec": "scene:tooth?resolution=16", "size": 16, "mode": "single", "devices": 1,
            "kind": "size"},
           {"spec": "scene:tooth?resolution=16", "size": 16, "mode": "bricked", "devices": 2,
            "kind": "devices"}]
    monkeypatch.setattr(bench_scale, "plan", lambda quick: pts)
    out = tmp_path / "scale.json"
    bench_scale.main(["--out", str(out)])
    rep = json.loads(out.read_text())
    assert [p.get("error") for p in rep["points"]] == [None, None]
    s = rep["summary"]
    assert s["devices"] == [1, 2] and s["volume_shape"] == [16, 12, 12]
    assert s["sharded_max_abs_diff"] < 1e-5 and s["peak_within_budget"]
    assert s["peak_rss_bytes"] >= rep["points"][0]["peak_rss_load_bytes"] > 0
    assert out.with_suffix(".png").is_file()
    capsys.readouterr()
    bench_scale.main(["--report", str(out)])
    assert "| tooth?resolution=16 | 2 | bricked | 16 |" in capsys.readouterr().out


def test_superres_eval_targets_count_each_volume(tmp_path):
    import json

    import superres_eval

    def rep(gain, gap, total, **extra):
        t = {"total_b_cluster": total, "full_dvr": 0.1}
        sc = {"sr_a": {"psnr": 30.0 + gain}, "bicubic_a": {"psnr": 30.0},
              "sr_b": {"psnr": 30.0 + gain + gap}, **extra.pop("scores", {})}
        return {"volume": "v", "sr": {"2": {"train_seconds": 100.0}},
                "summary": {"2": {"median_scores": sc, "median_time_s": t, **extra}}}

    def write(*reps):
        for name, r in zip("abc", reps, strict=False):
            (tmp_path / f"{name}_256.json").write_text(json.dumps(r))
        return superres_eval.targets(tmp_path, 256)

    md = write(rep(1.6, -0.1, 0.05), rep(1.4, -0.6, 0.2))
    assert "| v | 2 | +1.60 |  | -0.10 | 100 | 0.50 |" in md
    assert "x2: SR(a) >= bicubic(a) + 1.5 dB: 1 of 2 volumes" in md
    assert "x2: SR(b) within 0.5 dB of SR(a): 1 of 2 volumes" in md
    assert "x2: total latency (b) below the full-res DVR: 1 of 2 volumes" in md
    # round-robin runs: the median of the pairs' ratios wins over the medians' ratio;
    # runs with the mask also give the gain over bicubic times the mask
    md = write(rep(1.6, -0.1, 0.05, scores={"bicubic_masked_a": {"psnr": 30.5}}),
               rep(1.4, -0.6, 0.2, median_ratio={"total_b_cluster_over_full_dvr": 0.9}))
    assert "| v | 2 | +1.60 | +1.10 | -0.10 | 100 | 0.50 |" in md
    assert "| v | 2 | +1.40 |  | -0.60 | 100 | 0.90 |" in md
    assert "x2: total latency (b) below the full-res DVR: 2 of 2 volumes" in md
    assert "x2: training <= 20 minutes: 2 of 2 volumes" in md


@pytest.mark.parametrize("scales", ["3", "2,x"])
def test_superres_eval_refuses_bad_scales_before_any_work(scales, capsys):
    import superres_eval

    with pytest.raises(SystemExit):
        superres_eval.main(["--scales", scales, "--size", "256"])
    assert "--scales: " in capsys.readouterr().err


def test_mutation_state_is_saved_and_restored_only_where_mutmut_has_none(tmp_path,
                                                                          monkeypatch):
    # a full mutmut run spans several calls and machines: its verdicts go into the repo
    # and come back only where mutants/ has none (never over newer verdicts); a module is
    # its path under pixorjax/, kept in the same folders in both places
    import mutation

    monkeypatch.setattr(mutation, "REPO", tmp_path)
    monkeypatch.setattr(mutation, "STATE", tmp_path / "state")
    monkeypatch.setattr(mutation, "STATS", tmp_path / "mutants" / "mutmut-stats.json")
    assert not mutation.save_state("core/dvr") and not mutation.restore_state("core/dvr")
    meta = tmp_path / "mutants" / "pixorjax" / "core" / "dvr.py.meta"
    meta.parent.mkdir(parents=True)
    meta.write_text('{"exit_code_by_key": {"a": 1, "b": null}}')
    (tmp_path / "mutants" / "mutmut-stats.json").write_text('{"tests": 1}')
    assert mutation.save_state("core/dvr")
    assert (tmp_path / "state" / "mutmut-stats.json").read_text() == '{"tests": 1}'
    assert (tmp_path / "state" / "core" / "dvr.py.meta").read_text() == meta.read_text()
    assert not mutation.restore_state("core/dvr")  # mutants/ has its own: kept
    meta.write_text('{"exit_code_by_key": {"a": 1, "b": 0}}')
    assert mutation.unchecked("core/dvr") == []
    meta.unlink()
    (tmp_path / "mutants" / "mutmut-stats.json").unlink()
    assert mutation.unchecked("core/dvr") == ["pixorjax.core.dvr.*"]
    assert mutation.restore_state("core/dvr")
    assert mutation.unchecked("core/dvr") == ["b"]  # the saved state, not the later edit
    assert (tmp_path / "mutants" / "mutmut-stats.json").read_text() == '{"tests": 1}'


def test_mutation_modules_follow_only_mutate_and_have_their_tests(capsys):
    # a module is its path under pixorjax/ (as --modules takes it), each one mutmut
    # mutates, each with the test files that recheck runs, its mutants' keys dotted
    import tomllib

    import mutation

    config = tomllib.loads((mutation.REPO / "pyproject.toml").read_text())["tool"]["mutmut"]
    assert sorted(f"pixorjax/{m}.py" for m in mutation.MODULES) == sorted(config["only_mutate"])
    for mod in mutation.MODULES:
        assert (mutation.REPO / "pixorjax" / f"{mod}.py").is_file()
        assert all((mutation.REPO / t).is_file() for t in mutation.RECHECK_TESTS[mod])
    assert mutation.dotted("cluster/algorithm1") == "pixorjax.cluster.algorithm1"
    for (old, _), (new, _) in mutation.MOVED.items():
        assert {old, new} <= set(mutation.MODULES)
    with pytest.raises(SystemExit):
        mutation.main(["report", "--modules", "core/dvr,dvr"])
    err = capsys.readouterr().err
    assert "--modules: give some of core/dvr, cluster/clustering," in err
    assert err.rstrip().endswith("got dvr")


def test_mutation_saved_state_and_triage_name_the_modules_of_today():
    # the verdicts kept in the repo, the triage and the recheck results use the names of
    # MODULES (a module that moves or splits needs its keys converted, or they are lost)
    import json

    import mutation

    prefixes = {mutation.dotted(m): m for m in mutation.MODULES}
    for meta in sorted(mutation.STATE.rglob("*.py.meta")):
        mod = meta.relative_to(mutation.STATE).as_posix().removesuffix(".py.meta")
        assert mod in mutation.MODULES, meta
        data = json.loads(meta.read_text())
        for field, d in data.items():
            if field != "hash_by_function_name":
                assert all(k.startswith(mutation.dotted(mod) + ".x_") for k in d), field
    stats = json.loads((mutation.STATE / "mutmut-stats.json").read_text())
    assert all(k.rpartition(".x_")[0] in prefixes
               for k in stats["tests_by_mangled_function_name"])
    triage = json.loads(mutation.TRIAGE.read_text())
    assert {t["module"] for t in triage} <= set(mutation.MODULES)
    recheck = json.loads(mutation.RECHECK.read_text())
    assert all(k.rpartition(".x_")[0] in prefixes for k in recheck)
    for path in mutation.RESULTS.glob("mutation_sample*.json"):
        for mod, keys in json.loads(path.read_text())["keys"].items():
            assert {k.rpartition(".x_")[0] for k in keys} <= {mutation.dotted(mod)}, path
            assert mod in mutation.MODULES, path


def test_bench_import_times_this_checkout_in_fresh_processes(tmp_path, capsys, monkeypatch):
    import json

    import bench_import

    out = tmp_path / "import.json"
    monkeypatch.setattr(sys, "argv", ["bench_import.py", "--out", str(out), "--rounds", "1"])
    bench_import.main()
    rep = json.loads(out.read_text())
    (summary,) = rep["summary"].values()
    assert summary["modules"] == 1 and summary["jax_loaded"] is False  # lazy: nothing else
    assert 0 < summary["import_s_median"] < summary["first_name_s_median"]
    assert "import" in capsys.readouterr().out
