"""The stream coder of the lossless codec: run lengths and Huffman codes (paper Sec. 3.5.2).

Pure numpy. :func:`encode_stream` compresses a 1-D array of unsigned integers (the ids,
the alpha or one colour channel of a cluster image, :mod:`~pixorjax.codec.pxjc`) into
self-delimiting bytes, and :func:`decode_stream` gives back exactly the array encoded.

Our reading of Sec. 3.5.2
-------------------------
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
   limited to ``MAX_BITS`` (20, :mod:`~pixorjax.codec.huffman`). The code-length table
   (one length per value and bucket) is itself run-length + Huffman coded with a table
   of raw 5-bit lengths.

A stream is: the symbol count, the value alphabet's size and the number of buckets, the
code-length table, the token count and the payload's byte size (varints, one byte for
the buckets), then the payload (every token's code and extra bits, MSB first).

Decoding is stateless (a token's code fixes how many extra bits follow), so it is
vectorized: every bit position is decoded by one table lookup, pointer doubling gives
jumps of 32 tokens, a short loop follows the chain of every 32nd token start from bit 0
and the tokens in between are filled in array-wise. A 512 x 512 stream encodes and
decodes in about 0.1-0.5 s (the worst case, 262k distinct-looking 16-bit symbols, is the
slowest). Every decoding error raises :class:`~pixorjax.codec.bitio.CodecError` naming
the part of the stream that is wrong.
"""

from __future__ import annotations

import numpy as np

from pixorjax.codec.bitio import (
    CodecError,
    all_bit_windows,
    bit_windows,
    get_varint,
    pack_fields,
    put_varint,
)
from pixorjax.codec.huffman import MAX_BITS, canonical_codes, decode_table, huffman_lengths
from pixorjax.core import limits

_TABLE_BITS = 5  # raw code lengths of the inner (code-length) table
_MAX_SYMBOLS = 1 << 31  # symbols of one stream
MAX_ALPHABET = 1 << 24  # symbols of a stream are below this


# --------------------------------------------------------------------------- encoding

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
    put_varint(out, n)
    if n == 0:
        return
    alphabet = int(symbols.max()) + 1
    tok, extra, nextra = _tokens(symbols, alphabet)
    buckets = int(tok.max()) - alphabet + 1 if tok.max() >= alphabet else 0
    lengths = huffman_lengths(np.bincount(tok, minlength=alphabet + buckets))
    put_varint(out, alphabet)
    out.append(buckets)
    if raw_table:  # the code-length table of a code-length table: 5 bits each
        out += pack_fields(lengths, np.full(lengths.size, _TABLE_BITS))
    else:
        _encode(lengths, out, raw_table=True)
    codes = canonical_codes(lengths)
    fields = np.stack([codes[tok], extra], axis=1).reshape(-1)
    widths = np.stack([lengths[tok], nextra], axis=1).reshape(-1)
    payload = pack_fields(fields, widths)
    put_varint(out, tok.size)
    put_varint(out, len(payload))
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


# --------------------------------------------------------------------------- decoding

def _decode(buf, pos: int, raw_table: bool, max_symbols: int, max_alphabet: int, what: str):
    n, pos = get_varint(buf, pos, f"{what}'s length")
    if n > max_symbols:
        raise CodecError(f"corrupted data: the {what} claims {n} symbols, at most "
                         f"{max_symbols} expected")
    if n == 0:
        return np.zeros(0, np.int64), pos
    alphabet, pos = get_varint(buf, pos, f"{what}'s alphabet size")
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
        lengths = bit_windows(raw, np.arange(size) * _TABLE_BITS, _TABLE_BITS)
        pos += nbytes
    else:
        lengths, pos = _decode(buf, pos, True, size, MAX_BITS + 1, f"{what}'s code table")
        if lengths.size != size:
            raise CodecError(f"corrupted data: the {what}'s code table has {lengths.size} "
                             f"entries, {size} expected")
    if lengths.size == 0 or lengths.max() > MAX_BITS or lengths.max() < 1:
        raise CodecError(f"corrupted data: the {what}'s code lengths are out of range")
    ntok, pos = get_varint(buf, pos, f"{what}'s token count")
    nbytes, pos = get_varint(buf, pos, f"{what}'s payload size")
    if ntok < 1 or ntok > n:
        raise CodecError(f"corrupted data: the {what} has {ntok} tokens for {n} symbols")
    if pos + nbytes > len(buf):
        raise CodecError(f"truncated data: the {what}'s payload needs {nbytes} bytes, "
                         f"{len(buf) - pos} left")
    limits.check_memory(n * limits.STREAM_SYMBOL_BYTES + nbytes * limits.STREAM_PAYLOAD_BYTES,
                        f"the {what} ({n} symbols from {nbytes} bytes)")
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
    sym, lens, top = decode_table(lengths)
    nbits = payload.size * 8
    win = all_bit_windows(payload, top)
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
            ext[nz] = bit_windows(payload, at[nz], 32) >> (32 - b[nz])
        rep[is_rep] = (np.int64(1) << b) + ext
    return tok, rep


def decode_stream(data, *, max_symbols: int = _MAX_SYMBOLS,
                  max_alphabet: int = MAX_ALPHABET) -> np.ndarray:
    """Invert :func:`encode_stream`: int64 [N]. Raises :class:`CodecError` on data that is
    not exactly one stream (truncated, corrupted or followed by other bytes).

    A stream whose decoding (``limits.STREAM_SYMBOL_BYTES`` per symbol,
    ``limits.STREAM_PAYLOAD_BYTES`` per payload byte) cannot fit in memory is refused
    (ValueError) before its payload is decoded.

    Args:
      data: bytes, one stream.
      max_symbols: refuse streams that claim more symbols (bounds the memory used).
      max_alphabet: refuse streams whose largest symbol is not below this.
    """
    buf = memoryview(bytes(data))
    out, pos = decode_stream_at(buf, 0, "stream", max_symbols, max_alphabet)
    if pos != len(buf):
        raise CodecError(f"corrupted data: {len(buf) - pos} bytes follow the stream")
    return out


def decode_stream_at(buf, pos, what, max_symbols, max_alphabet):
    """The one stream that starts at byte ``pos`` of ``buf`` (a memoryview):
    (int64 values [N], the position after it). ``what`` names the stream in every
    CodecError, an unforeseen IndexError, OverflowError or MemoryError included;
    ``max_symbols`` and ``max_alphabet`` as in :func:`decode_stream`."""
    try:
        return _decode(buf, pos, False, max_symbols, max_alphabet, what)
    except (IndexError, OverflowError, MemoryError) as exc:  # belt and braces
        raise CodecError(f"corrupted data in the {what}: {exc}") from exc


# --------------------------------------------------------------------------- statistics

def entropy_bits(symbols) -> float:
    """Empirical order-0 entropy of a 1-D symbol array, in bits (all symbols together)."""
    s = np.asarray(symbols).reshape(-1)
    if s.size == 0:
        return 0.0
    _, c = np.unique(s, return_counts=True)
    p = c / s.size
    return float(-(c * np.log2(p)).sum())
