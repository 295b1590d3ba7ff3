"""Length-limited canonical Huffman codes, the entropy coder of the codec (paper Sec. 3.5.2).

Pure numpy. :func:`huffman_lengths` gives the optimal code lengths of given symbol
frequencies (Moffat and Katajainen's in-place algorithm), shortened to at most
``MAX_BITS`` bits as in JPEG; :func:`canonical_codes` numbers the codes canonically (by
length, then symbol), so that a file stores the lengths alone; :func:`decode_table` is
the lookup table of a canonical code over windows of its longest code's bits, one entry
per window, which :mod:`~pixorjax.codec.stream` reads at every bit position at once.
"""

from __future__ import annotations

import numpy as np

from pixorjax.codec.bitio import CodecError

MAX_BITS = 20  # longest Huffman code


def huffman_lengths(freq, max_bits: int = MAX_BITS) -> np.ndarray:
    """Code lengths of a Huffman code, limited to ``max_bits``.

    Args:
      freq: int, how often each symbol occurs (0 = absent), [A].
      max_bits: longest code allowed; needs 2**max_bits >= the symbols present.

    Returns:
      int64, code length of each symbol (0 for absent ones), [A]. A single present symbol
      gets length 1. Lengths come from the in-place algorithm of Moffat and Katajainen
      (1995) on the sorted frequencies; codes longer than ``max_bits`` are shortened as
      in JPEG (ITU T.81, Annex K.3), which keeps the code complete.
    """
    f = np.asarray(freq, np.int64)
    out = np.zeros(f.shape[0], np.int64)
    present = np.flatnonzero(f > 0)
    n = present.size
    if n == 0:
        return out
    if n == 1:
        out[present] = 1
        return out
    if n > 1 << max_bits:
        raise ValueError(f"{n} symbols do not fit codes of at most {max_bits} bits")
    order = present[np.argsort(f[present], kind="stable")]  # ascending frequency
    a = f[order].tolist()
    # Moffat & Katajainen, "In-place calculation of minimum-redundancy codes"
    a[0] += a[1]
    root, leaf = 0, 2
    for nxt in range(1, n - 1):
        if leaf >= n or a[root] < a[leaf]:
            a[nxt] = a[root]
            a[root] = nxt
            root += 1
        else:
            a[nxt] = a[leaf]
            leaf += 1
        if leaf >= n or (root < nxt and a[root] < a[leaf]):
            a[nxt] += a[root]
            a[root] = nxt
            root += 1
        else:
            a[nxt] += a[leaf]
            leaf += 1
    a[n - 2] = 0
    for nxt in range(n - 3, -1, -1):
        a[nxt] = a[a[nxt]] + 1
    avbl, used, depth, root, nxt = 1, 0, 0, n - 2, n - 1
    while avbl > 0:
        while root >= 0 and a[root] == depth:
            used += 1
            root -= 1
        while avbl > used:
            a[nxt] = depth
            nxt -= 1
            avbl -= 1
        avbl, depth, used = 2 * used, depth + 1, 0
    lengths = np.asarray(a, np.int64)  # non-increasing: the rarest symbol first
    if lengths[0] > max_bits:
        counts = np.bincount(lengths).tolist()
        for i in range(len(counts) - 1, max_bits, -1):
            while counts[i] > 0:
                j = i - 2
                while counts[j] == 0:
                    j -= 1
                counts[i] -= 2
                counts[i - 1] += 1
                counts[j + 1] += 2
                counts[j] -= 1
        lengths = np.repeat(np.arange(len(counts)), counts)[::-1]  # rarest first again
    out[order] = lengths
    return out


def canonical_codes(lengths) -> np.ndarray:
    """int64, the canonical Huffman code of each symbol (by length, then symbol), [A]."""
    ln = np.asarray(lengths, np.int64)
    codes = np.zeros(ln.shape[0], np.int64)
    present = np.flatnonzero(ln > 0)
    if present.size == 0:
        return codes
    top = int(ln.max())
    order = present[np.lexsort((present, ln[present]))]
    span = np.int64(1) << (top - ln[order])
    start = np.concatenate([[0], np.cumsum(span)[:-1]])
    codes[order] = start >> (top - ln[order])
    return codes


def decode_table(lengths):
    """Lookup tables of a canonical code over windows of ``top`` bits: (symbol of each
    window (-1: no code), code length of each window, top)."""
    ln = np.asarray(lengths, np.int64)
    present = np.flatnonzero(ln > 0)
    top = int(ln.max())
    order = present[np.lexsort((present, ln[present]))]
    span = np.int64(1) << (top - ln[order])
    if int(span.sum()) > 1 << top:
        raise CodecError("corrupted data: the Huffman code lengths are not a prefix code")
    fill = (1 << top) - int(span.sum())
    sym = np.concatenate([np.repeat(order, span), np.full(fill, -1, np.int64)])
    lens = np.concatenate([np.repeat(ln[order], span), np.zeros(fill, np.int64)])
    return sym, lens, top
