"""Feature front-end on real data (seabed pair, Sparus AUV video) and on synthetic pairs with known motion."""

import importlib.util

import cv2
import numpy as np
import pytest
from conftest import SEABED_PAIR, SPARUS_VIDEO, real_data_fixture

import gapmap
from gapmap import ConfigError, InputError
from gapmap.features import Features, make_extractor, match_descriptors, match_pair, preprocess
from gapmap.geometry import host

HAVE_SURF_LDB = importlib.util.find_spec("gapmap.features._surf_ldb") is not None
BACKENDS = [
    pytest.param("surf_ldb", marks=pytest.mark.skipif(not HAVE_SURF_LDB, reason="gapmap.features._surf_ldb not written yet")),
    "akaze", "orb", "sift",
]
ALL = [b for b in ("surf_ldb", "akaze", "orb", "sift") if b != "surf_ldb" or HAVE_SURF_LDB]


def _cfg(backend):
    cfg = gapmap.load_config()
    cfg["frontend"]["backend"] = backend
    return cfg


def _corners_mapped(p, w, h):
    s, t, tx, ty = p
    c = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], float)
    R = s * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    return c @ R.T + [tx, ty]


@real_data_fixture(SPARUS_VIDEO, scope="module")
def sparus_frames():
    cap = cv2.VideoCapture(str(SPARUS_VIDEO))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    assert len(frames) >= 10
    return frames


@real_data_fixture(*SEABED_PAIR, scope="module")
def seabed_images():
    return [cv2.imread(str(p), cv2.IMREAD_COLOR) for p in SEABED_PAIR]


@pytest.fixture(scope="module")
def real_results(sparus_frames, seabed_images):
    """Per backend: (consecutive sparus PairResults, seabed PairResult)."""
    out = {}
    for b in ALL:
        cfg = _cfg(b)
        ex = make_extractor(cfg)
        F = [ex.extract(f) for f in sparus_frames]
        s1, s2 = (ex.extract(im) for im in seabed_images)
        out[b] = ([match_pair(F[k], F[k + 1], cfg) for k in range(len(F) - 1)], match_pair(s1, s2, cfg), F, s1)
    return out


@real_data_fixture(SEABED_PAIR[0], scope="module")
def texture():
    grey = cv2.imread(str(SEABED_PAIR[0]), cv2.IMREAD_GRAYSCALE)
    return cv2.resize(grey, (960, 540), interpolation=cv2.INTER_AREA)


def _view(tex, G, w=256, h=192):
    """Frame whose pixel x shows texture point G x (G: 3x3 similarity, pixel centres)."""
    return cv2.warpAffine(tex, G[:2], (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)


# ---- extraction -----------------------------------------------------------------------------------

@pytest.mark.parametrize("backend", BACKENDS)
def test_extract_contract_on_real_frame(backend, seabed_images):
    f = make_extractor(_cfg(backend)).extract(seabed_images[0])
    assert isinstance(f, Features) and f.image_size == (1920, 1080)
    assert 100 <= len(f) <= 250 and f.keypoints.dtype == np.float64 and f.keypoints.shape == (len(f), 2)
    assert f.binary == (backend != "sift")
    assert f.descriptors.dtype == (np.uint8 if f.binary else np.float32) and len(f.descriptors) == len(f)
    assert abs(f.scale - 256 / 1920) < 1e-12
    # keypoints in ORIGINAL pixels, spread over the whole frame
    assert f.keypoints.min() >= -0.5 and f.keypoints[:, 0].max() <= 1919.5 and f.keypoints[:, 1].max() <= 1079.5
    assert np.ptp(f.keypoints[:, 0]) > 1000 and np.ptp(f.keypoints[:, 1]) > 500


def test_keypoints_map_back_to_original_pixels(sparus_frames):
    """A pixel-replicated 2x frame downscales (INTER_AREA) to the same processing frame: x_orig = 2 x + 0.5."""
    small = cv2.cvtColor(sparus_frames[0], cv2.COLOR_BGR2GRAY)[:192, :256]
    big = cv2.resize(small, (512, 384), interpolation=cv2.INTER_NEAREST)
    cfg = _cfg("orb")
    g_small, _, _ = preprocess(small, cfg)
    g_big, f, size = preprocess(big, cfg)
    assert np.array_equal(g_small, g_big) and f == (0.5, 0.5) and size == (512, 384)
    ex = make_extractor(cfg)
    a, b = ex.extract(small), ex.extract(big)
    np.testing.assert_allclose(b.keypoints, 2 * a.keypoints + 0.5, atol=1e-4)
    np.testing.assert_array_equal(a.descriptors, b.descriptors)


def test_any_dtype_and_channels(sparus_frames):
    bgr = sparus_frames[3]
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    ex = make_extractor(_cfg("orb"))
    ref = ex.extract(grey)
    variants = [bgr, cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA), grey[:, :, None], grey.astype(np.uint16) * 257,
                bgr.astype(np.uint16) * 257, grey.astype(np.float32) / 255.0, grey.astype(np.float64)]
    for v in variants:
        f = ex.extract(v)
        assert f.image_size == (384, 288)
        assert np.abs(f.keypoints[:50] - ref.keypoints[:50]).max() < 1e-6, v.dtype


def test_bad_input_and_config_raise_clear_errors():
    ex = make_extractor(_cfg("orb"))
    for bad in (np.zeros((0, 0), np.uint8), np.zeros((4, 4, 4, 4), np.uint8), np.zeros((8, 8, 2), np.uint8),
                np.array(["a"]), np.full((16, 16), np.nan)):
        with pytest.raises(InputError):
            ex.extract(bad)
    with pytest.raises(ConfigError):
        make_extractor(_cfg("brief"))
    cfg = _cfg("orb")
    cfg["frontend"]["max_features"] = 0
    with pytest.raises(ConfigError):
        make_extractor(cfg)


def test_flat_frame_gives_no_features_and_a_clean_failure():
    cfg = _cfg("orb")
    f = make_extractor(cfg).extract(np.full((192, 256), 90, np.uint8))
    assert len(f) == 0 and f.descriptors.shape[0] == 0
    r = match_pair(f, f, cfg)
    assert not r.success and "few matches" in r.reason


def test_match_descriptors_ratio_and_norms():
    rng = np.random.default_rng(0)
    b = rng.integers(0, 256, (50, 32), np.uint8)
    a = b[[3, 7, 11]].copy()
    ia, ib = match_descriptors(a, b, 0.8)
    assert ia.tolist() == [0, 1, 2] and ib.tolist() == [3, 7, 11]
    dup = np.concatenate([b, b[[3]]])  # two identical neighbours: the ratio test must reject
    ia, ib = match_descriptors(a, dup, 0.8)
    assert ib.tolist() == [7, 11]
    fb = rng.normal(size=(40, 128)).astype(np.float32)
    ia, ib = match_descriptors(fb[:5] + 0.01, fb, 0.8)
    assert ib.tolist() == [0, 1, 2, 3, 4]
    assert match_descriptors(a, b[:1], 0.8)[0].size == 0


# ---- real data ------------------------------------------------------------------------------------

@pytest.mark.parametrize("backend", BACKENDS)
def test_real_sparus_consecutive_pairs(backend, real_results):
    rs = real_results[backend][0]
    assert all(r.success for r in rs), [r.reason for r in rs if not r.success]
    for r in rs:
        assert r.inliers >= 60 and r.inliers == len(r.points_i) == len(r.points_j)
        assert abs(r.params[0] - 1) < 0.05 and abs(r.params[1]) < 0.1 and np.hypot(*r.params[2:]) < 20
        assert r.overlap >= 0.64 and np.all(np.isfinite(r.cov)) and np.all(np.linalg.eigvalsh(r.cov) > 0)
        s, t, tx, ty = r.params
        R = s * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
        err = np.linalg.norm(r.points_i - (r.points_j @ R.T + [tx, ty]), axis=1)
        assert np.sqrt(np.mean(err**2)) < 2.0 / 0.6667  # inlier RMS under the MSAC threshold (orig px)


@pytest.mark.parametrize("backend", BACKENDS)
def test_real_seabed_pair(backend, real_results):
    r = real_results[backend][1]
    assert r.success, r.reason
    assert r.inliers >= 60 and 1.0 < r.params[0] < 1.05 and abs(r.params[1]) < 0.02
    assert -80 < r.params[2] < -50 and -65 < r.params[3] < -40


def test_backends_agree_on_real_data(real_results):
    """Corners of frame j mapped by each backend's iHj agree within 1.5 processing px of the median."""
    assert len(real_results) >= 3
    for k in range(len(real_results[ALL[0]][0])):
        c = np.stack([_corners_mapped(real_results[b][0][k].params, 384, 288) for b in ALL])
        dev = np.linalg.norm(c - np.median(c, 0), axis=-1).max()
        assert dev < 1.5 / (256 / 384), (k, dev)
    c = np.stack([_corners_mapped(real_results[b][1].params, 1920, 1080) for b in ALL])
    assert np.linalg.norm(c - np.median(c, 0), axis=-1).max() < 1.5 / (256 / 1920)


@pytest.mark.parametrize("backend", BACKENDS)
def test_non_overlapping_pairs_fail_cleanly(backend, real_results, texture):
    cfg = _cfg(backend)
    F, seabed = real_results[backend][2], real_results[backend][3]
    ex = make_extractor(cfg)
    a = ex.extract(_view(texture, host.to_matrix([1, 0, 10, 10])))
    b = ex.extract(_view(texture, host.to_matrix([1, 0, 650, 330])))  # disjoint crops of the same seabed
    for fi, fj in ((a, b), (seabed, F[0]), (F[5], seabed)):
        r = match_pair(fi, fj, cfg)
        assert not r.success and r.reason != "ok"
        assert np.array_equal(r.params, [1, 0, 0, 0]) and np.all(np.isinf(r.cov)) and len(r.points_i) == 0


# ---- synthetic pairs with known motion -------------------------------------------------------------

@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("motion", [(1.0, 0.0, 23.0, -11.0), (1.1, 0.35, 12.0, -30.0), (0.92, -0.6, 60.0, 40.0)])
def test_synthetic_known_motion(backend, motion, texture):
    Gj = host.to_matrix([1, 0, 300, 150])
    Gi = Gj @ np.linalg.inv(host.to_matrix(motion))  # iHj = inv(Gi) Gj = H(motion)
    cfg = _cfg(backend)
    ex = make_extractor(cfg)
    fi, fj = ex.extract(_view(texture, Gi)), ex.extract(_view(texture, Gj))
    r = match_pair(fi, fj, cfg, rng=1)
    assert r.success, r.reason
    err = np.linalg.norm(_corners_mapped(r.params, 256, 192) - _corners_mapped(motion, 256, 192), axis=1)
    assert err.mean() < 1.0 and err.max() < 1.5, err
    # the propagated covariance is not wildly overconfident: corner error within a few sigma
    e = np.array(r.params) - motion
    assert e @ np.linalg.solve(r.cov, e) < 200


def test_match_pair_is_deterministic_and_direction(real_results):
    cfg = _cfg("orb")
    F = real_results["orb"][2]
    a, b = match_pair(F[2], F[3], cfg, rng=5), match_pair(F[2], F[3], cfg, rng=5)
    np.testing.assert_array_equal(a.params, b.params)
    np.testing.assert_array_equal(a.points_i, b.points_i)
    back = match_pair(F[3], F[2], cfg)  # jHi: the inverse motion
    c = _corners_mapped(a.params, 384, 288)
    s, t, tx, ty = back.params
    R = s * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    assert np.linalg.norm(c @ R.T + [tx, ty] - _corners_mapped((1, 0, 0, 0), 384, 288), axis=1).max() < 1.0


def test_implausible_scale_and_low_inliers_fail(real_results):
    F = real_results["orb"][2]
    cfg = _cfg("orb")
    cfg["matching"]["max_scale_change"] = 1.0001  # every real motion has some scale change
    r = match_pair(F[0], F[1], cfg)
    assert not r.success and "scale" in r.reason
    cfg = _cfg("orb")
    cfg["matching"]["min_inliers"] = 10_000
    assert not match_pair(F[0], F[1], cfg).success


@pytest.mark.parametrize("backend", ["orb", "akaze", "sift"])
def test_match_descriptors_equals_bfmatcher_on_real_frames(backend, real_results):
    F = real_results[backend][2]
    bf = cv2.BFMatcher(cv2.NORM_HAMMING if F[0].binary else cv2.NORM_L2)
    for k in (0, 7):
        ia, ib = match_descriptors(F[k], F[k + 2], 0.8)
        knn = bf.knnMatch(F[k].descriptors, F[k + 2].descriptors, k=2)
        ref = [(m.queryIdx, m.trainIdx) for m, n in knn if m.distance < 0.8 * n.distance]
        assert list(zip(ia.tolist(), ib.tolist())) == ref and len(ref) > 50
