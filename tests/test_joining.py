"""Joining a map across its gaps at low side overlap (issue 11): illumination flattening, mutual matching, the
loop path's second chance, side-overlap surveys and the pieces of the online map against the truth graph."""

import copy
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import gapmap
from gapmap._cache import CachedFrontEnd
from gapmap._errors import ConfigError
from gapmap.estimator import LinkGraph, components_of as components
from gapmap.features import match_descriptors
from gapmap.features._extract import flatten_illumination
from gapmap.features._types import Features
from gapmap.geometry import host
from gapmap.io import read_trajectory
from gapmap.simulate import simulate_survey

from conftest import SEABED_PAIR, real_data_fixture


def _cfg(**sets):
    cfg = gapmap.load_config()
    for key, v in sets.items():
        sec, k = key.split("__")
        cfg[sec][k] = v
    return cfg


@real_data_fixture(SEABED_PAIR[0], scope="module")
def seabed():
    """The real seabed photograph scene1 in grey (its users are skipped without the data)."""
    return cv2.imread(str(SEABED_PAIR[0]), cv2.IMREAD_GRAYSCALE)


def _seabed_grey(seabed, size=(640, 360)):
    return cv2.resize(seabed, size, interpolation=cv2.INTER_AREA)


# --------------------------------------------------------------------------------- illumination flattening
def test_flattening_removes_a_smooth_gain_and_keeps_the_texture(seabed):
    tex = _seabed_grey(seabed, (256, 192)).astype(np.float64)
    yy, xx = np.mgrid[0:192, 0:256]
    r2 = ((xx - 127.5) / 128) ** 2 + ((yy - 95.5) / 96) ** 2
    gain = 1.0 - 0.45 * r2 / r2.max()            # the simulator's vignetting shape, 45 % at the corners
    ramp = 0.6 + 0.4 * xx / 255.0                # and a light from one side
    lit = np.clip(tex * gain * ramp, 0, 255).astype(np.uint8)
    a = flatten_illumination(tex.astype(np.uint8), 8.0).astype(np.float64)
    b = flatten_illumination(lit, 8.0).astype(np.float64)
    # the same picture whatever the light: local contrast left, the gain gone
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.95
    assert np.corrcoef(lit.ravel().astype(float), tex.ravel())[0, 1] < np.corrcoef(a.ravel(), b.ravel())[0, 1]
    left, right = b[:, :64].mean(), b[:, -64:].mean()
    assert abs(left - right) < 0.1 * 128 < abs(lit[:, :64].mean() - lit[:, -64:].mean())
    assert a.std() > 10  # the texture is still there
    assert flatten_illumination(lit, 8.0).dtype == np.uint8


def test_flattening_is_on_by_default_and_can_be_switched_off():
    from gapmap.features import preprocess

    img = (np.random.default_rng(0).random((192, 256)) * 200).astype(np.uint8)
    on, _, _ = preprocess(img, _cfg())
    off, _, _ = preprocess(img, _cfg(frontend__illumination_sigma_proc_px=0.0))
    assert on.shape == off.shape == (192, 256) and not np.array_equal(on, off)


# ------------------------------------------------------------------------------------ mutual matching
@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.booleans(), st.floats(0.5, 1.0))
def test_mutual_matches_are_the_ratio_matches_that_are_mutual_nearest_neighbours(seed, binary, ratio):
    rng = np.random.default_rng(seed)
    if binary:
        da, db = (rng.integers(0, 256, (n, 32), dtype=np.uint8) for n in (40, 50))
        dist = np.unpackbits(da[:, None] ^ db[None], axis=2).sum(2).astype(float)
    else:
        da, db = (rng.normal(size=(n, 16)).astype(np.float32) for n in (40, 50))
        dist = np.linalg.norm(da[:, None].astype(float) - db[None].astype(float), axis=2)
    ia, ib = match_descriptors(da, db, ratio)
    ma, mb = match_descriptors(da, db, ratio, mutual=True)
    assert set(zip(ma.tolist(), mb.tolist())) <= set(zip(ia.tolist(), ib.tolist()))
    nn_of_b = np.argmin(dist, axis=0)
    ties = (dist == dist.min(axis=0, keepdims=True)).sum(axis=0) > 1
    for a, b in zip(ia.tolist(), ib.tolist()):
        if ties[b]:
            continue  # nearest neighbour not unique: either answer is right
        assert ((a, b) in set(zip(ma.tolist(), mb.tolist()))) == (nn_of_b[b] == a)


# ---------------------------------------------------------------------------------------------- graph
def test_link_graph_connected_through_real_links_only():
    g = LinkGraph()
    g.add_link(0, 1)
    g.add_link(1, 2, virtual=True)
    g.add_link(2, 3)
    assert g.connected(0, 1) and g.connected(3, 2) and g.connected(7, 7)
    assert not g.connected(1, 2) and not g.connected(0, 3) and not g.connected(0, 9)
    g.add_link(3, 0)
    assert g.connected(1, 2)


# -------------------------------------------------------------------------------------------- loop path
def _views(seabed, overlap: float, vignetting: float = 0.45):
    """Two 256x192 views of the real seabed, side by side with ``overlap`` of the width shared, each with the
    simulator's vignetting; returns (image_i, image_j, true iHj params)."""
    tex = _seabed_grey(seabed, (960, 540))
    w, h = 256, 192
    dx = int(round((1 - overlap) * w))
    x0, y0 = 200, 150
    yy, xx = np.mgrid[0:h, 0:w]
    r2 = ((xx - 127.5) / 128) ** 2 + ((yy - 95.5) / 96) ** 2
    gain = 1.0 - vignetting * r2 / r2.max()
    a = (tex[y0 : y0 + h, x0 : x0 + w] * gain).astype(np.uint8)
    b = (tex[y0 + 6 : y0 + 6 + h, x0 + dx : x0 + dx + w] * gain).astype(np.uint8)
    return a, b, np.array([1.0, 0.0, float(dx), 6.0])


@pytest.mark.parametrize("overlap", [0.25, 0.35])
def test_loop_path_recovers_a_low_overlap_pair_of_real_seabed(seabed, overlap):
    a, b, true = _views(seabed, overlap)
    fe = CachedFrontEnd(_cfg())
    fa, fb = fe.features("a", a), fe.features("b", b)
    r = fe.match_strong(fa, fb)
    assert r.success, r.reason
    assert r.inliers >= 15
    assert np.allclose(r.params[2:], true[2:], atol=1.0) and abs(r.params[1]) < 0.01 and abs(r.params[0] - 1) < 0.01


def test_loop_path_features_are_computed_lazily_and_deterministically(seabed):
    a, b, _ = _views(seabed, 0.3)
    cfg = _cfg(loop__cache_frames=1)
    fe = CachedFrontEnd(cfg)
    fa, fb = fe.features("a", a), fe.features("b", b)
    assert fa.grey is not None and fa.grey.shape == (192, 256) and not fe._strong
    first = fe.strong_features(fa)
    fe.strong_features(fb)  # evicts a (capacity 1)
    again = fe.strong_features(fa)
    assert again is not first and np.array_equal(again.keypoints, first.keypoints)
    assert np.array_equal(again.descriptors, first.descriptors) and not again.binary
    off = CachedFrontEnd(_cfg(loop__second_chance=False))
    assert off.features("a", a).grey is None
    with pytest.raises(ValueError):
        off.match_strong(off.features("a", a), off.features("b", b))


def test_loop_path_rejects_frames_that_do_not_overlap(seabed):
    tex = _seabed_grey(seabed, (960, 540))
    fe = CachedFrontEnd(_cfg())
    fa = fe.features("a", tex[0:192, 0:256].copy())
    fb = fe.features("b", tex[300:492, 600:856].copy())
    assert not fe.match_strong(fa, fb).success


# ---------------------------------------------------------------------------------------------- surveys
def test_side_overlap_option_sets_the_track_spacing(tmp_path):
    metas = {}
    for so in (0.3, 0.5):
        metas[so] = simulate_survey(tmp_path / f"s{so}", "sidelap", seed=0, n_frames=70, image_size=(128, 96),
                                    side_overlap=so, degrade=False)
        assert metas[so]["side_overlap"] == pytest.approx(so)
    # more side overlap: more overlapping pairs in the same number of frames
    assert metas[0.5]["overlapping_pairs"] > metas[0.3]["overlapping_pairs"]
    for bad in (float("nan"), 1.2, 0.0):
        with pytest.raises(ConfigError, match="side overlap"):
            simulate_survey(tmp_path / "bad", "sidelap", seed=0, n_frames=20, side_overlap=bad)
    assert not (tmp_path / "bad").exists()


def test_side_overlap_cli_refuses_nonsense(tmp_path):
    p = subprocess.run([sys.executable, "-m", "gapmap", "simulate", str(tmp_path / "x"), "--preset", "sidelap",
                        "--side-overlap", "nan"], capture_output=True, text=True)
    assert p.returncode == 2 and p.stderr.startswith("gapmap:") and "Traceback" not in p.stderr
    assert "side overlap" in p.stderr


@real_data_fixture(SEABED_PAIR[1], scope="module")
def scene_survey(tmp_path_factory):
    """`sidelap_scene` on the real seabed photograph scene2: 100 frames, 256x192, 3 jumps that only side pairs
    overlapping 20-35 % can bridge, 3 ruined frames, every degradation on."""
    d = tmp_path_factory.mktemp("sidelap_scene")
    meta = simulate_survey(d, "sidelap_scene", seed=2, source=SEABED_PAIR[1], image_size=(256, 192))
    names, truth, _ = read_trajectory(d / "groundtruth.csv")
    images = [cv2.imread(str(d / "images" / n)) for n in names]
    return d, meta, names, truth, images


def _truth_pieces(survey_dir, truth, w, h, min_overlap, drop):
    tp = np.genfromtxt(survey_dir / "true_pairs.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    area = truth[:, 0] ** 2 * (w - 1) * (h - 1)
    keep = [k for k in range(len(truth)) if k not in drop]
    index = {k: m for m, k in enumerate(keep)}
    pairs = [(index[int(a)], index[int(b)]) for a, b, x in zip(tp["i"], tp["j"], tp["intersection_px"])
             if int(a) in index and int(b) in index and x >= min_overlap * min(area[int(a)], area[int(b)])]
    return int(components(len(keep), np.array(pairs, np.int64).reshape(-1, 2)).max() + 1)


def _map(cfg, names, images):
    m = gapmap.OnlineMapper(cfg)
    for n, im in zip(names, images):
        m.add_frame(im, n)
    m.finish()
    return m


@pytest.mark.slow
def test_online_map_is_joined_as_far_as_the_truth_graph_allows(scene_survey):
    d, meta, names, truth, images = scene_survey
    ruined = set(meta["blurred_frames"]) | set(meta["low_texture_frames"])
    assert meta["jumps"] == 3 and meta["side_overlap"] == pytest.approx(0.3)
    truth_pieces = _truth_pieces(d, truth, 256, 192, 0.25, ruined)
    assert truth_pieces == 1
    m = _map(_cfg(), names, images)
    comps = m.components()
    kept = [k for k in range(len(names)) if k not in ruined]
    assert len(set(comps[kept].tolist())) <= truth_pieces
    rep = m.report()
    # only the ruined frames stand apart, and the report says so
    assert {p["frames"][0] for p in rep["unattached"]} <= ruined
    assert all(p["why"].startswith("isolated") for p in rep["unattached"])
    # the joined map is right: every frame of frame 0's piece within a few pixels of the truth
    est = m.trajectory()
    w, h = 256, 192
    c = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], float)

    err = [np.abs(host.transform_points(est[k], c) - host.transform_points(truth[k], c)).max()
           for k in kept if comps[k] == 0]
    assert np.max(err) < 25.0 and np.median(err) < 8.0
    # and every real link agrees with the truth (no false link): corners within 3 px on frame i
    for i, j, z, _ in m._links:
        true_ij = host.relative(truth[i], truth[j])
        assert np.abs(host.transform_points(true_ij, c) - host.transform_points(z, c)).max() < 3.0, (i, j)


@pytest.mark.slow
def test_the_previous_front_end_leaves_the_same_survey_in_pieces(scene_survey):
    """What the first round shipped (no flattening, no loop path, similarity threshold 8) on the same survey:
    the test above is one that the old method fails."""
    d, meta, names, truth, images = scene_survey
    old = _cfg(frontend__illumination_sigma_proc_px=0.0, loop__second_chance=False, search__similarity_min_matches=8)
    m = _map(old, names, images)
    ruined = set(meta["blurred_frames"]) | set(meta["low_texture_frames"])
    kept = [k for k in range(len(names)) if k not in ruined]
    assert len(set(m.components()[kept].tolist())) >= 5
    assert any(p["why"] != "isolated frame: nothing matched it" for p in m.report()["unattached"])


def _pieces_of(rows, n):
    """The pieces (components of the real links) of ``n`` frames after the mapper's pair records ``rows``."""
    real = [(r.i, r.j) for r in rows if r.status == "matched" and r.kind != "virtual"]
    return components(n, np.array(real, np.int64).reshape(-1, 2))


def _spied_map(cfg, names, images):
    """`_map` with every loop-path second chance and prior-guided match of the front-end recorded:
    ``(mapper, strong, prior, rows_before)`` with ``strong`` ``[(c, k)]``, ``prior`` ``[(c, k, records so far)]``
    (main thread: the mapper's state at the call) and ``rows_before[k]`` the mapper's records before frame k came."""
    index = {n: k for k, n in enumerate(names)}
    strong, prior, rows_before = [], [], []
    m = gapmap.OnlineMapper(cfg)
    match_strong, match_prior = CachedFrontEnd.match_strong, CachedFrontEnd.match_prior

    def spy_strong(self, a, b):  # the worker's thread: names only
        strong.append((index[a.name], index[b.name]))
        return match_strong(self, a, b)

    def spy_prior(self, a, b, *args):
        prior.append((index[a.name], index[b.name], len(m.pairs)))
        return match_prior(self, a, b, *args)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(CachedFrontEnd, "match_strong", spy_strong)
        mp.setattr(CachedFrontEnd, "match_prior", spy_prior)
        for n, im in zip(names, images):
            rows_before.append(len(m.pairs))
            m.add_frame(im, n)
        m.finish()
    return m, strong, prior, rows_before


@pytest.fixture(scope="module")
def tiny_spied(tiny_survey):
    """`_spied_map` of the tiny survey with the default settings (second chances deferred)."""
    names, _, _ = read_trajectory(tiny_survey / "groundtruth.csv")
    images = [cv2.imread(str(tiny_survey / "images" / n)) for n in names]
    return (names, images, *_spied_map(_cfg(), names, images))


def test_second_chances_only_go_to_pairs_between_pieces(tiny_spied):
    """On a survey whose gaps the fast path closes, every second chance was for a pair of different pieces at
    the time: none within a piece; with the loop path off there are none at all."""
    names, images, m, strong, _, rows_before = tiny_spied
    on = m.report()
    assert len(strong) == on["second_chance_attempts"] >= 1  # measured: 2, (0, 22) and (21, 32), both joined
    for c, k in strong:
        # the pieces when frame k asked (the ask may be deferred, so a lower bound of its links: every record
        # before frame k, and frame k's consecutive match, which its search comes after)
        before = list(m.pairs[:rows_before[k]])
        before += [r for r in m.pairs[rows_before[k]:] if (r.i, r.j, r.kind) == (k - 1, k, "consecutive")]
        pieces = _pieces_of(before, k + 1)
        assert c < k and pieces[c] != pieces[k], f"a second chance within a piece: ({c}, {k})"
    off = _map(_cfg(loop__second_chance=False), names, images).report()
    assert off["second_chance_attempts"] == 0
    assert on["second_chance_attempts"] <= 3 * on["frames"]
    assert on["second_chance_matched"] <= on["second_chance_attempts"]
    assert on["components"] <= off["components"]


# ------------------------------------------------------------------------------------------ guided matching
def _random_features(rng, pts, binary=True):
    n = len(pts)
    d = rng.integers(0, 256, (n, 32), dtype=np.uint8) if binary else rng.normal(size=(n, 64)).astype(np.float32)
    return Features(np.asarray(pts, np.float64), d, binary, (256, 192), 1.0)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(-0.5, 0.5), st.floats(0.8, 1.25))
def test_guided_matches_find_the_correspondences_a_hypothesis_predicts(seed, theta, s):
    from gapmap.features._guided import guided_matches

    rng = np.random.default_rng(seed)
    params = np.array([s, theta, rng.uniform(-40, 40), rng.uniform(-30, 30)])
    pj = rng.uniform([0, 0], [256, 192], (120, 2))
    fj = _random_features(rng, pj)
    # frame i: the 60 first keypoints of j where the hypothesis puts them (+ 0.3 px noise), same descriptors with
    # 2 flipped bits, plus 100 clutter keypoints with random descriptors
    true_i = host.transform_points(params, pj[:60]) + rng.normal(0, 0.3, (60, 2))
    desc = fj.descriptors[:60].copy()
    desc[:, 0] ^= 0b00010001
    clutter = rng.uniform([0, 0], [256, 192], (100, 2))
    fi = Features(np.vstack([true_i, clutter]),
                  np.vstack([desc, rng.integers(0, 256, (100, 32), dtype=np.uint8)]), True, (256, 192), 1.0)
    ii, jj = guided_matches(fi, fj, params, radius=2.0, max_distance=10)
    found = set(zip(ii.tolist(), jj.tolist()))
    assert len(found) >= 55 and all(a == b for a, b in found)  # the planted ones, nothing else
    assert len(set(ii.tolist())) == len(ii)  # one-to-one
    # a wrong hypothesis finds (next to) nothing
    wrong = params + np.array([0.0, 0.0, 37.0, -23.0])
    assert len(guided_matches(fi, fj, wrong, radius=2.0, max_distance=10)[0]) <= 2


def test_guided_matching_raises_the_inliers_of_a_low_overlap_pair(seabed):
    a, b, true = _views(seabed, 0.25)
    base = _cfg(loop__guided_radius_proc_px=0.0)
    fe0, fe1 = CachedFrontEnd(base), CachedFrontEnd(_cfg())
    r0 = fe0.match_strong(fe0.features("a", a), fe0.features("b", b))
    r1 = fe1.match_strong(fe1.features("a", a), fe1.features("b", b))
    assert r1.success and np.allclose(r1.params[2:], true[2:], atol=1.0)
    assert r1.inliers >= (r0.inliers if r0.success else 0)


def test_guided_distance_factor_admits_the_partners_the_consensus_descriptors_are_closer_than():
    from gapmap.features._pair import _guided

    rng = np.random.default_rng(5)
    params = np.array([1.02, 2.9, 300.0, 150.0])      # a side pair: frame j turned by ~pi
    pj = rng.uniform([0, 0], [256, 192], (90, 2))
    fj = _random_features(rng, pj)
    # frame i: 60 partners of j's first keypoints where the motion puts them; the first 20 (the MSAC seed) with 2
    # flipped bits, the other 40 with 3 (further than any seed: what the nearest-descriptor test lost); clutter
    true_i = host.transform_points(params, pj[:60]) + rng.normal(0, 0.3, (60, 2))
    desc = fj.descriptors[:60].copy()
    desc[:, 0] ^= 0b00000011
    desc[20:, 1] ^= 0b00000001
    clutter = rng.uniform([0, 0], [256, 192], (150, 2))
    fi = Features(np.vstack([true_i, clutter]), np.vstack([desc, rng.integers(0, 256, (150, 32), dtype=np.uint8)]),
                  True, (256, 192), 1.0)
    seed = np.arange(20)
    p1, pi1, pj1, m1 = _guided(fi, fj, params, seed, seed, radius=2.0, threshold=2.0)
    p2, pi2, pj2, m2 = _guided(fi, fj, params, seed, seed, radius=2.0, threshold=2.0, distance_factor=1.6)
    assert m1.sum() == 20 and m2.sum() >= 55                # the seeds only; then the far partners too
    err = np.linalg.norm(host.transform_points(params, pj2[m2]) - pi2[m2], axis=1)
    assert err.max() < 1.5                                   # and nothing but partners
    c = np.array([[0.0, 0.0], [255.0, 0.0], [255.0, 191.0], [0.0, 191.0]])
    assert np.abs(host.transform_points(p2, c) - host.transform_points(params, c)).max() < 1.0


_PREVIOUS_LOOP = dict(loop__ratio=0.8, loop__min_inliers=15, loop__sift_contrast_threshold=0.02,
                      loop__guided_radius_proc_px=3.0, loop__guided_distance_factor=1.0,
                      loop__max_corner_std_proc_px=4.0, loop__photometric_refine=False)
_UNREFINED_LOOP = dict(loop__photometric_refine=False, loop__max_corner_std_proc_px=2.5)  # 04b39f7's loop path


@pytest.mark.slow
def test_loop_path_joins_side_pairs_of_real_seabed_down_to_10_percent_without_false_links(scene_survey):
    d, meta, names, truth, images = scene_survey
    w, h = meta["image_size"]
    ruined = set(meta["blurred_frames"]) | set(meta["low_texture_frames"])
    tp = np.genfromtxt(d / "true_pairs.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    area = truth[:, 0] ** 2 * (w - 1) * (h - 1)
    overlap = {(int(a), int(b)): x / min(area[int(a)], area[int(b)])
               for a, b, x in zip(tp["i"], tp["j"], tp["intersection_px"]) if not {int(a), int(b)} & ruined}
    rng = np.random.default_rng(0)
    bins = {}
    for lo, hi in ((0.1, 0.2), (0.2, 0.4)):
        ps = sorted(p for p, o in overlap.items() if lo <= o < hi)
        rng.shuffle(ps)
        bins[lo] = ps[:24]
    c = np.array([[0.0, 0.0], [w - 1.0, 0.0], [w - 1.0, h - 1.0], [0.0, h - 1.0]])
    matched = {}
    for tag, cfg in (("new", _cfg()), ("previous", _cfg(**_PREVIOUS_LOOP)), ("unrefined", _cfg(**_UNREFINED_LOOP))):
        fe = CachedFrontEnd(cfg)
        frames = {}
        for lo, ps in bins.items():
            ok = 0
            for i, j in ps:
                for k in (i, j):
                    frames.setdefault(k, fe.features(names[k], images[k]))
                r = fe.match(frames[i], frames[j])
                if not r.success:
                    r = fe.match_strong(frames[i], frames[j])
                if not r.success:
                    continue
                err = np.linalg.norm(host.transform_points(host.relative(truth[i], truth[j]), c)
                                     - host.transform_points(r.params, c), axis=1).max()
                if tag == "new":
                    assert err <= 3.0, ((i, j), err)  # no false link, by the strict corner rule
                ok += err <= 3.0
            matched[tag, lo] = ok
    # measured (OpenCV 5.1): 22 of 24 at 20-40 % (previous settings 19, unrefined 22), 14 of 24 at 10-20 %
    # (previous 3, unrefined: 04b39f7's loop path without the photometric refinement, 5)
    assert matched["new", 0.2] >= 0.85 * len(bins[0.2]), matched
    assert matched["new", 0.1] > matched["previous", 0.1], matched
    assert matched["new", 0.1] > matched["unrefined", 0.1], matched  # the photometric refinement's gain


# ------------------------------------------------------------------------------------ prior-guided matching
def test_predicted_pair_covariance_matches_monte_carlo():
    from gapmap.features import predict_pair

    rng = np.random.default_rng(3)
    x_c, x_r = np.array([1.05, 0.3, 120.0, -40.0]), np.array([0.97, -0.2, 310.0, 85.0])
    A = np.diag([0.01, 0.01, 2.0, 2.0] * 2) @ rng.normal(size=(8, 8)) / np.sqrt(8)
    P = A @ A.T  # joint covariance of (c, r), correlated
    z_rk, R = np.array([1.01, 0.05, 60.0, 5.0]), np.diag([1e-4, 1e-4, 0.5, 0.5])
    z, Pz = predict_pair(x_c, x_r, P[:4, :4], P[:4, 4:], P[4:, 4:], z_rk, R)
    n = 20000
    xs = rng.multivariate_normal(np.r_[x_c, x_r], P, n)
    zs = rng.multivariate_normal(z_rk, R, n)
    samples = np.array([host.compose(host.relative(a[:4], a[4:]), b) for a, b in zip(xs, zs)])
    d = host.difference(samples, z)
    assert np.allclose(d.mean(0), 0, atol=3 * np.sqrt(np.diag(Pz) / n) + 1e-3)
    emp = np.cov(d.T)
    assert np.allclose(np.sqrt(np.diag(emp)), np.sqrt(np.diag(Pz)), rtol=0.05)


def _prior_case(seabed):
    a, b, true = _views(seabed, 0.25)
    fe = CachedFrontEnd(_cfg())
    return fe, fe.features("a", a), fe.features("b", b), true


def test_prior_guided_match_agrees_with_a_right_prediction_and_refuses_a_wrong_one(seabed):
    fe, fa, fb, true = _prior_case(seabed)
    P = np.diag([1e-4, 1e-4, 4.0, 4.0])
    r = fe.match_prior(fa, fb, true + np.array([0.0, 0.0, 1.5, -1.0]), P)
    assert r.success, r.reason
    assert np.allclose(r.params[2:], true[2:], atol=1.0)
    # a confident prediction 25 px off: the gated matches are not the true ones, or the test refuses them
    wrong = fe.match_prior(fa, fb, true + np.array([0.0, 0.0, 25.0, 0.0]), P)
    assert not wrong.success
    # a prediction too vague to gate anything is no prior
    vague = fe.match_prior(fa, fb, true, np.diag([0.01, 0.01, 1e4, 1e4]))
    assert not vague.success and vague.reason == "prior too vague"


def test_mapper_uses_the_prior_only_within_a_piece(tiny_spied):
    """Every prior-guided match is of two frames of one piece when it runs (the mapper's records so far); with
    ``loop.prior_guided`` off there are none, and the prior never costs a match."""
    names, images, m, _, prior, _ = tiny_spied
    rep = m.report()
    assert len(prior) == rep["prior_guided_attempts"] >= 5  # measured: 20, 3 matched
    for c, k, n_rows in prior:
        pieces = _pieces_of(m.pairs[:n_rows], k + 1)
        assert c < k and pieces[c] == pieces[k], f"a prior-guided match across pieces: ({c}, {k})"
    off = _map(_cfg(loop__prior_guided=False), names, images)
    assert off.report()["prior_guided_attempts"] == 0
    assert rep["prior_guided_matched"] <= rep["prior_guided_attempts"]
    assert rep["successfully_matched_pairs"] >= off.report()["successfully_matched_pairs"]


@pytest.mark.slow
def test_all_against_all_bridges_its_pieces_with_the_loop_path(scene_survey):
    from gapmap.baselines import run_method
    from gapmap.io import open_frames

    d, meta, names, truth, images = scene_survey
    cfg = _cfg(offline__workers=1)
    with_loop = run_method("aga", open_frames(d / "images"), cfg, workers=1)
    without = run_method("aga", open_frames(d / "images"), _cfg(offline__workers=1, loop__second_chance=False),
                         workers=1)
    res, ps, off, ps_off = with_loop.result, with_loop.pairs, without.result, without.pairs
    assert res.report["components"] <= off.report["components"]
    # the loop path only turns failures into matches, and only between pieces of the fast path's matches
    assert np.all(ps.success >= ps_off.success)
    new = np.flatnonzero(ps.success & ~ps_off.success)
    comps = components(len(names), ps_off.matched)
    assert all(comps[ps.pairs[m, 0]] != comps[ps.pairs[m, 1]] for m in new)
    ruined = set(meta["blurred_frames"]) | set(meta["low_texture_frames"])
    kept = [k for k in range(len(names)) if k not in ruined]
    assert len(set(res.components[kept].tolist())) == 1




def test_every_command_prints_its_help():
    """A '%' in a preset's description once broke `gapmap simulate --help` (argparse formats help with %)."""
    for cmd in ("simulate", "run", "baseline", "eval", "sweep", "tune", "demo"):
        p = subprocess.run([sys.executable, "-m", "gapmap", cmd, "--help"], capture_output=True, text=True)
        assert p.returncode == 0 and "usage" in p.stdout and "Traceback" not in p.stderr, (cmd, p.stderr[-500:])


def test_simulate_force_never_overwrites_a_users_files(tmp_path):
    user = tmp_path / "mine"
    (user / "images").mkdir(parents=True)
    (user / "groundtruth.csv").write_text("my own truth\n")
    (user / "images" / "frame_00000.png").write_bytes(b"my photo")
    with pytest.raises(gapmap.GapmapError, match="refusing"):
        simulate_survey(user, "tiny", seed=0, n_frames=4, image_size=(64, 48), force=True)
    assert (user / "groundtruth.csv").read_text() == "my own truth\n"
    assert (user / "images" / "frame_00000.png").read_bytes() == b"my photo"
    # a survey gapmap wrote is replaced with --force, a user's unrelated file beside it stays
    sim = tmp_path / "sim"
    simulate_survey(sim, "tiny", seed=0, n_frames=4, image_size=(64, 48))
    (sim / "notes.txt").write_text("keep me")
    simulate_survey(sim, "tiny", seed=1, n_frames=4, image_size=(64, 48), force=True)
    assert (sim / "notes.txt").read_text() == "keep me" and json.loads((sim / "meta.json").read_text())["seed"] == 1


@settings(max_examples=25, deadline=None)
@given(st.floats(0.5, 2.0), st.floats(-3.1, 3.1), st.floats(-100, 100), st.floats(-100, 100))
def test_corner_jacobians_match_finite_differences(s, t, x, y):
    from gapmap.features._covariance import corner_jacobians

    p = np.array([s, t, x, y])
    c = np.array([[0, 0], [255, 0], [255, 191], [0, 191]], float)

    def corners(q):
        return c @ (q[0] * np.array([[np.cos(q[1]), -np.sin(q[1])], [np.sin(q[1]), np.cos(q[1])]])).T + q[2:]

    J = corner_jacobians(p, (256, 192))
    for k in range(4):
        e = np.zeros(4)
        e[k] = 1e-6
        num = (corners(p + e) - corners(p - e)) / 2e-6
        assert np.allclose(J[:, :, k], num, atol=1e-4)
