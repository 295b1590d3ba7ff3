"""Checkpoint folders on disk: the one orbax writer, crash recovery and checksums.

Every checkpoint (PixOrNet+OpNet, the metric embedding, super-resolution) is a folder
``out/`` of orbax sub-folders (one per pytree), ``config.json`` and ``checksums.json``
(:data:`MANIFEST`: the sha256 and size of every other file). :func:`write_checkpoint`
writes all of it into ``out.tmp/``, the manifest last, then swaps the folders
(:func:`replace_dir`: ``out`` -> ``out.old``, ``out.tmp`` -> ``out``, ``out.old``
removed). A crash at any point of a save leaves one of these states, and
:func:`newest_complete` finds the newest complete one:

* ``out.tmp`` with its manifest (and checksums that match): the save finished writing,
  so it is the newest state, whether or not ``out`` was already moved aside;
* else ``out`` (an ``out.tmp`` without a manifest is a save that did not finish);
* else, with no ``out``, an ``out.tmp`` with ``config.json`` (a folder a writer without
  manifests finished) or else ``out.old`` (the state before the save).

Loading reads that folder and leaves the files alone; :func:`recover` (run before every
save and before resuming) puts it in place as ``out`` and removes the leftovers.
Damage is refused with a ``ValueError`` naming the file: a checksum or size that differs
from the manifest, a file the manifest lists that is gone, an unreadable orbax tree,
``config.json`` without the keys or types its reader needs. A checkpoint without a
manifest (written before checksums existed) loads unverified, with a warning.

Pipeline layer: host-side file handling around orbax; no maths.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import signal
import threading
import warnings
from pathlib import Path

MANIFEST = "checksums.json"
MANIFEST_FORMAT = "pixorjax-checksums"


# --------------------------------------------------------------------------- small steps
# The file operations of a save, one function each, so that tests can make a save crash
# at any of them.

def _rename(src: Path, dst: Path) -> None:
    os.replace(src, dst)


def _remove(path: Path) -> None:
    shutil.rmtree(path)


def _save_trees(folder: Path, trees: dict) -> None:
    import orbax.checkpoint as ocp

    ckptr = ocp.StandardCheckpointer()
    for name, tree in trees.items():
        ckptr.save(folder / name, tree)
    ckptr.wait_until_finished()


def _write_file(path: Path, text: str) -> None:
    """``text`` into ``path`` through ``path.tmp``, flushed to disk before the rename."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    _rename(tmp, path)


# --------------------------------------------------------------------------- checksums

def _digest(path: Path, *, sync: bool = False) -> str:
    """sha256 of a file (hex); with ``sync``, the file is also flushed to disk."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
        if sync:
            os.fsync(f.fileno())
    return h.hexdigest()


def _files(folder: Path) -> list[str]:
    """Every regular file under ``folder`` but the manifest, as sorted relative paths."""
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*")
                  if p.is_file() and p.relative_to(folder).as_posix() != MANIFEST)


def write_manifest(folder) -> Path:
    """Write ``folder/checksums.json``: {"format", "version", "files": {relative path:
    {"sha256": hex, "bytes": size}}} over every other file of the folder."""
    folder = Path(folder)
    files = {rel: {"sha256": _digest(folder / rel, sync=True),
                   "bytes": (folder / rel).stat().st_size} for rel in _files(folder)}
    path = folder / MANIFEST
    _write_file(path, json.dumps({"format": MANIFEST_FORMAT, "version": 1, "files": files},
                                 indent=1))
    return path


def verify(folder, *, quiet: bool = False) -> bool:
    """Check every file of checkpoint ``folder`` against its manifest.

    Returns True when verified, False for a checkpoint without a manifest (legacy; a
    warning unless ``quiet``). Raises ValueError naming the first file that is missing,
    has another size or another sha256, or a manifest that cannot be read.
    """
    folder = Path(folder)
    path = folder / MANIFEST
    if not path.is_file():
        if not quiet:
            warnings.warn(f"{folder}: no {MANIFEST} (a checkpoint written before checksums); "
                          "loaded without verifying its files", stacklevel=3)
        return False
    try:
        manifest = json.loads(path.read_text())
        files = manifest["files"]
        if manifest.get("format") != MANIFEST_FORMAT or not isinstance(files, dict):
            raise ValueError("not a checksum manifest")
        entries = [(rel, str(e["sha256"]), int(e["bytes"])) for rel, e in files.items()]
    except (ValueError, KeyError, TypeError, AttributeError) as err:
        raise ValueError(f"{path}: unreadable checksum manifest ({err})") from None
    for rel, sha, size in entries:
        f = folder / rel
        if not f.is_file():
            raise ValueError(f"{f}: missing (the checkpoint's manifest lists it)")
        got = f.stat().st_size
        if got != size:
            raise ValueError(f"{f}: damaged, {got} bytes where the checkpoint's manifest "
                             f"says {size}")
        if _digest(f) != sha:
            raise ValueError(f"{f}: damaged, its sha256 differs from the checkpoint's manifest")
    return True


# --------------------------------------------------------------------------- writing

def _aside(out: Path, suffix: str) -> Path:
    return out.with_name(out.name + suffix)


def write_checkpoint(out, trees: dict, conf: dict) -> Path:
    """The one checkpoint writer: each pytree of ``trees`` in its orbax sub-folder,
    ``conf`` as ``config.json`` and the manifest last, in ``out.tmp``, which then
    replaces ``out`` (:func:`replace_dir`); a crash leaves the old or the new state
    (see the module docstring). Returns ``out`` (resolved)."""
    out = Path(out).resolve()
    recover(out)  # an earlier save that died: its newest complete state becomes ``out``
    tmp = _aside(out, ".tmp")
    if tmp.exists():
        _remove(tmp)
    tmp.mkdir(parents=True)
    _save_trees(tmp, trees)
    _write_file(tmp / "config.json", json.dumps(conf, indent=1))
    write_manifest(tmp)
    return replace_dir(tmp, out)


def replace_dir(tmp: Path, out: Path) -> Path:
    """Put the finished folder ``tmp`` in place of ``out`` (atomic renames; an existing
    ``out`` is kept aside as ``out.old`` until the new one is in place)."""
    tmp, out = Path(tmp), Path(out)
    if out.exists():
        old = _aside(out, ".old")
        if old.exists():
            _remove(old)
        _rename(out, old)
        _rename(tmp, out)
        _remove(old)
    else:
        _rename(tmp, out)
    return out


def update_config(out, conf: dict) -> Path:
    """Replace the ``config.json`` of checkpoint ``out`` (a copy with the new config and
    its manifest, swapped in like a save), so that a crash leaves the old or the new."""
    out = Path(out).resolve()
    recover(out)
    tmp = _aside(out, ".tmp")
    if tmp.exists():
        _remove(tmp)
    shutil.copytree(out, tmp)
    _write_file(tmp / "config.json", json.dumps(conf, indent=1))
    write_manifest(tmp)
    return replace_dir(tmp, out)


@contextlib.contextmanager
def no_interrupts():
    """Ignore Ctrl-C (SIGINT) inside the block, e.g. the save after a first Ctrl-C, so
    that a second one does not break orbax's writer threads mid-save (pages of their
    tracebacks); the handler is restored after. Only in the main thread (elsewhere
    signals cannot be set, and the block runs as it is)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


# --------------------------------------------------------------------------- finding, recovery

def _complete_tmp(tmp: Path) -> bool:
    """A finished save: the manifest is there and every file matches it."""
    if not (tmp / MANIFEST).is_file():
        return False
    try:
        return verify(tmp, quiet=True)
    except ValueError:
        return False


def newest_complete(out) -> Path | None:
    """The folder holding the newest complete state of checkpoint ``out``: ``out``,
    ``out.tmp`` or ``out.old`` (module docstring), or None when there is none. Reads
    only."""
    out = Path(out)
    tmp, old = _aside(out, ".tmp"), _aside(out, ".old")
    if tmp.is_dir() and _complete_tmp(tmp):
        return tmp
    if out.is_dir():
        return out
    if (tmp / "config.json").is_file():
        return tmp
    if (old / "config.json").is_file():
        return old
    return None


def recover(out) -> Path | None:
    """Make ``out`` the newest complete state of the checkpoint (:func:`newest_complete`)
    and remove ``out.tmp`` and ``out.old``; returns ``out``, or None when there is no
    state at all (the leftovers are then removed too)."""
    out = Path(out)
    tmp, old = _aside(out, ".tmp"), _aside(out, ".old")
    best = newest_complete(out)
    if best == tmp:
        replace_dir(tmp, out)
    elif best == old:
        _rename(old, out)
    for leftover in (tmp, old):
        if leftover.exists():
            _remove(leftover)
    return out if best is not None else None


def locate(path, kind: str = "pixorjax") -> Path:
    """The folder to load for checkpoint ``path`` (:func:`newest_complete`), with a
    warning when it is not ``path`` itself (a save was interrupted); FileNotFoundError
    when there is no checkpoint at all."""
    path = Path(path).resolve()
    found = newest_complete(path)
    if found is None or not (found / "config.json").is_file():
        raise FileNotFoundError(f"{path}: not a {kind} checkpoint (no config.json)")
    if found != path:
        warnings.warn(f"{path}: a save was interrupted; loading its newest complete state "
                      f"from {found.name}", stacklevel=3)
    return found


# --------------------------------------------------------------------------- reading

def read_config(folder, fmt: str, version: int, kind: str, fields: dict) -> dict:
    """``folder/config.json``, checked: format ``fmt`` v``version`` and each key of
    ``fields`` present with a value of its type (a type or a tuple of types). ``kind``
    names the checkpoint in the errors. FileNotFoundError without the file, ValueError
    naming it otherwise."""
    folder = Path(folder)
    cfg_file = folder / "config.json"
    if not cfg_file.is_file():
        raise FileNotFoundError(f"{folder}: not a {kind} checkpoint (no config.json)")
    try:
        conf = json.loads(cfg_file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{cfg_file}: not valid JSON ({err})") from None
    if not isinstance(conf, dict) or conf.get("format") != fmt or conf.get("version") != version:
        raise ValueError(f"{folder}: not a {fmt} v{version} checkpoint")
    check_fields(cfg_file, conf, fields)
    return conf


def check_fields(where, conf: dict, fields: dict, prefix: str = "") -> None:
    """ValueError naming ``where`` unless each key of ``fields`` is in ``conf`` with a
    value of its type (bool is no number here)."""
    for key, types in fields.items():
        if key not in conf:
            raise ValueError(f"{where}: damaged, no '{prefix}{key}'")
        value, types = conf[key], types if isinstance(types, tuple) else (types,)
        if not isinstance(value, types) or (isinstance(value, bool) and bool not in types):
            names = " or ".join("null" if t is type(None) else t.__name__ for t in types)
            raise ValueError(f"{where}: damaged, '{prefix}{key}' is {value!r}, expected "
                             f"{names}")


def restore_tree(folder, name: str, template):
    """The orbax tree ``folder/name`` restored like ``template``; ValueError naming the
    folder (and orbax's first line) when it cannot be read."""
    import orbax.checkpoint as ocp

    path = Path(folder) / name
    if not path.is_dir():
        raise ValueError(f"{path}: missing (the checkpoint has no {name}/)")
    try:
        return ocp.StandardCheckpointer().restore(path, template)
    except Exception as err:  # orbax and tensorstore raise many types, with pages of text
        first = (str(err).strip().splitlines() or [type(err).__name__])[0][:300]
        raise ValueError(f"{path}: damaged, orbax cannot read it ({first})") from None
