"""The per-frame digest of decoded pixels (`gapmap._input_digest.pixels_digest`): its fast subsampling is the
strided one it replaces, so digests kept in earlier checkpoints still match."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from gapmap._input_digest import _FULL, _subsampled, pixels_digest


def _reference(img: np.ndarray) -> str:
    h = hashlib.blake2b(repr((img.shape, img.dtype.str)).encode(), digest_size=16)
    h.update(memoryview(np.ascontiguousarray(img if img.nbytes <= _FULL else img[::4, ::4])).cast("B"))
    return h.hexdigest()


@pytest.mark.parametrize("shape, dtype", [((1080, 1920, 3), np.uint8), ((1080, 1920), np.uint8),
                                          ((720, 1280, 4), np.uint8), ((1080, 1920, 1), np.uint8),
                                          ((1082, 1918, 3), np.uint8), ((600, 800, 3), np.uint16),
                                          ((300, 400, 3), np.uint8)])
def test_the_subsampled_pixels_are_every_4th_row_and_column(shape, dtype):
    rng = np.random.default_rng(sum(shape))
    img = rng.integers(0, np.iinfo(dtype).max, shape, dtype=dtype, endpoint=True)
    ref = np.ascontiguousarray(img if img.nbytes <= _FULL else img[::4, ::4])
    got = _subsampled(img)
    assert got.shape == ref.shape and got.dtype == ref.dtype and np.array_equal(got, ref)
    assert pixels_digest(img) == _reference(img)
    view = img[:, ::-1]  # not contiguous: the strided copy
    assert pixels_digest(view) == _reference(view)
