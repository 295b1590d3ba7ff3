"""Output files written atomically, and never in place of what they should not replace.

Every writer of the package (PNGs, TF JSON, reports, compressed images, pattern pools)
goes through :func:`write_atomic`: the data go to a temporary file beside the file the
path names, which then replaces it in one rename, so a crash leaves the old file or the
new one. The checks of :func:`check_output`, which the CLI also runs on every output path
before any work starts:

* a symlink is written through: the file it points to is replaced (beside it), the link
  stays;
* an existing directory, device node, FIFO or socket is refused (ValueError), never
  replaced by a regular file;
* the folder the file goes in may be missing (it is created), but the nearest existing
  one must be a folder, not a file.

Pure file handling, no pixorjax imports.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Callable
from pathlib import Path


def target(path) -> Path:
    """The file that writing ``path`` replaces: ``path`` itself, or for a symlink (or a
    chain of them, dangling or not) the file it finally points to."""
    p = Path(path)
    return Path(os.path.realpath(p)) if p.is_symlink() else p


def check_output(path, what: str = "output") -> Path:
    """Check, before any work, that ``path`` can be written as a file: returns the file
    to replace (:func:`target`). ``what`` names the option in the errors.

    Raises ValueError: the target is a directory, or exists and is not a regular file
    (a device node, FIFO or socket), or the nearest existing folder above it is a file.
    """
    t = target(path)
    shown = f"{what} {path}" if what else str(path)
    try:
        mode = t.stat().st_mode
    except (FileNotFoundError, NotADirectoryError):  # not there (or under a file: below)
        mode = None
    except OSError as err:
        raise ValueError(f"{shown}: cannot be written ({err.strerror})") from None
    if mode is not None and stat.S_ISDIR(mode):
        raise ValueError(f"{shown}: is a directory, expected a file name")
    if mode is not None and not stat.S_ISREG(mode):
        raise ValueError(f"{shown}: exists and is not a regular file (a device, FIFO or "
                         "socket); refusing to replace it")
    folder = t.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        raise ValueError(f"{shown}: {folder} is a file, not a folder")
    return t


def check_folder(path, what: str = "output folder") -> Path:
    """Check that ``path`` is a folder or can be made one: ValueError when it, or the
    nearest existing path above it, is not a folder."""
    p = Path(path)
    shown = f"{what} {path}" if what else str(path)
    if p.exists() and not p.is_dir():
        raise ValueError(f"{shown}: exists and is not a folder")
    folder = p
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        raise ValueError(f"{shown}: {folder} is a file, not a folder")
    return p


def write_atomic(path, write: Callable[[Path], object], *, what: str = "output",
                 suffix: str = ".tmp") -> Path:
    """``write(tmp)`` into ``TARGET + suffix`` beside the file ``path`` names (through a
    symlink), then rename it over that file; missing folders are made. The checks of
    :func:`check_output` come first; the temporary file is removed when ``write``
    fails. ``suffix`` keeps an extension for writers that read it (".tmp.png").
    Returns ``path``."""
    t = check_output(path, what)
    t.parent.mkdir(parents=True, exist_ok=True)
    tmp = t.with_name(t.name + suffix)
    try:
        write(tmp)
        os.replace(tmp, t)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return Path(path)


def write_bytes(path, data: bytes, **kwargs) -> Path:
    """:func:`write_atomic` of ``data``."""
    return write_atomic(path, lambda tmp: tmp.write_bytes(data), **kwargs)


def write_text(path, text: str, **kwargs) -> Path:
    """:func:`write_atomic` of ``text`` (UTF-8)."""
    return write_atomic(path, lambda tmp: tmp.write_text(text, encoding="utf-8"), **kwargs)


def save_figure(fig, path, dpi: int = 110) -> Path:
    """A matplotlib figure written as PNG to ``path`` by :func:`write_atomic` (a crash
    leaves the old file or the new one)."""
    return write_atomic(path, lambda tmp: fig.savefig(tmp, dpi=dpi), what="",
                        suffix=".tmp.png")
