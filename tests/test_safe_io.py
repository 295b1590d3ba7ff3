"""Output files (pixorjax.io.safe_io): written atomically, through symlinks, never in place
of a directory, device or FIFO; bad paths refused before any work."""

from __future__ import annotations

import os
import stat

import pytest

from pixorjax.io import safe_io


def test_a_symlink_is_written_through_beside_its_target(tmp_path):
    real = tmp_path / "data" / "real.json"
    real.parent.mkdir()
    real.write_text("old")
    link = tmp_path / "links" / "out.json"
    link.parent.mkdir()
    link.symlink_to(real)
    assert safe_io.write_text(link, "new") == link
    assert link.is_symlink() and real.read_text() == "new"
    assert sorted(p.name for p in real.parent.iterdir()) == ["real.json"]  # no .tmp left
    assert sorted(p.name for p in link.parent.iterdir()) == ["out.json"]
    # a link to a link, and a dangling link: the final target is written
    second = tmp_path / "second.json"
    second.symlink_to(link)
    safe_io.write_bytes(second, b"again")
    assert real.read_text() == "again" and second.is_symlink() and link.is_symlink()
    dangling = tmp_path / "dangling.json"
    dangling.symlink_to(tmp_path / "data" / "made.json")
    safe_io.write_text(dangling, "made")
    assert (tmp_path / "data" / "made.json").read_text() == "made" and dangling.is_symlink()


def test_a_fifo_a_device_or_a_directory_is_refused_not_replaced(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    with pytest.raises(ValueError, match="not a regular file"):
        safe_io.write_text(fifo, "x")
    assert stat.S_ISFIFO(fifo.stat().st_mode)
    link = tmp_path / "to_pipe"
    link.symlink_to(fifo)
    with pytest.raises(ValueError, match="not a regular file"):
        safe_io.write_text(link, "x")
    with pytest.raises(ValueError, match="--out /dev/null: exists and is not a regular file"):
        safe_io.check_output("/dev/null", "--out")  # checked only: nothing is written
    with pytest.raises(ValueError, match="is a directory"):
        safe_io.write_text(tmp_path, "x")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pipe", "to_pipe"]


def test_a_path_under_a_file_is_refused_saying_so(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    with pytest.raises(ValueError, match=f"{afile} is a file, not a folder"):
        safe_io.check_output(afile / "sub" / "x.png", "--out")
    with pytest.raises(ValueError, match="exists and is not a folder"):
        safe_io.check_folder(afile, "--out")
    with pytest.raises(ValueError, match="is a file, not a folder"):
        safe_io.check_folder(afile / "run", "--out")
    # missing folders are fine: they are made
    safe_io.write_text(tmp_path / "new" / "deep" / "x.txt", "ok")
    assert (tmp_path / "new" / "deep" / "x.txt").read_text() == "ok"
    assert safe_io.check_folder(tmp_path / "new" / "run") == tmp_path / "new" / "run"


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    out = tmp_path / "x.txt"
    out.write_text("old")

    def fail(tmp):
        tmp.write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        safe_io.write_atomic(out, fail)
    assert out.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["x.txt"]
