"""Tests for the command line (pixorjax.cli), run in-process through ``main([...])``.

Tiny inputs only: a 24-voxel tooth scene and 32x24 (or smaller) images. Compilation
dominates the run time, so the tests share a few shapes and settings (the CLI caches its
jitted functions per configuration, and XLA reuses them for equal shapes).
"""

from __future__ import annotations

import json

import pytest
from PIL import Image

from pixorjax import __version__
from pixorjax.cli import main

TOOTH = "scene:tooth?resolution=24"
SIZE = "32,24"
DEMO_ARGS = ["--scene", TOOTH, "--views", "2", "--tfs", "2", "--size", "24", "--seed", "1",
             "--eval-size", "24", "--eval-tfs", "2", "--ratios", "0.3"]
DEMO_TRAIN = ["--train-seconds", "1", "--train-cases", "1200"]  # a tiny model, one epoch


def _render(tmp_path, name, *extra, volume=TOOTH):
    out = tmp_path / name
    rc = main(["render", volume, "--size", SIZE, "--out", str(out), *extra])
    assert rc == 0
    return out


def _one_line_error(err: str) -> str:
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "error:" in lines[0]
    return lines[0]


# --------------------------------------------------------------------------- render


def test_render_writes_png_of_requested_size(tmp_path, capsys):
    out = tmp_path / "img.png"
    assert main(["render", TOOTH, "--size", SIZE, "--out", str(out)]) == 0
    with Image.open(out) as im:
        assert im.format == "PNG"
        assert im.size == (32, 24)
        assert im.mode == "RGB"
        assert im.getextrema() != ((0, 0), (0, 0), (0, 0))  # something was drawn
    stdout = capsys.readouterr().out
    assert str(out) in stdout
    assert " s " in stdout or " s (" in stdout  # the render time


def test_random_tf_is_deterministic(tmp_path):
    a = _render(tmp_path, "a.png", "--random-tf", "7")
    b = _render(tmp_path, "b.png", "--random-tf", "7")
    c = _render(tmp_path, "c.png", "--random-tf", "8")
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes()


def test_save_tf_then_tf_reproduces_the_image(tmp_path):
    tf_path = tmp_path / "used.json"
    a = _render(tmp_path, "a.png", "--random-tf", "3", "--save-tf", str(tf_path))
    assert json.loads(tf_path.read_text())["format"] == "pixorjax-tf"
    b = _render(tmp_path, "b.png", "--tf", str(tf_path))
    assert a.read_bytes() == b.read_bytes()


def test_default_tf_can_be_saved_and_reused(tmp_path):
    tf_path = tmp_path / "default.json"
    a = _render(tmp_path, "a.png", "--save-tf", str(tf_path))
    b = _render(tmp_path, "b.png", "--tf", str(tf_path))
    assert a.read_bytes() == b.read_bytes()


def test_tf_with_other_groups_or_edges_is_usable(tmp_path, capsys):
    tf3 = tmp_path / "three.json"
    _render(tmp_path, "a.png", "--random-tf", "1", "--groups", "3", "--save-tf", str(tf3))
    assert len(json.loads(tf3.read_text())["colors"]) == 3
    # A TF with 3 groups on the tooth (whose palette has 9), and --groups disagreeing.
    _render(tmp_path, "b.png", "--tf", str(tf3), "--groups", "5")
    assert "ignored" in capsys.readouterr().err
    # A TF whose edges differ from the volume's palette (e.g. made for another volume):
    # its own edges are used.
    tf9, tf_other = tmp_path / "nine.json", tmp_path / "other.json"
    a = _render(tmp_path, "c.png", "--random-tf", "2", "--save-tf", str(tf9))
    d = json.loads(tf9.read_text())
    d["edges"] = [0.3 + 0.07 * k for k in range(len(d["edges"]))]
    tf_other.write_text(json.dumps(d))
    b = _render(tmp_path, "d.png", "--tf", str(tf_other))
    assert a.read_bytes() != b.read_bytes()


def test_render_camera_and_background_options(tmp_path):
    out = _render(tmp_path, "o.png", "--view=-30,-20", "--ortho", "--background", "1,1,1",
                  "--step", "2", "--early-stop", "0.01", "--fov", "50", "--distance", "3")
    with Image.open(out) as im:
        assert im.getpixel((0, 0)) == (255, 255, 255)  # corner ray misses: background


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--view", "30"], "--view"),
        (["--view", "a,b"], "--view"),
        (["--view", "0,90"], "--view"),
        (["--size", "0,32"], "--size"),
        (["--size", "32x32"], "--size"),
        (["--background", "1,0"], "--background"),
        (["--background", "2,0,0"], "--background"),
        (["--step", "0"], "--step"),
        (["--step", "-1"], "--step"),
        (["--early-stop", "1"], "--early-stop"),
        (["--groups", "0"], "--groups"),
        (["--fov", "180"], "--fov"),
        (["--distance", "0"], "--distance"),
        (["--random-tf", "x"], "--random-tf"),
        (["--alpha-max", "0"], "--alpha-max"),
        (["--tf", "t.json", "--random-tf", "1"], "--random-tf"),
    ],
)
def test_render_bad_options(tmp_path, capsys, args, named):
    rc = main(["render", TOOTH, "--out", str(tmp_path / "x.png"), *args])
    assert rc == 2
    line = _one_line_error(capsys.readouterr().err)
    assert named in line
    assert not (tmp_path / "x.png").exists()


def test_render_missing_out(capsys):
    assert main(["render", TOOTH]) == 2
    assert "--out" in _one_line_error(capsys.readouterr().err)


def _bad_tf_files(tmp_path):
    (tmp_path / "notjson.json").write_text("{ not json")
    (tmp_path / "wrong.json").write_text(json.dumps({"format": "something-else"}))
    (tmp_path / "short.json").write_text(json.dumps(
        {"format": "pixorjax-tf", "version": 1, "edges": [0.1, 0.5, 1.0],
         "colors": [[1, 0, 0]], "alpha_range": [[0, 1]], "control": [[0, 1]]}))


@pytest.mark.parametrize(
    ("volume", "extra", "named"),
    [
        ("{tmp}/missing_8x8x8_uint8.raw", [], "missing_8x8x8_uint8.raw"),
        ("{tmp}/volume.xyz", [], "volume.xyz"),
        ("scene:nope", [], "nope"),
        ("scene:tooth?res=3", [], "res"),
        ("scene:tooth?resolution=4", [], "scene:tooth?resolution=4"),
        (TOOTH, ["--tf", "{tmp}/absent.json"], "absent.json"),
        (TOOTH, ["--tf", "{tmp}/notjson.json"], "notjson.json"),
        (TOOTH, ["--tf", "{tmp}/wrong.json"], "wrong.json"),
        (TOOTH, ["--tf", "{tmp}/short.json"], "short.json"),
    ],
)
def test_render_bad_files(tmp_path, capsys, volume, extra, named):
    _bad_tf_files(tmp_path)
    (tmp_path / "volume.xyz").write_bytes(b"\0" * 64)
    fill = lambda s: s.replace("{tmp}", str(tmp_path))
    rc = main(["render", fill(volume), "--out", str(tmp_path / "x.png"),
               *[fill(a) for a in extra]])
    assert rc == 2
    line = _one_line_error(capsys.readouterr().err)
    assert line.startswith("pixorjax: error:")
    assert named in line
    assert not (tmp_path / "x.png").exists()


def test_render_out_is_a_directory(tmp_path, capsys):
    assert main(["render", TOOTH, "--size", "8,8", "--out", str(tmp_path)]) == 2
    assert "--out" in _one_line_error(capsys.readouterr().err)


def test_render_writes_through_a_symlink_and_refuses_a_fifo(tmp_path, capsys):
    import os
    import stat

    real = tmp_path / "images" / "real.png"
    real.parent.mkdir()
    link = tmp_path / "link.png"
    link.symlink_to(real)
    assert main(["render", TOOTH, "--size", "8,8", "--out", str(link)]) == 0
    assert link.is_symlink() and Image.open(real).size == (8, 8)
    fifo = tmp_path / "pipe.png"
    os.mkfifo(fifo)
    capsys.readouterr()
    # refused before any work, never replaced (a device node the same way: not tried
    # here, where a broken check would replace /dev/null)
    assert main(["render", TOOTH, "--size", "8,8", "--out", str(fifo)]) == 2
    assert "not a regular file" in _one_line_error(capsys.readouterr().err)
    assert stat.S_ISFIFO(fifo.stat().st_mode)
    # compress and decompress refuse it the same way
    assert main(["compress", str(real), "-o", str(fifo)]) == 2
    assert "not a regular file" in _one_line_error(capsys.readouterr().err)
    assert main(["decompress", str(real), "-o", str(fifo)]) == 2
    assert "not a regular file" in _one_line_error(capsys.readouterr().err)
    assert stat.S_ISFIFO(fifo.stat().st_mode)


def test_render_checks_every_output_before_the_work(tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("x")
    out = tmp_path / "x.png"
    rc = main(["render", TOOTH, "--size", "8,8", "--out", str(out), "--save-tf",
               str(afile / "tf.json")])
    assert rc == 2
    line = _one_line_error(capsys.readouterr().err)
    assert "--save-tf" in line and f"{afile} is a file, not a folder" in line
    assert not out.exists()  # the PNG was not written first
    assert main(["render", TOOTH, "--size", "8,8", "--out", str(afile / "x.png")]) == 2
    assert "is a file, not a folder" in _one_line_error(capsys.readouterr().err)


def test_no_command_and_unknown_command(capsys):
    assert main([]) == 2
    _one_line_error(capsys.readouterr().err)
    assert main(["paint"]) == 2
    assert "paint" in _one_line_error(capsys.readouterr().err)


# --------------------------------------------------------------------------- demo


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """One tiny demo run (it trains its model: the shipped one is of the full-size
    scene): (output folder, stdout)."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("demo") / "demo"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["demo", "--out", str(out), *DEMO_ARGS, *DEMO_TRAIN]) == 0
    return out, buf.getvalue()


def test_demo_tiny(demo_run):
    out, stdout = demo_run
    assert stdout.strip().splitlines()[-1] == str(out.resolve())
    assert "the shipped one does not fit" in stdout  # the 24-voxel scene is not its scene
    for i in range(2):
        for j in range(2):
            with Image.open(out / f"view{i}_tf{j}.png") as im:
                assert im.size == (24, 24)
    assert (out / "tf0.json").is_file() and (out / "tf1.json").is_file()
    assert not list(out.glob("*.tmp"))
    report = json.loads((out / "report.json").read_text())
    assert report["scene"] == "scene:tooth"
    assert report["volume_shape_zyx"] == [24, 18, 18]
    assert len(report["palette_edges"]) == report["groups"] + 1
    assert report["samples_per_ray"] > 1
    assert report["image_size"] == [24, 24]
    assert len(report["views"]) == 2
    assert len(report["images"]) == 4
    for img in report["images"]:
        assert {"file", "azimuth", "elevation", "tf", "render_s",
                "background_fraction"} <= img.keys()
        assert (out / img["file"]).is_file() and (out / img["tf"]).is_file()
        assert img["render_s"] > 0
        assert 0.0 <= img["background_fraction"] <= 1.0
    assert 0.0 < report["views"][0]["background_fraction"] < 1.0  # corners miss, centre hits
    rc_ = report["recolor_check"]
    assert rc_["max_abs_diff_recomposite"] < 1e-4  # Eq. 2 == exact recomposite
    assert rc_["fraction_over_tol"] <= 0.01  # full render: only edge-rounding outliers
    assert rc_["recolor_s"] > 0 and rc_["full_render_s"] > 0
    assert rc_["speedup_vs_full"] > 0


def test_demo_pipeline(demo_run):
    """Step 3: the model, Algorithm 1 against SLIC and low-res, images, charts, report."""
    out, _ = demo_run
    report = json.loads((out / "report.json").read_text())
    pl = report["pipeline"]
    assert pl["model"]["trained_here"] and (out / "model" / "checkpoint" / "config.json").is_file()
    assert set(pl["summary"]) == {"pixornet", "slic", "lowres"}
    ev = pl["evaluation"]
    fg = ev["rays"]["total"] - ev["rays"]["background"]
    assert ev["methods"]["pixornet"]["rays_cast"] == ev["rays"]["rendered"] == round(0.085 * fg)
    assert [r["rays"]["ratio"] for r in ev["sweep"]] == [0.3]
    for name in ("exact", "pixornet", "slic", "lowres"):
        with Image.open(out / f"classified_{name}.png") as im:
            assert im.size == (24, 24)
    for name in ("classified_comparison.png", "fig4_psnr_vs_rays.png", "speed_accuracy.png"):
        assert name in pl["figures"] and (out / name).stat().st_size > 0
    assert "Table 4" in (out / "report.md").read_text()
    for v in pl["summary"].values():
        assert len(ev["methods"]) == 3 and v["time_s"] > 0 and v["psnr"]["median"] > 10


def test_demo_same_seed_same_images(demo_run, tmp_path, capsys):
    """A second run, with the first run's model (--model): the same renders and TFs."""
    a, _ = demo_run
    b = tmp_path / "b"
    assert main(["demo", "--out", str(b), *DEMO_ARGS, "--model", str(a / "model")]) == 0
    assert "model: " + str(a / "model" / "checkpoint") in capsys.readouterr().out
    for name in ("view1_tf1.png", "tf1.json", "classified_exact.png"):
        assert (a / name).read_bytes() == (b / name).read_bytes()
    ra, rb = (json.loads((d / "report.json").read_text())["pipeline"]["evaluation"]
              for d in (a, b))
    assert ra["methods"]["pixornet"]["psnr"] == pytest.approx(rb["methods"]["pixornet"]["psnr"])


def test_demo_model_mismatch(demo_run, tmp_path, capsys):
    """--model of another scene is refused with the reason, before any work."""
    a, _ = demo_run
    assert main(["demo", "--out", str(tmp_path / "c"), *DEMO_ARGS, "--groups", "3",
                 "--model", str(a / "model")]) == 2
    assert "does not match the scene" in _one_line_error(capsys.readouterr().err)


def test_shipped_demo_model_fits_the_default_scene():
    """``make demo`` on a fresh clone loads the shipped checkpoint instead of training."""
    import pixorjax as pj
    from pixorjax.cli.demo import DEMO_MODEL, DemoConfig
    from pixorjax.train import checkpoints

    cfg = DemoConfig()
    vol = pj.load_volume(cfg.scene)
    model, conf = checkpoints.load_checkpoint(
        DEMO_MODEL, checkpoints.scene_metadata(vol, pj.default_palette(vol, cfg.groups), cfg.step))
    assert model.cfg.samples == vol.max_samples(cfg.step)
    assert conf["history"] and not (DEMO_MODEL / "state").exists()


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--views", "0"], "--views"),
        (["--tfs", "-2"], "--tfs"),
        (["--size", "0"], "--size"),
        (["--scene", "scene:nope"], "nope"),
        (["--ratios", "0.1,2"], "--ratios"),
        (["--eval-tfs", "0"], "--eval-tfs"),
        (["--train-seconds", "-1"], "--train-seconds"),
        (["--model", "/nonexistent/model"], "nonexistent"),
    ],
)
def test_demo_bad_input(tmp_path, capsys, args, named):
    assert main(["demo", "--out", str(tmp_path / "d"), *args]) == 2
    assert named in _one_line_error(capsys.readouterr().err)


# --------------------------------------------------------------------------- info, version


def test_info_prints_shape(capsys):
    assert main(["info", TOOTH]) == 0
    out = capsys.readouterr().out
    assert "24 x 18 x 18" in out
    for word in ("dtype", "value range", "spacing", "box", "background", "palette",
                 "samples/ray"):
        assert word in out


def test_info_missing_file(tmp_path, capsys):
    assert main(["info", str(tmp_path / "nothing.npy")]) == 2
    assert "nothing.npy" in _one_line_error(capsys.readouterr().err)


def test_version(capsys):
    assert main(["--version"]) == 0
    assert __version__ in capsys.readouterr().out


# --------------------------------------------------------------------------- train

TRAIN_ARGS = ["train", "scene:tooth?resolution=16", "--views", "2", "--size", "10",
              "--num-cases", "600", "--batch", "100", "--widths", "4,4,8", "--opnet-widths",
              "8", "--lr-pixornet", "3e-3", "--lr-opnet", "3e-3", "--eval-tfs", "2",
              "--eval-size", "12"]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """One tiny 'pixorjax train' run (2 epochs, scored), shared by the train and
    evaluate tests; returns (run folder, what it printed)."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("trainrun") / "run"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main([*TRAIN_ARGS, "--out", str(out), "--epochs", "2"]) == 0
    return out, buf.getvalue()


@pytest.mark.xdist_group("tiny_run")  # one worker trains the shared run
def test_train_tiny_then_resume(tiny_run, tmp_path, capsys):
    import shutil

    run, printed = tiny_run
    for name in ("run.json", "patterns.npy", "checkpoint/config.json", "report.json"):
        assert (run / name).exists(), name
    report = json.loads((run / "report.json").read_text())
    assert report["epochs"] == 2 and report["unique_patterns"] > 0
    assert 0 < report["table2"]["mean"] < 1
    assert len(report["table3"]["images"]) == 2 * 2  # 2 views x 2 TFs
    assert "Table 3: PSNR median" in printed
    out = tmp_path / "run"
    shutil.copytree(run, out)
    assert main([*TRAIN_ARGS, "--out", str(out), "--epochs", "3", "--resume",
                 "--no-eval"]) == 0
    conf = json.loads((out / "checkpoint" / "config.json").read_text())
    assert [h["epoch"] for h in conf["history"]] == [0, 1, 2]
    # Resuming with another model is refused, with the reason, before any work.
    capsys.readouterr()
    rc = main([*TRAIN_ARGS, "--out", str(out), "--resume", "--widths", "4,4,4"])
    assert rc == 2
    assert "widths" in _one_line_error(capsys.readouterr().err)


@pytest.mark.parametrize(("args", "named"), [
    (["--widths", "4,0"], "--widths"),
    (["--num-cases", "0"], "--num-cases"),
    (["--align", "middle"], "--align"),
])
def test_train_bad_options(tmp_path, capsys, args, named):
    rc = main([*TRAIN_ARGS, "--out", str(tmp_path / "r"), *args])
    assert rc == 2
    assert named in _one_line_error(capsys.readouterr().err)


def test_train_out_is_a_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main([*TRAIN_ARGS, "--out", str(f)]) == 2
    assert str(f) in _one_line_error(capsys.readouterr().err)


# --------------------------------------------------------------------------- evaluate

@pytest.mark.xdist_group("tiny_run")  # one worker trains the shared run
def test_evaluate_tiny(tiny_run, tmp_path, capsys):
    js = tmp_path / "report.json"
    figs = tmp_path / "figs"
    rc = main(["evaluate", "scene:tooth?resolution=16", "--model", str(tiny_run[0]), "--size",
               "16", "--tfs", "2", "--ratio", "0.2", "--ratios", "0.5", "--json", str(js),
               "--figures", str(figs), "--fit-views", "3", "--spread", "0.5"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "Table 4" in out and "Table 5" in out
    rep = json.loads(js.read_text())
    assert set(rep["rays"]) == {"total", "background", "rendered", "ratio"}
    assert rep["config"]["spread"] == 0.5 and rep["config"]["fit_views"] == 3
    for name in ("pixornet", "pixornet_views", "slic", "lowres", "histogram", "probe", "opnet"):
        assert len(rep["methods"][name]["psnr"]) == 2
        assert rep["timing_s"][name] > 0
    assert rep["timing_s"]["pixornet_alpha_update"] > 0
    assert (figs / "fig4_psnr_vs_rays.png").is_file() and (figs / "speed_accuracy.png").is_file()


@pytest.mark.xdist_group("tiny_run")  # one worker trains the shared run
@pytest.mark.parametrize(("args", "named"), [
    (["--ratio", "0"], "--ratio"),
    (["--ratio", "1.5"], "--ratio"),
    (["--ratios", "0.1,2"], "--ratios"),
    (["--figures", "x"], "--ratios"),
    (["--methods", "pixornet,magic"], "magic"),
    (["--spread", "1.5"], "--spread"),
    (["--fit-views", "0"], "--fit-views"),
])
def test_evaluate_bad_options(tiny_run, capsys, args, named):
    rc = main(["evaluate", "scene:tooth?resolution=16", "--model", str(tiny_run[0]), "--size",
               "8", "--tfs", "1", *args])
    assert rc == 2
    assert named in _one_line_error(capsys.readouterr().err)


@pytest.mark.xdist_group("tiny_run")  # one worker trains the shared run
def test_evaluate_refuses_unreadable_or_mismatched_model(tiny_run, tmp_path, capsys):
    rc = main(["evaluate", "scene:tooth?resolution=16", "--model", str(tmp_path / "none")])
    assert rc == 2
    assert "none" in _one_line_error(capsys.readouterr().err)
    rc = main(["evaluate", "scene:tooth?resolution=20", "--model", str(tiny_run[0])])
    assert rc == 2
    assert "does not match" in _one_line_error(capsys.readouterr().err)


@pytest.fixture
def failing_methods():
    """Two methods registered for one test: 'broken_cli' raises an error, 'crash_cli' a
    Ctrl-C (what a crash late in a long run looks like from the report's side)."""
    import numpy as np

    from pixorjax import methods as classifiers
    from pixorjax.methods import base

    class Broken(classifiers.Classifier):
        name = "broken_cli"

        def features(self, view):
            raise RuntimeError("no features here")

    class Crash(classifiers.Classifier):
        name = "crash_cli"

        def features(self, view):
            raise KeyboardInterrupt

    class Depth(classifiers.Classifier):
        name = "depth_cli"

        def features(self, view):
            return np.asarray(view.fg.length, np.float32)[:, None]

    for c in (Broken, Crash, Depth):
        classifiers.register(c())
    yield
    for c in (Broken, Crash, Depth):
        base._REGISTRY.pop(c.name)


EVAL_TINY = ["evaluate", "scene:tooth?resolution=16", "--size", "16", "--tfs", "2",
             "--ratio", "0.2"]


def test_evaluate_keeps_the_others_when_a_method_fails(failing_methods, tmp_path, capsys):
    js = tmp_path / "report.json"
    rc = main([*EVAL_TINY, "--methods", "histogram,broken_cli,depth_cli", "--json", str(js)])
    assert rc == 1
    out, err = capsys.readouterr()
    line = _one_line_error(err)
    assert "1 of 3 methods failed" in line and "broken_cli: RuntimeError: no features" in line
    assert "| broken_cli | failed: RuntimeError: no features here |" in out
    rep = json.loads(js.read_text())
    assert "partial" not in rep and rep["errors"] == {"broken_cli":
                                                      "RuntimeError: no features here"}
    assert set(rep["methods"]) == {"histogram", "depth_cli"}
    assert all(len(m["psnr"]) == 2 for m in rep["methods"].values())
    # a crash after the first methods: the JSON holds what was measured before it
    js2 = tmp_path / "crash.json"
    rc = main([*EVAL_TINY, "--methods", "histogram,broken_cli,crash_cli", "--json", str(js2)])
    assert rc == 130
    part = json.loads(js2.read_text())
    assert part["partial"] is True and part["volume"] == rep["volume"]
    assert part["methods"]["histogram"]["psnr"] == rep["methods"]["histogram"]["psnr"]
    assert set(part["errors"]) == {"broken_cli"}


def test_train_resume_with_nothing_to_resume_says_so(tmp_path, capsys):
    out = tmp_path / "empty"
    rc = main([*TRAIN_ARGS, "--out", str(out), "--resume"])
    assert rc == 2
    assert "nothing to resume" in _one_line_error(capsys.readouterr().err)
    assert not (out / "run.json").exists()


@pytest.mark.xdist_group("tiny_run")  # one worker trains the shared run
@pytest.mark.parametrize("damage", ["flip", "empty", "delete", "config"])
def test_evaluate_with_a_damaged_checkpoint_names_the_file(tiny_run, tmp_path, capsys, damage):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(tiny_run[0], run)
    files = [p for p in (run / "checkpoint" / "params").rglob("*") if p.is_file()]
    f = max(files, key=lambda p: p.stat().st_size)
    if damage == "flip":
        data = bytearray(f.read_bytes())
        data[len(data) // 2] ^= 1
        f.write_bytes(bytes(data))
    elif damage == "empty":
        f.write_bytes(b"")
    elif damage == "delete":
        f.unlink()
    else:
        f = run / "checkpoint" / "config.json"
        conf = json.loads(f.read_text())
        del conf["scene"]["groups"]
        f.write_text(json.dumps(conf))
    rc = main(["evaluate", "scene:tooth?resolution=16", "--model", str(run), "--size", "8",
               "--tfs", "1", "--methods", "pixornet"])
    assert rc == 2
    line = _one_line_error(capsys.readouterr().err)
    assert str(f) in line and ("damaged" in line or "missing" in line)


@pytest.mark.xdist_group("tiny_run")  # one worker trains the shared run
def test_train_into_a_run_refuses_unless_overwrite(tiny_run, tmp_path, capsys):
    import shutil

    out = tmp_path / "run"
    shutil.copytree(tiny_run[0], out)
    before = (out / "checkpoint" / "config.json").read_text()
    rc = main([*TRAIN_ARGS, "--out", str(out), "--epochs", "1", "--no-eval"])
    assert rc == 2
    line = _one_line_error(capsys.readouterr().err)
    assert "holds a run" in line and "--overwrite" in line and "--resume" in line
    assert (out / "checkpoint" / "config.json").read_text() == before
    assert main([*TRAIN_ARGS, "--out", str(out), "--epochs", "1", "--no-eval",
                 "--overwrite"]) == 0
    conf = json.loads((out / "checkpoint" / "config.json").read_text())
    assert len(conf["history"]) == 1
    capsys.readouterr()
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert main([*TRAIN_ARGS, "--out", str(afile)]) == 2
    assert "not a folder" in _one_line_error(capsys.readouterr().err)
