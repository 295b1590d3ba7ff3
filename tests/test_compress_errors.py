"""The codec's refusals (paper Sec. 3.5.2's streams, our PXJC file), each at its boundary
and with its whole message: streams built field by field from tokens (incomplete codes,
repeats without a value, the limits of the run-length buckets and of the code lengths),
files whose checksum is right but whose parts are wrong, and the encoder's checks.

The expected texts are written out here; a message that names the wrong part, the wrong
count or nothing ("None") fails."""

from __future__ import annotations

import re

import numpy as np
import pytest

from pixorjax.codec import pxjc, stream
from pixorjax.codec.bitio import CodecError
from pixorjax.codec.huffman import canonical_codes, huffman_lengths
from tests.test_compress import _with_crc

HEADER_BYTES = 37  # "PXJC", version, flags, 3 filters (u8 each), 7 u32 fields


def _refused(message: str, fn, *args, **kwargs):
    """``fn(*args)`` raises CodecError with exactly ``message``."""
    with pytest.raises(CodecError, match=f"^{re.escape(message)}$"):
        fn(*args, **kwargs)


# --------------------------------------------------------------------------- streams

def _varint(v: int) -> bytes:
    out = bytearray()
    while True:  # 7 bits at a time, low first; the top bit says "more follows"
        out.append((v & 0x7F) | (0x80 if v >> 7 else 0))
        v >>= 7
        if not v:
            return bytes(out)


def _bits(fields) -> bytes:
    """MSB-first bit string of (value, width) fields, zero-padded to whole bytes."""
    s = "".join(format(v, f"0{w}b") for v, w in fields if w)
    s += "0" * (-len(s) % 8)
    return bytes(int(s[i:i + 8], 2) for i in range(0, len(s), 8))


def _codes(lengths) -> dict:
    """Canonical code (by length, then symbol) of every symbol with a length: {s: (c, l)}."""
    code, prev, out = 0, 0, {}
    for s, ln in sorted(((s, ln) for s, ln in enumerate(lengths) if ln), key=lambda t: t[::-1]):
        code <<= ln - prev
        out[s], prev = (code, ln), ln
        code += 1
    return out


def _raw_stream(values, lengths, alphabet, buckets=0) -> bytes:
    """A stream with a raw table (5-bit lengths): how a code table itself is stored."""
    codes = _codes(lengths)
    payload = _bits(codes[v] for v in values)
    return (_varint(len(values)) + _varint(alphabet) + bytes([buckets])
            + _bits((ln, 5) for ln in lengths) + _varint(len(values)) + _varint(len(payload))
            + payload)


def _stream(tokens, alphabet, buckets=0, *, lengths=None, n=None, ntok=None, pad=b"",
            table=None) -> bytes:
    """A stream of the given tokens: values (< alphabet) and repeats (alphabet + b, each
    followed by b extra bits, here 0, so that it repeats 2**b times), with the code
    ``lengths`` (default: a complete code of lengths 1, 2, ..., u - 1, u - 1 over the u
    tokens used) and the given header fields."""
    size = alphabet + buckets
    if lengths is None:
        used = sorted(set(tokens))
        lengths = [0] * size
        for i, t in enumerate(used):  # lengths 1, 2, 3, ..., the last one repeated
            lengths[t] = min(i + 1, len(used) - 1) if len(used) > 1 else 1
    codes = _codes(lengths)
    fields = []
    for t in tokens:
        fields.append(codes.get(t, (0, 1)))  # no code: a 0 bit (refused before it)
        if t >= alphabet:
            fields.append((0, t - alphabet))
    payload = _bits(fields) + pad
    if n is None:
        n = sum(1 << (t - alphabet) if t >= alphabet else 1 for t in tokens)
    if table is None:  # the code table: a stream of the lengths, stored as they are
        k = max(lengths) + 1  # its symbols 0..k-1, each in ceil(log2 k) bits
        table = _raw_stream(lengths, [max(1, (k - 1).bit_length())] * k, k)
    return (_varint(n) + _varint(alphabet) + bytes([buckets]) + table
            + _varint(len(tokens) if ntok is None else ntok) + _varint(len(payload)) + payload)


def test_the_hand_built_streams_are_streams():
    """The builders above write what the decoder reads (else the refusals below would
    test nothing): values, a repeat, and a table of many lengths."""
    np.testing.assert_array_equal(stream.decode_stream(_stream([0, 1, 2], 3)), [0, 1, 2])
    np.testing.assert_array_equal(stream.decode_stream(_stream([1, 4, 0], 3, 2)), [1, 1, 1, 0])
    s = stream.decode_stream(_stream([0, 4, 1, 3], 2, 3))  # buckets 2 and 1: 4 and 2 repeats
    np.testing.assert_array_equal(s, [0, 0, 0, 0, 0, 1, 1, 1])
    assert s.dtype == np.int64


def test_a_repeat_first_or_after_a_repeat_is_refused():
    _refused("corrupted data: a repeat without a value in the stream",
             stream.decode_stream, _stream([2, 1], 2, 1))
    _refused("corrupted data: a repeat without a value in the stream",
             stream.decode_stream, _stream([0, 1, 2, 2, 1], 2, 1))


def test_32_run_length_buckets_are_the_most():
    s = stream.decode_stream(_stream([1, 2, 0], 2, 32))  # 32 buckets, one of them used
    np.testing.assert_array_equal(s, [1, 1, 0])
    _refused("corrupted data: the stream has 33 run-length buckets, at most 32 allowed",
             stream.decode_stream, _stream([1, 2, 0], 2, 33))


def test_code_lengths_out_of_range_are_refused():
    _refused("corrupted data: the stream's code lengths are out of range",
             stream.decode_stream, _stream([0, 1], 2, lengths=[0, 0]))
    _refused("corrupted data: the stream's code table holds symbols up to 21, at most 20 "
             "allowed", stream.decode_stream, _stream([0, 1], 2, lengths=[21, 1]))
    # the code table's own raw 5-bit lengths: 21 is past MAX_BITS
    bad_table = _raw_stream([1, 1], [0, 21], 2)
    _refused("corrupted data: the stream's code table's code lengths are out of range",
             stream.decode_stream, _stream([0, 1], 2, table=bad_table))


def test_codes_of_20_bits_round_trip():
    """Fibonacci counts make the longest code n - 1 bits: 21 symbols, 20 bits, the most
    allowed; no two neighbours equal, so the tokens are the symbols."""
    fib = [1, 1]
    while len(fib) < 21:
        fib.append(fib[-1] + fib[-2])
    assert huffman_lengths(np.array(fib)).max() == 20
    srt = np.repeat(np.arange(21), fib)
    s = np.empty_like(srt)
    half = -(-srt.size // 2)
    s[0::2], s[1::2] = srt[:half], srt[half:]
    assert not np.any(s[1:] == s[:-1])
    np.testing.assert_array_equal(stream.decode_stream(stream.encode_stream(s)), s)


def test_incomplete_codes_and_payload_ends_are_named():
    # codes '0' and '10' (the window '11' is no code): the second token is not a code
    data = bytearray(_stream([0, 1], 3, lengths=[1, 2, 0]))
    assert data[-1] == 0b01000000
    data[-1] = 0b01100000
    _refused("corrupted data: the stream's payload does not end with its last token",
             stream.decode_stream, bytes(data))
    # a byte of payload after the last token
    _refused("corrupted data: the stream's payload does not end with its last token",
             stream.decode_stream, _stream([0, 1], 2, pad=b"\0"))
    # eight 1-bit tokens fill the byte; a ninth is announced
    _refused("corrupted data: the stream's payload ends before its 9 tokens",
             stream.decode_stream, _stream([0, 1] * 4, 2, n=9, ntok=9))


def test_long_payload_that_ends_before_its_tokens():
    """Over 4096 tokens (the decoder jumps 32 tokens at a time): the payload's last bit
    begins a 2-bit code, at every place within a jump, the one just before a jump too."""
    lengths = [1, 2, 2]  # codes '0', '10', '11'
    places = set()
    for t in range(4100, 4132):
        m = (-1 - t) % 8  # m 2-bit codes among t tokens: t + m + 1 bits, whole bytes
        toks = [0, 1] * m + [0] * (t - 2 * m)
        n = len(toks) + 40
        data = bytearray(_stream(toks, 3, lengths=lengths, n=n, ntok=n))
        assert data[-1] & 1 == 0  # the one bit of padding
        data[-1] |= 1
        _refused(f"corrupted data: the stream's payload ends before its {n} tokens",
                 stream.decode_stream, bytes(data))
        places.add(len(toks) % 32)
    assert places == set(range(32))


def test_varints_are_at_most_ten_bytes():
    _refused(f"corrupted data: the stream claims {2**64 - 1} symbols, at most {1 << 31} "
             "expected", stream.decode_stream, b"\xff" * 9 + b"\x01")
    _refused("corrupted data: the stream's length is not a valid number",
             stream.decode_stream, b"\xff" * 10)


def test_each_cut_of_a_stream_names_the_field_it_cuts():
    s = np.repeat(np.arange(7), [1, 3, 1, 9, 2, 1, 40])
    enc = stream.encode_stream(s.astype(np.uint8))
    said = []
    for cut in range(len(enc)):
        with pytest.raises(CodecError) as err:
            stream.decode_stream(enc[:cut])
        said.append(str(err.value))
    assert said[0] == "truncated data: the end came inside the stream's length"
    assert said[1] == "truncated data: the end came inside the stream's alphabet size"
    assert said[2] == "truncated data: the end came inside the stream's header"
    for field in ("code table's length", "code table's header", "code table's code table",
                  "code table's token count", "code table's payload size", "token count",
                  "payload size"):
        assert f"truncated data: the end came inside the stream's {field}" in said, field
    for left in (1, 2):  # a cut inside the payload says how much is missing
        m = re.fullmatch(r"truncated data: the stream's payload needs (\d+) bytes, (\d+) "
                         r"left", said[-left])
        assert m and int(m[1]) - int(m[2]) == left, said[-left]
    _refused("corrupted data: 1 bytes follow the stream", stream.decode_stream, enc + b"\0")
    _refused("corrupted data: 3 bytes follow the stream", stream.decode_stream, enc + b"abc")


def test_decoded_streams_are_int64():
    for s in (np.zeros(0, np.uint8), np.array([4, 4, 4, 1], np.uint16)):
        out = stream.decode_stream(stream.encode_stream(s))
        assert out.dtype == np.int64 and out.shape == s.shape


def test_an_index_error_inside_a_decode_is_a_codec_error(monkeypatch):
    """The belt and braces of ``decode_stream_at``: an unforeseen IndexError still says what
    was being decoded."""
    def broken(*args):
        raise IndexError("index 9 is out of bounds")
    monkeypatch.setattr(stream, "_decode", broken)
    _refused("corrupted data in the stream: index 9 is out of bounds", stream.decode_stream, b"")


# --------------------------------------------------------------------------- files

def _pxjc(col: bytes, ids: bytes, alpha: bytes, h: int, w: int, ncol: int,
          id_filter: str = "none") -> bytes:
    """A file of the given parts with its header and checksum right."""
    head = pxjc._HEADER.pack(pxjc.MAGIC, pxjc.VERSION, 0, pxjc.ID_FILTERS.index(id_filter), 0,
                             0, h, w, ncol, len(col), len(ids), len(alpha), 0)
    return _with_crc(head, col + ids + alpha)


def _parts(ncol=9, h=3, w=4):
    rng = np.random.default_rng(3)
    col = [rng.integers(0, 256, ncol) for _ in range(3)]
    return col, rng.integers(0, ncol, (h, w)), rng.integers(0, 256, (h, w))


def _enc(col, ids, alpha):
    return (b"".join(stream.encode_stream(np.asarray(c)) for c in col), stream.encode_stream(ids),
            stream.encode_stream(alpha))


def test_the_hand_built_file_is_a_file():
    col, ids, alpha = _parts()
    out = pxjc.decode_image(_pxjc(*_enc(col, ids, alpha), 3, 4, 9))
    np.testing.assert_array_equal(out[0], ids)
    np.testing.assert_array_equal(out[1], alpha)
    np.testing.assert_array_equal(out[2], np.stack(col, 1))


def test_headers_too_short_or_foreign_are_named():
    _refused("not a PXJC file (bad magic b'', expected b'PXJC')", pxjc.decode_image, b"")
    _refused("not a PXJC file (bad magic b'PNG0', expected b'PXJC')", pxjc.decode_image,
             b"PNG0xyz")
    _refused(f"truncated data: 5 bytes, the header alone needs {HEADER_BYTES}",
             pxjc.decode_image, pxjc.MAGIC + bytes([pxjc.VERSION]))
    _refused(f"truncated data: 20 bytes, the header alone needs {HEADER_BYTES}",
             pxjc.decode_image, (pxjc.MAGIC + bytes([pxjc.VERSION])).ljust(20, b"\0"))
    empty = _pxjc(b"", b"", b"", 3, 4, 9)
    assert len(empty) == HEADER_BYTES
    _refused("truncated data: the end came inside the colour table (R)'s length",
             pxjc.decode_image, empty)
    col, ids, alpha = _parts()
    good = _pxjc(*_enc(col, ids, alpha), 3, 4, 9)
    _refused(f"corrupted data: 2 bytes after the announced {len(good)}", pxjc.decode_image,
             good + b"\0\0")


def test_each_part_out_of_range_is_named():
    col, ids, alpha = _parts()
    c, i, a = _enc(col, ids, alpha)
    wide = [np.asarray(x).copy() for x in col]
    wide[1][4] = 256
    _refused("corrupted data: the colour table (G) holds symbols up to 256, at most 255 "
             "allowed", pxjc.decode_image, _pxjc(_enc(wide, ids, alpha)[0], i, a, 3, 4, 9))
    big = ids.copy()
    big[1, 2] = 65537
    _refused("corrupted data: the id stream holds symbols up to 65537, at most 65536 "
             "allowed", pxjc.decode_image, _pxjc(c, stream.encode_stream(big), a, 3, 4, 9))
    big[1, 2] = 9  # one past the colour table
    _refused("corrupted data: ids up to 9, outside the colour table of 9", pxjc.decode_image,
             _pxjc(c, stream.encode_stream(big), a, 3, 4, 9))
    wa = alpha.copy()
    wa[2, 3] = 256
    _refused("corrupted data: the alpha stream holds symbols up to 256, at most 255 "
             "allowed", pxjc.decode_image, _pxjc(c, i, stream.encode_stream(wa), 3, 4, 9))


def test_parts_of_the_wrong_size_are_named():
    col, ids, alpha = _parts()
    c, i, a = _enc(col, ids, alpha)
    short = stream.encode_stream(ids.reshape(-1)[:11])
    _refused("corrupted data: the id stream holds 11 ids for 3x4 pixels", pxjc.decode_image,
             _pxjc(c, short, a, 3, 4, 9))
    _refused("corrupted data: the id stream holds 12 ids for 3x4 pixels", pxjc.decode_image,
             _pxjc(c, i + b"\0", a, 3, 4, 9))  # a byte inside the ids' part after it
    _refused("corrupted data: the alpha stream holds 12 values for 3x4 pixels",
             pxjc.decode_image, _pxjc(c, i, a + b"\0", 3, 4, 9))


# --------------------------------------------------------------------------- encoder

def test_the_encoder_names_what_it_cannot_store():
    ids = np.array([[0, 3]], np.uint16)
    a = np.zeros((1, 2), np.uint8)
    _refused("colors must be uint8 [n, 3] with 1 <= n <= 65536, got float32 (4, 3)",
             pxjc.encode_image, ids, a, np.zeros((4, 3), np.float32))
    e = np.zeros((1, 0), np.uint16)
    _refused("colors must be uint8 [n, 3] with 1 <= n <= 65536, got uint8 (0, 3)",
             pxjc.encode_image, e, e.astype(np.uint8), np.zeros((0, 3), np.uint8))
    _refused("colors must be uint8 [n, 3] with 1 <= n <= 65536, got uint8 (65537, 3)",
             pxjc.encode_image, ids, a, np.zeros((65537, 3), np.uint8))
    pxjc.encode_image(ids, a, np.zeros((65536, 3), np.uint8))  # the most
    _refused("ids must be in [0, 2) (the colour table), got 0..3", pxjc.encode_image, ids, a,
             np.zeros((2, 3), np.uint8))  # 2 rows, not the 3 channels
    _refused("filters must be 'auto', 'none' or (id, alpha), got 5", pxjc.encode_image, ids, a,
             np.zeros((4, 3), np.uint8), filters=5)


def test_the_colour_table_delta_is_the_row_difference():
    rng = np.random.default_rng(8)
    colors = np.sort(rng.integers(0, 256, (40, 3)), axis=0).astype(np.uint8)
    want = np.diff(colors.astype(np.int64), axis=0, prepend=0) % 256
    got = pxjc._color_filter(colors, "delta")
    for ch in range(3):
        np.testing.assert_array_equal(got[ch], want[:, ch])
    np.testing.assert_array_equal(pxjc._color_unfilter(np.stack(got, 1), "delta"), colors)
    # a smooth sorted table is smaller as differences: the encoder keeps them
    ramp = np.stack([np.arange(200)] * 3, 1).astype(np.uint8)
    ids = np.arange(200, dtype=np.uint16).reshape(10, 20)
    data = pxjc.encode_image(ids, np.zeros(ids.shape, np.uint8), ramp)
    assert pxjc.sizes(data)["color_filter"] == "delta"
    np.testing.assert_array_equal(pxjc.decode_image(data)[2], ramp)


# --------------------------------------------------------------------------- the code

def test_canonical_codes_follow_their_definition():
    rng = np.random.default_rng(11)
    for _ in range(20):
        freq = rng.integers(0, 5, rng.integers(2, 40)) * rng.integers(1, 50)
        freq[:2] = [1, 3]  # at least two symbols present
        lengths = huffman_lengths(freq)
        assert lengths.dtype == np.int64
        want = _codes(lengths.tolist())
        got = canonical_codes(lengths)
        assert got.dtype == np.int64
        assert got.tolist() == [want[s][0] if s in want else 0 for s in range(freq.size)]


def test_the_length_limit_by_hand():
    """freq (24, 2, 1, 8, 1): Huffman depths (1, 3, 4, 2, 4); at most 3 bits, ITU T.81
    K.3 moves the two 4-bit leaves up and the 2-bit one down (one at 1, four at 3 bits),
    which is also the cheapest code of at most 3 bits (cost 60)."""
    np.testing.assert_array_equal(huffman_lengths([24, 2, 1, 8, 1]), [1, 3, 4, 2, 4])
    np.testing.assert_array_equal(huffman_lengths([24, 2, 1, 8, 1], max_bits=3),
                                  [1, 3, 3, 3, 3])


def test_the_stream_header_says_what_it_holds():
    # (length, alphabet size, run-length buckets): a run of two needs bucket 0 only
    assert stream.encode_stream(np.array([0, 0], np.uint8))[:3] == bytes([2, 1, 1])
    assert stream.encode_stream(np.array([0, 1], np.uint8))[:3] == bytes([2, 2, 0])
    assert stream.encode_stream(np.array([3] * 5, np.uint8))[:3] == bytes([5, 4, 3])  # r = 4
    top = stream.MAX_ALPHABET - 1
    np.testing.assert_array_equal(stream.decode_stream(stream.encode_stream([0, top])), [0, top])
    _refused(f"symbols must be below {1 << 24}, got {1 << 24}", stream.encode_stream,
             np.array([1 << 24]))
