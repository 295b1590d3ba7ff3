"""The CLI refuses out-of-range options and requests that cannot fit in memory with one
``error:`` line and exit 2, before any work or output.
Every case here stops before rendering or training; "little memory" is simulated."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from pixorjax import cli
from pixorjax.cli import main
from pixorjax.core import limits

TOOTH = "scene:tooth?resolution=16"  # its generation fits the fake 1 MB
BIG_SEED = str(2**64)


def _error(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "error:" in lines[0]
    return lines[0]


@pytest.fixture
def little_memory(monkeypatch):
    """1 MB of memory available, and every estimate checked."""
    monkeypatch.setattr(limits, "UNCHECKED_BYTES", 0)
    monkeypatch.setattr(limits, "available_bytes", lambda device=False: 1 << 20)


@pytest.mark.parametrize(("args", "named"), [
    (["--size", "100000"], "--size"),
    (["--size", "70000,70000"], "rays, more than the 2147483647"),
    (["--step", "1e-9"], "--step 1e-09 gives"),
    (["--groups", "100000"], "--groups"),
    (["--random-tf", BIG_SEED], "--random-tf"),
    (["--random-tf", "-1"], "--random-tf"),
    (["--value-range", "5,1"], "--value-range"),
    (["--clip-percentile", "50"], "--clip-percentile"),
    (["--value-range", "0,1"], "not supported for procedural scenes"),
])
def test_render_out_of_range(tmp_path, capsys, args, named):
    out = tmp_path / "x.png"
    assert main(["render", TOOTH, "--out", str(out), *args]) == 2
    assert named in _error(capsys)
    assert not out.exists()


def test_render_too_large_for_memory(tmp_path, capsys, little_memory):
    out = tmp_path / "x.png"
    assert main(["render", TOOTH, "--size", "300", "--out", str(out)]) == 2
    line = _error(capsys)
    assert "--size 300,300 needs about" in line and "1.05 MB available" in line
    assert not out.exists()


def test_train_refusals_leave_nothing_behind(tmp_path, capsys, little_memory):
    out = tmp_path / "run"
    for args, named in [(["--seed", BIG_SEED], "--seed"), (["--size", "100000"], "--size"),
                        (["--groups", "5000"], "--groups"), (["--size", "64"], "needs about")]:
        assert main(["train", TOOTH, "--out", str(out), "--no-eval", *args]) == 2
        assert named in _error(capsys)
        assert not out.exists()  # no run.json, no patterns.npy


@pytest.mark.parametrize(("args", "named"), [
    (["--size", "1"], "--size"),
    (["--size", "6"], "SSIM"),
    (["--methods", ","], "--methods"),
    (["--seed", BIG_SEED], "--seed"),
    (["--kmeans-seed-batch", "3"], "--kmeans-seed-batch"),
    (["--kmeans-iter", "-1"], "--kmeans-iter"),
    (["--candidates", "-1"], "--candidates"),
])
def test_evaluate_out_of_range(tmp_path, capsys, args, named):
    assert main(["evaluate", TOOTH, "--json", str(tmp_path / "r.json"), *args]) == 2
    assert named in _error(capsys)
    assert not (tmp_path / "r.json").exists()


def test_evaluate_view_too_large_refused_before_training(tmp_path, capsys, little_memory):
    run = tmp_path / "run"
    assert main(["evaluate", TOOTH, "--size", "256", "--train-out", str(run)]) == 2
    assert "--size 256 (65536 rays x" in _error(capsys)
    assert not run.exists()
    assert main(["evaluate", TOOTH, "--methods", "lowres", "--size", "256"]) == 2
    assert "needs about" in _error(capsys)


def test_demo_out_of_range(tmp_path, capsys):
    for args in (["--eval-size", "1"], ["--seed", BIG_SEED]):
        assert main(["demo", "--scene", TOOTH, "--out", str(tmp_path / "d"), *args]) == 2
        assert args[0] in _error(capsys)
    assert not (tmp_path / "d").exists()


def _png16(path):
    Image.fromarray((np.arange(80).reshape(8, 10) * 500).astype(np.uint16)).save(path)


def test_compress_refusals(tmp_path, capsys, monkeypatch):
    deep, ok, out = tmp_path / "deep.png", tmp_path / "ok.png", tmp_path / "o.pxjc"
    _png16(deep)
    Image.fromarray(np.full((8, 10, 4), 9, np.uint8)).save(ok)
    for args, named in [([str(deep)], "more than 8 bits per sample"),
                        ([str(ok), "--tf-seed", BIG_SEED], "--tf-seed"),
                        ([str(ok), "--seed", "-1"], "--seed"),
                        ([str(ok), "--size", "100000"], "--size")]:
        assert main(["compress", *args, "-o", str(out)]) == 2
        assert named in _error(capsys)
        assert not out.exists()
    monkeypatch.setattr(limits, "UNCHECKED_BYTES", 0)
    monkeypatch.setattr(limits, "available_bytes", lambda device=False: 1000)
    assert main(["compress", str(ok), "-o", str(out)]) == 2
    assert "ok.png (10x8 pixels) needs about 10.6 kB" in _error(capsys)


def test_decompress_too_large_for_memory(tmp_path, capsys, monkeypatch):
    from pixorjax.codec.pxjc import encode_image

    src, out = tmp_path / "a.pxjc", tmp_path / "a.png"
    ids = np.zeros((8, 10), np.uint16)
    src.write_bytes(encode_image(ids, ids.astype(np.uint8), np.zeros((1, 3), np.uint8)))
    monkeypatch.setattr(limits, "UNCHECKED_BYTES", 0)
    monkeypatch.setattr(limits, "available_bytes", lambda device=False: 1000)
    assert main(["decompress", str(src), "-o", str(out)]) == 2
    assert "a.pxjc (10x8 pixels) needs about 10.2 kB" in _error(capsys)
    assert not out.exists()


def test_info_of_a_volume_with_a_fill_value_and_value_range(tmp_path, capsys):
    a = np.linspace(0, 100, 512, dtype=np.float32).reshape(8, 8, 8)
    a[3, 3, 3] = np.finfo(np.float32).max
    path = tmp_path / "fill.npy"
    np.save(path, a)
    with pytest.warns(UserWarning, match="1 fill value"):
        assert main(["info", str(path)]) == 0
    assert "value range:  0 .. 100 " in capsys.readouterr().out
    with pytest.warns(UserWarning, match="1 fill value"):
        assert main(["info", str(path), "--value-range", "10,50"]) == 0
    assert "value range:  10 .. 50 " in capsys.readouterr().out


def test_warnings_print_as_one_line():
    line = cli._format_warning("a: 1 fill value\n  (|v| >= FLT_MAX)", UserWarning, "f", 1)
    assert line == "pixorjax: warning: a: 1 fill value (|v| >= FLT_MAX)\n"


def test_extreme_spacing_is_described_and_refused_at_render(tmp_path, capsys):
    import nrrd

    path = tmp_path / "thin.nrrd"
    nrrd.write(str(path), np.linspace(0, 1, 512).reshape(8, 8, 8), {"spacings": [1, 1, 1e-6]})
    assert main(["info", str(path)]) == 0
    assert "samples/ray:  more than the 1048576 supported" in capsys.readouterr().out
    assert main(["render", str(path), "--out", str(tmp_path / "x.png")]) == 2
    line = _error(capsys)
    assert "--step 1 gives" in line and "spacing 1, 1, 1e-06" in line
