"""Output files written atomically, and never in place of what they should not replace.

Every writer of the package (PNGs, TF JSON, reports, compressed images, pattern pools)
goes through :func:`write_atomic`: the data go to a new temporary file of a unique name
beside the file the path names (created with ``O_EXCL``, never through a link, so no
file of the user's is opened or consumed), flushed to disk, given the mode of the file
it replaces, and then renamed over it in one step, so a crash leaves the old file or the
new one. The checks of :func:`check_output`, which the CLI also runs on every output path
before any work starts:

* a symlink is written through: the file it points to is replaced (beside it), the link
  stays;
* an existing directory, device node, FIFO or socket is refused (ValueError), never
  replaced by a regular file;
* the folder the file goes in may be missing (it is created), but the nearest existing
  one must be a folder, not a file, and one this process can create files in.

:func:`check_distinct` refuses, before the work, an output that is one of the inputs
(by name, through a symlink or a hard link), a file inside an input folder, or two
outputs at one file.

Pure file handling, no pixorjax imports.
"""

from __future__ import annotations

import os
import stat
import tempfile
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
    if mode is not None and not os.access(t, os.W_OK):
        raise ValueError(f"{shown}: is read-only; refusing to replace it")
    _check_writable(t.parent, shown)
    return t


def _check_writable(folder: Path, shown: str) -> None:
    """The nearest existing folder at or above ``folder`` is a folder this process can
    create files in: a file is made there (unique name) and removed. ValueError naming
    ``shown`` otherwise."""
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        raise ValueError(f"{shown}: {folder} is a file, not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".pixorjax-write-check.", dir=folder)
    except OSError as err:
        reason = err.strerror or type(err).__name__
        raise ValueError(f"{shown}: cannot be written: no file can be made in {folder} "
                         f"({reason})") from None
    os.close(fd)
    os.unlink(probe)


def check_folder(path, what: str = "output folder") -> Path:
    """Check that ``path`` is a folder or can be made one: ValueError when it, or the
    nearest existing path above it, is not a folder."""
    p = Path(path)
    shown = f"{what} {path}" if what else str(path)
    if p.exists() and not p.is_dir():
        raise ValueError(f"{shown}: exists and is not a folder")
    _check_writable(p, shown)
    return p


_NOT_REGULAR = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"),
                (stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a character device"),
                (stat.S_ISBLK, "a block device"))


def check_input(path, what: str = "input", *, noun: str = "file",
                error: type[Exception] = ValueError) -> Path:
    """Check, without opening it, that ``path`` names a regular file to read (a symlink
    counts as what it points to): returns it as a Path. ``what`` prefixes the name in
    the errors, ``noun`` names what was looked for ("no such volume file").

    Raises:
      TypeError: ``path`` is not a str or os.PathLike (e.g. None).
      FileNotFoundError: nothing is there.
      error (ValueError by default): it is a directory, FIFO, socket or device ("is a
        FIFO, not a regular file"; reading a FIFO would wait for a writer), or cannot
        be looked at.
    """
    if not isinstance(path, str | os.PathLike):
        raise TypeError(f"{what or 'path'}: expected a file path (str or os.PathLike), got "
                        f"{path!r}")
    p = Path(os.fspath(path))
    shown = f"{what} {p}" if what else str(p)
    try:
        mode = p.stat().st_mode
    except (FileNotFoundError, NotADirectoryError):
        raise FileNotFoundError(f"{shown}: no such {noun}") from None
    except OSError as err:
        raise error(f"{shown}: cannot be read ({err.strerror})") from None
    if not stat.S_ISREG(mode):
        kind = next((k for test, k in _NOT_REGULAR if test(mode)), "not a file")
        raise error(f"{shown}: is {kind}, not a regular file")
    return p


def check_distinct(inputs, outputs) -> None:
    """Refuse (ValueError), before any work, outputs that would destroy an input or
    each other.

    Args:
      inputs: (option, path) pairs of what the command reads: files or folders; a path
        that does not exist (a scene name, None) is skipped.
      outputs: (option, path) pairs of what it writes (None skipped).

    Refused: an output that is an input (the same path, a symlink to it, a hard link
    of it), an existing file inside an input folder, an output folder that is an input
    folder, and two outputs at one file. The messages name both options.
    """
    ins = [(w, *_identity(p)) for w, p in inputs if p is not None]
    ins = [(w, real, st) for w, real, st in ins if st is not None]
    seen = []
    for what, path in outputs:
        if path is None:
            continue
        real, st = _identity(path)
        for iwhat, ireal, ist in ins:
            if _same(real, st, ireal, ist):
                raise ValueError(f"{what} {path}: is the input {iwhat}; refusing to "
                                 "overwrite it")
            if (st is not None and not stat.S_ISDIR(st.st_mode)
                    and stat.S_ISDIR(ist.st_mode) and ireal in real.parents):
                raise ValueError(f"{what} {path}: is a file inside the input {iwhat}; "
                                 "refusing to overwrite it")
        for owhat, oreal, ost in seen:
            if _same(real, st, oreal, ost):
                raise ValueError(f"{what} {path}: is also the path of {owhat}; give "
                                 "each output its own file")
        seen.append((what, real, st))


def _identity(path):
    """(the real path, its os.stat or None when it does not exist) of ``path``."""
    real = Path(os.path.realpath(path))
    try:
        return real, real.stat()
    except OSError:
        return real, None


def _same(a: Path, sa, b: Path, sb) -> bool:
    """Whether two (real path, stat) name one file: equal paths or one inode."""
    return a == b or (sa is not None and sb is not None
                      and (sa.st_dev, sa.st_ino) == (sb.st_dev, sb.st_ino))


def write_atomic(path, write: Callable[[Path], object], *, what: str = "output",
                 suffix: str = ".tmp") -> Path:
    """``write(tmp)`` into a new temporary file beside the file ``path`` names (through a
    symlink), then rename it over that file; missing folders are made.

    The checks of :func:`check_output` come first. The temporary file has a unique name
    (``.NAME.XXXXXXXX`` + ``suffix``, made with ``O_EXCL``), so an existing file of that
    name, or a link there, is never opened; it is flushed to disk and given the mode of
    the file it replaces (a new file: the default mode under the process umask) before
    the rename, and removed when anything fails. ``suffix`` keeps an extension for
    writers that read it (".tmp.png"). An OSError names ``what`` and ``path``, not the
    temporary file. Returns ``path``.
    """
    t = check_output(path, what)
    shown = f"{what} {path}" if what else str(path)
    try:
        mode = stat.S_IMODE(t.stat().st_mode)
    except FileNotFoundError:
        mode = 0o666 & ~_umask()
    try:
        t.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(prefix=f".{t.name}.", suffix=suffix, dir=t.parent)
    except OSError as err:
        raise _named(err, shown) from None
    os.close(fd)
    tmp = Path(name)
    try:
        write(tmp)
        _finish(tmp, mode)
        os.replace(tmp, t)
    except BaseException as err:
        tmp.unlink(missing_ok=True)
        if isinstance(err, OSError) and not isinstance(err, _NamedError):
            raise _named(err, shown) from err
        raise
    _sync_folder(t.parent)
    return Path(path)


class _NamedError(OSError):
    """An OSError whose message already names the output (one line, no "[Errno N]")."""

    def __str__(self) -> str:
        return str(self.strerror)


def _named(err: OSError, shown: str) -> OSError:
    reason = err.strerror or str(err) or type(err).__name__
    return _NamedError(err.errno, f"{shown}: cannot be written ({reason})")


def _finish(tmp: Path, mode: int) -> None:
    """The temporary file flushed to disk with its final mode, before the rename."""
    os.chmod(tmp, mode)
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _sync_folder(folder: Path) -> None:
    """The rename made durable (best effort: some file systems refuse a folder fsync)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _umask() -> int:
    """This process's umask, read without changing it where Linux tells it."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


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
