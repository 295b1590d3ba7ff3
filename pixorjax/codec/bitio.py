"""The byte and bit layer of the lossless codec (paper Sec. 3.5.2), pure numpy.

* :class:`CodecError`, the codec's one error: every bad, truncated or corrupted input of
  any of its parts (:mod:`~pixorjax.codec.stream`, :mod:`~pixorjax.codec.pxjc`,
  :mod:`~pixorjax.codec.ids`) raises it with a message that says what is wrong;
* unsigned LEB128 varints, the lengths and counts of a stream's header;
* MSB-first bit fields: :func:`pack_fields` writes values of given widths one after the
  other, :func:`bit_windows` and :func:`all_bit_windows` read up to 32 bits at any bit
  position, which makes the table-driven Huffman decoder of
  :mod:`~pixorjax.codec.stream` array-wise.
"""

from __future__ import annotations

import numpy as np


class CodecError(ValueError):
    """Bad, truncated or corrupted compressed data (or input the codec cannot store)."""


# --------------------------------------------------------------------------- varints

def put_varint(out: bytearray, v: int) -> None:
    """Append ``v`` (an int >= 0) to ``out`` as an unsigned LEB128 varint: 7 bits a
    byte, the low ones first, the high bit set on every byte but the last."""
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


def get_varint(buf, pos: int, what: str) -> tuple[int, int]:
    """The varint at byte ``pos`` of ``buf`` and the position after it; CodecError
    naming ``what`` when the data ends inside it or it runs past 64 bits."""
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


# --------------------------------------------------------------------------- bits

def pack_fields(values, widths) -> bytes:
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


def bit_windows(payload: np.ndarray, pos, width: int) -> np.ndarray:
    """int64, the ``width`` (<= 32) bits starting at each bit position ``pos``."""
    pos = np.asarray(pos, np.int64)
    word = _words(payload)[pos >> 3]
    return (word >> (40 - width - (pos & 7))) & ((1 << width) - 1)


def all_bit_windows(payload: np.ndarray, width: int) -> np.ndarray:
    """int64, the ``width`` (<= 32) bits starting at every bit position, [8 * bytes]."""
    word = _words(payload)
    out = np.empty((payload.size, 8), np.int64)
    for o in range(8):
        out[:, o] = (word >> (40 - width - o)) & ((1 << width) - 1)
    return out.reshape(-1)
