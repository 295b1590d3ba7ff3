"""Command-line entry point: ``pixorjax render | demo | info | train | evaluate |
compress | decompress`` and ``pixorjax --version``.

A thin layer: it parses arguments, calls the library and prints. All maths lives in the
library modules. Bad input (malformed options, missing or unreadable files, unknown
scenes, out-of-range values, requests whose memory estimate (:mod:`pixorjax.core.limits`)
exceeds what is free) ends with a one-line ``error:`` message on stderr and exit
status 2, before any work or output, never a traceback; warnings print as one
``warning:`` line. ``evaluate`` exits 1, with one ``error:`` line, when some
methods failed; its report then holds the other methods' scores and the errors.

Default transfer function (``render`` without ``--tf`` / ``--random-tf``): the ramp colours
of ``default_palette(volume, --groups)`` with an opacity rising linearly from 0 to 0.1
inside every group (``make_tf(palette, alpha_range=[[0, 0.1]] * m)``): translucent enough
to show inner structure at step 1.

Compiled programs are kept in JAX's persistent compilation cache
(:mod:`pixorjax.renderer.compile_cache`), so that the next run does not compile them
again; ``--no-compilation-cache`` or ``PIXORJAX_COMPILATION_CACHE=off`` turns it off.
"""

from __future__ import annotations

import sys
import warnings

from pixorjax.cli.options import EXIT_USAGE
from pixorjax.cli.parser import build_parser
from pixorjax.renderer.compile_cache import use_compilation_cache

__all__ = ["build_parser", "main"]


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (0 ok, 1 some evaluated methods
    failed, 2 bad input, 130 interrupted)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help/--version (0) or a usage error (2)
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    shown = warnings.formatwarning
    warnings.formatwarning = _format_warning
    try:
        use_compilation_cache(not args.no_compilation_cache)
        return args.func(args)
    except (OSError, ValueError) as exc:  # FileNotFoundError, VolumeError, bad TF, ...
        msg = " ".join(str(exc).split()) or type(exc).__name__
        print(f"pixorjax: error: {msg}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("pixorjax: interrupted", file=sys.stderr)
        return 130
    finally:
        warnings.formatwarning = shown


def _format_warning(message, category, filename, lineno, line=None) -> str:
    """A warning as one ``pixorjax: warning:`` line (no source line)."""
    return f"pixorjax: warning: {' '.join(str(message).split())}\n"


if __name__ == "__main__":
    sys.exit(main())
