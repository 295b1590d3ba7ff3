"""Lossless compression of cluster-rendered images (paper Sec. 3.5.2, Table 6).

Bottom layer: pure numpy (no jax). A cluster-rendered image (Algorithm 1) gives every
member of a cluster its representative's RGB, so the 8-bit RGBA image is stored as

* a colour table, uint8 [n, 3]: row 0 is the background (black), row c the 8-bit RGB of
  id c;
* the id of each pixel, uint16 [H, W] (0 = background), flattened row by row;
* the alpha of each pixel, uint8 [H, W] (``round(255 * alpha)``), flattened likewise.

Each of the two pixel streams (and each colour channel) is compressed independently
by :func:`encode_stream`, and :func:`decode_image` gives back exactly the arrays that
were encoded, so :func:`to_rgba` reproduces the 8-bit cluster-rendered image bit for bit.

The stream coder: our reading of Sec. 3.5.2
-------------------------------------------
The paper compresses each stream "using Huffman Encoding, followed by RLE", where
"patterns of length 1 do not have their counts appended" and "a series of patterns of
length 1 from the RLE output [is] substituted with a single code". We read this as one
run-length + Huffman coder over one token alphabet, the same layout as DEFLATE's
literal/length alphabet (Huffman codes are given to the run-length tokens; run-length
coding the Huffman bit string instead would cut runs at code boundaries):

1. RLE: the symbols split into maximal runs (value v, length n).
2. Each run emits the *value token* v; a run with n >= 2 then emits one *repeat
   token*: "the previous value again r = n - 1 times", with r coded as bucket
   b = floor(log2 r) (token V + b, V = the value alphabet's size) followed by b extra
   bits (r - 2**b), as Elias-gamma codes do. A run of length 1 is its value token alone:
   it carries no count.
2'. Pattern replacement: a series of length-1 runs is replaced by the series of its
   value codes alone. Repeat tokens are their own part of the alphabet, so a decoder
   knows that a count follows only when it reads one; the series needs no marker, and
   an explicit "series of L literals" code (a marker plus L) would only add bits.
3. Huffman: one canonical Huffman code over all value and repeat tokens, code lengths
   limited to ``MAX_BITS`` (20). The code-length table (one length per value and bucket)
   is itself run-length + Huffman coded with a table of raw 5-bit lengths.

Decoding is stateless (a token's code fixes how many extra bits follow), so it is
vectorized: every bit position is decoded by one table lookup, pointer doubling gives
jumps of 32 tokens, a short loop follows the chain of every 32nd token start from bit 0
and the tokens in between are filled in array-wise. A 512 x 512 stream encodes and
decodes in about 0.1-0.5 s (the worst case, 262k distinct-looking 16-bit symbols, is the
slowest).

2-D prediction (our addition to the paper's scheme)
---------------------------------------------------
The paper codes the flattened streams as they are ("none" below). The encoder may also
apply a reversible 2-D prediction before the stream coder and keeps whichever is
smallest (``filters="auto"``, the default):

* ids: "up" replaces every id equal to the id above it by an escape symbol (n, one past
  the colour table), so that a cluster spanning several rows becomes runs of escapes;
* alpha: "sub", "up" or "grad" code ``alpha - prediction`` mod 256 with the left, the
  upper, or the gradient (left + up - upper-left) neighbour as prediction (PNG's Sub
  and Up filters, and LOCO-I's planar predictor); each inverts with cumulative sums.

The colour table may likewise be coded as row differences ("delta"); the ids are kept as
given, and :func:`rgba_to_ids` and :func:`cluster_ids` number them in colour order, so
that the table is sorted.

File format (version 1)
-----------------------
``b"PXJC"``, version (u8), flags (u8, 0), id, alpha and colour filters (u8 each),
height, width, colours n, byte sizes of the colour, id and alpha parts (u32 each), CRC32
of everything else (u32), then the three parts (integers little-endian). The colour
part is three streams (R, G, B). Every decoding error (bad magic, unknown version,
truncated or corrupted data, checksum mismatch, ids outside the colour table) raises
:class:`CodecError`, a ValueError that says what is wrong.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

MAGIC = b"PXJC"
VERSION = 1
MAX_BITS = 20  # longest Huffman code
_TABLE_BITS = 5  # raw code lengths of the inner (code-length) table
_MAX_SYMBOLS = 1 << 31  # symbols of one stream
MAX_ALPHABET = 1 << 24  # symbols of a stream are below this
ID_FILTERS = ("none", "up")
ALPHA_FILTERS = ("none", "sub", "up", "grad")
COLOR_FILTERS = ("none", "delta")
_HEADER = struct.Struct("<4sBBBBBIIIIIII")


class CodecError(ValueError):
    """Bad, truncated or corrupted compressed data (or input the codec cannot store)."""


# --------------------------------------------------------------------------- varints

def _put_varint(out: bytearray, v: int) -> None:
    v = int(v)
    if v < 0:
        raise ValueError("varints are unsigned")
    while True:
        b = v & 0x7F
        v >>= 7
        if v:
            out.append(b | 0x80)
        else:
            out.append(b)
            return


def _get_varint(buf, pos: int, what: str) -> tuple[int, int]:
    v, shift = 0, 0
    while True:
        if pos >= len(buf):
            raise CodecError(f"truncated data: the end came inside the {what}")
        b = buf[pos]
        pos += 1
        v |= (b & 0x7F) << shift
        if not b & 0x80:
            return v, pos
        shift += 7
        if shift > 63:
            raise CodecError(f"corrupted data: the {what} is not a valid number")


# --------------------------------------------------------------------------- Huffman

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


def _decode_table(lengths):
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


# --------------------------------------------------------------------------- bits

def _pack_fields(values, widths) -> bytes:
    """MSB-first concatenation of ``values[i]`` written in ``widths[i]`` bits."""
    v = np.asarray(values, np.int64)
    w = np.asarray(widths, np.int64)
    keep = w > 0
    v, w = v[keep], w[keep]
    total = int(w.sum())
    if total == 0:
        return b""
    field = np.repeat(np.arange(w.size), w)
    start = np.cumsum(w) - w
    j = np.arange(total, dtype=np.int64) - start[field]
    bits = ((v[field] >> (w[field] - 1 - j)) & 1).astype(np.uint8)
    return np.packbits(bits).tobytes()


def _words(payload: np.ndarray) -> np.ndarray:
    """int64, the 40 bits starting at each byte of ``payload`` (zeros past its end)."""
    b = np.concatenate([payload, np.zeros(5, np.uint8)]).astype(np.int64)
    n = payload.size
    return (b[:n] << 32) | (b[1:n + 1] << 24) | (b[2:n + 2] << 16) | (b[3:n + 3] << 8) | \
        b[4:n + 4]


def _windows(payload: np.ndarray, pos, width: int) -> np.ndarray:
    """int64, the ``width`` (<= 32) bits starting at each bit position ``pos``."""
    pos = np.asarray(pos, np.int64)
    word = _words(payload)[pos >> 3]
    return (word >> (40 - width - (pos & 7))) & ((1 << width) - 1)


def _all_windows(payload: np.ndarray, width: int) -> np.ndarray:
    """int64, the ``width`` (<= 32) bits starting at every bit position, [8 * bytes]."""
    word = _words(payload)
    out = np.empty((payload.size, 8), np.int64)
    for o in range(8):
        out[:, o] = (word >> (40 - width - o)) & ((1 << width) - 1)
    return out.reshape(-1)


# --------------------------------------------------------------------------- streams

def _runs(symbols: np.ndarray):
    """Maximal runs of a 1-D array: (value of each run, length of each run)."""
    change = np.flatnonzero(symbols[1:] != symbols[:-1]) + 1
    start = np.concatenate([[0], change])
    length = np.diff(np.concatenate([start, [symbols.size]]))
    return symbols[start].astype(np.int64), length.astype(np.int64)


def _tokens(symbols: np.ndarray, alphabet: int):
    """RLE tokens: (token of each, extra-bit value, extra-bit count)."""
    value, length = _runs(symbols)
    rep = length - 1
    has = rep > 0
    bucket = np.zeros(rep.shape, np.int64)
    bucket[has] = np.floor(np.log2(rep[has])).astype(np.int64)
    # floating-point log2 can be off by one near powers of two: fix exactly
    bucket[has] -= (np.int64(1) << bucket[has]) > rep[has]
    bucket[has] += (np.int64(1) << (bucket[has] + 1)) <= rep[has]
    n = value.size + int(has.sum())
    at = np.arange(value.size) + np.concatenate([[0], np.cumsum(has)[:-1]])
    tok = np.empty(n, np.int64)
    extra = np.zeros(n, np.int64)
    nextra = np.zeros(n, np.int64)
    tok[at] = value
    tok[at[has] + 1] = alphabet + bucket[has]
    extra[at[has] + 1] = rep[has] - (np.int64(1) << bucket[has])
    nextra[at[has] + 1] = bucket[has]
    return tok, extra, nextra


def _encode(symbols: np.ndarray, out: bytearray, raw_table: bool) -> None:
    n = symbols.size
    _put_varint(out, n)
    if n == 0:
        return
    alphabet = int(symbols.max()) + 1
    tok, extra, nextra = _tokens(symbols, alphabet)
    buckets = int(tok.max()) - alphabet + 1 if tok.max() >= alphabet else 0
    lengths = huffman_lengths(np.bincount(tok, minlength=alphabet + buckets))
    _put_varint(out, alphabet)
    out.append(buckets)
    if raw_table:  # the code-length table of a code-length table: 5 bits each
        out += _pack_fields(lengths, np.full(lengths.size, _TABLE_BITS))
    else:
        _encode(lengths, out, raw_table=True)
    codes = canonical_codes(lengths)
    fields = np.stack([codes[tok], extra], axis=1).reshape(-1)
    widths = np.stack([lengths[tok], nextra], axis=1).reshape(-1)
    payload = _pack_fields(fields, widths)
    _put_varint(out, tok.size)
    _put_varint(out, len(payload))
    out += payload


def encode_stream(symbols) -> bytes:
    """Compress a 1-D array of unsigned integers (run-length + Huffman, Sec. 3.5.2).

    Args:
      symbols: unsigned int (or non-negative int), the values, flattened, [N].

    Returns:
      bytes, self-delimiting (see the module docstring); :func:`decode_stream` inverts it.
    """
    s = np.asarray(symbols)
    if s.dtype.kind not in "ui":
        raise CodecError(f"symbols must be integers, got {s.dtype}")
    s = s.reshape(-1).astype(np.int64)
    if s.size and s.min() < 0:
        raise CodecError("symbols must be non-negative")
    if s.size and s.max() >= MAX_ALPHABET:
        raise CodecError(f"symbols must be below {MAX_ALPHABET}, got {int(s.max())}")
    if s.size > _MAX_SYMBOLS:
        raise CodecError(f"at most {_MAX_SYMBOLS} symbols per stream, got {s.size}")
    out = bytearray()
    _encode(s, out, raw_table=False)
    return bytes(out)


def _decode(buf, pos: int, raw_table: bool, max_symbols: int, max_alphabet: int, what: str):
    n, pos = _get_varint(buf, pos, f"{what}'s length")
    if n > max_symbols:
        raise CodecError(f"corrupted data: the {what} claims {n} symbols, at most "
                         f"{max_symbols} expected")
    if n == 0:
        return np.zeros(0, np.int64), pos
    alphabet, pos = _get_varint(buf, pos, f"{what}'s alphabet size")
    if pos >= len(buf):
        raise CodecError(f"truncated data: the end came inside the {what}'s header")
    buckets = buf[pos]
    pos += 1
    size = alphabet + buckets
    if not 1 <= alphabet <= max_alphabet:
        raise CodecError(f"corrupted data: the {what} holds symbols up to {alphabet - 1}, "
                         f"at most {max_alphabet - 1} allowed")
    if buckets > 32:
        raise CodecError(f"corrupted data: the {what} has {buckets} run-length buckets, "
                         f"at most 32 allowed")
    if raw_table:
        nbytes = (size * _TABLE_BITS + 7) // 8
        if pos + nbytes > len(buf):
            raise CodecError(f"truncated data: the end came inside the {what}'s code table")
        raw = np.frombuffer(bytes(buf[pos:pos + nbytes]), np.uint8)
        lengths = _windows(raw, np.arange(size) * _TABLE_BITS, _TABLE_BITS)
        pos += nbytes
    else:
        lengths, pos = _decode(buf, pos, True, size, MAX_BITS + 1, f"{what}'s code table")
        if lengths.size != size:
            raise CodecError(f"corrupted data: the {what}'s code table has {lengths.size} "
                             f"entries, {size} expected")
    if lengths.size == 0 or lengths.max() > MAX_BITS or lengths.max() < 1:
        raise CodecError(f"corrupted data: the {what}'s code lengths are out of range")
    ntok, pos = _get_varint(buf, pos, f"{what}'s token count")
    nbytes, pos = _get_varint(buf, pos, f"{what}'s payload size")
    if ntok < 1 or ntok > n:
        raise CodecError(f"corrupted data: the {what} has {ntok} tokens for {n} symbols")
    if pos + nbytes > len(buf):
        raise CodecError(f"truncated data: the {what}'s payload needs {nbytes} bytes, "
                         f"{len(buf) - pos} left")
    payload = np.frombuffer(bytes(buf[pos:pos + nbytes]), np.uint8)
    pos += nbytes
    tok, rep = _decode_tokens(payload, ntok, lengths, alphabet, what)
    is_rep = tok >= alphabet
    if is_rep[0] or np.any(is_rep[1:] & is_rep[:-1]):
        raise CodecError(f"corrupted data: a repeat without a value in the {what}")
    count = np.where(is_rep, rep, 1)
    if int(count.sum()) != n:
        raise CodecError(f"corrupted data: the {what} decodes to {int(count.sum())} symbols, "
                         f"{n} expected")
    value = np.where(is_rep, 0, tok)
    value[is_rep] = tok[np.flatnonzero(is_rep) - 1]
    return np.repeat(value, count), pos


def _decode_tokens(payload, ntok: int, lengths, alphabet: int, what: str):
    """The tokens of a payload and the repeat count r of each (0 for values)."""
    sym, lens, top = _decode_table(lengths)
    nbits = payload.size * 8
    win = _all_windows(payload, top)
    tok_at = sym[win]
    idx = np.int32 if nbits < (1 << 30) else np.int64
    nxt = np.arange(nbits, dtype=np.int64) + lens[win] + np.where(tok_at >= alphabet,
                                                                  tok_at - alphabet, 0)
    bad = nbits + 1  # sentinel: no code starts here, it runs past the end, or the end
    nxt[(tok_at < 0) | (nxt > nbits)] = bad
    one = np.concatenate([nxt, [bad, bad]]).astype(idx)
    # the chain of token starts from bit 0: jumps of 2**levels tokens by pointer
    # doubling, a short loop over every 2**levels-th token, then the tokens in between
    levels = 5 if ntok > 1 << 12 else 0
    far = one
    for _ in range(levels):
        far = far[far]
    block = 1 << levels
    coarse = np.full(-(-ntok // block), bad, np.int64)  # bad once the chain runs out
    q = 0
    for i in range(coarse.size):
        coarse[i] = q
        q = int(far[q])
        if q == bad:
            break
    chain = np.empty((coarse.size, block), np.int64)
    chain[:, 0] = coarse
    for j in range(1, block):
        chain[:, j] = one[np.minimum(chain[:, j - 1], bad)]
    chain = chain.reshape(-1)[:ntok]
    if nbits == 0 or chain.max() >= nbits:
        raise CodecError(f"corrupted data: the {what}'s payload ends before its "
                         f"{ntok} tokens")
    end = int(one[chain[-1]])
    if end > nbits or (end + 7) // 8 != payload.size:
        raise CodecError(f"corrupted data: the {what}'s payload does not end with its "
                         f"last token")
    tok = tok_at[chain]
    rep = np.zeros(ntok, np.int64)
    is_rep = tok >= alphabet
    if np.any(is_rep):
        b = tok[is_rep] - alphabet
        at = chain[is_rep] + lens[win[chain[is_rep]]]
        ext = np.zeros(b.size, np.int64)
        nz = b > 0
        if np.any(nz):
            ext[nz] = _windows(payload, at[nz], 32) >> (32 - b[nz])
        rep[is_rep] = (np.int64(1) << b) + ext
    return tok, rep


def decode_stream(data, *, max_symbols: int = _MAX_SYMBOLS,
                  max_alphabet: int = MAX_ALPHABET) -> np.ndarray:
    """Invert :func:`encode_stream`: int64 [N]. Raises :class:`CodecError` on data that is
    not exactly one stream (truncated, corrupted or followed by other bytes).

    Args:
      data: bytes, one stream.
      max_symbols: refuse streams that claim more symbols (bounds the memory used).
      max_alphabet: refuse streams whose largest symbol is not below this.
    """
    buf = memoryview(bytes(data))
    out, pos = _decode_one(buf, 0, "stream", max_symbols, max_alphabet)
    if pos != len(buf):
        raise CodecError(f"corrupted data: {len(buf) - pos} bytes follow the stream")
    return out


def _decode_one(buf, pos, what, max_symbols, max_alphabet):
    try:
        return _decode(buf, pos, False, max_symbols, max_alphabet, what)
    except (IndexError, OverflowError, MemoryError) as exc:  # belt and braces
        raise CodecError(f"corrupted data in the {what}: {exc}") from exc


# --------------------------------------------------------------------------- 2-D filters

def _id_filter(ids: np.ndarray, name: str, escape: int) -> np.ndarray:
    if name == "none":
        return ids
    out = ids.astype(np.int64)
    same = np.zeros(ids.shape, bool)
    same[1:] = ids[1:] == ids[:-1]
    out[same] = escape
    return out


def _id_unfilter(sym: np.ndarray, name: str, escape: int) -> np.ndarray:
    if name == "none":
        return sym
    out = sym.copy()
    if out.shape[0] and np.any(out[0] == escape):
        raise CodecError("corrupted data: an 'up' escape in the first row of ids")
    for y in range(1, out.shape[0]):
        row = out[y]
        esc = row == escape
        row[esc] = out[y - 1][esc]
    return out


def _alpha_filter(a: np.ndarray, name: str) -> np.ndarray:
    a = a.astype(np.uint8)
    if name in ("sub", "grad"):
        a = a.copy()
        a[:, 1:] = a[:, 1:] - a[:, :-1]
    if name in ("up", "grad"):
        a = a.copy()
        a[1:] = a[1:] - a[:-1]
    return a


def _alpha_unfilter(r: np.ndarray, name: str) -> np.ndarray:
    r = r.astype(np.uint8)
    if name in ("up", "grad"):
        r = np.cumsum(r, axis=0, dtype=np.uint8)
    if name in ("sub", "grad"):
        r = np.cumsum(r, axis=1, dtype=np.uint8)
    return r


def _color_filter(colors: np.ndarray, name: str) -> list:
    """The three channel streams of the colour table: as they are, or each row's
    difference to the row before (mod 256; the table is sorted by colour)."""
    c = colors.astype(np.uint8)
    if name == "delta":
        c = c.copy()
        c[1:] = c[1:] - c[:-1]
    return [c[:, i] for i in range(3)]


def _color_unfilter(channels: np.ndarray, name: str) -> np.ndarray:
    c = channels.astype(np.uint8)
    return np.cumsum(c, axis=0, dtype=np.uint8) if name == "delta" else c


# --------------------------------------------------------------------------- images

def _check_image(ids, alpha, colors):
    ids = np.asarray(ids)
    alpha = np.asarray(alpha)
    colors = np.asarray(colors)
    if ids.ndim != 2 or ids.dtype.kind not in "ui":
        raise CodecError(f"ids must be a 2-D integer array [H, W], got {ids.dtype} "
                         f"{ids.shape}")
    if alpha.shape != ids.shape or alpha.dtype != np.uint8:
        raise CodecError(f"alpha must be uint8 of the ids' shape {ids.shape}, got "
                         f"{alpha.dtype} {alpha.shape}")
    if colors.ndim != 2 or colors.shape[1] != 3 or colors.dtype != np.uint8 or \
            not 1 <= colors.shape[0] <= 65536:
        raise CodecError(f"colors must be uint8 [n, 3] with 1 <= n <= 65536, got "
                         f"{colors.dtype} {colors.shape}")
    if max(ids.shape) >= 1 << 32:  # the header's uint32 height and width
        raise CodecError(f"image too large: {ids.shape}")
    if ids.size and (int(ids.min()) < 0 or int(ids.max()) >= colors.shape[0]):
        raise CodecError(f"ids must be in [0, {colors.shape[0]}) (the colour table), got "
                         f"{int(ids.min())}..{int(ids.max())}")
    return ids.astype(np.int64), alpha, colors


def encode_image(ids, alpha, colors, *, filters="auto") -> bytes:
    """Compress a cluster image: colour table, ids and alpha (Sec. 3.5.2, Table 6).

    Args:
      ids: uint16 (any unsigned int < 65536), colour-table row of each pixel, 0 =
        background, [H, W].
      alpha: uint8, 8-bit opacity of each pixel, [H, W].
      colors: uint8, 8-bit RGB of each id (row 0: the background), [n, 3], n <= 65536.
      filters: "auto" (try every 2-D prediction, keep the smallest), "none" (the
        paper's flattened streams), or a pair (id filter, alpha filter) of ``ID_FILTERS``
        and ``ALPHA_FILTERS``.

    Returns:
      bytes in the PXJC format (module docstring); :func:`sizes` splits it into parts.
    """
    ids, alpha, colors = _check_image(ids, alpha, colors)
    h, w = ids.shape
    ncol = colors.shape[0]
    color_opts = COLOR_FILTERS
    if filters == "auto":
        id_opts, alpha_opts = ID_FILTERS, ALPHA_FILTERS
    elif filters == "none":
        id_opts, alpha_opts, color_opts = ("none",), ("none",), ("none",)
    else:
        try:
            fid, fal = filters
        except (TypeError, ValueError):
            raise CodecError(f"filters must be 'auto', 'none' or (id, alpha), got "
                             f"{filters!r}") from None
        if fid not in ID_FILTERS or fal not in ALPHA_FILTERS:
            raise CodecError(f"unknown filters {filters!r}: ids {ID_FILTERS}, alpha "
                             f"{ALPHA_FILTERS}")
        id_opts, alpha_opts = (fid,), (fal,)
    # the smallest stream of each option (the first one on ties)
    fid, id_bytes = min(((f, encode_stream(_id_filter(ids, f, ncol))) for f in id_opts),
                        key=lambda t: len(t[1]))
    fal, alpha_bytes = min(((f, encode_stream(_alpha_filter(alpha, f))) for f in alpha_opts),
                           key=lambda t: len(t[1]))
    id_f, alpha_f = ID_FILTERS.index(fid), ALPHA_FILTERS.index(fal)
    fco, color_bytes = min(((f, b"".join(encode_stream(c) for c in _color_filter(colors, f)))
                            for f in color_opts), key=lambda t: len(t[1]))
    head = _HEADER.pack(MAGIC, VERSION, 0, id_f, alpha_f, COLOR_FILTERS.index(fco), h, w,
                        ncol, len(color_bytes), len(id_bytes), len(alpha_bytes), 0)
    body = color_bytes + id_bytes + alpha_bytes
    crc = zlib.crc32(body, zlib.crc32(head[:-4]))
    return head[:-4] + struct.pack("<I", crc) + body


def _parse_header(data: bytes) -> dict:
    if len(data) < 4 or data[:4] != MAGIC:
        raise CodecError(f"not a PXJC file (bad magic {bytes(data[:4])!r}, expected "
                         f"{MAGIC!r})")
    if len(data) < 5:
        raise CodecError("truncated data: the end came inside the header")
    if data[4] != VERSION:
        raise CodecError(f"unknown PXJC version {data[4]} (this reader knows {VERSION})")
    if len(data) < _HEADER.size:
        raise CodecError(f"truncated data: {len(data)} bytes, the header alone needs "
                         f"{_HEADER.size}")
    _, _, flags, id_f, alpha_f, col_f, h, w, ncol, nc, ni, na, crc = _HEADER.unpack_from(data)
    head = {"height": h, "width": w, "colors": ncol, "id_filter": id_f,
            "alpha_filter": alpha_f, "color_filter": col_f, "sizes": (nc, ni, na)}
    total = _HEADER.size + nc + ni + na
    if len(data) < total:
        raise CodecError(f"truncated data: {len(data)} bytes, the header announces {total}")
    if len(data) > total:
        raise CodecError(f"corrupted data: {len(data) - total} bytes after the announced "
                         f"{total}")
    if zlib.crc32(data[_HEADER.size:], zlib.crc32(data[:_HEADER.size - 4])) != crc:
        raise CodecError("corrupted data: CRC32 checksum mismatch")
    if flags != 0 or id_f >= len(ID_FILTERS) or alpha_f >= len(ALPHA_FILTERS) or \
            col_f >= len(COLOR_FILTERS) or not 1 <= ncol <= 65536:
        raise CodecError("corrupted data: header fields out of range")
    return head


def sizes(data) -> dict:
    """Byte counts of the parts of a PXJC file: ``header``, ``colors``, ``ids``,
    ``alpha``, ``total``; plus the filters chosen and the image shape."""
    data = bytes(data)
    head = _parse_header(data)
    nc, ni, na = head["sizes"]
    return {"header": _HEADER.size, "colors": nc, "ids": ni, "alpha": na,
            "total": len(data), "height": head["height"], "width": head["width"],
            "num_colors": head["colors"], "id_filter": ID_FILTERS[head["id_filter"]],
            "alpha_filter": ALPHA_FILTERS[head["alpha_filter"]],
            "color_filter": COLOR_FILTERS[head["color_filter"]]}


def decode_image(data):
    """Invert :func:`encode_image`: (ids uint16 [H, W], alpha uint8 [H, W], colors uint8
    [n, 3]). Raises :class:`CodecError` naming the problem on any bad input; the
    checksum makes a corrupted file an error, never a wrong image."""
    data = bytes(data)
    head = _parse_header(data)
    h, w, ncol = head["height"], head["width"], head["colors"]
    nc, ni, na = head["sizes"]
    buf = memoryview(data)
    pos = _HEADER.size
    channels = []
    for c in "RGB":
        ch, pos = _decode_one(buf, pos, f"colour table ({c})", ncol, 256)
        if ch.size != ncol or (ch.size and ch.max() > 255):
            raise CodecError(f"corrupted data: colour table ({c}) has {ch.size} entries, "
                             f"{ncol} expected")
        channels.append(ch)
    if pos != _HEADER.size + nc:
        raise CodecError("corrupted data: the colour table's size does not match the header")
    colors = _color_unfilter(np.stack(channels, axis=1), COLOR_FILTERS[head["color_filter"]])
    id_name = ID_FILTERS[head["id_filter"]]
    sym, pos = _decode_one(buf, pos, "id stream", h * w, 65537)
    if sym.size != h * w or pos != _HEADER.size + nc + ni:
        raise CodecError(f"corrupted data: the id stream holds {sym.size} ids for {h}x{w} "
                         f"pixels")
    limit = ncol + (id_name == "up")
    if sym.size and sym.max() >= limit:
        raise CodecError(f"corrupted data: ids up to {int(sym.max())}, outside the colour "
                         f"table of {ncol}")
    ids = _id_unfilter(sym.reshape(h, w), id_name, ncol).astype(np.uint16)
    res, pos = _decode_one(buf, pos, "alpha stream", h * w, 256)
    if res.size != h * w or pos != len(data) or (res.size and res.max() > 255):
        raise CodecError(f"corrupted data: the alpha stream holds {res.size} values for "
                         f"{h}x{w} pixels")
    alpha = _alpha_unfilter(res.reshape(h, w), ALPHA_FILTERS[head["alpha_filter"]])
    return ids, alpha, colors


def to_rgba(ids, alpha, colors) -> np.ndarray:
    """uint8, the 8-bit RGBA image: ``colors[ids]`` and ``alpha``, [H, W, 4]."""
    ids, alpha, colors = _check_image(ids, alpha, colors)
    return np.concatenate([colors[ids], alpha[..., None]], axis=-1)


# --------------------------------------------------------------------------- building ids

def _key(rgb) -> np.ndarray:
    rgb = np.asarray(rgb, np.int64)
    return (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]


def _unkey(key) -> np.ndarray:
    key = np.asarray(key, np.int64)
    return np.stack([(key >> 16) & 255, (key >> 8) & 255, key & 255], -1).astype(np.uint8)


def rgba_to_ids(rgba8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ids, alpha and colour table of any 8-bit RGBA image with at most 65535 distinct
    non-black RGB colours: id 0 is RGB (0, 0, 0) and the other ids number the distinct
    colours in lexicographic (R, G, B) order, so that the sorted colour table codes
    compactly as row differences.

    Args:
      rgba8: uint8, [H, W, 4].

    Returns:
      (ids uint16 [H, W], alpha uint8 [H, W], colors uint8 [n, 3]) with
      ``to_rgba(ids, alpha, colors) == rgba8``.
    """
    img = np.asarray(rgba8)
    if img.ndim != 3 or img.shape[2] != 4 or img.dtype != np.uint8:
        raise CodecError(f"expected a uint8 RGBA image [H, W, 4], got {img.dtype} "
                         f"{img.shape}")
    h, w, _ = img.shape
    uniq, inverse = np.unique(_key(img[..., :3]).reshape(-1), return_inverse=True)
    shift = 0 if uniq.size and uniq[0] == 0 else 1  # id 0 stays black, used or not
    if uniq.size + shift > 65536:
        raise CodecError(f"{uniq.size + shift - 1} distinct non-black colours: ids are "
                         f"uint16 (at most 65535)")
    ids = (inverse.reshape(h, w) + shift).astype(np.uint16)
    colors = _unkey(np.concatenate([np.zeros(shift, np.int64), uniq]))
    return ids, img[..., 3].copy(), colors


def cluster_ids(rgba, index, labels, *, merge: bool = True):
    """Ids, alpha and colour table of a cluster-rendered image (Algorithm 1 output).

    Args:
      rgba: float32, the cluster renderer's premultiplied RGBA in [0, 1], [H, W, 4].
      index: int, pixel (row-major) of each foreground ray, [F].
      labels: int, cluster (0..k-1) of each foreground ray, [F].
      merge: True (default): the id of a pixel is its 8-bit RGB's (:func:`rgba_to_ids`),
        which merges clusters whose 8-bit colours agree and gives black pixels id 0;
        False: id = the cluster + 1 on foreground pixels, 0 elsewhere (the paper's ids),
        clusters numbered by colour (then by first pixel).

    Returns:
      (ids uint16 [H, W], alpha uint8 [H, W], colors uint8 [n, 3]) whose
      :func:`to_rgba` is the 8-bit image ``pixorjax.core.image.to_uint8(rgba)``. Raises
      CodecError when members of one cluster have different 8-bit RGB (then ``rgba`` is
      not the cluster image of these labels).
    """
    from pixorjax.core.image import to_uint8

    img = np.asarray(rgba, np.float32)
    if img.ndim != 3 or img.shape[2] != 4:
        raise CodecError(f"expected an RGBA image [H, W, 4], got {img.shape}")
    h, w, _ = img.shape
    rgba8 = to_uint8(img)
    flat = rgba8.reshape(-1, 4)
    index = np.asarray(index, np.int64).reshape(-1)
    labels = np.asarray(labels, np.int64).reshape(-1)
    if index.shape != labels.shape or (index.size and (
            index.min() < 0 or index.max() >= flat.shape[0] or labels.min() < 0)):
        raise CodecError("index and labels must have one entry per foreground ray, the "
                         "index inside the image and labels >= 0")
    if np.any(np.bincount(index, minlength=flat.shape[0]) > 1):
        raise CodecError("index names a pixel twice")
    k = int(labels.max()) + 1 if labels.size else 0
    col = np.zeros((k, 3), np.uint8)
    col[labels] = flat[index, :3]
    if np.any(col[labels] != flat[index, :3]):
        raise CodecError("members of one cluster have different 8-bit RGB: not the "
                         "cluster-rendered image of these labels")
    background = np.ones(flat.shape[0], bool)
    background[index] = False
    if np.any(flat[background] != 0):
        raise CodecError("pixels of no foreground ray are not transparent black")
    if merge:
        return rgba_to_ids(rgba8)
    if k > 65535:
        raise CodecError(f"{k} clusters: ids are uint16 (at most 65535)")
    first = np.full(k, index.size, np.int64)
    np.minimum.at(first, labels, np.arange(index.size))
    used = np.flatnonzero(first < index.size)  # clusters with a member
    order = used[np.lexsort((first[used], _key(col[used])))]
    rank = np.zeros(k, np.int64)
    rank[order] = np.arange(1, order.size + 1)
    ids = np.zeros(flat.shape[0], np.uint16)
    ids[index] = rank[labels]
    colors = np.concatenate([np.zeros((1, 3), np.uint8), col[order]])
    return ids.reshape(h, w), rgba8[..., 3].copy(), colors


def entropy_bits(symbols) -> float:
    """Empirical order-0 entropy of a 1-D symbol array, in bits (all symbols together)."""
    s = np.asarray(symbols).reshape(-1)
    if s.size == 0:
        return 0.0
    _, c = np.unique(s, return_counts=True)
    p = c / s.size
    return float(-(c * np.log2(p)).sum())
