"""Video keyframes (`gapmap._keyframes`): the decision by itself, then `gapmap run` on a short video of real texture.

The video (`benchmarks/bench_keyframes.crop_video`): 150 frames of 480x270 cropped from the real seabed photograph
in two rows overlapping 50 %, 96 % consecutive overlap, frames 20 and 21 blurred, a gap (no overlap) between the
rows; its truth is indexed by input frame.
"""

from __future__ import annotations

import json
import sys

import cv2
import numpy as np
import pytest

from conftest import REPO, SEABED_PAIR, SPARUS_VIDEO, gapmap_here, real_data_fixture

from gapmap._keyframes import KeyframeParams, coverage_overlap, decide, sharpness
from gapmap.io import read_pairs, read_trajectory

sys.path.insert(0, str(REPO / "benchmarks"))
from bench_keyframes import crop_video  # noqa: E402

FRAMES, BLURRED, FPS = 150, (20, 21), 30.0
# the tests of the selector's decisions track every frame (the default); at `keyframes.track_rate` 15 `gapmap run`
# reads this 30 fps video at every 2nd frame, tested on its own below
PER_FRAME, STRIDED = "keyframes.track_rate=0", "keyframes.track_rate=15"
P = KeyframeParams(mode="on", max_overlap=0.8, min_overlap=0.6, window=3, lost_frames=3)
T, F, X = "tracked", "failed", "rejected"


# ---- the decision -------------------------------------------------------------------------------------------

def test_the_window_opens_below_max_overlap_and_gives_its_sharpest_frame():
    states, ov, sharp = [T, T, T, T], [0.95, 0.85, 0.75, 0.7], [9.0, 9.0, 3.0, 5.0]
    for n in range(1, 5):  # two frames in the window: it waits for the third
        assert decide(states[:n], ov[:n], sharp[:n], P) is None
    assert decide(states + [T], ov + [0.65], sharp + [4.0], P) == (3, "coverage")  # not 0/1: before the window
    # the sharpest even when it is the first of the window; a tie goes to the later frame
    assert decide([T, T, T], [0.75, 0.7, 0.65], [8.0, 1.0, 2.0], P) == (0, "coverage")
    assert decide([T, T, T], [0.75, 0.7, 0.65], [2.0, 2.0, 1.0], P) == (1, "coverage")


def test_the_window_closes_early_below_min_overlap_and_at_the_end():
    assert decide([T, T], [0.75, 0.55], [5.0, 1.0], P) == (0, "coverage")
    assert decide([T], [0.75], [1.0], P) is None
    assert decide([T], [0.75], [1.0], P, final=True) == (0, "coverage")
    assert decide([T, T], [0.9, 0.85], [1.0, 1.0], P, final=True) is None  # nothing new to cover


def test_a_blurred_frame_that_fails_to_track_waits_and_is_left_out():
    assert decide([T, F], [0.9, 0.0], [5.0, 0.5], P) is None
    assert decide([T, F, F], [0.9, 0.0, 0.0], [5.0, 0.5, 0.4], P) is None
    assert decide([T, F, T, F, F], [0.9, 0, 0.85, 0, 0], [5, 0.5, 5, 1, 1], P) is None  # runs of 1 and 2 failures


def test_lost_tracking_promotes_the_last_tracked_frame_then_enters_with_a_virtual_link():
    # some frame tracked: it becomes the keyframe (no window open: the last tracked one; else the window's sharpest)
    assert decide([T, T, F, F, F], [0.95, 0.9, 0, 0, 0], [5.0, 4.0, 1.0, 1.0, 1.0], P) == (1, "fallback")
    assert decide([T, T, T, F, F, F], [0.75, 0.7, 0.95, 0, 0, 0], [9, 1, 1, 1, 1, 1], P) == (0, "fallback")
    # nothing tracked since the last keyframe (a gap): the sharpest of the failed frames enters the map
    assert decide([F, F, F], [0, 0, 0], [1.0, 3.0, 2.0], P) == (1, "lost")
    # an unusable frame counts for nothing
    assert decide([F, X, F], [0, 0, 0], [1.0, 9.0, 2.0], P) is None
    assert decide([X, X], [0, 0], [1.0, 1.0], P) is None


def test_a_run_of_blurred_frames_is_waited_through_not_mapped():
    """After lost tracking, a frame far blurrier than the last keyframe (sharpness below lost_sharpness of its) does
    not enter the map: the frames after a blur run track again; a sharp failed frame (a gap) enters at once, and a
    blur that lasts 5 x lost_frames frames, or the end of the input, lets the sharpest in."""
    blurred = [F, F, F]
    assert decide(blurred, [0, 0, 0], [20.0, 25.0, 22.0], P, key_sharp=250.0) is None
    assert decide(blurred, [0, 0, 0], [20.0, 130.0, 22.0], P, key_sharp=250.0) == (1, "lost")  # a gap: sharp
    long_run = [F] * (5 * P.lost_frames)
    assert decide(long_run[:-1], [0] * 14, [20.0] * 14, P, key_sharp=250.0) is None
    assert decide(long_run, [0] * 15, [20.0] * 14 + [10.0], P, key_sharp=250.0) == (13, "lost")
    assert decide(blurred, [0, 0, 0], [20.0, 25.0, 22.0], P, final=True, key_sharp=250.0) == (1, "lost")
    assert decide([T, F, F, F], [0.9, 0, 0, 0], [240.0, 20, 20, 20], P, key_sharp=250.0) == (0, "fallback")


def test_sharpness_and_overlap_measures():
    img = cv2.imread(str(SEABED_PAIR[0]), cv2.IMREAD_COLOR)[:270, :480] if SEABED_PAIR[0].exists() else \
        np.random.default_rng(0).integers(0, 255, (270, 480, 3), dtype=np.uint8)
    blurred = cv2.GaussianBlur(img, (0, 0), 3.0)
    assert sharpness(blurred, 0.5) < 0.5 * sharpness(img, 0.5)
    assert sharpness(img[..., 0], 1.0) > 0
    assert coverage_overlap(np.array([1.0, 0.0, 0.0, 0.0]), 480, 270) == pytest.approx(1.0)
    assert coverage_overlap(np.array([1.0, 0.0, 120.0, 0.0]), 480, 270) == pytest.approx(0.75)
    assert coverage_overlap(np.array([1.0, 0.0, 240.0, 135.0]), 480, 270) == pytest.approx(0.25)
    assert coverage_overlap(np.array([1.0, 0.0, 500.0, 0.0]), 480, 270) == 0.0
    assert coverage_overlap(np.array([0.5, 0.0, 120.0, 67.5]), 480, 270) == pytest.approx(1.0)  # inside


def test_tracking_converts_a_frame_once_and_a_keyframe_keeps_its_tracked_features(tmp_path):
    """A tracked frame's features and sharpness come from one downscaled grey image (the frame is not converted
    twice), the cache is not touched for it; once promoted, the mapper takes those very features (`offer`) and
    stores them, the same as extracting afresh."""
    from gapmap._cache import CachedFrontEnd, MatchCache, image_digest, settings_key
    from gapmap._config import load_config
    from gapmap.features import downscale

    img = cv2.imread(str(SEABED_PAIR[0]), cv2.IMREAD_COLOR)[:540, :960] if SEABED_PAIR[0].exists() else \
        np.random.default_rng(1).integers(0, 255, (540, 960, 3), dtype=np.uint8)
    cfg = load_config()
    small = downscale(img, cfg)
    assert small[0].shape == (144, 256) and small[2] == (960, 540)
    fresh = CachedFrontEnd(cfg).features("f", img)
    assert sharpness(small[0], 1.0) == pytest.approx(sharpness(img, float(fresh.features.scale)))
    cache = MatchCache(tmp_path / "cache")
    fe = CachedFrontEnd(cfg, cache=cache)
    tracked = fe.features("f", img, store=False, small=small)
    assert tracked.digest == fresh.digest  # the same features as from the frame itself
    key, digest = settings_key(cfg), image_digest(img)
    assert cache.get_features(key, "f", digest) is None  # a tracked frame is not stored
    fe.offer(img, tracked)
    assert fe.features("f", img) is tracked
    assert cache.get_features(key, "f", digest) is not None
    fe.offer(img, tracked)
    assert fe.features("f", img.copy()).digest == fresh.digest  # another array: the offer is not taken
    assert fe._offered is None
    cache.close()


@pytest.mark.real_data(SEABED_PAIR[0])  # the descriptor side needs real texture (blurred noise fails to match)
def test_optical_flow_gives_the_similarity_the_descriptors_give():
    """`track_similarity` from a keyframe's corners into later frames of real seabed texture (a known shift, a
    rotation and a zoom): the similarity within a pixel of the truth and of the descriptor match, with and without
    a guess; a frame of other texture, or none, is refused (None: the selector falls back to descriptors)."""
    from gapmap._cache import CachedFrontEnd
    from gapmap._config import load_config
    from gapmap.features import downscale, preprocess
    from gapmap.features._track import anchor_points, track_similarity
    from gapmap.geometry import host

    scene = cv2.imread(str(SEABED_PAIR[0]), cv2.IMREAD_COLOR)
    cfg = load_config()
    W, H = 960, 540
    centre = np.array([scene.shape[1] / 2, scene.shape[0] / 2])

    def view(p):  # the frame whose pixel x shows scene point H(p) x + offset: truth 0Hk = p (frame 0: identity)
        M = host.to_matrix(p)[:2].copy()
        M[:, 2] += centre - np.array([W / 2, H / 2])
        return cv2.warpAffine(scene, M, (W, H), flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR)

    def proc(img):
        small = downscale(img, cfg)
        return preprocess(None, cfg, small=small)[0], small[1]

    fe = CachedFrontEnd(cfg)
    k0 = view(np.array([1.0, 0.0, 0.0, 0.0]))
    g0, f0 = proc(k0)
    corners = anchor_points(g0)
    assert len(corners) >= 100
    ff0 = fe.features("k0", k0, store=False)
    # a turn of 26 degrees from the keyframe (the frame resampled by the guess: translation-only windows lose it)
    for truth in ([1.0, 0.0, 60.0, -25.0], [1.0, 0.05, 150.0, 40.0], [1.08, -0.03, -120.0, 30.0],
                  [1.0, 0.45, 40.0, -30.0]):
        truth = np.array(truth)
        img = view(truth)
        g, f = proc(img)
        got = track_similarity(g0, corners, f0, g, f, guess=truth + np.array([0.01, 0.01, 8.0, -6.0]))
        assert got is not None and got[1] >= 50
        pts = host.corners(W, H)
        assert np.abs(host.transform_points(got[0], pts) - host.transform_points(truth, pts)).max() < 1.5
        r = fe.match(ff0, fe.features("k", img, store=False), store=False)
        assert r.success
        assert np.abs(host.transform_points(got[0], pts) - host.transform_points(r.params, pts)).max() < 2.0
        assert coverage_overlap(got[0], W, H) == pytest.approx(coverage_overlap(truth, W, H), abs=0.01)
    small_motion = np.array([1.0, 0.0, 12.0, 5.0])
    got = track_similarity(g0, corners, f0, *proc(view(small_motion)))  # no guess: from the identity
    assert got is not None and np.abs(got[0][2:] - small_motion[2:]).max() < 1.0
    other = cv2.flip(k0, -1)  # half a turn: beyond what the flow follows from the identity
    assert track_similarity(g0, corners, f0, *proc(other)) is None
    flat = np.full_like(k0, 90)
    assert track_similarity(g0, corners, f0, *proc(flat)) is None
    assert track_similarity(proc(flat)[0], anchor_points(proc(flat)[0]), f0, g0, f0) is None  # no corners


# ---- gapmap run on a video ----------------------------------------------------------------------------------

@real_data_fixture(SEABED_PAIR[0], scope="module")
def crop(tmp_path_factory):
    d = tmp_path_factory.mktemp("kf_video")
    return crop_video(d, FRAMES, (480, 270), blurred=BLURRED, fps=FPS), d / "groundtruth.csv"


def _run(capsys, video, out, truth, *sets):
    args = ["run", video, "--out", out, "--quiet", "--no-pictures"] + [a for s in sets for a in ("--set", s)]
    rc, _, err = gapmap_here(capsys, *args)
    assert rc == 0, err
    rc, _, err = gapmap_here(capsys, "eval", out, "--truth", truth)
    assert rc == 0, err
    return (json.loads((out / "report.json").read_text()), json.loads((out / "metrics.json").read_text()),
            read_trajectory(out / "trajectory.csv"))


@pytest.fixture(scope="module")
def runs(crop, tmp_path_factory):
    d = tmp_path_factory.mktemp("kf_runs")
    video, truth = crop
    capsys = _NoCapture()
    return {"on": _run(capsys, video, d / "on", truth, PER_FRAME),
            "off": _run(capsys, video, d / "off", truth, "keyframes.mode=off"),
            "strided": _run(capsys, video, d / "strided", truth, STRIDED), "dir": d}


class _NoCapture:
    """`gapmap_here` outside a test (a module fixture has no capsys): nothing to capture."""

    def readouterr(self):
        return "", ""


def test_a_video_maps_far_fewer_states_than_frames_and_accounts_for_every_frame(runs):
    rep, _, (names, params, extra) = runs["on"]
    kf = rep["keyframes"]
    assert kf["enabled"] and kf["frames_read"] == FRAMES and rep["complete"] is True
    assert rep["frames"] == kf["keyframes"] == len(names) <= FRAMES // 3
    assert kf["keyframes"] + kf["tracked"] + kf["untracked"] + kf["rejected"] == FRAMES
    assert kf["reasons"]["first"] == 1 and kf["reasons"]["coverage"] >= 10
    # the gap: nothing tracks across it, a frame after it enters with a virtual link, and a loop joins it again
    assert kf["reasons"]["lost"] >= 1 and rep["virtual_links_added"] >= 1
    assert set(extra["component"]) == {0} and rep.get("unattached", []) == []
    assert runs["off"][0]["frames"] == FRAMES and runs["off"][0]["keyframes"] == {"enabled": False}


def test_a_30fps_video_is_tracked_at_every_second_frame_and_still_joins_across_its_gap(runs):
    """``keyframes.track_rate`` 15 (a second): every 2nd frame of this 30 fps video is read (the
    others decoded, not looked at), every one of those is accounted for, the gap is still bridged by a loop into
    one piece, and the trajectory is as accurate as tracking every frame, at a motion of 2 x 19.5 px a step."""
    rep, metrics, (names, _, extra) = runs["strided"]
    kf = rep["keyframes"]
    assert kf["track_every"] == 2 and kf["frames_read"] == FRAMES // 2 and rep["complete"] is True
    assert kf["keyframes"] + kf["tracked"] + kf["untracked"] + kf["rejected"] == FRAMES // 2
    assert all(k % 2 == 0 for k in extra["frame"]) and names == [f"frame_{k:06d}" for k in extra["frame"]]
    assert np.allclose(extra["time_s"], np.asarray(extra["frame"]) / FPS, atol=1e-3, rtol=0)
    assert kf["reasons"]["lost"] >= 1 and rep["virtual_links_added"] >= 1
    assert set(extra["component"]) == {0} and rep.get("unattached", []) == []
    per_frame = runs["on"][1]
    assert metrics["centre_error"]["mean"] <= per_frame["centre_error"]["mean"] + 1.0
    assert metrics["centre_error"]["max"] <= max(3.0, 1.5 * per_frame["centre_error"]["max"])
    assert runs["on"][0]["keyframes"]["track_every"] == 1


def test_keyframes_avoid_the_blurred_frames_and_keep_input_numbers_and_times(runs):
    rep, _, (names, params, extra) = runs["on"]
    frames = list(extra["frame"])
    # the window after keyframe 15 opens at frame 20 (overlap just below 0.8): 20 and 21 are its first members
    assert 15 in frames and not set(BLURRED) & set(frames)
    assert frames[0] == 0 and all(a < b for a, b in zip(frames, frames[1:])) and frames[-1] < FRAMES
    assert names == [f"frame_{k:06d}" for k in frames]
    assert np.allclose(extra["time_s"], np.asarray(frames) / FPS, atol=1e-3, rtol=0)
    pairs = read_pairs(runs["dir"] / "on" / "pairs.csv")
    assert pairs and {p["i"] for p in pairs} | {p["j"] for p in pairs} <= set(frames)
    # consecutive keyframes overlap about max_overlap: the spacing follows the 19.5 px a frame the camera moves
    steps = np.diff(frames)[:20]
    assert np.median(steps) >= 3


def test_keyframe_trajectory_is_as_accurate_as_mapping_every_frame(runs):
    on, off = runs["on"][1], runs["off"][1]
    assert on["frames"] < off["frames"] == FRAMES  # eval lined the keyframes up with the truth by frame
    assert on["centre_error"]["mean"] <= off["centre_error"]["mean"] + 1.0
    assert on["centre_error"]["max"] <= max(3.0, 1.5 * off["centre_error"]["max"])


def test_a_resumed_keyframe_run_equals_an_uninterrupted_one(crop, runs, tmp_path):
    """Stopped after 6 keyframes (frames pending in the selector are not in the checkpoint) and resumed: the frames
    after the last settled one are tracked again, so the result is the uninterrupted run's."""
    from gapmap._config import load_config
    from gapmap._run import run_mapping

    video, _ = crop
    out = tmp_path / "resumed"
    cfg = load_config(sets=[STRIDED])  # read at every 2nd frame: the resume reads the same ones again
    part = run_mapping(video, out, cfg, end=60, stop_after=6, render=False)
    assert part["complete"] is False and part["keyframes"]["keyframes"] == 6
    whole = run_mapping(video, tmp_path / "whole", cfg, end=60, render=False)
    rest = run_mapping(video, out, cfg, end=60, resume=True, render=False)
    assert whole["keyframes"]["track_every"] == 2
    drop = lambda kf: {k: v for k, v in kf.items() if k != "tracking_s"}  # noqa: E731  (a time)
    assert drop(rest["keyframes"]) == drop(whole["keyframes"]) and rest["complete"] is True
    a, b = read_trajectory(out / "trajectory.csv"), read_trajectory(tmp_path / "whole" / "trajectory.csv")
    assert a[0] == b[0] and np.allclose(a[1], b[1], atol=1e-6)


def test_stills_map_every_frame_by_default(crop, tmp_path, capsys):
    video, _ = crop
    cap, d = cv2.VideoCapture(str(video)), tmp_path / "stills"
    d.mkdir()
    for k in range(12):
        ok, img = cap.read()
        cv2.imwrite(str(d / f"img_{k:03d}.png"), img)
    cap.release()
    rc, _, err = gapmap_here(capsys, "run", d, "--out", tmp_path / "out", "--quiet", "--no-pictures")
    assert rc == 0, err
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert rep["frames"] == 12 and rep["keyframes"] == {"enabled": False} and rep["complete"] is True
    rc, _, err = gapmap_here(capsys, "run", d, "--out", tmp_path / "kf", "--quiet", "--no-pictures",
                             "--set", "keyframes.mode=on")
    assert rc == 0, err
    rep = json.loads((tmp_path / "kf" / "report.json").read_text())
    assert rep["keyframes"]["enabled"] and rep["frames"] < 12 and rep["keyframes"]["frames_read"] == 12


def test_bad_keyframe_settings_are_one_line(crop, tmp_path, capsys):
    video, _ = crop
    for sets in (["keyframes.mode=sometimes"], ["keyframes.max_overlap=0.5", "keyframes.min_overlap=0.7"]):
        rc, _, err = gapmap_here(capsys, "run", video, "--out", tmp_path / "o", "--quiet",
                                 *[a for s in sets for a in ("--set", s)])
        assert rc == 2 and len(err.strip().splitlines()) == 1 and "keyframes." in err, err
    assert not (tmp_path / "o").exists()


@pytest.mark.real_data(SPARUS_VIDEO)
def test_the_real_auv_video_still_maps_with_keyframes(tmp_path, capsys):
    rc, _, err = gapmap_here(capsys, "run", SPARUS_VIDEO, "--out", tmp_path / "o", "--no-pictures")
    assert rc == 0, err
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    assert f"keyframes: {rep['frames']} of 22 frames read (1 first, " in err  # the summary says so
    names, params, extra = read_trajectory(tmp_path / "o" / "trajectory.csv")
    kf = rep["keyframes"]
    assert kf["enabled"] and kf["frames_read"] == 22 and rep["complete"] is True
    # the camera turns slowly (5 fps): a keyframe every ~10 frames, each matched with the one before, to the end
    assert rep["frames"] == len(names) == kf["keyframes"] >= 3 and np.all(np.isfinite(params))
    assert kf["keyframes"] + kf["tracked"] == 22 and rep["virtual_links_added"] == 0
    assert extra["frame"][-1] >= 15 and set(extra["component"]) == {0}
    consecutive = {(p["i"], p["j"]) for p in read_pairs(tmp_path / "o" / "pairs.csv")
                   if p["kind"] == "consecutive" and p["status"] == "matched"}
    assert consecutive == set(zip(extra["frame"][:-1], extra["frame"][1:]))


def test_only_a_few_frames_are_held_whatever_the_length(crop):
    """Memory follows the map: the selector holds images and features only of the frames that may still become a
    keyframe (the window, the last tracked frame, the failed ones), a few at any moment."""
    from gapmap._config import load_config
    from gapmap._keyframes import KeyframeSelector
    from gapmap._mapper import OnlineMapper
    from gapmap.io import open_frames

    video, _ = crop
    mapper = OnlineMapper(load_config())
    sel = KeyframeSelector(mapper, KeyframeParams.from_config(load_config())._replace(mode="on"))
    held, settled = [], []
    for fr in open_frames(video, end=90):
        settled += sel.push(fr)
        held.append(sum(p.image is not None for p in sel.pending))
    settled += sel.flush()
    assert [s.index for s in settled] == list(range(90)) and not sel.pending
    assert max(held) <= sel.params.window + sel.params.lost_frames
    assert mapper.n == sum(s.fate == "keyframe" for s in settled) < 30


def test_a_calibrated_video_undistorts_only_its_keyframes_at_full_size(crop, tmp_path, monkeypatch):
    """With a calibration, the reader makes each frame's tracking image (downscaled, then undistorted at that size)
    and its digest from the frame as decoded; the full-size undistortion (~10 ms at 1080p) runs for the keyframes
    alone, and their features are the full path's (a tracked frame's descriptors are never offered): the same
    keyframes within a frame or two of the eager path, and the mapped frames' poses within a pixel."""
    from gapmap._config import load_config
    from gapmap._input_digest import frame_digest, pixels_digest
    from gapmap._keyframes import KeyframeSelector, tracking_image
    from gapmap._mapper import OnlineMapper
    from gapmap.geometry import host
    from gapmap.io import Calibration, DeferredFrame, Undistorter, open_frames

    video, _ = crop
    K = np.array([[420.0, 0, 239.5], [0, 420.0, 134.5], [0, 0, 1]])
    cal = Calibration(K, np.array([-0.06, 0.01, 0, 0, 0]), "plumb_bob", (480, 270))
    calls = []
    full = Undistorter.__call__
    monkeypatch.setattr(Undistorter, "__call__", lambda self, img: calls.append(img.shape) or full(self, img))
    cfg = load_config()

    def keyframes(prepared: bool):
        calls.clear()
        src = open_frames(video, calibration=cal, end=80)
        if prepared:
            src.prepare_with(tracking_image(cfg), pixels_digest)
        mapper = OnlineMapper(cfg)
        sel = KeyframeSelector(mapper, KeyframeParams.from_config(cfg)._replace(mode="on"))
        digests = {}
        for fr in src:
            assert isinstance(fr, DeferredFrame) and (fr.small is not None) == prepared and fr._image is None
            digests[fr.name] = frame_digest(src, fr)
            sel.push(fr)
        sel.flush()
        mapper.finish()
        res = mapper.result()
        return list(res.names), res.params, len(calls), digests

    names, params, undistorted, digests = keyframes(True)
    eager_names, eager_params, eager_undistorted, eager_digests = keyframes(False)
    assert undistorted == len(names) < 30  # the keyframes, each once
    assert eager_undistorted == 80  # every frame read, for its tracking
    assert digests == eager_digests  # of the frame as decoded, either way
    assert abs(len(names) - len(eager_names)) <= 2
    common = [n for n in names if n in eager_names]
    assert len(common) >= len(names) - 3
    a = np.array([params[names.index(n)] for n in common])
    b = np.array([eager_params[eager_names.index(n)] for n in common])
    pts = host.corners(480, 270)
    assert np.abs(host.transform_points(a[:, None], pts) - host.transform_points(b[:, None], pts)).max() < 1.0


def test_downscaled_undistortion_agrees_with_undistorting_the_full_frame():
    """`Undistorter.downscaled` (maps resampled to the small size, pixel centres kept) against the full frame
    undistorted and then downscaled: within a few grey levels on real texture, no shift (the centre convention:
    a bias of half a full pixel per small pixel would show as a shift of the best alignment)."""
    from gapmap.io import Calibration, Undistorter

    img = cv2.imread(str(SEABED_PAIR[0]), cv2.IMREAD_GRAYSCALE)[:1080, :1920] if SEABED_PAIR[0].exists() else \
        cv2.GaussianBlur(np.random.default_rng(3).integers(0, 255, (1080, 1920), dtype=np.uint8), (0, 0), 4.0)
    img = cv2.GaussianBlur(img, (0, 0), 3.0)  # detail the small size can hold
    K = np.array([[1400.0, 0, 959.5], [0, 1400.0, 539.5], [0, 0, 1]])
    und = Undistorter(Calibration(K, np.array([-0.12, 0.02, 0, 0, 0]), "plumb_bob", (1920, 1080)))
    size = (256, 144)
    want = cv2.resize(und(img), size, interpolation=cv2.INTER_AREA).astype(np.float32)
    got = und.downscaled(cv2.resize(img, size, interpolation=cv2.INTER_AREA), (1920, 1080)).astype(np.float32)
    inner = (slice(8, -8), slice(8, -8))
    assert np.abs(got - want)[inner].mean() < 2.0
    shift, _ = cv2.phaseCorrelate(want, got)
    assert np.hypot(*shift) < 0.1
    flat = Undistorter(Calibration(K, np.zeros(5), "plumb_bob", (1920, 1080)))
    small = np.zeros((144, 256), np.uint8)
    assert flat.downscaled(small, (1920, 1080)) is small


def test_the_python_api_selects_the_same_keyframes_as_the_command(crop, runs):
    import gapmap
    from gapmap.io import open_frames

    from gapmap._keyframes import stride_video

    video, _ = crop
    for run, sets in (("on", [PER_FRAME]), ("strided", [STRIDED])):
        cfg = gapmap.load_config(sets=sets)
        mapper = gapmap.OnlineMapper(cfg)
        sel = gapmap.KeyframeSelector(mapper)
        frames = open_frames(video)
        stride_video(frames, cfg, 1)  # what `gapmap run` does to a video file (`keyframes.track_rate`)
        keyframes = [s.index for fr in frames for s in sel.push(fr) if s.fate == "keyframe"]
        keyframes += [s.index for s in sel.flush() if s.fate == "keyframe"]
        assert keyframes == list(runs[run][2][2]["frame"])


def test_checkpoints_count_input_frames_and_a_crash_after_one_resumes_exactly(crop, runs, tmp_path, monkeypatch):
    """``run.checkpoint_every`` counts the frames read, tracked ones too (a video maps a few of them as states):
    60 frames, every 10, give 6 background checkpoints. A crash after frame 25 keeps the checkpoint of frame 20,
    which may fall on a tracked frame with frames pending; the resume equals the uninterrupted run."""
    import gapmap._run as run_module
    from gapmap._config import load_config
    from gapmap._run import run_mapping

    video, _ = crop
    cfg = load_config(sets=["run.checkpoint_every=10", "run.checkpoint_share=1", PER_FRAME])
    whole = run_mapping(video, tmp_path / "whole", cfg, end=60, render=False)
    assert whole["keyframes"]["keyframes"] < 30 and whole["checkpoints"]["count"] == 6

    class Crash(Exception):
        pass

    calls = {"n": 0}

    def crash_at_25(stage):
        calls["n"] += stage == "frame"
        if calls["n"] == 25:
            raise Crash

    out = tmp_path / "crashed"
    with monkeypatch.context() as m:
        m.setattr(run_module, "pause_point", crash_at_25)
        with pytest.raises(Crash):
            run_mapping(video, out, cfg, end=60, render=False)
    part = json.loads((out / "report.json").read_text())
    assert part["complete"] is False and part["keyframes"]["frames_read"] <= 20
    rest = run_mapping(video, out, cfg, end=60, resume=True, render=False)
    drop = lambda kf: {k: v for k, v in kf.items() if k != "tracking_s"}  # noqa: E731  (a time)
    assert drop(rest["keyframes"]) == drop(whole["keyframes"]) and rest["complete"] is True
    a, b = read_trajectory(out / "trajectory.csv"), read_trajectory(tmp_path / "whole" / "trajectory.csv")
    assert a[0] == b[0] and np.allclose(a[1], b[1], atol=1e-6)


def test_the_mosaic_of_a_video_reads_only_its_keyframes_again(crop, runs, tmp_path, capsys, monkeypatch):
    """The mosaic stage draws the keyframes kept while mapping (`gapmap.io._mosaic._spool`: the video is read
    once); with ``mosaic.keep_frames = false`` it re-reads the keyframes alone (`FrameSource.only`: the other frames
    are grabbed, never made images). Either way it draws every one of them, the same mosaic, the same trajectory
    as a run without pictures."""
    from gapmap.io import _loaders

    video, _ = crop
    read = []
    real = _loaders._presentation_time
    monkeypatch.setattr(_loaders, "_presentation_time", lambda cap, k, fps: read.append(k) or real(cap, k, fps))
    frames = list(runs["on"][2][2]["frame"])
    for keep, again in ((True, []), (False, frames)):
        read.clear()
        out = tmp_path / f"pictures-{keep}"
        rc, _, err = gapmap_here(capsys, "run", video, "--out", out, "--quiet", "--set",
                                 f"mosaic.keep_frames={str(keep).lower()}", "--set", PER_FRAME)
        assert rc == 0, err
        rep = json.loads((out / "report.json").read_text())
        assert rep["complete"] is True and "missing_frames" not in rep["mosaic"] and (out / "mosaic.png").is_file()
        n = len(again)  # (before them, the opening reads the first frame)
        assert read[-n - FRAMES:] == list(range(FRAMES)) + again  # every frame to map them, then what is re-read
        assert (out / "trajectory.csv").read_text() == (runs["dir"] / "on" / "trajectory.csv").read_text()
    assert (tmp_path / "pictures-True" / "mosaic.png").read_bytes() == (
        tmp_path / "pictures-False" / "mosaic.png").read_bytes()
