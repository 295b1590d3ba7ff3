"""Nothing a user has is lost: an output never replaces an input or another output, a
write that dies leaves the old file or the new one, and a user's own files beside the
target (``*.tmp`` included) are never opened. Every refusal comes before the work, with
one ``error:`` line naming the option."""

from __future__ import annotations

import hashlib
import os
import signal
import stat
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from pixorjax.cli import main
from pixorjax.io import safe_io

TOOTH = "scene:tooth?resolution=16"


def _error(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "error:" in lines[0], err
    return lines[0]


def _tree(folder: Path) -> dict:
    """{relative path: sha256 or link target} of everything under ``folder``."""
    out = {}
    for p in sorted(folder.rglob("*")):
        key = str(p.relative_to(folder))
        if p.is_symlink():
            out[key] = "-> " + os.readlink(p)
        elif p.is_file():
            out[key] = hashlib.sha256(p.read_bytes()).hexdigest()
        else:
            out[key] = "dir"
    return out


@pytest.fixture
def inputs(tmp_path, capsys):
    """One valid file of each input kind, and a run folder (checkpoint/config.json)."""
    rng = np.random.default_rng(0)
    np.save(tmp_path / "v.npy", rng.random((6, 6, 6), dtype=np.float32))
    Image.fromarray(rng.integers(0, 255, (4, 4, 4), dtype=np.uint8), "RGBA").save(
        tmp_path / "a.png")
    assert main(["compress", str(tmp_path / "a.png"), "-o", str(tmp_path / "a.pxjc")]) == 0
    assert main(["render", TOOTH, "--size", "8", "--out", str(tmp_path / "x0.png"),
                 "--save-tf", str(tmp_path / "t.json")]) == 0
    (tmp_path / "x0.png").unlink()
    (tmp_path / "R" / "checkpoint").mkdir(parents=True)
    (tmp_path / "R" / "checkpoint" / "config.json").write_text('{"model": {}}')
    capsys.readouterr()
    return tmp_path


# (command before the input, input name, command after it, the output option): every
# command that reads a file and writes one
CASES = [
    (["render"], "v.npy", ["--out"], "--out"),
    (["render"], "v.npy", ["--out", "{d}/x.png", "--save-tf"], "--save-tf"),
    (["render", TOOTH, "--tf"], "t.json", ["--out"], "--out"),
    (["compress"], "a.png", ["-o"], "--out"),
    (["decompress"], "a.pxjc", ["-o"], "--out"),
    (["evaluate"], "v.npy", ["--model", "{d}/R", "--json"], "--json"),
    (["train"], "v.npy", ["--out"], "--out"),
    (["demo", "--scene"], "v.npy", ["--out"], "--out"),
]


@pytest.mark.parametrize("how", ["same", "symlink", "hardlink"])
@pytest.mark.parametrize(("before", "name", "after", "option"), CASES)
def test_an_output_equal_to_an_input_is_refused_and_the_input_kept(
        inputs, capsys, how, before, name, after, option):
    d = inputs
    out = d / name
    if how == "symlink":
        out = d / ("link_" + name)
        out.symlink_to(d / name)
    elif how == "hardlink":
        out = d / ("hard_" + name)
        os.link(d / name, out)
    held = _tree(d)
    args = [*before, str(d / name), *[a.format(d=d) for a in after], str(out)]
    assert main(args) == 2
    line = _error(capsys)
    assert option in line or (option == "--out" and "-o" in " ".join(after)), line
    assert _tree(d) == held  # byte for byte, and nothing added


def test_an_output_inside_an_input_run_folder_is_refused(inputs, capsys):
    d = inputs
    held = _tree(d)
    target = d / "R" / "checkpoint" / "config.json"
    assert main(["evaluate", TOOTH, "--model", str(d / "R"), "--json", str(target)]) == 2
    assert "--json" in (line := _error(capsys)) and "inside the input --model" in line
    assert main(["evaluate", TOOTH, "--model", str(d / "R"), "--figures", str(d / "R"),
                 "--ratios", "0.1"]) == 2
    assert "--figures" in _error(capsys)
    assert main(["demo", "--model", str(d / "R"), "--out", str(d / "R")]) == 2
    assert "--out" in _error(capsys)
    assert _tree(d) == held


@pytest.mark.parametrize("how", ["same", "symlink"])
def test_two_outputs_at_one_path_are_refused(tmp_path, capsys, how):
    out, other = tmp_path / "x.png", tmp_path / "x.png"
    if how == "symlink":
        other = tmp_path / "y.png"
        other.symlink_to(out)
    assert main(["render", TOOTH, "--out", str(out), "--save-tf", str(other)]) == 2
    line = _error(capsys)
    assert "--save-tf" in line and "--out" in line
    assert not out.exists()


def test_evaluate_keeps_a_finished_run_in_train_out(inputs, capsys):
    held = _tree(inputs)
    assert main(["evaluate", TOOTH, "--methods", "pixornet",
                 "--train-out", str(inputs / "R")]) == 2
    assert "--train-out" in (line := _error(capsys)) and "--model" in line
    assert _tree(inputs) == held


def test_an_unwritable_output_folder_is_named_before_the_work(tmp_path, capsys):
    # /proc takes no new files, for root too: the check makes a file there and fails
    assert main(["render", TOOTH, "--out", "/proc/pixorjax-check/x.png"]) == 2
    assert "--out /proc/pixorjax-check/x.png: cannot be written" in _error(capsys)
    assert main(["evaluate", TOOTH, "--model", str(tmp_path), "--json",
                 "/proc/r.json"]) == 2
    assert _error(capsys).startswith("pixorjax: error: --json /proc/r.json: cannot be written")
    assert main(["train", TOOTH, "--out", "/proc/run"]) == 2
    assert "--out /proc/run: cannot be written" in _error(capsys)


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write any file")
def test_a_read_only_file_is_not_replaced(tmp_path, capsys):
    out = tmp_path / "x.png"
    out.write_bytes(b"mine")
    out.chmod(0o444)
    assert main(["render", TOOTH, "--out", str(out)]) == 2
    assert "read-only" in _error(capsys) and out.read_bytes() == b"mine"


@pytest.mark.parametrize("kind", ["dir", "fifo"])
def test_compress_and_decompress_say_what_their_input_is(tmp_path, capsys, kind):
    src = tmp_path / "in"
    src.mkdir() if kind == "dir" else os.mkfifo(src)
    expected = "is a directory" if kind == "dir" else "is a FIFO"
    for cmd, out in (("compress", "o.pxjc"), ("decompress", "o.png")):
        assert main([cmd, str(src), "-o", str(tmp_path / out)]) == 2
        assert expected in _error(capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in"]


# --------------------------------------------------------------------------- write_atomic

def _user_files(folder: Path) -> None:
    """What a user may have beside an output: its old ``.tmp``, a link there, a FIFO."""
    (folder / "precious.txt").write_text("precious")
    (folder / "p.png").write_bytes(b"old")
    (folder / "p.png").chmod(0o600)
    (folder / "p.png.tmp").symlink_to(folder / "precious.txt")
    (folder / "p.png.tmp.png").write_text("user's own")
    os.mkfifo(folder / ".p.png.tmp")


def test_the_temporary_file_is_new_and_the_mode_is_kept(tmp_path):
    _user_files(tmp_path)
    held = {k: v for k, v in _tree(tmp_path).items() if k != "p.png"}
    safe_io.write_bytes(tmp_path / "p.png", b"new")
    safe_io.write_atomic(tmp_path / "p.png", lambda t: t.write_bytes(b"newer"),
                         suffix=".tmp.png")
    assert (tmp_path / "p.png").read_bytes() == b"newer"
    assert not (tmp_path / "p.png").is_symlink()
    assert stat.S_IMODE((tmp_path / "p.png").stat().st_mode) == 0o600
    assert {k: v for k, v in _tree(tmp_path).items() if k != "p.png"} == held


def test_a_new_file_gets_the_mode_of_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        safe_io.write_text(tmp_path / "n.json", "{}")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "n.json").stat().st_mode) == 0o640


class Crash(Exception):
    pass


def _crash(*args, **kwargs):
    raise Crash("crash")


STEPS = ["mkstemp", "write", "chmod", "fsync", "replace"]


@pytest.mark.parametrize("step", STEPS)
def test_a_crash_at_any_step_leaves_the_old_file_and_the_users_files(
        tmp_path, monkeypatch, step):
    _user_files(tmp_path)
    held = _tree(tmp_path)

    def write(tmp):
        tmp.write_bytes(b"ne")
        if step == "write":
            raise Crash("crash")
        tmp.write_bytes(b"new")

    if step == "mkstemp":
        monkeypatch.setattr(tempfile, "mkstemp", _crash)
    elif step in ("chmod", "fsync", "replace"):
        monkeypatch.setattr(os, step, _crash)
    with pytest.raises(Crash):
        safe_io.write_atomic(tmp_path / "p.png", write)
    assert _tree(tmp_path) == held  # the old file, the user's files, no temporary left


def test_an_os_error_names_the_output_not_the_temporary(tmp_path, monkeypatch):
    def full(tmp):
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError, match=r"^--json .*r\.json: cannot be written \(No space"):
        safe_io.write_atomic(tmp_path / "r.json", full, what="--json")
    assert list(tmp_path.iterdir()) == []


def test_kill_9_during_a_write_leaves_the_old_file(tmp_path):
    target = tmp_path / "p.png"
    target.write_bytes(b"old")
    script = textwrap.dedent(f"""
        import sys, time
        from pixorjax.io import safe_io
        def write(tmp):
            tmp.write_bytes(b"half")
            print("writing", flush=True)
            time.sleep(60)
        safe_io.write_atomic({str(target)!r}, write)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE,
                            cwd=Path(__file__).parents[1])
    assert proc.stdout.readline().strip() == b"writing"
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert target.read_bytes() == b"old"
    left = [p.name for p in tmp_path.iterdir() if p.name != "p.png"]
    assert len(left) == 1 and left[0].startswith(".p.png.")  # a hidden, unique leftover


# --------------------------------------------------------------------------- run folders

def test_a_replaced_run_never_mixes_with_the_old_checkpoint(tmp_path, monkeypatch):
    """``train --overwrite`` dying after the new ``run.json``: the old checkpoint is
    gone, not left beside it."""
    import pixorjax as pj
    from pixorjax.train import runs

    out = tmp_path / "R"
    (out / "checkpoint").mkdir(parents=True)
    (out / "checkpoint" / "config.json").write_text("{}")
    (out / "checkpoint.old").mkdir()
    (out / "run.json").write_text('{"old": true}')
    monkeypatch.setattr(runs.data, "collect_patterns",
                        lambda *a, **k: np.zeros((4, 8), np.int8))

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(runs, "train", killed)
    with pytest.raises(KeyboardInterrupt):
        runs.train_volume(pj.load_volume(TOOTH), out)
    assert sorted(p.name for p in out.iterdir()) == ["patterns.npy", "run.json"]
    assert "old" not in (out / "run.json").read_text()


def test_an_image_output_must_be_named_png(inputs, capsys):
    held = _tree(inputs)
    assert main(["render", TOOTH, "--out", str(inputs / "x.jpg")]) == 2
    assert "--out" in (line := _error(capsys)) and ".png" in line
    assert main(["decompress", str(inputs / "a.pxjc"), "-o", str(inputs / "b.jpg")]) == 2
    assert "--out" in _error(capsys)
    assert _tree(inputs) == held


def test_a_detached_nrrd_data_file_is_an_input(tmp_path, capsys):
    np.arange(64, dtype=np.uint8).tofile(tmp_path / "v.raw")
    (tmp_path / "v.nhdr").write_text("NRRD0004\ntype: uint8\ndimension: 3\nsizes: 4 4 4\n"
                                     "encoding: raw\ndata file: v.raw\n")
    held = _tree(tmp_path)
    assert main(["render", str(tmp_path / "v.nhdr"), "--out", str(tmp_path / "x.png"),
                 "--save-tf", str(tmp_path / "v.raw")]) == 2
    assert "--save-tf" in (line := _error(capsys)) and "data file" in line
    assert _tree(tmp_path) == held


def test_tf_files_name_a_bad_argument(tmp_path):
    import pixorjax as pj

    os.mkfifo(tmp_path / "t.json")
    with pytest.raises(ValueError, match="t.json: is a FIFO"):
        pj.load_tf(tmp_path / "t.json")  # refused, not opened (it would wait for a writer)
    with pytest.raises(TypeError, match="load_tf: path"):
        pj.load_tf(None)
    with pytest.raises(TypeError, match="save_tf: tf must be a TransferFunction"):
        pj.save_tf(None, tmp_path / "u.json")
    with pytest.raises(FileNotFoundError, match="no such TF file"):
        pj.load_tf(tmp_path / "none.json")


def test_every_guarantee_names_a_test_that_exists():
    import re

    root = Path(__file__).parents[1]
    text = (root / "docs" / "guarantees.md").read_text()
    cited = re.findall(r"`(test_\w+\.py)::(test_\w+)`", text)
    assert len(cited) >= 40
    missing = [f"{f}::{t}" for f, t in cited
               if not re.search(rf"^def {t}\(", (root / "tests" / f).read_text(), re.M)]
    assert not missing
