"""Standard codecs on the same cluster-rendered images as our PXJC files
(:mod:`pixorjax.codec.pxjc`, paper Table 6).

Every size is in bytes of the compressed data alone (no container of ours around it)
and is set against the original of 4 x 8-bit RGBA per pixel, split as Table 6 splits it:
the paper's parts are relative to their own channels (the id part to 3 bytes of RGB per
pixel, the alpha part to 1 byte), so that 0.75 * id % + 0.25 * alpha % = total %
(for the paper's tooth: 0.75 * 8.63 + 0.25 * 18.11 = 11.00).

The codecs (Pillow, the standard library, zstandard):

* ``ours`` and ``ours_paper``: :func:`pixorjax.codec.pxjc.encode_image` with the 2-D
  prediction chosen per stream, and without it (the paper's flattened streams). The id
  part holds the id stream and the colour table; the total adds the 37-byte header.
* ``jpeg75`` / ``jpeg95``: JPEG (Pillow's defaults: 4:2:0 chroma subsampling, optimized
  Huffman tables off) of the RGB channels, i.e. the premultiplied image over black, which
  is what a viewer shows; JPEG has no alpha channel, so the alpha is *not stored* and
  these sizes flatter JPEG. ``jpeg75_444`` / ``jpeg95_444`` keep full-resolution chroma
  (4:4:4; the colour noise between neighbouring clusters is what 4:2:0 discards).
  ``jpeg75_rgba`` / ``jpeg95_rgba`` add the alpha as a second, greyscale JPEG at the same
  quality (4:2:0 colour). ``jpeg75_pngalpha``, ``jpeg95_pngalpha``,
  ``jpeg75_444_pngalpha`` and ``jpeg95_444_pngalpha`` store the same RGBA as every other
  column: the JPEG of the RGB channels (as in ``jpeg75`` ...) and the alpha losslessly as
  an 8-bit greyscale PNG (``optimize=True``, checked to decode bit for bit); their size
  is the JPEG's bytes plus the PNG's (:func:`with_png_alpha`). Lossy: each comes with its
  PSNR (dB, 8-bit range) against the RGB channels (``psnr_alpha`` for a JPEG alpha).
* ``png``: RGBA PNG, ``optimize=True``. ``webp``: lossless WebP of the RGBA image
  (``method=6``, ``exact=True`` keeps the RGB of transparent pixels). Both are checked
  to decode to the same 8-bit RGBA.
* ``zlib`` (level 9), ``lzma`` (preset 9 | EXTREME), ``zstd`` (level 22, if zstandard
  is installed): the id part (the colour table's bytes, then the ids as little-endian
  uint16) and the alpha bytes, each compressed on its own, like ours.
"""

from __future__ import annotations

import io
import lzma
import zlib

import numpy as np

from pixorjax.codec import pxjc
from pixorjax.codec.ids import to_rgba
from pixorjax.core.image import psnr

LOSSLESS = ("ours", "ours_paper", "png", "webp", "zlib", "lzma", "zstd")
LOSSY = ("jpeg75", "jpeg95", "jpeg75_444", "jpeg95_444", "jpeg75_rgba", "jpeg95_rgba",
         "jpeg75_pngalpha", "jpeg95_pngalpha", "jpeg75_444_pngalpha", "jpeg95_444_pngalpha")


def _pil_bytes(array, **save) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(array).save(buf, **save)
    return buf.getvalue()


def _pil_decode(data: bytes) -> np.ndarray:
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im)


def _general(name: str):
    if name == "zlib":
        return lambda b: zlib.compress(b, 9)
    if name == "lzma":
        return lambda b: lzma.compress(b, preset=9 | lzma.PRESET_EXTREME)
    try:
        import zstandard
    except ImportError:
        return None
    return zstandard.ZstdCompressor(level=22).compress


def png_alpha(alpha) -> tuple[int, bool]:
    """(bytes, decodes bit for bit) of the alpha plane (uint8 [H, W]) as an 8-bit
    greyscale PNG (Pillow, ``optimize=True``)."""
    a = np.ascontiguousarray(alpha, np.uint8)
    data = _pil_bytes(a, format="PNG", optimize=True)
    back = _pil_decode(data)
    return len(data), bool(back.dtype == np.uint8 and np.array_equal(back, a))


def with_png_alpha(jpeg: dict, alpha) -> dict:
    """A JPEG entry of the RGB channels alone (``codec_sizes``' ``jpeg75`` ...) with the
    alpha (uint8 [H, W]) stored next to it losslessly, as an 8-bit greyscale PNG: the
    same entry with ``bytes`` = the JPEG's bytes + the PNG's, ``id_bytes`` = the JPEG's,
    ``alpha_bytes`` = the PNG's and ``alpha_lossless`` (the PNG decoded bit for bit)."""
    n, exact = png_alpha(alpha)
    return {**jpeg, "bytes": jpeg["id_bytes"] + n, "alpha_bytes": n, "alpha_codec": "png",
            "alpha_lossless": exact}


def _jpeg(name: str, rgba, alpha, rgb_entries: dict) -> dict:
    """One JPEG codec's entry (see the module docstring); the RGB-only JPEG of each
    quality and subsampling is encoded once and kept in ``rgb_entries``."""
    base = name.removesuffix("_pngalpha").removesuffix("_rgba")
    q = int(name[4:6])
    sub = 0 if base.endswith("_444") else 2  # 4:4:4 or Pillow's default 4:2:0
    if base not in rgb_entries:
        rgb = np.ascontiguousarray(rgba[..., :3])
        data = _pil_bytes(rgb, format="JPEG", quality=q, subsampling=sub)
        rgb_entries[base] = {"bytes": len(data), "id_bytes": len(data), "quality": q,
                             "subsampling": "4:4:4" if sub == 0 else "4:2:0",
                             "psnr": psnr(rgb, _pil_decode(data), data_range=255.0),
                             "lossless": False}
    entry = dict(rgb_entries[base])
    if name.endswith("_pngalpha"):
        return with_png_alpha(entry, alpha)
    if name.endswith("_rgba"):
        adata = _pil_bytes(np.ascontiguousarray(alpha), format="JPEG", quality=q)
        entry.update(bytes=entry["bytes"] + len(adata), alpha_bytes=len(adata),
                     psnr_alpha=psnr(alpha, _pil_decode(adata), data_range=255.0))
    return entry


def codec_sizes(ids, alpha, colors, *, codecs=LOSSLESS + LOSSY) -> dict:
    """Bytes of every codec on one cluster image (see the module docstring).

    Args:
      ids: uint16, colour-table row of each pixel (0 = background), [H, W].
      alpha: uint8, [H, W].
      colors: uint8, [n, 3].
      codecs: names from ``LOSSLESS`` and ``LOSSY`` to run.

    Returns:
      dict NAME -> {``bytes`` (total), ``id_bytes``, ``alpha_bytes`` (the parts, where
      the codec keeps them apart; a JPEG's id part is its RGB), ``psnr`` (lossy ones, of
      the RGB), ``lossless`` (checked), ``alpha_lossless`` (``_pngalpha`` ones, checked)};
      a codec whose library is missing is left out.
    """
    rgba = to_rgba(ids, alpha, colors)
    out, rgb_entries = {}, {}
    for name in codecs:
        if name in ("ours", "ours_paper"):
            data = pxjc.encode_image(ids, alpha, colors,
                                     filters="auto" if name == "ours" else "none")
            s = pxjc.sizes(data)
            got = to_rgba(*pxjc.decode_image(data))
            out[name] = {"bytes": s["total"], "id_bytes": s["ids"] + s["colors"],
                         "alpha_bytes": s["alpha"], "colors_bytes": s["colors"],
                         "filters": [s["id_filter"], s["alpha_filter"], s["color_filter"]],
                         "lossless": bool(np.array_equal(got, rgba))}
        elif name in ("png", "webp"):
            save = {"format": "PNG", "optimize": True} if name == "png" else \
                {"format": "WEBP", "lossless": True, "method": 6, "exact": True}
            data = _pil_bytes(rgba, **save)
            out[name] = {"bytes": len(data),
                         "lossless": bool(np.array_equal(_pil_decode(data), rgba))}
        elif name in ("zlib", "lzma", "zstd"):
            fn = _general(name)
            if fn is None:
                continue
            id_raw = np.ascontiguousarray(colors).tobytes() + \
                np.asarray(ids, "<u2").tobytes()
            i, a = len(fn(id_raw)), len(fn(np.ascontiguousarray(alpha).tobytes()))
            out[name] = {"bytes": i + a, "id_bytes": i, "alpha_bytes": a, "lossless": True}
        elif name in LOSSY:
            out[name] = _jpeg(name, rgba, alpha, rgb_entries)
        else:
            raise ValueError(f"unknown codec {name!r}; known: {LOSSLESS + LOSSY}")
    return out


def table6_entry(sizes: dict, height: int, width: int) -> dict:
    """Table 6's numbers of one codec's sizes: compression ``rate`` (original / bytes)
    and ``pct`` (% of the 4 x 8-bit RGBA original), and where the codec has them,
    ``id_rate`` / ``id_pct`` (against 3 bytes a pixel) and ``alpha_rate`` / ``alpha_pct``
    (against 1 byte a pixel)."""
    px = height * width
    out = {"rate": 4 * px / sizes["bytes"], "pct": 100.0 * sizes["bytes"] / (4 * px)}
    for part, ref in (("id", 3 * px), ("alpha", px)):
        b = sizes.get(f"{part}_bytes")
        if b:
            out[f"{part}_rate"] = ref / b
            out[f"{part}_pct"] = 100.0 * b / ref
    return out
