"""The PXJC file: one cluster-rendered image, losslessly (paper Sec. 3.5.2, Table 6).

Pure numpy. :func:`encode_image` stores a cluster image in the id form of
:mod:`~pixorjax.codec.ids` (colour table, ids, alpha) as three parts, each coded by the
stream coder of :mod:`~pixorjax.codec.stream`: the colour table (three streams, R, G and
B), the ids and the alpha, flattened row by row. :func:`decode_image` gives back exactly
the arrays that were encoded, so :func:`~pixorjax.codec.ids.to_rgba` reproduces the
8-bit cluster-rendered image bit for bit; :func:`sizes` splits a file into its parts.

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
given, and :func:`~pixorjax.codec.ids.rgba_to_ids` and
:func:`~pixorjax.codec.ids.cluster_ids` number them in colour order, so that the table
is sorted.

File format (version 1)
-----------------------
``b"PXJC"``, version (u8), flags (u8, 0), id, alpha and colour filters (u8 each),
height, width, colours n, byte sizes of the colour, id and alpha parts (u32 each), CRC32
of everything else (u32), then the three parts (integers little-endian). The colour
part is three streams (R, G, B). Every decoding error (bad magic, unknown version,
truncated or corrupted data, checksum mismatch, ids outside the colour table) raises
:class:`~pixorjax.codec.bitio.CodecError`, a ValueError that says what is wrong.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

from pixorjax.codec.bitio import CodecError
from pixorjax.codec.ids import check_image
from pixorjax.codec.stream import decode_stream_at, encode_stream
from pixorjax.core import limits

MAGIC = b"PXJC"
VERSION = 1
ID_FILTERS = ("none", "up")
ALPHA_FILTERS = ("none", "sub", "up", "grad")
COLOR_FILTERS = ("none", "delta")
_HEADER = struct.Struct("<4sBBBBBIIIIIII")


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


# --------------------------------------------------------------------------- files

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
    ids, alpha, colors = check_image(ids, alpha, colors)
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
    checksum makes a corrupted file an error, never a wrong image. An image of more
    than ``limits.MAX_RAYS`` pixels, or one whose decoding (``limits.PIXEL_BYTES`` per
    pixel, as ``decompress`` checks) cannot fit in memory, is refused (ValueError)
    before anything is decoded."""
    data = bytes(data)
    head = _parse_header(data)
    h, w, ncol = head["height"], head["width"], head["colors"]
    limits.check_image_size(w, h, "the PXJC data")
    nc, ni, na = head["sizes"]
    buf = memoryview(data)
    pos = _HEADER.size
    channels = []
    for c in "RGB":
        ch, pos = decode_stream_at(buf, pos, f"colour table ({c})", ncol, 256)
        if ch.size != ncol or (ch.size and ch.max() > 255):
            raise CodecError(f"corrupted data: colour table ({c}) has {ch.size} entries, "
                             f"{ncol} expected")
        channels.append(ch)
    if pos != _HEADER.size + nc:
        raise CodecError("corrupted data: the colour table's size does not match the header")
    colors = _color_unfilter(np.stack(channels, axis=1), COLOR_FILTERS[head["color_filter"]])
    id_name = ID_FILTERS[head["id_filter"]]
    sym, pos = decode_stream_at(buf, pos, "id stream", h * w, 65537)
    if sym.size != h * w or pos != _HEADER.size + nc + ni:
        raise CodecError(f"corrupted data: the id stream holds {sym.size} ids for {h}x{w} "
                         f"pixels")
    limit = ncol + (id_name == "up")
    if sym.size and sym.max() >= limit:
        raise CodecError(f"corrupted data: ids up to {int(sym.max())}, outside the colour "
                         f"table of {ncol}")
    ids = _id_unfilter(sym.reshape(h, w), id_name, ncol).astype(np.uint16)
    res, pos = decode_stream_at(buf, pos, "alpha stream", h * w, 256)
    if res.size != h * w or pos != len(data) or (res.size and res.max() > 255):
        raise CodecError(f"corrupted data: the alpha stream holds {res.size} values for "
                         f"{h}x{w} pixels")
    alpha = _alpha_unfilter(res.reshape(h, w), ALPHA_FILTERS[head["alpha_filter"]])
    return ids, alpha, colors
