"""The kornia_sift front-end (kornia scale-space SIFT on torch, CPU here): pixel convention, known motions, real
pair, device choice, feature cap. Real data is read from ../shared/data, never copied in."""

import cv2
import numpy as np
import pytest
from conftest import SEABED_PAIR, real_data_fixture

import gapmap
from gapmap import ConfigError
from gapmap.features import BACKENDS, make_extractor, match_pair, preprocess
from gapmap.geometry import host

pytest.importorskip("torch")
pytest.importorskip("kornia")
from gapmap.features._kornia import KorniaSiftDetector  # noqa: E402


def _cfg(*sets):
    return gapmap.load_config(sets=["frontend.backend=kornia_sift", *sets])


def _corners_mapped(p, w, h):
    s, t, tx, ty = p
    c = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], float)
    return c @ (s * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])).T + [tx, ty]


@pytest.fixture(scope="module")
def cfg():
    return _cfg()


@pytest.fixture(scope="module")
def extractor(cfg):
    return make_extractor(cfg)


@real_data_fixture(SEABED_PAIR[0], scope="module")
def scene1():
    return cv2.imread(str(SEABED_PAIR[0]), cv2.IMREAD_GRAYSCALE)


@pytest.fixture(scope="module")
def texture(scene1):
    return cv2.resize(scene1, (960, 540), interpolation=cv2.INTER_AREA)


def test_registered_as_a_float_backend(extractor):
    assert "kornia_sift" in BACKENDS
    assert extractor.backend_name == "kornia_sift" and extractor.binary is False
    assert extractor._backend.device.type in ("cpu", "cuda")


def test_blob_centre_uses_pixel_centre_convention(cfg):
    """A Gaussian blob centred at sub-pixel (x0, y0), (0, 0) = centre of the top-left pixel, is found there."""
    det = KorniaSiftDetector(cfg["frontend"])
    yy, xx = np.mgrid[0:192, 0:256].astype(float)
    for x0, y0 in ((100.0, 80.0), (100.3, 80.7), (57.5, 120.25)):
        img = np.clip(60 + 150 * np.exp(-((xx - x0) ** 2 + (yy - y0) ** 2) / (2 * 4.0**2)) + 0.5, 0, 255)
        pts, desc = det.detect_and_describe(img.astype(np.uint8))
        assert pts.dtype == np.float64 and desc.dtype == np.float32 and desc.shape == (len(pts), 128)
        assert np.hypot(*(pts[0] - (x0, y0))) < 0.1, (x0, y0, pts[0])


def test_integer_shift_moves_keypoints_by_the_shift(cfg, texture):
    """Crops 16 x 8 px apart (a multiple of every pyramid stride): interior keypoints move by exactly that."""
    det = KorniaSiftDetector(cfg["frontend"])
    a, _ = det.detect_and_describe(np.ascontiguousarray(texture[100:292, 300:556]))
    b, _ = det.detect_and_describe(np.ascontiguousarray(texture[108:300, 316:572]))
    a = a[(a[:, 0] > 40) & (a[:, 0] < 200) & (a[:, 1] > 40) & (a[:, 1] < 140)]  # clear of both crops' borders
    d = np.linalg.norm(a[:, None] - (b + [16, 8])[None], axis=-1).min(1)
    assert len(a) > 50 and np.mean(d < 0.01) > 0.8, np.quantile(d, [0.5, 0.8])


def test_keypoints_map_back_to_original_pixels(extractor, texture):
    """A pixel-replicated 2x frame downscales (INTER_AREA) to the same processing frame: x_orig = 2 x + 0.5."""
    small = np.ascontiguousarray(texture[200:392, 300:556])
    big = cv2.resize(small, (512, 384), interpolation=cv2.INTER_NEAREST)
    assert np.array_equal(preprocess(small, extractor.cfg)[0], preprocess(big, extractor.cfg)[0])
    a, b = extractor.extract(small), extractor.extract(big)
    assert len(a) == 250 and b.image_size == (512, 384)
    np.testing.assert_allclose(b.keypoints, 2 * a.keypoints + 0.5, atol=1e-4)
    np.testing.assert_array_equal(a.descriptors, b.descriptors)


@pytest.mark.parametrize("motion", [(1.0, 0.0, 23.0, -11.0), (1.1, 0.35, 12.0, -30.0), (0.92, -0.6, 60.0, 40.0)])
def test_known_similarity_of_the_real_seabed(cfg, extractor, texture, motion):
    """512x384 views (processing scale 0.5) of the real seabed related by a known iHj in ORIGINAL pixels."""
    Gj = host.to_matrix([1, 0, 200, 80])
    Gi = Gj @ np.linalg.inv(host.to_matrix(motion))  # iHj = inv(Gi) Gj = H(motion)
    view = lambda G: cv2.warpAffine(texture, G[:2], (512, 384), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    fi, fj = extractor.extract(view(Gi)), extractor.extract(view(Gj))
    assert fi.scale == 0.5 and fj.image_size == (512, 384)
    r = match_pair(fi, fj, cfg, rng=1)
    assert r.success, r.reason
    assert r.inliers >= 60
    err = np.linalg.norm(_corners_mapped(r.params, 512, 384) - _corners_mapped(motion, 512, 384), axis=1)
    assert err.mean() < 0.5 and err.max() < 1.0, err  # original px (measured mean 0.06-0.08, max 0.11)


@pytest.mark.real_data(SEABED_PAIR[1])
def test_real_seabed_pair_matches(cfg, extractor, scene1):
    s1, s2 = (extractor.extract(cv2.imread(str(p), cv2.IMREAD_COLOR)) for p in SEABED_PAIR)
    assert s1.image_size == (1920, 1080) and 100 <= len(s1) <= 250
    r = match_pair(s1, s2, cfg)
    assert r.success, r.reason
    # the same motion the OpenCV backends find (tests/test_features.py::test_real_seabed_pair)
    assert r.inliers >= 60 and 1.0 < r.params[0] < 1.05 and abs(r.params[1]) < 0.02
    assert -80 < r.params[2] < -50 and -65 < r.params[3] < -40


def test_device_choice():
    import torch

    assert KorniaSiftDetector(_cfg("frontend.kornia_device=cpu")["frontend"]).device.type == "cpu"
    with pytest.raises(ConfigError, match="kornia_device"):
        make_extractor(_cfg("frontend.kornia_device=tpu"))
    with pytest.raises(ConfigError, match="kornia_threads"):
        make_extractor(_cfg("frontend.kornia_threads=-1"))
    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present: kornia_device = 'cuda' is valid here")
    with pytest.raises(ConfigError, match="no CUDA device") as e:
        make_extractor(_cfg("frontend.kornia_device=cuda"))
    assert "\n" not in str(e.value)


def test_max_features_strongest_first_and_deterministic(extractor, texture):
    frame = np.ascontiguousarray(texture[150:342, 400:656])
    full = extractor.extract(frame)
    few = make_extractor(_cfg("frontend.max_features=40")).extract(frame)
    assert len(full) == 250 and len(few) == 40
    np.testing.assert_array_equal(few.keypoints, full.keypoints[:40])  # the 40 strongest of the 250
    again = extractor.extract(frame)
    np.testing.assert_array_equal(again.keypoints, full.keypoints)
    np.testing.assert_array_equal(again.descriptors, full.descriptors)


@pytest.mark.parametrize("shape", [(192, 256), (20, 20)])
def test_flat_or_tiny_frame_gives_no_features(cfg, extractor, shape):
    f = extractor.extract(np.full(shape, 90, np.uint8))
    assert len(f) == 0 and f.keypoints.shape == (0, 2) and f.descriptors.shape == (0, 128)
    assert f.descriptors.dtype == np.float32
    r = match_pair(f, f, cfg)
    assert not r.success and "few matches" in r.reason
