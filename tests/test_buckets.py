"""Shape buckets (pixorjax.core.buckets): padding bounded, blocks that divide."""

from __future__ import annotations

import pytest

from pixorjax.core import buckets


@pytest.mark.parametrize("n", [1, 5, 16, 17, 31, 75, 100, 1000, 19195, 20861, 65536, 77001])
def test_geometric_bucket_bounds_the_padding(n):
    g = buckets.geometric(n)
    assert g >= max(n, 16)
    assert g <= 1.25 * max(n, 16)
    assert buckets.geometric(g) == g  # a bucket is its own bucket


def test_few_buckets_per_octave():
    assert len({buckets.geometric(n) for n in range(1024, 2049)}) == 5  # 1024 and 4 above


@pytest.mark.parametrize("rows,chunk", [(20480, 8192), (24576, 8192), (80, 8192), (112, 16)])
def test_block_divides_the_rows(rows, chunk):
    b = buckets.block(rows, chunk)
    assert rows % b == 0 and b <= max(chunk, rows if rows <= chunk else 0)
    assert b == rows or b * 2 > chunk or rows % (2 * b)


def test_bucket_rounds_up_to_a_multiple():
    assert buckets.bucket(1, 256) == 256 and buckets.bucket(257, 256) == 512
