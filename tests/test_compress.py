"""The lossless codec of cluster-rendered images (paper Sec. 3.5.2, Table 6): property
tests of the stream and image round trips, adversarial and corrupted inputs, the RGBA
round trip of a tiny cluster-rendered scene, the comparisons and the command line.

Small arrays only; the one 262k-symbol stream checks the speed: under 5 s each way (about
0.1 s when idle)."""

from __future__ import annotations

import heapq
import struct
import time
import zlib

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from PIL import Image

import pixorjax as pj
from pixorjax.apps import clustered as applications
from pixorjax.cli import main
from pixorjax.codec import huffman, pxjc
from pixorjax.codec.bitio import CodecError, put_varint
from pixorjax.codec.ids import cluster_ids, rgba_to_ids, to_rgba
from pixorjax.codec.stream import decode_stream, encode_stream, entropy_bits
from pixorjax.core.image import to_uint8
from pixorjax.eval import codecs as compare_codecs
from pixorjax.methods import baselines
from pixorjax.methods.settings import ClusterSettings

FAST = settings(max_examples=60, deadline=None,
                suppress_health_check=[HealthCheck.too_slow])


@st.composite
def run_arrays(draw):
    """Runs of every length (1..3000) of values up to the uint16 maximum."""
    values = draw(st.lists(st.integers(0, 65535), min_size=1, max_size=30))
    lengths = draw(st.lists(st.integers(1, 3000), min_size=len(values), max_size=len(values)))
    return np.repeat(np.asarray(values, np.int64), np.asarray(lengths, np.int64))


# --------------------------------------------------------------------------- streams

@FAST
@given(st.one_of(hnp.arrays(np.uint16, st.integers(0, 400)),
                 hnp.arrays(np.uint8, st.integers(0, 400), elements=st.integers(0, 3)),
                 run_arrays()))
def test_stream_round_trip(s):
    data = encode_stream(s)
    np.testing.assert_array_equal(decode_stream(data), s.astype(np.int64))


@pytest.mark.parametrize("s", [
    np.zeros(0, np.uint16),  # empty
    np.array([7], np.uint16),  # one symbol
    np.full(1000, 65535, np.uint16),  # one value, the maximum id
    np.arange(65536, dtype=np.uint16)[np.random.default_rng(0).permutation(65536)],  # distinct
    np.array([0, 65535] * 50, np.uint16),  # alternating extremes: no run at all
    np.repeat(np.array([3, 0, 3], np.uint16), [1, (1 << 21) + 3, 1]),  # a very long run
    np.repeat(np.arange(40, dtype=np.uint16), 2 ** np.arange(40) % 997 + 1),  # odd lengths
], ids=["empty", "one", "max", "distinct", "alternating", "long-run", "odd-runs"])
def test_stream_adversarial(s):
    data = encode_stream(s)
    np.testing.assert_array_equal(decode_stream(data), s.astype(np.int64))


def test_stream_refuses_bad_symbols():
    with pytest.raises(CodecError, match="non-negative"):
        encode_stream(np.array([1, -1]))
    with pytest.raises(CodecError, match="integers"):
        encode_stream(np.array([1.5]))


def _huffman_cost(freq) -> int:
    """Reference: weighted code length of a Huffman code built with a heap."""
    heap = [int(f) for f in freq if f > 0]
    if len(heap) == 1:
        return heap[0]
    heapq.heapify(heap)
    cost = 0
    while len(heap) > 1:
        a, b = heapq.heappop(heap), heapq.heappop(heap)
        cost += a + b
        heapq.heappush(heap, a + b)
    return cost


@FAST
@given(st.lists(st.integers(0, 10 ** 6), min_size=1, max_size=300).filter(any))
def test_huffman_lengths_are_optimal_and_complete(freq):
    f = np.asarray(freq)
    ln = huffman.huffman_lengths(f)
    assert np.all((ln > 0) == (f > 0))
    kraft = np.sum(2.0 ** -ln[ln > 0])
    assert kraft == pytest.approx(1.0) or (f > 0).sum() == 1
    if ln.max() <= huffman.MAX_BITS:
        assert int((ln * f).sum()) == _huffman_cost(f)


def test_huffman_length_limit_keeps_a_prefix_code():
    fib = [1, 1]
    while len(fib) < 24:
        fib.append(fib[-1] + fib[-2])
    f = np.asarray(fib)  # 121392 symbols whose Huffman code is 23 bits deep
    assert huffman.huffman_lengths(f, max_bits=64).max() == 23
    ln = huffman.huffman_lengths(f, max_bits=12)
    assert ln.max() == 12 and np.sum(2.0 ** -ln) == 1.0
    s = np.repeat(np.arange(24), f)
    np.random.default_rng(1).shuffle(s)  # MAX_BITS = 20 < 23: the limit is used
    np.testing.assert_array_equal(decode_stream(encode_stream(s)), s)


def test_size_against_the_entropy():
    """Independent check of the Huffman coder: with no two equal neighbours every symbol
    is a token, and the stream's size lies between the order-0 entropy and the entropy
    + 1 bit a symbol + the header and code table."""
    rng = np.random.default_rng(2)
    p = 0.5 ** np.arange(1, 13)
    s = rng.choice(12, size=20000, p=p / p.sum())
    s = s[np.r_[True, s[1:] != s[:-1]]]  # no runs
    bits = 8 * len(encode_stream(s))
    h = entropy_bits(s)
    assert h <= bits <= h + s.size + 8 * 64, (h / s.size, bits / s.size)
    # runs: far below the order-0 entropy of the pixels
    r = np.repeat(rng.integers(0, 50, 500), rng.integers(20, 200, 500))
    assert 8 * len(encode_stream(r)) < 0.1 * entropy_bits(r)


def test_stream_speed_262k_symbols():
    rng = np.random.default_rng(3)
    s = np.repeat(rng.integers(0, 4000, 80000), rng.integers(1, 6, 80000))[:262144]
    t0 = time.perf_counter()
    data = encode_stream(s)
    t1 = time.perf_counter()
    np.testing.assert_array_equal(decode_stream(data), s)
    t2 = time.perf_counter()
    assert t1 - t0 < 5 and t2 - t1 < 5, (t1 - t0, t2 - t1)  # ~0.1 s each when idle


@FAST
@given(st.data())
def test_corrupted_stream_raises_codec_error_only(data):
    s = data.draw(st.one_of(hnp.arrays(np.uint16, st.integers(1, 200)), run_arrays()))
    enc = bytearray(encode_stream(s))
    cut = data.draw(st.integers(0, len(enc) - 1))
    with pytest.raises(CodecError) as err:
        decode_stream(bytes(enc[:cut]))  # every truncation is detected
    _says_what(err.value)
    with pytest.raises(CodecError) as err:
        decode_stream(bytes(enc) + b"\0")
    _says_what(err.value)
    at = data.draw(st.integers(0, len(enc) - 1))
    enc[at] ^= data.draw(st.integers(1, 255))
    try:  # without a checksum a flip may decode to other symbols, but never crashes
        decode_stream(bytes(enc), max_symbols=1 << 20)
    except CodecError as exc:
        _says_what(exc)


def _says_what(exc):
    """A codec error is a sentence about the data, not a bare exception."""
    text = str(exc)
    assert text.startswith(("corrupted data", "truncated data")) and "None" not in text, text


def test_every_bit_flip_of_a_stream_is_refused_with_a_reason_or_decodes():
    """Every single-bit flip of a run-length stream (no checksum at this level): either
    some symbols, or a CodecError whose text says what is wrong, including a repeat
    token with no value before it."""
    rng = np.random.default_rng(0)
    s = np.repeat(rng.integers(0, 5, 40), np.random.default_rng(9).integers(1, 6, 40))
    enc = encode_stream(s.astype(np.uint16))
    said = set()
    for at in range(len(enc)):
        for bit in range(8):
            bad = bytearray(enc)
            bad[at] ^= 1 << bit
            try:
                decode_stream(bytes(bad), max_symbols=1 << 16)
            except CodecError as exc:
                _says_what(exc)
                said.add(str(exc))
    assert "corrupted data: a repeat without a value in the stream" in said


def test_a_cut_inside_the_code_table_says_so():
    s = np.random.default_rng(2).integers(0, 300, 5000).astype(np.uint16)  # a raw table
    enc = encode_stream(s)
    said = set()
    for cut in range(len(enc)):
        with pytest.raises(CodecError) as err:
            decode_stream(enc[:cut])
        said.add(str(err.value))
    # the code table is itself a stream with a raw (fixed-width) code table
    assert "truncated data: the end came inside the stream's code table's code table" in said


# --------------------------------------------------------------------------- images

@st.composite
def images(draw):
    h, w = draw(st.integers(0, 12)), draw(st.integers(0, 12))
    n = draw(st.integers(1, 70))
    ids = draw(hnp.arrays(np.uint16, (h, w), elements=st.integers(0, n - 1)))
    alpha = draw(hnp.arrays(np.uint8, (h, w)))
    colors = draw(hnp.arrays(np.uint8, (n, 3)))
    return ids, alpha, colors


@FAST
@given(images(), st.sampled_from(["auto", "none", ("up", "grad"), ("none", "sub"),
                                  ("up", "up")]))
def test_image_round_trip(img, filters):
    ids, alpha, colors = img
    data = pxjc.encode_image(ids, alpha, colors, filters=filters)
    i2, a2, c2 = pxjc.decode_image(data)
    assert i2.dtype == np.uint16 and a2.dtype == np.uint8 and c2.dtype == np.uint8
    np.testing.assert_array_equal(i2, ids)
    np.testing.assert_array_equal(a2, alpha)
    np.testing.assert_array_equal(c2, colors)
    s = pxjc.sizes(data)
    assert s["total"] == len(data) == s["header"] + s["colors"] + s["ids"] + s["alpha"]


@pytest.mark.parametrize("shape", [(1, 1), (1, 37), (41, 1), (7, 13), (0, 5)])
def test_image_odd_shapes_and_max_id(shape):
    rng = np.random.default_rng(4)
    ids = rng.integers(0, 65536, shape).astype(np.uint16)
    ids.reshape(-1)[:1] = 65535
    colors = rng.integers(0, 256, (65536, 3)).astype(np.uint8)
    alpha = rng.integers(0, 256, shape).astype(np.uint8)
    out = pxjc.decode_image(pxjc.encode_image(ids, alpha, colors))
    np.testing.assert_array_equal(to_rgba(*out), to_rgba(ids, alpha, colors))


def test_encode_image_refuses_bad_input():
    ids = np.array([[0, 3]], np.uint16)
    a = np.zeros((1, 2), np.uint8)
    with pytest.raises(CodecError, match="colour table"):
        pxjc.encode_image(ids, a, np.zeros((3, 3), np.uint8))
    with pytest.raises(CodecError, match="alpha"):
        pxjc.encode_image(ids, a.astype(np.float32), np.zeros((4, 3), np.uint8))
    with pytest.raises(CodecError, match="colors"):
        pxjc.encode_image(ids, a, np.zeros((4, 4), np.uint8))
    with pytest.raises(CodecError, match="filters"):
        pxjc.encode_image(ids, a, np.zeros((4, 3), np.uint8), filters=("left", "none"))


@pytest.fixture(scope="module")
def small_file():
    rng = np.random.default_rng(5)
    ids = np.repeat(rng.integers(0, 9, (6, 5)), 3, axis=1).astype(np.uint16)
    alpha = rng.integers(0, 256, ids.shape).astype(np.uint8)
    colors = rng.integers(0, 256, (9, 3)).astype(np.uint8)
    return pxjc.encode_image(ids, alpha, colors), (ids, alpha, colors)


def test_every_flip_and_truncation_is_an_error(small_file):
    data, _ = small_file
    for cut in range(len(data)):
        with pytest.raises(CodecError):
            pxjc.decode_image(data[:cut])
    for at in range(len(data)):
        for bit in (0, 7):
            bad = bytearray(data)
            bad[at] ^= 1 << bit
            with pytest.raises(CodecError):
                pxjc.decode_image(bytes(bad))


def _with_crc(head: bytes, body: bytes) -> bytes:
    crc = zlib.crc32(body, zlib.crc32(head[:-4]))
    return head[:-4] + struct.pack("<I", crc) + body


def test_decode_errors_name_the_problem(small_file):
    data, (ids, alpha, colors) = small_file
    hs = pxjc._HEADER.size
    with pytest.raises(CodecError, match="bad magic"):
        pxjc.decode_image(b"PNG0" + data[4:])
    with pytest.raises(CodecError, match="unknown PXJC version 9"):
        pxjc.decode_image(_with_crc(data[:4] + b"\x09" + data[5:hs], data[hs:]))
    with pytest.raises(CodecError, match="checksum"):
        pxjc.decode_image(data[:-1] + bytes([data[-1] ^ 1]))
    with pytest.raises(CodecError, match="truncated"):
        pxjc.decode_image(data[:-3])
    with pytest.raises(CodecError, match="after"):
        pxjc.decode_image(data + b"\0")
    # a well-formed file (right sizes and checksum) whose ids point past its colour table
    col = b"".join(encode_stream(colors[:4, c]) for c in range(3))
    body = col + encode_stream(ids) + encode_stream(alpha)
    head = pxjc._HEADER.pack(pxjc.MAGIC, pxjc.VERSION, 0, 0, 0, 0, *ids.shape, 4, len(col),
                             len(body) - len(col) - len(encode_stream(alpha)),
                             len(encode_stream(alpha)), 0)
    with pytest.raises(CodecError, match="outside the colour table of 4"):
        pxjc.decode_image(_with_crc(head, body))
    assert pxjc.sizes(data)["num_colors"] == 9 and ids.max() >= 4


def _file(ids, alpha, channels, ncol):
    """A well-formed file (sizes and checksum right) from the given streams' values."""
    col = b"".join(encode_stream(c) for c in channels)
    sid, sal = encode_stream(ids), encode_stream(alpha)
    head = pxjc._HEADER.pack(pxjc.MAGIC, pxjc.VERSION, 0, 0, 0, 0, *ids.shape, ncol, len(col),
                             len(sid), len(sal), 0)
    return _with_crc(head, col + sid + sal)


def test_well_formed_files_with_wrong_contents_are_named(small_file):
    _, (ids, alpha, colors) = small_file
    ch = [colors[:, c].astype(np.uint16) for c in range(3)]
    pxjc.decode_image(_file(ids, alpha, ch, 9))  # the helper makes a valid file
    wide = [c.copy() for c in ch]
    wide[1][2] = 256  # a colour channel value past 8 bits
    with pytest.raises(CodecError, match="corrupted data: .*colour table"):
        pxjc.decode_image(_file(ids, alpha, wide, 9))
    with pytest.raises(CodecError, match="corrupted data: .*colour table"):
        pxjc.decode_image(_file(ids, alpha, [c[:8] for c in ch], 9))
    with pytest.raises(CodecError, match="corrupted data: the alpha stream holds 29"):
        pxjc.decode_image(_file(ids, alpha.reshape(-1)[:29], ch, 9))
    # the header's colour-table size one byte off (the id stream's one byte shorter)
    good = _file(ids, alpha, ch, 9)
    f = list(pxjc._HEADER.unpack(good[:pxjc._HEADER.size]))
    f[-4], f[-3] = f[-4] + 1, f[-3] - 1
    with pytest.raises(CodecError, match="colour table's size does not match"):
        pxjc.decode_image(_with_crc(pxjc._HEADER.pack(*f), good[pxjc._HEADER.size:]))


def test_rgba_to_ids_round_trip_and_limit():
    rng = np.random.default_rng(6)
    rgba = rng.integers(0, 256, (9, 11, 4)).astype(np.uint8)
    rgba[:3, :3] = 0
    ids, alpha, colors = rgba_to_ids(rgba)
    np.testing.assert_array_equal(to_rgba(ids, alpha, colors), rgba)
    assert np.all(colors[0] == 0) and np.all(ids[:3, :3] == 0)
    keys = colors[1:].astype(np.int64) @ np.array([1 << 16, 1 << 8, 1])
    assert np.all(np.diff(keys) > 0)  # colour order
    many = np.zeros((256, 257, 4), np.uint8)
    k = np.arange(256 * 257) + 1
    many[..., 0], many[..., 1], many[..., 2] = ((k >> 16) & 255).reshape(256, 257), \
        ((k >> 8) & 255).reshape(256, 257), (k & 255).reshape(256, 257)
    with pytest.raises(CodecError, match="65535"):
        rgba_to_ids(many)
    # the limit exactly: 65535 non-black colours fit (id 0 is black), 65536 do not
    for count, fits in ((65535, True), (65536, False)):
        img = many.reshape(-1, 4)[:count].reshape(1, count, 4)
        if fits:
            ids, alpha, colors = rgba_to_ids(img)  # no black pixel: ids from 1
            assert int(ids.min()) == 1 and int(ids.max()) == 65535
            np.testing.assert_array_equal(to_rgba(ids, alpha, colors), img)
        else:
            with pytest.raises(CodecError, match="65536 distinct non-black"):
                rgba_to_ids(img)


def test_rgba_to_ids_refuses_what_is_not_uint8_rgba():
    for bad in (np.zeros((2, 2, 4), np.uint16), np.zeros((2, 2, 4), np.float32),
                np.zeros((2, 2), np.uint8), np.zeros((2, 2, 3), np.uint8)):
        with pytest.raises(CodecError, match=r"expected a uint8 RGBA image \[H, W, 4\], "
                                             f"got {bad.dtype}"):
            rgba_to_ids(bad)


# --------------------------------------------------------------------------- cluster images

SETTINGS = ClusterSettings.of(size=16, ratio=0.2, distance=3.0, kmeans="kmeans")
SPEC = "scene:tooth?resolution=16"


@pytest.fixture(scope="module")
def cluster_image():
    """A tiny cluster-rendered view: 16-voxel tooth, 16x16 pixels, an untrained PixOrNet
    (one model and one set of shapes for every test here: compilation dominates)."""
    from pixorjax.nets.pixornet import ModelConfig, create_model

    vol = pj.load_volume(SPEC)
    pal = pj.default_palette(vol)
    mcfg = ModelConfig(groups=pal.num_groups, samples=vol.max_samples(1.0), widths=(4, 4, 6),
                       opnet_widths=(8,))
    model = create_model(mcfg, jax.random.key(0))
    cv = applications.cluster_view_for(model, vol, pal, SETTINGS)
    return (vol, pal, model, mcfg), cv, cv.image(pj.random_tf(jax.random.key(1), pal))


@pytest.mark.parametrize("merge", [True, False])
def test_cluster_image_round_trip_bit_for_bit(cluster_image, merge):
    _, cv, img = cluster_image
    assert img.shape == (16, 16, 4) and 0 < cv.num_clusters < cv.index.size
    ids, alpha, colors = cluster_ids(img, cv.index, cv.labels, merge=merge)
    if not merge:  # the paper's ids: one per cluster, 0 on the background
        assert colors.shape[0] == cv.num_clusters + 1
        bg = np.ones(256, bool)
        bg[cv.index] = False
        assert np.all(ids.reshape(-1)[bg] == 0) and np.all(ids.reshape(-1)[~bg] > 0)
    for filters in ("auto", "none"):
        data = pxjc.encode_image(ids, alpha, colors, filters=filters)
        np.testing.assert_array_equal(to_rgba(*pxjc.decode_image(data)), to_uint8(img))


def test_cluster_ids_with_baseline_features_and_refusals(cluster_image):
    (vol, pal, _, _), _, _ = cluster_image
    cv = applications.cluster_view_for(
        None, vol, pal, SETTINGS, features=lambda fg, e: baselines.histogram_features(fg, e, 2))
    img = cv.image(pj.random_tf(jax.random.key(2), pal))
    ids, alpha, colors = cluster_ids(img, cv.index, cv.labels)
    np.testing.assert_array_equal(to_rgba(ids, alpha, colors), to_uint8(img))
    other = np.roll(cv.labels, 1)  # not this image's clusters
    with pytest.raises(CodecError, match="different 8-bit RGB"):
        cluster_ids(img, cv.index, other)


def test_codec_comparisons(cluster_image):
    _, cv, img = cluster_image
    ids, alpha, colors = cluster_ids(img, cv.index, cv.labels)
    sizes = compare_codecs.codec_sizes(ids, alpha, colors)
    assert set(sizes) >= {"ours", "ours_paper", "png", "webp", "zlib", "lzma", "jpeg75",
                          "jpeg95"}
    for name in compare_codecs.LOSSLESS:
        if name in sizes:
            assert sizes[name]["lossless"], name
    assert np.isfinite(sizes["jpeg75"]["psnr"]) and sizes["jpeg75"]["psnr"] > 5
    t = compare_codecs.table6_entry(sizes["ours"], 16, 16)
    assert t["rate"] == pytest.approx(1024 / sizes["ours"]["bytes"])
    # Table 6's split: 0.75 * id % + 0.25 * alpha % = total % less the header
    header_pct = 100 * pxjc._HEADER.size / 1024
    assert 0.75 * t["id_pct"] + 0.25 * t["alpha_pct"] + header_pct == pytest.approx(t["pct"])


def test_jpeg_with_png_alpha_stores_the_same_rgba(cluster_image):
    """The ``_pngalpha`` JPEGs: the RGB JPEG of the plain entry plus the alpha as an 8-bit
    greyscale PNG that decodes bit for bit; the size is the sum of the two parts."""
    import io

    from PIL import Image

    _, cv, img = cluster_image
    ids, alpha, colors = cluster_ids(img, cv.index, cv.labels)
    sizes = compare_codecs.codec_sizes(ids, alpha, colors)
    buf = io.BytesIO()
    Image.fromarray(alpha).save(buf, format="PNG", optimize=True)
    with Image.open(io.BytesIO(buf.getvalue())) as im:
        assert im.mode == "L"
        np.testing.assert_array_equal(np.asarray(im), alpha)
    for name in ("jpeg75", "jpeg95", "jpeg75_444", "jpeg95_444"):
        plain, both = sizes[name], sizes[name + "_pngalpha"]
        assert both["alpha_lossless"] is True and both["alpha_codec"] == "png"
        assert both["alpha_bytes"] == len(buf.getvalue())
        assert both["id_bytes"] == plain["bytes"] == plain["id_bytes"]
        assert both["bytes"] == plain["bytes"] + both["alpha_bytes"]
        assert both["psnr"] == plain["psnr"] and both["subsampling"] == plain["subsampling"]
        t = compare_codecs.table6_entry(both, *ids.shape)
        assert t["pct"] == pytest.approx(100 * both["bytes"] / (4 * ids.size))
    # every 8-bit value and a 1-pixel plane decode bit for bit
    rng = np.random.default_rng(0)
    for plane in (rng.integers(0, 256, (37, 23), dtype=np.uint8),
                  np.arange(256, dtype=np.uint8).reshape(16, 16), np.full((1, 1), 7, np.uint8)):
        n, exact = compare_codecs.png_alpha(plane)
        assert exact and n > 0
        entry = compare_codecs.with_png_alpha({"bytes": 10, "id_bytes": 10}, plane)
        assert entry["bytes"] == 10 + n and entry["alpha_bytes"] == n


# --------------------------------------------------------------------------- CLI

def _one_line_error(err: str) -> str:
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "error:" in lines[0], err
    return lines[0]


def test_cli_png_round_trip_and_errors(tmp_path, capsys, cluster_image):
    _, _, img = cluster_image
    rgba = to_uint8(img)
    png = tmp_path / "in.png"
    Image.fromarray(rgba).save(png)
    out, back = tmp_path / "x.pxjc", tmp_path / "back.png"
    assert main(["compress", str(png), "-o", str(out)]) == 0
    assert main(["decompress", str(out), "-o", str(back)]) == 0
    with Image.open(back) as im:
        assert im.mode == "RGBA"
        np.testing.assert_array_equal(np.asarray(im), rgba)
    assert "% of RGBA" in capsys.readouterr().out
    assert not list(tmp_path.glob("*.tmp"))
    bad = tmp_path / "bad.pxjc"
    bad.write_bytes(out.read_bytes()[:-5])
    for args, named in [(["decompress", str(bad), "-o", str(back)], "truncated"),
                        (["decompress", str(png), "-o", str(back)], "bad magic"),
                        (["decompress", str(tmp_path / "none.pxjc"), "-o", str(back)],
                         "no such file"),
                        (["compress", str(out), "-o", str(tmp_path / "y.pxjc")], "image"),
                        (["compress", str(png)], "--out")]:
        capsys.readouterr()
        assert main(args) == 2, args
        line = _one_line_error(capsys.readouterr().err)
        assert named in line, line
        if args[0] != "compress" or "-o" in args:
            assert args[1] in line, line


def test_cli_compress_volume_with_model(tmp_path, capsys, cluster_image):
    from pixorjax.train import checkpoints
    from pixorjax.train import pixornet as train

    (vol, pal, model, mcfg), cv, _ = cluster_image
    run = tmp_path / "run"
    checkpoints.save_checkpoint(run / "checkpoint", model, mcfg, train.TrainConfig(),
                          checkpoints.scene_metadata(vol, pal, 1.0))
    out = tmp_path / "v.pxjc"
    assert main(["compress", SPEC, "--model", str(run), "--size", "16", "--distance", "3",
                 "--ratio", "0.2", "--kmeans", "kmeans", "--tf-seed", "3", "-o",
                 str(out)]) == 0
    assert f"{cv.num_clusters} clusters" in capsys.readouterr().out
    ids, alpha, colors = pxjc.decode_image(out.read_bytes())
    assert ids.shape == (16, 16) and np.any(alpha > 0)
    assert np.all(ids.reshape(-1)[np.setdiff1d(np.arange(256), cv.index)] == 0)


def test_auto_filters_keep_the_smallest_of_every_candidate():
    """'auto' is no larger than any fixed (id filter, alpha filter) pair, and equals the
    smallest of them (a chooser that took the largest, or the first, would fail)."""
    rng = np.random.default_rng(11)
    h, w = 24, 32
    base = np.repeat(rng.integers(1, 40, (1, w)), h, axis=0)  # columns: "same as above"
    ids = np.where(rng.random((h, w)) < 0.1, rng.integers(1, 40, (h, w)), base)
    alpha = np.clip(np.add.outer(np.arange(h) * 7, np.arange(w) * 3), 0, 255)  # a ramp
    alpha = alpha.astype(np.uint8)
    colors = rng.integers(0, 256, (40, 3)).astype(np.uint8)
    auto = len(pxjc.encode_image(ids, alpha, colors))
    fixed = {(f, a): len(pxjc.encode_image(ids, alpha, colors, filters=(f, a)))
             for f in pxjc.ID_FILTERS for a in pxjc.ALPHA_FILTERS}
    assert auto == min(fixed.values())
    assert max(fixed.values()) > min(fixed.values())  # the choice matters here
    best = min(fixed, key=fixed.get)
    assert best[0] != pxjc.ID_FILTERS[0] and best[1] != pxjc.ALPHA_FILTERS[0]  # not the first
    chosen = pxjc.sizes(pxjc.encode_image(ids, alpha, colors))
    assert fixed[(chosen["id_filter"], chosen["alpha_filter"])] == auto
    # the colour table too: the smaller of its filters
    for table in (colors, np.sort(colors, axis=0)):  # random: "none"; smooth: "delta"
        per = {f: sum(len(encode_stream(c)) for c in pxjc._color_filter(table, f))
               for f in pxjc.COLOR_FILTERS}
        got = pxjc.sizes(pxjc.encode_image(ids, alpha, table))
        assert got["colors"] == min(per.values())
        assert per[got["color_filter"]] == min(per.values())
    assert len({min(per, key=per.get), "none"}) == 2  # the sorted table needs "delta"


def test_cluster_ids_merge_equal_colours_by_default():
    rgba = np.zeros((2, 3, 4), np.float32)
    rgba.reshape(-1, 4)[[0, 1, 2, 4]] = [[0.5, 0.2, 0.1, 0.9], [0.5, 0.2, 0.1, 0.4],
                                         [0.1, 0.7, 0.3, 0.8], [0.1, 0.7, 0.3, 0.8]]
    index, labels = np.array([0, 1, 2, 4]), np.array([0, 1, 2, 2])  # 0 and 1: one colour
    ids, _, colors = cluster_ids(rgba, index, labels)
    assert colors.shape[0] == 3 and ids.reshape(-1)[0] == ids.reshape(-1)[1]
    ids, _, colors = cluster_ids(rgba, index, labels, merge=False)
    assert colors.shape[0] == 4 and ids.reshape(-1)[0] != ids.reshape(-1)[1]
    # a label no ray has (1 of 0..2) takes no id and no colour row
    ids, _, colors = cluster_ids(rgba, index, np.array([0, 0, 2, 2]), merge=False)
    ids2, _, colors2 = cluster_ids(rgba, index, np.array([0, 0, 1, 1]), merge=False)
    np.testing.assert_array_equal(ids, ids2)
    np.testing.assert_array_equal(colors, colors2)
    assert colors.shape[0] == 3 and sorted(np.unique(ids).tolist()) == [0, 1, 2]
    # a lit pixel that no foreground ray names
    with pytest.raises(CodecError, match="pixels of no foreground ray are not transparent"):
        cluster_ids(rgba, index[:3], labels[:3])


@pytest.mark.parametrize("kind", ["ramp", "noise"])
def test_each_stream_takes_its_smallest_filter(kind):
    """The filter of every stream is the one with the fewest bytes, whichever it is (on
    i.i.d. noise no predictor helps and "none" wins; on a ramp a predictor does)."""
    rng = np.random.default_rng(12)
    h, w = 20, 24
    if kind == "ramp":
        ids = np.repeat(rng.integers(1, 30, (1, w)), h, axis=0).astype(np.uint16)
        alpha = np.add.outer(np.arange(h) * 5, np.arange(w) * 2).astype(np.uint8)
    else:
        ids = rng.integers(1, 30, (h, w)).astype(np.uint16)
        alpha = rng.integers(0, 256, (h, w)).astype(np.uint8)
    colors = rng.integers(0, 256, (30, 3)).astype(np.uint8)
    got = pxjc.sizes(pxjc.encode_image(ids, alpha, colors))
    per_id = {f: len(encode_stream(pxjc._id_filter(ids, f, 30))) for f in pxjc.ID_FILTERS}
    per_alpha = {f: len(encode_stream(pxjc._alpha_filter(alpha, f))) for f in pxjc.ALPHA_FILTERS}
    assert per_id[got["id_filter"]] == min(per_id.values())
    assert per_alpha[got["alpha_filter"]] == min(per_alpha.values())
    # the smallest is not the first name in any order here
    assert len(set(per_alpha.values())) > 1


def test_cluster_ids_and_varints_refuse_with_a_reason():
    rgba = np.zeros((2, 2, 4), np.float32)
    with pytest.raises(CodecError, match="index and labels must have one entry"):
        cluster_ids(rgba, np.array([0, 9]), np.array([0, 0]))
    with pytest.raises(ValueError, match="varints are unsigned"):
        put_varint(bytearray(), -1)


def test_cluster_ids_refuse_other_shapes_and_a_pixel_named_twice():
    for shape in ((2, 2), (2, 2, 3), (2, 2, 4, 1)):  # not [H, W, 4]
        with pytest.raises(CodecError, match=r"expected an RGBA image \[H, W, 4\], got"):
            cluster_ids(np.zeros(shape, np.float32), np.array([0]), np.array([0]))
    rgba = np.zeros((2, 2, 4), np.float32)
    with pytest.raises(CodecError, match="index names a pixel twice"):
        cluster_ids(rgba, np.array([1, 1]), np.array([0, 0]))  # exactly twice
    with pytest.raises(CodecError, match="index names a pixel twice"):
        cluster_ids(rgba, np.array([1, 3, 1, 1]), np.array([0, 0, 0, 0]))
    for merge in (True, False):  # a view with no foreground ray: all id 0, no colour
        ids, alpha, colors = cluster_ids(rgba, np.zeros(0, int), np.zeros(0, int),
                                         merge=merge)
        assert not ids.any() and not alpha.any() and colors.shape[1] == 3
        assert not colors.any()
    assert entropy_bits(np.zeros(0, np.uint16)) == 0.0  # nothing to code
    assert entropy_bits(np.array([[3, 3], [5, 5]])) == 4.0  # 2-D: all symbols together


def test_header_fields_are_checked_at_their_boundaries(small_file):
    """Each header field one past its range (its own, the others valid) is refused."""
    data, (ids, alpha, colors) = small_file
    with pytest.raises(CodecError, match="truncated data: the end came inside the header"):
        pxjc.decode_image(pxjc.MAGIC)  # the magic alone
    hs = pxjc._HEADER.size
    good = list(pxjc._HEADER.unpack(data[:hs]))
    for at, value in [(2, 1), (3, len(pxjc.ID_FILTERS)), (4, len(pxjc.ALPHA_FILTERS)),
                      (5, len(pxjc.COLOR_FILTERS)), (8, 0), (8, 65537)]:
        f = list(good)
        f[at] = value
        with pytest.raises(CodecError, match="header fields out of range"):
            pxjc.decode_image(_with_crc(pxjc._HEADER.pack(*f), data[hs:]))
    for at, last in [(3, len(pxjc.ID_FILTERS)), (4, len(pxjc.ALPHA_FILTERS)),
                     (5, len(pxjc.COLOR_FILTERS))]:  # the last filter of each is accepted
        f = list(good)
        f[at] = last - 1
        pxjc.sizes(_with_crc(pxjc._HEADER.pack(*f), data[hs:]))


def test_an_up_escape_in_the_first_row_is_named(small_file):
    _, (ids, alpha, colors) = small_file
    ch = [colors[:, c].astype(np.uint16) for c in range(3)]
    sym = ids.astype(np.uint16).copy()
    sym[0, 1] = 9  # the escape of the 'up' filter (one past the 9 colours)
    f = list(pxjc._HEADER.unpack(_file(sym, alpha, ch, 9)[:pxjc._HEADER.size]))
    f[3] = pxjc.ID_FILTERS.index("up")
    body = _file(sym, alpha, ch, 9)[pxjc._HEADER.size:]
    with pytest.raises(CodecError, match="an 'up' escape in the first row of ids"):
        pxjc.decode_image(_with_crc(pxjc._HEADER.pack(*f), body))


def test_image_and_stream_limits_hold_at_the_boundary(monkeypatch):
    a = np.zeros((1, 2), np.uint8)
    with pytest.raises(CodecError, match=r"ids must be a 2-D integer array \[H, W\]"):
        pxjc.encode_image(np.zeros((1, 2, 1), np.uint16), a, np.zeros((1, 3), np.uint8))
    wide = np.broadcast_to(np.zeros((1, 1), np.uint8), (1, 1 << 32))  # no memory
    with pytest.raises(CodecError, match="image too large"):
        pxjc.encode_image(wide, wide, np.zeros((1, 3), np.uint8))
    monkeypatch.setattr("pixorjax.codec.stream._MAX_SYMBOLS", 10)
    encode_stream(np.zeros(10, np.uint8))  # exactly the limit
    with pytest.raises(CodecError, match="at most 10 symbols per stream, got 11"):
        encode_stream(np.zeros(11, np.uint8))


def test_cluster_ids_refuse_an_index_one_past_the_image():
    rgba = np.zeros((2, 2, 4), np.float32)
    cluster_ids(rgba, np.array([3]), np.array([0]))  # the last pixel
    with pytest.raises(CodecError, match="the index inside the image"):
        cluster_ids(rgba, np.array([4]), np.array([0]))


def test_huffman_limits_and_cluster_limit_say_what_is_wrong():
    freq = np.ones(17, np.int64)  # 17 symbols need 5 bits
    assert huffman.huffman_lengths(np.ones(16, np.int64), max_bits=4).max() == 4  # 16 fit
    with pytest.raises(ValueError, match="17 symbols do not fit codes of at most 4 bits"):
        huffman.huffman_lengths(freq, max_bits=4)
    rgba = np.zeros((1, 65536, 4), np.float32)
    rgba[0, :, 0] = 1.0  # one colour, but 65,536 clusters
    with pytest.raises(CodecError, match=r"65536 clusters: ids are uint16 \(at most"):
        cluster_ids(rgba, np.arange(65536), np.arange(65536), merge=False)
    ids, _, colors = cluster_ids(rgba[:, :65535], np.arange(65535), np.arange(65535),
                                 merge=False)  # 65535 clusters: the most that fit
    assert int(ids.max()) == 65535 and colors.shape[0] == 65536


def test_a_stream_past_the_alphabet_names_both_sizes():
    data = encode_stream(np.arange(300))
    with pytest.raises(CodecError, match="symbols up to 299, at most 255 allowed"):
        decode_stream(data, max_alphabet=256)
