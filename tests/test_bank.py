"""DescriptorBank: per-frame ratio-test counts equal a brute-force per-frame BFMatcher reference."""

import cv2
import numpy as np
import pytest
from conftest import SPARUS_VIDEO, real_data_fixture

import gapmap
from gapmap.features import DescriptorBank, Features, make_extractor


def _reference(q: Features, frames, ratio):
    norm = cv2.NORM_HAMMING if q.binary else cv2.NORM_L2
    bf = cv2.BFMatcher(norm)
    out = []
    for f in frames:
        if len(f) < 2 or len(q) == 0:
            out.append(0)
            continue
        knn = bf.knnMatch(q.descriptors, f.descriptors, k=2)
        out.append(sum(1 for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance))
    return np.array(out)


@real_data_fixture(SPARUS_VIDEO, scope="module")
def sparus_grey():
    cap = cv2.VideoCapture(str(SPARUS_VIDEO))
    frames = []
    while len(frames) < 22:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    return frames


@pytest.mark.parametrize("backend", ["orb", "akaze", "sift"])  # 32-byte, 61-byte (padded words), float
def test_counts_equal_bruteforce_on_real_frames(backend, sparus_grey):
    cfg = gapmap.load_config()
    cfg["frontend"]["backend"] = backend
    ex = make_extractor(cfg)
    feats = [ex.extract(f) for f in sparus_grey]
    bank = DescriptorBank(initial_capacity=2, frame_chunk=3)  # forces several doublings and chunks
    for f in feats[:-1]:
        bank.add(f)
    assert len(bank) == len(feats) - 1 and bank.capacity >= len(bank)
    for ratio in (0.7, 0.8):
        got = bank.similarity(feats[-1], ratio)
        ref = _reference(feats[-1], feats[:-1], ratio)
        assert got.dtype.kind == "i" and got.shape == (len(feats) - 1,)
        if backend == "sift":  # float32 matmul vs BFMatcher's L2 may flip a ratio exactly at the boundary
            assert np.abs(got - ref).max() <= 1 and np.abs(got - ref).sum() <= 2
        else:
            np.testing.assert_array_equal(got, ref)
        assert got[-1] > 30 and got[-1] > 2 * np.median(got[:5])  # the previous frame is the most similar


def test_variable_sizes_growth_and_edge_cases():
    rng = np.random.default_rng(0)

    def feat(k, d=32):
        return Features(np.zeros((k, 2)), rng.integers(0, 256, (k, d), np.uint8), True, (256, 192), 1.0)

    frames = [feat(k) for k in (5, 1, 0, 40, 300, 2, 17)]  # wider-than-first frames grow K_max
    q = Features(np.zeros((60, 2)), np.concatenate([frames[4].descriptors[:50], frames[3].descriptors[:10]]),
                 True, (256, 192), 1.0)
    bank = DescriptorBank(initial_capacity=1)
    assert bank.similarity(q, 0.8).shape == (0,)
    for k, f in enumerate(frames):
        assert bank.add(f) == k
    got = bank.similarity(q, 0.8)
    np.testing.assert_array_equal(got, _reference(q, frames, 0.8))
    assert got[4] == 50 and got[3] == 10 and got[1] == 0 and got[2] == 0
    assert bank.capacity == 8
    empty = Features(np.zeros((0, 2)), np.zeros((0, 32), np.uint8), True, (256, 192), 1.0)
    np.testing.assert_array_equal(bank.similarity(empty, 0.8), np.zeros(len(frames)))
    with pytest.raises(ValueError):
        bank.add(feat(3, d=61))


def test_hamming_kernels_are_a_leaf_module():
    """The numba kernels import nothing from gapmap (no _bank <-> _matching cycle); both use the same ones."""
    import ast
    import inspect

    from gapmap.features import _bank, _hamming, _matching

    tree = ast.parse(inspect.getsource(_hamming))
    imported = [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    imported += [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    assert not [m for m in imported if m == "" or m.startswith(("gapmap", "."))], imported
    assert _bank.to_words is _hamming.to_words and _matching.hamming_top2 is _hamming.hamming_top2
    src = inspect.getsource(_matching)
    assert "from ._bank" not in src and "import _bank" not in src
