"""SURF fast-Hessian + LDB (gapmap/features/_surf_ldb.py, _fast_hessian.py, _ldb.py)."""

import cv2
import numpy as np
import pytest
from conftest import SEABED_PAIR, SPARUS_VIDEO, real_data_fixture

import gapmap
from gapmap.features._fast_hessian import (fast_hessian, haar_responses, hessian_responses, hessian_responses_strided,
                                          integral_image)
from gapmap.features._ldb import (_blur_levels, bit_layout, cell_means, full_bit_count, ldb_describe, patch_channels,
                                 sample_patches)
from gapmap.features._surf_ldb import SurfLdbDetector

FRONTEND = gapmap.default_config()["frontend"]
CLAHE = cv2.createCLAHE(clipLimit=FRONTEND["clahe_clip"], tileGridSize=(FRONTEND["clahe_tiles"],) * 2)


def _processing(gray, size):
    """The extractor's processing frame: INTER_AREA downscale, then CLAHE."""
    return CLAHE.apply(cv2.resize(gray, size, interpolation=cv2.INTER_AREA))


@real_data_fixture(SPARUS_VIDEO, scope="module")
def sparus_frames():
    cap = cv2.VideoCapture(str(SPARUS_VIDEO))
    frames = []
    while len(frames) < 6:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(_processing(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY), (256, 192)))
    cap.release()
    assert len(frames) == 6, "could not read the sparus video"
    return frames


@real_data_fixture(*SEABED_PAIR, scope="module")
def seabed_pair():
    return [_processing(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE), (256, 144)) for p in SEABED_PAIR]


@pytest.fixture(scope="module")
def detector():
    return SurfLdbDetector(FRONTEND)


def _ratio_matches(da, db, ratio=0.8):
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(da, db, k=2)
    return [(m.queryIdx, m.trainIdx) for m, n in (p for p in pairs if len(p) == 2) if m.distance < ratio * n.distance]


def _similarity_fit(ka, kb, matches):
    """RANSAC similarity mapping a's keypoints to b's -> (2x3 matrix, inlier count)."""
    pa = np.float32([ka[i] for i, _ in matches])
    pb = np.float32([kb[j] for _, j in matches])
    m, inl = cv2.estimateAffinePartial2D(pa, pb, method=cv2.RANSAC, ransacReprojThreshold=2.0, maxIters=2000,
                                         confidence=0.999, refineIters=10)
    return m, int(inl.sum()) if inl is not None else 0


def _hamming(a, b):
    return np.unpackbits(a ^ b, axis=-1).sum(-1)


# ---------------------------------------------------------------- LDB


def test_ldb_bits_are_deterministic_with_documented_count(sparus_frames, detector):
    assert full_bit_count((2, 3, 4, 5)) == 18 + 108 + 360 + 900 == 1386
    assert full_bit_count((2, 3, 4)) == 486
    k1, d1 = detector.detect_and_describe(sparus_frames[0])
    k2, d2 = SurfLdbDetector(FRONTEND).detect_and_describe(sparus_frames[0].copy())
    assert d1.dtype == np.uint8 and d1.shape == (len(k1), FRONTEND["ldb_bits"] // 8) == (len(k1), 32)
    np.testing.assert_array_equal(k1, k2)
    np.testing.assert_array_equal(d1, d2)
    # the bits are not degenerate: each is set for a fair share of keypoints
    frac = np.unpackbits(d1, axis=1).mean(0)
    assert 0.2 < frac.mean() < 0.8 and (frac > 0).mean() > 0.9
    # all bits: 1386 -> 174 bytes; another seed picks another subset
    full = SurfLdbDetector({**FRONTEND, "ldb_bits": 0})
    assert full.detect_and_describe(sparus_frames[0])[1].shape == (len(k1), 174)
    a, b = bit_layout((2, 3, 4, 5), 24, 256, 0), bit_layout((2, 3, 4, 5), 24, 256, 1)
    assert len(a[1]) == 256 and not (np.array_equal(a[2], b[2]) and np.array_equal(a[3], b[3]))


def test_cell_means_and_gradients_match_direct_computation():
    rng = np.random.default_rng(1)
    patches = rng.uniform(0, 255, size=(7, 26, 26)).astype(np.float32)
    ch = patch_channels(patches)  # (P, P, K, 3)
    p = patches.astype(np.float64)
    direct_dx = (p[:, 1:-1, 2:] - p[:, 1:-1, :-2]) / 2
    direct_dy = (p[:, 2:, 1:-1] - p[:, :-2, 1:-1]) / 2
    np.testing.assert_allclose(ch[..., 0].transpose(2, 0, 1), p[:, 1:-1, 1:-1])
    np.testing.assert_allclose(ch[..., 1].transpose(2, 0, 1), direct_dx)
    np.testing.assert_allclose(ch[..., 2].transpose(2, 0, 1), direct_dy)
    bounds = bit_layout((2, 3, 4, 5), 24, 256, 0)[0]
    means = cell_means(ch, bounds)  # (K, 3, C)
    assert means.shape == (7, 3, 4 + 9 + 16 + 25)
    for c, (r0, r1, c0, c1) in enumerate(bounds):
        for q, img in enumerate((p[:, 1:-1, 1:-1], direct_dx, direct_dy)):
            np.testing.assert_allclose(means[:, q, c], img[:, r0:r1, c0:c1].mean(axis=(1, 2)), rtol=1e-10, atol=1e-9)
    # the cells of each level tile the patch
    for n, start in ((2, 0), (3, 4), (4, 13), (5, 29)):
        cells = bounds[start: start + n * n]
        assert ((cells[:, 1] - cells[:, 0]) * (cells[:, 3] - cells[:, 2])).sum() == 24 * 24


def test_integral_box_sums_and_hessian_box_filters_match_direct():
    rng = np.random.default_rng(2)
    img = rng.uniform(0, 255, size=(60, 70)).astype(np.float32)
    ii = integral_image(img)
    img64 = img.astype(np.float64)
    for x0, y0, x1, y1 in ((3, 5, 9, 40), (0, 2, 70, 3), (10, 0, 11, 60)):
        np.testing.assert_allclose(ii[y1, x1] - ii[y0, x1] - ii[y1, x0] + ii[y0, x0], img64[y0:y1, x0:x1].sum())
    # the orientation's Haar wavelets (8 shared corners) against direct half-square sums
    xy, sigma = np.array([[30.0, 25.0], [35.4, 31.6], [2.0, 57.0]]), np.array([1.6, 2.4, 3.1])
    dx, dy = haar_responses(ii, xy, sigma)
    offsets = np.array([(i, j) for j in range(-6, 7) for i in range(-6, 7) if i * i + j * j <= 36])
    for k in range(3):
        h = max(int(np.rint(2 * sigma[k])), 1)
        for m in (0, 20, 56, 90, 112):
            px, py = np.rint(xy[k] + offsets[m] * sigma[k]).astype(int)
            part = lambda ya, yb, xa, xb: img64[max(ya, 0):max(yb, 0), max(xa, 0):max(xb, 0)].sum()  # noqa: E731
            np.testing.assert_allclose(dx[k, m], part(py - h, py + h, px, px + h) - part(py - h, py + h, px - h, px),
                                       atol=1e-6)
            np.testing.assert_allclose(dy[k, m], part(py, py + h, px - h, px + h) - part(py - h, py, px - h, px + h),
                                       atol=1e-6)
    for side in (9, 15, 21):
        lobe, half = side // 3, side // 2
        kyy = np.zeros((side, side))
        kyy[:, half - (lobe - 1): half + lobe] = 1.0
        kyy[lobe: 2 * lobe, half - (lobe - 1): half + lobe] = -2.0
        kxy = np.zeros((side, side))
        kxy[half - lobe: half, half - lobe: half] = 1
        kxy[half + 1: half + 1 + lobe, half + 1: half + 1 + lobe] = 1
        kxy[half - lobe: half, half + 1: half + 1 + lobe] = -1
        kxy[half + 1: half + 1 + lobe, half - lobe: half] = -1
        dxx, dyy, dxy = hessian_responses(img, side)
        inner = (slice(half, -half), slice(half, -half))
        for got, kern in ((dyy, kyy), (dxx, kyy.T), (dxy, kxy)):
            want = cv2.filter2D(img.astype(np.float64), -1, kern, borderType=cv2.BORDER_CONSTANT) / side**2
            np.testing.assert_allclose(got[inner], want[inner], rtol=1e-4, atol=1e-3)
        # the coarse octaves' strided integral-image path gives the same responses on its grid
        for step in (1, 2, 4):
            for got, full in zip(hessian_responses_strided(ii, side, step), (dxx, dyy, dxy)):
                sub = full[::step, ::step]
                rows, cols = np.arange(sub.shape[0]) * step, np.arange(sub.shape[1]) * step
                keep = np.ix_((rows >= half) & (rows < 60 - half), (cols >= half) & (cols < 70 - half))
                np.testing.assert_allclose(got[keep], sub[keep], rtol=1e-4, atol=1e-3)


# ---------------------------------------------------------------- fast-Hessian


def test_fast_hessian_finds_blob_centres_at_proportional_scales():
    yy, xx = np.mgrid[0:192, 0:256].astype(np.float64)
    blobs = [(60.3, 55.7, 2.5), (190.6, 60.2, 3.5), (62.1, 134.4, 5.0), (188.8, 128.9, 7.0)]
    img = np.full((192, 256), 90.0)
    for cx, cy, s in blobs:
        img += 130 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s * s))
    det = fast_hessian(img.astype(np.float32), threshold=50.0)
    ratios = []
    for cx, cy, s in blobs:
        dist = np.hypot(det["xy"][:, 0] - cx, det["xy"][:, 1] - cy)
        i = int(np.argmin(dist))
        assert dist[i] < 0.5, (cx, cy, s, det["xy"][i])
        assert det["laplacian"][i] == -1  # bright blob: negative trace
        ratios.append(det["sigma"][i] / s)
    # the box-filter scale (1.2 L / 9) lands at a fixed fraction of the blob's sigma: scale-covariant
    assert 0.6 < min(ratios) and max(ratios) < 0.95 and max(ratios) / min(ratios) < 1.2, ratios
    # the four blobs are the four strongest responses; a flat image gives nothing
    assert np.all(np.min(np.hypot(*(det["xy"][:4, None, :] - np.array(blobs)[None, :, :2]).transpose(2, 0, 1)),
                         axis=1) < 0.5)
    assert len(fast_hessian(np.full((192, 256), 90.0, np.float32), threshold=1.0)["xy"]) == 0


# ---------------------------------------------------------------- rotation


def _rotated_pair(gray, angle_deg):
    """A square crop of ``gray`` and its rotation about the centre -> (crop, rotated, 2x3 map crop -> rotated)."""
    h, w = gray.shape
    s = min(h, w)
    crop = np.ascontiguousarray(gray[(h - s) // 2:(h - s) // 2 + s, (w - s) // 2:(w - s) // 2 + s])
    if angle_deg == 90:
        # np.rot90: out[i, j] = crop[j, s - 1 - i], i.e. (x, y) -> (y, s - 1 - x)
        return crop, np.ascontiguousarray(np.rot90(crop)), np.array([[0.0, 1, 0], [-1, 0, s - 1]])
    m = cv2.getRotationMatrix2D(((s - 1) / 2, (s - 1) / 2), angle_deg, 1.0)
    return crop, cv2.warpAffine(crop, m, (s, s), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT), m


@real_data_fixture(SPARUS_VIDEO, scope="module")
def texture():
    """A full-resolution sparus frame, CLAHE'd (rotating it needs no downscale)."""
    cap = cv2.VideoCapture(str(SPARUS_VIDEO))
    ok, frame = cap.read()
    cap.release()
    assert ok
    return CLAHE.apply(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))


@pytest.mark.parametrize("angle_deg", [90, 37])
def test_ldb_descriptor_follows_rotation(texture, detector, angle_deg):
    crop, rot, m = _rotated_pair(texture, angle_deg)
    out = detector.detect_and_describe_full(crop)
    s = crop.shape[0]
    keep = np.hypot(*(out["keypoints"] - (s - 1) / 2).T) < 0.3 * s   # away from the rotated-in corners
    xy, sig, ang = out["keypoints"][keep], out["sigma"][keep], out["orientation"][keep]
    assert len(xy) >= 30
    alpha = np.arctan2(m[1, 0], m[0, 0])
    xy_r = xy @ m[:, :2].T + m[:, 2]
    kw = dict(levels=detector.levels, n_bits=detector.n_bits, seed=detector.seed,
              patch_sigmas=detector.patch_sigmas, patch_samples=detector.patch_samples)
    d0 = ldb_describe(crop, xy, sig, ang, **kw)
    d1 = ldb_describe(rot, xy_r, sig, ang + alpha, **kw)
    same = _hamming(d0, d1)
    rng = np.random.default_rng(3)
    random = _hamming(d0, d1[rng.permutation(len(d1))])
    assert np.median(same) < 0.15 * np.median(random), (np.median(same), np.median(random))
    # without turning the patch, the rotated descriptor is no better than chance
    unturned = _hamming(d0, ldb_describe(rot, xy_r, sig, ang, **kw))
    assert np.median(unturned) > 2 * np.median(same)


@pytest.mark.parametrize("angle_deg", [90, 37])
def test_detector_orientation_shifts_by_rotation_and_matches(texture, detector, angle_deg):
    crop, rot, m = _rotated_pair(texture, angle_deg)
    a, b = detector.detect_and_describe_full(crop), detector.detect_and_describe_full(rot)
    alpha = np.arctan2(m[1, 0], m[0, 0])
    xy_r = a["keypoints"] @ m[:, :2].T + m[:, 2]
    dist = np.hypot(*(xy_r[:, None, :] - b["keypoints"][None, :, :]).transpose(2, 0, 1))
    j = np.argmin(dist, axis=1)
    ok = (dist[np.arange(len(j)), j] < 1.0) & (np.abs(np.log(b["sigma"][j] / a["sigma"])) < 0.15)
    assert ok.sum() >= 40  # repeatable keypoints under rotation
    err = np.angle(np.exp(1j * (b["orientation"][j[ok]] - a["orientation"][ok] - alpha)))
    assert np.median(np.abs(err)) < np.radians(8) and np.mean(np.abs(err) < np.radians(20)) > 0.7
    # the whole pipeline: ratio matches + similarity recover the rotation
    matches = _ratio_matches(a["descriptors"], b["descriptors"])
    fit, inliers = _similarity_fit(a["keypoints"], b["keypoints"], matches)
    assert inliers >= 40
    assert abs(np.angle(np.exp(1j * (np.arctan2(fit[1, 0], fit[0, 0]) - alpha)))) < np.radians(1)


# ---------------------------------------------------------------- real frames


def test_keypoint_counts_on_real_frames(sparus_frames, seabed_pair, detector):
    for img in sparus_frames + seabed_pair:
        out = detector.detect_and_describe_full(img)
        k = len(out["keypoints"])
        assert 120 <= k <= FRONTEND["max_features"], k
        assert np.all(np.diff(out["response"]) <= 0)  # strongest first
        h, w = img.shape
        assert np.all((out["keypoints"] >= 0) & (out["keypoints"] <= [w - 1, h - 1]))


def test_consecutive_sparus_frames_register(sparus_frames, detector):
    feats = [detector.detect_and_describe(f) for f in sparus_frames]
    for (ka, da), (kb, db) in zip(feats[:-1], feats[1:]):
        matches = _ratio_matches(da, db)
        fit, inliers = _similarity_fit(ka, kb, matches)
        assert inliers >= 60 and inliers >= 0.6 * len(matches), (inliers, len(matches))
        assert abs(np.hypot(fit[0, 0], fit[1, 0]) - 1) < 0.05  # AUV at constant altitude


def test_seabed_pair_registers(seabed_pair, detector):
    (ka, da), (kb, db) = (detector.detect_and_describe(img) for img in seabed_pair)
    matches = _ratio_matches(da, db)
    fit, inliers = _similarity_fit(ka, kb, matches)
    assert inliers >= 60 and inliers >= 0.6 * len(matches), (inliers, len(matches))
    assert abs(np.hypot(fit[0, 0], fit[1, 0]) - 1) < 0.1
    # and a pair that does not overlap (frame vs. a shuffled-block version) finds no consistent motion
    rng = np.random.default_rng(4)
    blocks = seabed_pair[1][:144, :256].reshape(4, 36, 8, 32).transpose(0, 2, 1, 3).reshape(32, 36, 32)
    shuffled = blocks[rng.permutation(32)].reshape(4, 8, 36, 32).transpose(0, 2, 1, 3).reshape(144, 256)
    kc, dc = detector.detect_and_describe(np.ascontiguousarray(shuffled))
    bad = _ratio_matches(da, dc)
    assert len(bad) < 3 or _similarity_fit(ka, kc, bad)[1] < 20


# ---------------------------------------------------------------- edges


def test_empty_results_and_bad_input():
    det = SurfLdbDetector(FRONTEND)
    for img in (np.full((192, 256), 128, np.uint8), np.zeros((20, 20), np.uint8)):
        k, d = det.detect_and_describe(img)
        assert k.shape == (0, 2) and k.dtype == np.float64 and d.shape == (0, 32) and d.dtype == np.uint8
    capped = SurfLdbDetector({**FRONTEND, "max_features": 10})
    rng = np.random.default_rng(5)
    noise = cv2.GaussianBlur(rng.uniform(0, 255, (192, 256)).astype(np.uint8), (0, 0), 2)
    assert len(capped.detect_and_describe(noise)[0]) == 10
    with pytest.raises(gapmap.InputError):
        det.detect_and_describe(np.zeros((10, 10, 3), np.uint8))
    for bad in ({"ldb_bits": 100}, {"ldb_bits": 2000}, {"ldb_levels": [1, 2]}, {"surf_octaves": 0},
                {"surf_hessian_threshold": -1.0}):
        with pytest.raises(gapmap.ConfigError):
            SurfLdbDetector({**FRONTEND, **bad})


# ---------------------------------------------------------------- exact uint8 paths


@pytest.mark.parametrize("size", [(192, 256), (288, 384), (77, 101)])  # float32 / float64 table, odd sizes
def test_uint8_fast_paths_give_the_float_paths_bits(sparus_frames, texture, size):
    """uint8 images take exact integer box-sum paths (separable filters, separable look-ups, a float32 table
    where exact); their float32 copy takes the box-filter / four-corner paths: the keypoints must be the same
    bits, or the match cache (keyed on the config only) would go stale."""
    h, w = size
    img = np.ascontiguousarray(sparus_frames[0][:h, :w]) if h <= 192 else np.ascontiguousarray(texture[:h, :w])
    for octaves in (1, 3, 4):
        for refine in (True, False):
            fast = fast_hessian(img, 15.0, octaves, refine)
            ref = fast_hessian(img.astype(np.float32), 15.0, octaves, refine)
            assert len(fast["xy"]) > 0 or min(size) < 100
            for key in ref:
                np.testing.assert_array_equal(fast[key], ref[key], err_msg=f"{size} {octaves} {refine} {key}")
    for side in (9, 15, 21, 27):
        half = side // 2
        for got, want in zip(hessian_responses(img, side), hessian_responses(img.astype(np.float32), side)):
            np.testing.assert_array_equal(got[half:-half, half:-half], want[half:-half, half:-half])


def test_ldb_is_per_keypoint_whatever_the_order(sparus_frames, detector):
    """ldb_describe works in blur-level order internally: each keypoint's bytes must not depend on which
    other keypoints are described with it, and sample_patches returns the patches in input order."""
    out = detector.detect_and_describe_full(sparus_frames[1])
    xy, sig, ang = out["keypoints"], out["sigma"], out["orientation"]
    kw = dict(levels=detector.levels, n_bits=detector.n_bits, seed=detector.seed,
              patch_sigmas=detector.patch_sigmas, patch_samples=detector.patch_samples)
    assert len(np.unique(_blur_levels(sig, detector.patch_sigmas, detector.patch_samples))) >= 2  # several runs
    perm = np.random.default_rng(6).permutation(len(xy))
    np.testing.assert_array_equal(ldb_describe(sparus_frames[1], xy[perm], sig[perm], ang[perm], **kw),
                                  out["descriptors"][perm])
    for i in (0, len(xy) // 2, len(xy) - 1):
        np.testing.assert_array_equal(ldb_describe(sparus_frames[1], xy[i:i + 1], sig[i:i + 1], ang[i:i + 1], **kw),
                                      out["descriptors"][i:i + 1])
    patches = sample_patches(sparus_frames[1], xy[perm], sig[perm], ang[perm], detector.patch_sigmas,
                             detector.patch_samples, margin=1)
    for i in (0, 5, len(xy) - 1):
        one = sample_patches(sparus_frames[1], xy[perm][i:i + 1], sig[perm][i:i + 1], ang[perm][i:i + 1],
                             detector.patch_sigmas, detector.patch_samples, margin=1)
        np.testing.assert_array_equal(patches[i], one[0])


# ---------------------------------------------------------------- numba kernels against direct references


def _ldb_direct(patch, bounds, chan, a, b):
    """One keypoint's LDB bits ``(n_bits,)`` bool from its ``(P + 2, P + 2)`` patch, in plain numpy with the
    kernel's summation order (running sums down the columns, then along the rows), and which of them are firm:
    not a tie of the two cell means to round-off (1e-9 grey levels: each mean sums <= 576 values < 256)."""
    p = patch.astype(np.float64)
    planes = (p[1:-1, 1:-1], p[1:-1, 2:] - p[1:-1, :-2], p[2:, 1:-1] - p[:-2, 1:-1])   # gradients x 2
    means = np.empty((3, len(bounds)))
    for q, x in enumerate(planes):
        ii = np.zeros((x.shape[0] + 1, x.shape[1] + 1))
        ii[1:, 1:] = np.cumsum(np.cumsum(x, axis=0), axis=1)
        for c, (r0, r1, c0, c1) in enumerate(bounds):
            means[q, c] = (ii[r1, c1] - ii[r0, c1] - ii[r1, c0] + ii[r0, c0]) / ((r1 - r0) * (c1 - c0))
    return means[chan, a] > means[chan, b], np.abs(means[chan, a] - means[chan, b]) > 1e-9


def test_ldb_kernel_matches_direct_per_keypoint_reference(sparus_frames, detector):
    """The kernel's bits are the direct reference's, but for the comparisons that tie to round-off (equal cells
    of flat patches are exact ties: both say 0)."""
    out = detector.detect_and_describe_full(sparus_frames[2])
    xy, sig, ang = out["keypoints"], out["sigma"], out["orientation"]
    patches = sample_patches(sparus_frames[2], xy, sig, ang, detector.patch_sigmas, detector.patch_samples, margin=1)
    for n_bits in (detector.n_bits, 0):
        bounds, chan, a, b = bit_layout(detector.levels, detector.patch_samples, n_bits, detector.seed)
        desc = out["descriptors"] if n_bits else SurfLdbDetector({**FRONTEND, "ldb_bits": 0}).detect_and_describe_full(
            sparus_frames[2])["descriptors"]
        for i in (0, 1, len(xy) // 3, len(xy) // 2, len(xy) - 1):
            want, firm = _ldb_direct(patches[i], bounds, chan, a, b)
            got = np.unpackbits(desc[i])[: len(want)].astype(bool)
            assert firm.mean() > 0.9, (n_bits, i, firm.mean())
            np.testing.assert_array_equal(got[firm], want[firm], err_msg=f"{n_bits} {i}")


def _orientation_direct(ii, xy, sigma):
    """SURF orientation with numpy (Haar responses, np.arctan2 bins, running-sum sectors): the kernel's order.
    Returns the angles and which keypoints are firm: no sample within 1e-12 bins (~70 ulp) of a bin edge (numpy's
    arctan2 is another implementation than the kernel's libm one on some CPUs, e.g. SVML under AVX-512: an ulp there
    moves a sample across an edge) but for a zero dx or dy (atan2's exact special values, in any libm). With the
    same bins, the sums are the same additions in the same order."""
    from gapmap.features import _orientation as ori
    dx, dy = haar_responses(ii, xy, sigma)
    dx, dy = dx * ori._ORI_WEIGHTS, dy * ori._ORI_WEIGHTS
    ang = np.arctan2(dy, dx)
    ang += (ang < 0) * (2 * np.pi)
    v = ang * ori._BIN_SCALE
    bins = np.minimum(v.astype(np.int64), ori.ORI_STEPS - 1)
    firm = ~((np.abs(v - np.rint(v)) <= 1e-12) & (dx != 0) & (dy != 0)).any(axis=1)
    out = np.empty(len(xy))
    w = ori._ORI_WIDTH
    for k in range(len(xy)):
        hist = np.zeros((2, ori.ORI_STEPS + w))
        for j in range(len(bins[k])):
            hist[0, 1 + bins[k, j]] += dx[k, j]
            hist[1, 1 + bins[k, j]] += dy[k, j]
        hist[:, ori.ORI_STEPS + 1:] = hist[:, 1:w]
        run = np.cumsum(hist, axis=1)
        sx, sy = run[:, w: w + ori.ORI_STEPS] - run[:, :ori.ORI_STEPS]
        best = np.argmax(sx * sx + sy * sy)
        out[k] = np.arctan2(sy[best], sx[best])
    return out, firm


def test_orientation_kernel_matches_direct_reference(sparus_frames, detector):
    """The kernel's orientations are the direct reference's at every firm keypoint, to 1e-12 rad (room for another
    arctan2); the detector's are the kernel's, bit for bit (one implementation, one machine)."""
    from gapmap.features._orientation import surf_orientation
    img = sparus_frames[3]
    out = detector.detect_and_describe_full(img)
    ii = integral_image(img)
    idx = np.arange(0, len(out["keypoints"]), 3)
    xy, sig = out["keypoints"][idx], out["sigma"][idx]
    got = surf_orientation(ii, xy, sig)
    want, firm = _orientation_direct(ii, xy, sig)
    assert firm.mean() > 0.8, firm.mean()  # samples at exactly 45 degrees (dx = dy) sit on an edge
    np.testing.assert_allclose(np.angle(np.exp(1j * (got - want)))[firm], 0.0, atol=1e-12)
    np.testing.assert_array_equal(out["orientation"][idx], got)


def test_maxima_kernel_matches_brute_force():
    from gapmap.features._fast_hessian import _maxima
    rng = np.random.default_rng(8)
    dets = cv2.GaussianBlur(rng.normal(size=(4 * 40, 50)).astype(np.float32), (0, 0), 1.0).reshape(4, 40, 50)
    dets[1, 20, 20:23] = dets[2, 20:23, 30] = 5.0   # plateaus: ties are maxima (>=)
    box, thr = (3, 37, 2, 47), 0.05
    want = []
    for li in (1, 2):
        for r in range(box[0], box[1]):
            for c in range(box[2], box[3]):
                v = dets[li, r, c]
                if v > np.float32(thr) and v >= dets[li - 1:li + 2, r - 1:r + 2, c - 1:c + 2].max():
                    want.append((li, r, c))
    got = np.stack(_maxima(dets, box, thr), 1)
    assert len(want) > 10
    np.testing.assert_array_equal(got, np.array(want).reshape(-1, 3))
