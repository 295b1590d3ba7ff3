"""JAX's persistent compilation cache for pixorjax: the compiled programs of one
process kept on disk, so that a fresh process (a notebook restarted, a script run again,
the CLI) loads them instead of compiling again. XLA compilation is most of what a user
waits for on the first camera of a fresh process (experiments/viewer_bench.py, cold
against warm).

:class:`~pixorjax.apps.viewer.Viewer` and the CLI turn it on by default in
:func:`default_dir`. ``PIXORJAX_COMPILATION_CACHE`` chooses the folder, or turns it off
(``off``); ``Viewer(compilation_cache=False)`` and ``pixorjax --no-compilation-cache``
turn it off for one use. A cache folder set by the user for JAX itself
(``JAX_COMPILATION_CACHE_DIR`` or ``jax.config``) is used as it is.

The cache is trusted code: keep it in a folder only you can write (JAX's warning).
"""

from __future__ import annotations

import os
import tempfile
import warnings
from pathlib import Path

import jax

ENV = "PIXORJAX_COMPILATION_CACHE"
OFF = ("0", "off", "false", "no", "none", "")
MAX_BYTES = 1 << 30  # at most 1 GiB on disk, the least recently used programs dropped
# (a bound on disk use, not tuned: the demo and one viewer benchmark filled 3 MB)
MIN_COMPILE_S = 0.0  # every program: a camera move's cold cost is the sum of many
# small compiles (experiments/cold_start.py); JAX by default skips those under 1 s


def default_dir() -> Path | None:
    """The cache folder: ``$PIXORJAX_COMPILATION_CACHE`` (None when it says ``off``), else
    ``$XDG_CACHE_HOME/pixorjax/jax``, else ``~/.cache/pixorjax/jax``."""
    value = os.environ.get(ENV)
    if value is not None:
        return None if value.strip().lower() in OFF else Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "pixorjax" / "jax"


def in_use() -> Path | None:
    """The folder JAX's persistent compilation cache uses now (None: off)."""
    path = jax.config.jax_compilation_cache_dir
    return None if path is None else Path(path)


def use_compilation_cache(path: Path | str | None | bool = True) -> Path | None:
    """Turn on JAX's persistent compilation cache in ``path`` (True: :func:`default_dir`;
    None or False: leave it as it is) and return the folder in use (None: off).

    A folder already set for JAX is kept. An unwritable folder warns once (one line
    naming it) and leaves the cache off: it never stops a render. Called before or
    after the first compilation of the process alike (JAX checks again at the next
    compilation)."""
    current = in_use()
    if current is not None or path is None or path is False:
        return current
    folder = default_dir() if path is True else Path(path).expanduser()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".probe-"):
            pass
    except OSError as err:
        warnings.warn(f"compilation cache {folder}: cannot be written ({err.strerror or err}); "
                      f"compiling without it (set {ENV}=off to silence this)", stacklevel=2)
        return None
    from jax.experimental.compilation_cache import compilation_cache  # noqa: PLC0415

    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    try:  # JAX caps the folder's size only with filelock (a dependency of pixorjax)
        import filelock  # noqa: F401, PLC0415

        jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    except ImportError:
        pass
    jax.config.update("jax_compilation_cache_dir", str(folder))
    compilation_cache.reset_cache()  # a process that compiled already checks again
    return folder
