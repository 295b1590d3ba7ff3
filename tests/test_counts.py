"""Every count a caller gives (views, TFs, test cases, layer widths, refinements, the
pixels a PXJC header or the symbols a stream header claims, list entries) is bounded
before the work by one check of :mod:`pixorjax.core.limits`: the command line refuses
it with one ``error:`` line naming the option (exit 2, nothing written), the API with
a ValueError naming the argument.

Huge counts are refused on any machine; the memory of the smaller ones is simulated
("little memory")."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import pixorjax as pj
from pixorjax.cli import main
from pixorjax.cli.demo import DemoConfig, run_demo
from pixorjax.codec import pxjc, stream
from pixorjax.core import limits
from pixorjax.eval.scoring import EvalConfig, evaluate_view
from pixorjax.methods import builtin
from pixorjax.methods.settings import ClusterSettings
from pixorjax.train import patterns
from pixorjax.train.pixornet import TrainConfig
from tests.test_compress_errors import _pxjc, _stream

TOOTH = "scene:tooth?resolution=16"
HUGE = "1000000000"


def _error(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "error:" in lines[0]
    return lines[0]


def _memory(monkeypatch, available: int) -> None:
    """``available`` bytes of memory, and every estimate checked."""
    monkeypatch.setattr(limits, "UNCHECKED_BYTES", 0)
    monkeypatch.setattr(limits, "available_bytes", lambda device=False: available)


@pytest.fixture(scope="module")
def tooth():
    volume = pj.load_volume(TOOTH)
    return volume, pj.default_palette(volume)


# --------------------------------------------------------------------------- views


def test_evaluate_fit_views_refused_before_training(tmp_path, capsys):
    js, run = tmp_path / "r.json", tmp_path / "run"
    assert main(["evaluate", TOOTH, "--methods", "pixornet_views", "--fit-views", HUGE,
                 "--json", str(js), "--train-out", str(run)]) == 2
    line = _error(capsys)
    assert "argument --fit-views: 1000000000 (1000000000 views x 16384 rays x at least 1 " \
           "sample per ray) needs about" in line
    assert not js.exists() and not run.exists()


def test_fit_views_bounded_in_the_api(tooth, monkeypatch):
    """EvalConfig refuses what cannot fit at one sample per ray; the method, before the
    view is sampled, what cannot fit at the scene's samples per ray."""
    volume, palette = tooth
    n = volume.max_samples(1.0)
    with pytest.raises(ValueError, match=r"^fit_views 1000000000 \(1000000000 views x 16384 "
                                         r"rays x at least 1 sample per ray\) needs about"):
        EvalConfig.of(fit_views=10**9)
    # 1000 views of 64 rays: 1.2 MB at one sample per ray, 3.9 MB at the scene's n = 22
    cfg = EvalConfig.of(fit_views=1000, fit_size=8, size=8, tfs=1, methods=("pixornet_views",))
    _memory(monkeypatch, 2 << 20)
    assert EvalConfig.of(fit_views=1000, fit_size=8, size=8, tfs=1) is not None
    with pytest.raises(ValueError, match=rf"^fit_views 1000 \(1000 views x 64 rays x {n} "
                                         r"samples per ray\) needs about 3\.92 MB"):
        evaluate_view(object(), volume, palette, cfg)  # (a stand-in model: never used)
    with pytest.raises(ValueError, match=rf"x {n} samples per ray\) needs about"):
        builtin.PixOrNetViews().check(volume, palette, cfg.cluster)


def test_feature_counts_bounded_before_the_view_is_sampled(tooth, monkeypatch):
    volume, palette = tooth
    settings = ClusterSettings.of(size=8, probe_tfs=10**6, hist_bins=10**9)
    _memory(monkeypatch, 1 << 30)  # 10.7 GB of probe TFs and features
    with pytest.raises(ValueError, match=r"^probe_tfs 1000000 \(1000000 x 10\.\d kB: probe "
                                         r"TFs and their \d+ contributions on 64 rays\)"):
        evaluate_view(None, volume, palette,
                      EvalConfig(cluster=settings, tfs=1, methods=("probe",)))
    with pytest.raises(ValueError, match=r"^hist_bins 1000000000 .* needs about"):
        builtin.HISTOGRAM.check(volume, palette, settings)
    with pytest.raises(ValueError, match="^fit_views must be an integer in"):
        ClusterSettings.of(fit_views=0)


# --------------------------------------------------------------------------- demo


@pytest.mark.parametrize(("option", "named"), [
    ("--views", "--views 1000000000 x --tfs 3 at --size 256,256 (3000000000 images: the "
                "cameras, TFs and report records) needs about"),
    ("--tfs", "--views 3 x --tfs 1000000000 at --size 256,256 (3000000000 images"),
    ("--eval-tfs", "--eval-tfs 1000000000 (1000000000 TFs x 65536 rays) needs about"),
])
def test_demo_counts_refused_before_any_work(tmp_path, capsys, option, named):
    out = tmp_path / "d"
    assert main(["demo", "--scene", TOOTH, "--out", str(out), option, HUGE]) == 2
    assert named in _error(capsys)
    assert not out.exists()


def test_demo_files_bounded_by_the_disk(tmp_path, capsys, monkeypatch, tooth):
    out = tmp_path / "d"
    monkeypatch.setattr(limits, "UNCHECKED_BYTES", 0)
    monkeypatch.setattr(limits, "disk_free", lambda path: 100_000)
    assert main(["demo", "--scene", TOOTH, "--out", str(out), "--views", "4", "--tfs", "5",
                 "--size", "64"]) == 2
    assert ("--views 4 x --tfs 5 at --size 64,64 (20 PNGs of 64x64 and 5 TF files) writes "
            "about 384 kB of files, more than the 100 kB free on the disk of") in _error(capsys)
    assert not out.exists()
    cfg = DemoConfig(scene=TOOTH, views=4, tfs=5, size=(64, 64))  # the API: run_demo
    with pytest.raises(ValueError, match=r"^views 4 x tfs 5 at size 64,64 \(20 PNGs"):
        run_demo(cfg, out, volume=tooth[0], log=lambda *a, **k: None)
    assert not out.exists()


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"views": 10**9}, r"^views 1000000000 x tfs 3 at size 256,256 \(3000000000 images"),
    ({"tfs": 0}, r"^tfs must be an integer in \[1, "),
    ({"eval_tfs": 10**9}, r"^eval_tfs 1000000000 \(1000000000 TFs x 65536 rays\)"),
    ({"train_cases": 5}, r"^train_cases must be an integer in \[6, "),
    ({"ratios": (0.1, 0.1)}, r"^ratios: 0\.1 given more than once"),
    ({"model": "m", "train": True}, r"^model and train: give one"),
])
def test_demo_config_refuses_when_built(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DemoConfig(**kwargs)


# --------------------------------------------------------------------------- TFs


def test_evaluate_tfs_refused_before_any_work(tmp_path, capsys):
    js, run = tmp_path / "r.json", tmp_path / "run"
    assert main(["evaluate", TOOTH, "--tfs", HUGE, "--json", str(js),
                 "--train-out", str(run)]) == 2
    assert ("argument --tfs: 1000000000 (1000000000 TFs x at least 49 rays) needs about"
            in _error(capsys))
    assert not js.exists() and not run.exists()


def test_tfs_bounded_by_their_exact_images(monkeypatch):
    """EvalConfig: every TF set keeps its TFs' exact images (16 bytes a pixel)."""
    with pytest.raises(ValueError, match=r"^tfs 1000000000 \(1000000000 TFs x 262144 rays\)"):
        EvalConfig.of(tfs=10**9)
    _memory(monkeypatch, 10 << 20)
    assert EvalConfig.of(tfs=10, size=128).cluster.size == 128  # 10 x 8.2 kB + 10 x 524 kB
    with pytest.raises(ValueError, match=r"^tfs 10 \(10 TFs x 16384 rays x 3 TF sets\) needs "
                                         r"about 10\.\d MB"):
        EvalConfig.of(tfs=10, size=128, families=("gaussian",), spreads=(0.5,))


# --------------------------------------------------------------------------- codec


def _claims(bits: int, h: int) -> tuple[bytes, int]:
    """A valid PXJC file of one colour whose id and alpha streams are one run of
    1 + 2**bits zeros each: a few bytes that decode to h x (1 + 2**bits) / h pixels."""
    n = 1 + (1 << bits)
    col = b"".join(stream.encode_stream(np.zeros(1, np.int64)) for _ in range(3))
    run = _stream([0, 1 + bits], 1, bits + 1)
    return _pxjc(col, run, run, h, n // h, 1), n // h


def test_the_crafted_file_is_a_file():
    data, w = _claims(4, 1)
    ids, alpha, colors = pxjc.decode_image(data)
    assert ids.shape == alpha.shape == (1, 17) and not ids.any() and colors.shape == (1, 3)


def test_decode_image_refuses_a_huge_header_before_decoding(monkeypatch):
    def never(*args):
        raise AssertionError("a stream was decoded")

    data, w = _claims(29, 3)  # 3 x 178956971 pixels: 4.3 GB of int64 ids alone
    assert len(data) == 127
    monkeypatch.setattr(pxjc, "decode_stream_at", never)
    _memory(monkeypatch, 1 << 30)
    with pytest.raises(ValueError, match=rf"^the PXJC data \({w}x3 pixels\) needs about "
                                         r"68\.7 GB of memory, more than the 1\.07 GB"):
        pxjc.decode_image(data)
    big, w = _claims(31, 3)  # past the int32 pixel indices, whatever the memory
    with pytest.raises(ValueError, match=rf"^the PXJC data: an image of {w}x3: 2147483649 "
                                         r"rays, more than the 2147483647 supported"):
        pxjc.decode_image(big)


def test_decode_stream_refuses_what_cannot_fit(monkeypatch):
    data = _stream([0, 1 + 29], 1, 30)  # 1 + 2**29 zeros in a few bytes
    _memory(monkeypatch, 1 << 30)
    with pytest.raises(ValueError, match=r"^the stream \(536870913 symbols from 4 bytes\) "
                                         r"needs about 4\.29 GB"):
        stream.decode_stream(data)
    np.testing.assert_array_equal(stream.decode_stream(_stream([0, 1 + 4], 1, 5)), [0] * 17)


# --------------------------------------------------------------------------- test cases


def test_num_cases_refused_when_the_config_is_built():
    for n in (5, 2**31, True):
        with pytest.raises(ValueError, match=r"^num_cases must be an integer in \[6, "
                                             r"2147483647\] \(4:1:1 training, validation"):
            TrainConfig(num_cases=n)
    cfg = TrainConfig(num_cases=limits.MIN_CASES)  # the least: a case in every split
    assert [patterns.split_ids(cfg.num_cases, s).size for s in patterns.SPLITS] == [4, 1, 1]


@pytest.mark.parametrize("command", ["train", "demo"])
def test_num_cases_refused_before_patterns_are_collected(tmp_path, capsys, command):
    out = tmp_path / "run"
    args = (["train", TOOTH, "--out", str(out), "--num-cases", "5"] if command == "train"
            else ["demo", "--scene", TOOTH, "--out", str(out), "--train-cases", "5"])
    assert main(args) == 2
    assert "-cases: must be an integer in [6, 2147483647]" in _error(capsys)
    assert not out.exists()  # no run.json, no patterns.npy


# --------------------------------------------------------------------------- lists


@pytest.mark.parametrize(("args", "named"), [
    (["--families", ","], "argument --families: expected a comma-separated list of TF fam"),
    (["--families", "gaussian,gaussian"], "--families: gaussian given more than once"),
    (["--methods", "pixornet,pixornet"], "--methods: pixornet given more than once"),
    (["--methods", ","], "--methods: give at least one of"),
    (["--ratios", ","], "argument --ratios: expected a comma-separated list of ratios"),
    (["--ratios", "0.1,0.10"], "argument --ratios: 0.1 given more than once in '0.1,0.10'"),
    (["--refine", HUGE], "argument --refine: must be an integer in [1, 127] (int8 ray"),
])
def test_evaluate_lists_refused(tmp_path, capsys, args, named):
    run = tmp_path / "run"
    assert main(["evaluate", TOOTH, "--train-out", str(run), *args]) == 2
    assert named in _error(capsys)
    assert not run.exists()


@pytest.mark.parametrize(("field", "value", "match"), [
    ("methods", ("slic", "lowres", "slic"), r"^methods: slic given more than once"),
    ("families", ("gaussian", "gaussian"), r"^families: gaussian given more than once"),
    ("ratios", (0.1, 0.2, 0.1), r"^ratios: 0\.1 given more than once"),
    ("spreads", (0.5, 0.5), r"^spreads: 0\.5 given more than once"),
])
def test_eval_config_refuses_repeated_entries(field, value, match):
    with pytest.raises(ValueError, match=match):
        EvalConfig.of(**{field: value})
    with pytest.raises(ValueError, match=match):  # also when replaced
        dataclasses.replace(EvalConfig(), **{field: value})


@pytest.mark.parametrize(("command", "args", "named"), [
    ("train", ["--resume", "--overwrite"], "argument --overwrite: not allowed with argument "
                                           "--resume"),
    ("demo", ["--train", "--model", "m"], "argument --model: not allowed with argument "
                                          "--train"),
    ("demo", ["--ratios", "0.1,0.1"], "argument --ratios: 0.1 given more than once"),
])
def test_exclusive_options_and_lists(tmp_path, capsys, command, args, named):
    out = tmp_path / "o"
    head = ["train", TOOTH] if command == "train" else ["demo", "--scene", TOOTH]
    assert main([*head, "--out", str(out), *args]) == 2
    assert named in _error(capsys)
    assert not out.exists()


# --------------------------------------------------------------------------- networks


@pytest.mark.parametrize(("args", "named"), [
    (["--widths", "1000000000,8,8"], "argument --widths: 1000000000,8,8 (25000000080 "
                                     "parameters in training) needs about 600 GB"),
    (["--opnet-widths", HUGE], "argument --opnet-widths: 1000000000 (5000000002 parameters"),
    (["--refine", HUGE], "argument --refine: must be an integer in [1, 127] (int8 ray"),
    (["--groups", "20", "--refine", "7"], "--refine 7 with 20 colour groups gives 140 groups"),
    (["--eval-tfs", HUGE], "--eval-tfs 1000000000 (1000000000 x 10.2 kB: a random TF"),
])
def test_train_sizes_refused_naming_their_option(tmp_path, capsys, args, named):
    out = tmp_path / "run"
    assert main(["train", TOOTH, "--out", str(out), *args]) == 2
    assert named in _error(capsys)
    assert not out.exists()


def test_widths_bounded_by_their_parameters(monkeypatch):
    assert limits.network_parameters((16, 64, 64, 64)) == 16 * 64 + 64 + 2 * (64 * 64 + 64)
    _memory(monkeypatch, 10 << 20)  # 10 MB: 436k parameters at 24 bytes
    assert limits.check_widths((64, 64), "widths", inputs=16) == (64, 64)
    with pytest.raises(ValueError, match=r"^widths 1024,512 \(542208 parameters in training\) "
                                         r"needs about 13 MB of memory, more than the 10\.5 MB"):
        limits.check_widths((1024, 512), "widths", inputs=16)
    with pytest.raises(ValueError, match=r"^widths must be positive integers, got \(4, 0\)"):
        limits.check_widths((4, 0), "widths", inputs=16)


def test_the_file_estimates_bound_the_files(tmp_path, tooth):
    """An incompressible PNG and a TF of many groups stay within what the disk check
    counts for them."""
    import jax
    from PIL import Image

    noise = np.random.default_rng(0).integers(0, 256, (48, 80, 4), dtype=np.uint8)
    Image.fromarray(noise).save(tmp_path / "n.png")
    assert 0.9 * limits.png_bytes(80, 48) < (tmp_path / "n.png").stat().st_size \
        <= limits.png_bytes(80, 48)
    palette = pj.default_palette(tooth[0], 64)
    pj.save_tf(pj.random_tf(jax.random.key(0), palette), tmp_path / "t.json")
    assert (tmp_path / "t.json").stat().st_size <= (limits.TF_FILE_BYTES
                                                     + 64 * limits.TF_GROUP_FILE_BYTES)
