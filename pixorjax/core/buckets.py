"""Shape buckets: sizes that many views round up to, so that a jitted per-view function
compiles once for views of similar sizes (a camera move then costs no compilation).

Maths layer: plain integers.
"""

from __future__ import annotations


def bucket(n: int, step: int) -> int:
    """``n`` rounded up to a multiple of ``step`` (>= step)."""
    return max(step, -(-int(n) // step) * step)


def geometric(n: int, *, floor: int = 16) -> int:
    """The smallest size ``m * 2**e`` >= ``n`` (and >= ``floor``) with m in 4..7: sizes
    grow by at most 5/4 from one bucket to the next, so padding wastes at most 25% and a
    range of sizes from n to 2n meets at most 4 buckets."""
    n = max(int(n), int(floor), 4)
    e = max(0, n.bit_length() - 3)  # n < 8 * 2**e
    for m in (4, 5, 6, 7, 8):
        if m << e >= n:
            return m << e
    raise AssertionError(n)  # unreachable: 8 * 2**e > n


def block(rows: int, chunk: int) -> int:
    """The largest power of two <= ``chunk`` that divides ``rows`` (rows per block of a
    chunked loop over ``rows``; ``rows`` itself when it is at most ``chunk``)."""
    if rows <= chunk:
        return rows
    b = 1
    while b * 2 <= chunk and rows % (b * 2) == 0:
        b *= 2
    return b
