"""`gapmap simulate --preset video` (gapmap.simulate._video): an MP4 filmed through the barrel lens of the
calibration.yaml it writes, with the truth per video frame in undistorted pixels.

Undistorting the video's frames with its calibration gives the frames the same survey has without distortion
(patches agree to a fraction of a pixel where the raw frames are pixels off); the truth carries a patch of one
frame onto the same seabed in another; frame count and time stamps are the container's; `gapmap run
--calibration` maps the video with a small error and names the lens model; an absurd size is refused in one line.
"""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from conftest import REPO, gapmap_here

from gapmap.io import Undistorter, load_calibration, read_trajectory

W, H, SECONDS = 320, 180, 3


def _simulate(capsys, out, *extra):
    rc, stdout, err = gapmap_here(capsys, "simulate", out, "--preset", "video", "--size", f"{W}x{H}", "--duration",
                                  SECONDS, "--seed", 3, *extra)
    assert rc == 0, err
    assert "video.mp4" in stdout and f"{SECONDS * 30} frames" in stdout
    return out


def _frames(path, indices):
    cap = cv2.VideoCapture(str(path))
    out, k = {}, 0
    while True:
        ok, img = cap.read()
        if not ok:
            break
        if k in indices:
            out[k] = img.astype(np.float32)
        k += 1
    cap.release()
    return out, k


def _shift(a, b) -> float:
    """Length of the translation between two equal patches (phase correlation, px)."""
    ga, gb = (cv2.cvtColor(p, cv2.COLOR_BGR2GRAY).astype(np.float64) for p in (a, b))
    (dx, dy), _ = cv2.phaseCorrelate(ga, gb, cv2.createHanningWindow(ga.shape[::-1], cv2.CV_64F))
    return float(np.hypot(dx, dy))


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    from gapmap.simulate import simulate_survey

    root = tmp_path_factory.mktemp("video")
    simulate_survey(root / "lens", "video", seed=3, image_size=(W, H), duration_s=SECONDS, degrade=False)
    simulate_survey(root / "pinhole", "video", seed=3, image_size=(W, H), duration_s=SECONDS, degrade=False,
                    distortion=0.0)
    return root


def test_cli_writes_video_calibration_and_truth(tmp_path, capsys):
    out = _simulate(capsys, tmp_path / "v")
    meta = json.loads((out / "meta.json").read_text())
    assert meta["preset"] == "video" and meta["frames"] == SECONDS * 30 and meta["image_size"] == [W, H]
    cap = cv2.VideoCapture(str(out / "video.mp4"))
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(30.0)
    assert int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == W and int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == H
    cap.release()
    _, count = _frames(out / "video.mp4", set())
    assert count == SECONDS * 30
    names, truth, extra = read_trajectory(out / "groundtruth.csv")
    assert len(names) == count and names[7] == "frame_000007"
    assert np.allclose(extra["time_s"], np.arange(count) / 30.0, atol=1e-6)
    assert np.allclose(truth[0], [1, 0, 0, 0])
    # consecutive frames overlap as 30 fps footage does: a small step, a small rotation
    step = np.hypot(*np.diff(truth[:, 2:], axis=0).T)
    assert 0.005 * H < np.median(step) < 0.03 * H
    cal = load_calibration(out / "calibration.yaml")
    assert cal.model == "plumb_bob" and cal.image_size == (W, H)
    assert cal.distortion[0] == pytest.approx(-0.12) and meta["lens"]["corner_shift_px"] > 5
    # same seed, same bytes
    again = _simulate(capsys, tmp_path / "w")
    assert (again / "video.mp4").read_bytes() == (out / "video.mp4").read_bytes()
    assert (again / "groundtruth.csv").read_bytes() == (out / "groundtruth.csv").read_bytes()


def test_undistorted_frames_are_the_pinhole_survey(survey):
    """Through the calibration the lens video becomes the survey without distortion: patches near the corners
    agree within a fraction of a pixel, where the raw distorted frames are pixels off (so the check can fail)."""
    cal = load_calibration(survey / "lens" / "calibration.yaml")
    assert load_calibration(survey / "pinhole" / "calibration.yaml").is_identity
    lens, _ = _frames(survey / "lens" / "video.mp4", {0, 40})
    pin, _ = _frames(survey / "pinhole" / "video.mp4", {0, 40})
    und = Undistorter(cal)
    p = 64
    corners = [(8, 8), (W - p - 8, 8), (8, H - p - 8), (W - p - 8, H - p - 8)]
    fixed, raw = [], []
    for k in (0, 40):
        undistorted = und(lens[k])
        for x, y in corners:
            ref = pin[k][y:y + p, x:x + p]
            fixed.append(_shift(undistorted[y:y + p, x:x + p], ref))
            raw.append(_shift(lens[k][y:y + p, x:x + p], ref))
    assert np.mean(fixed) < 0.3 and np.max(fixed) < 0.6, fixed
    assert np.mean(raw) > 2.0, raw


def test_truth_carries_one_frame_onto_another(survey):
    """A patch of frame k, mapped by the truth ``0Hk`` into frame 0, shows the same seabed as frame 0 there."""
    names, truth, _ = read_trajectory(survey / "pinhole" / "groundtruth.csv")
    from gapmap.geometry import host

    frames, _ = _frames(survey / "pinhole" / "video.mp4", {0, 12})
    Hk = host.to_matrix(truth[12])
    warped = cv2.warpAffine(frames[12], Hk[:2], (W, H), flags=cv2.INTER_LINEAR)
    c = (Hk @ [(W - 1) / 2, (H - 1) / 2, 1])[:2]
    x, y = int(c[0]) - 32, int(c[1]) - 32
    assert 0 <= x and x + 64 <= W and 0 <= y and y + 64 <= H
    assert _shift(warped[y:y + 64, x:x + 64], frames[0][y:y + 64, x:x + 64]) < 0.3
    off = cv2.warpAffine(frames[12], (Hk @ np.array([[1, 0, 3], [0, 1, 0], [0, 0, 1.0]]))[:2], (W, H))
    assert _shift(off[y:y + 64, x:x + 64], frames[0][y:y + 64, x:x + 64]) > 2.0


def test_run_with_the_calibration_maps_the_video(tmp_path, capsys, survey, jit_cache_dir):
    lens = survey / "lens"
    rc, _, err = gapmap_here(capsys, "run", lens / "video.mp4", "--out", tmp_path / "r", "--calibration",
                             lens / "calibration.yaml", "--every", 3, "--quiet", "--no-pictures", "--set",
                             "keyframes.mode=off", "--set", f"run.jit_cache_dir={jit_cache_dir}")  # every frame a state
    assert rc == 0, err
    rc, _, err = gapmap_here(capsys, "eval", tmp_path / "r", "--truth", lens / "groundtruth.csv")
    assert rc == 0, err
    m = json.loads((tmp_path / "r" / "metrics.json").read_text())
    rep = json.loads((tmp_path / "r" / "report.json").read_text())
    assert rep["camera"]["model"] == "plumb_bob"
    assert m["frames"] == SECONDS * 10 and m["transfer_error"]["mean"] < 1.0, m["transfer_error"]
    _, _, extra = read_trajectory(tmp_path / "r" / "trajectory.csv")
    _, _, truth = read_trajectory(lens / "groundtruth.csv")
    assert np.array_equal(extra["frame"], np.arange(0, SECONDS * 30, 3))
    assert np.allclose(extra["time_s"], truth["time_s"][extra["frame"]], atol=1e-3)  # the container's time stamps


def test_absurd_video_is_one_line(tmp_path):
    p = subprocess.run([sys.executable, "-m", "gapmap", "simulate", tmp_path / "o", "--preset", "video",
                        "--size", "7680x4320", "--duration", "1e7"], cwd=REPO, capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gapmap: ") and "GiB of disk" in lines[0], p.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("args,match", [(["--distortion", "0.9"], "between 0 (none) and 0.3"),
                                         (["--distortion", "0.2", "--size", "200x400"], "cannot be inverted"),
                                         (["--shuffle"], "cannot be shuffled"),
                                         (["--duration", "2", "--frames", "50"], "not both"),
                                         (["--size", "9000x100"], "between 32 and 8192")])
def test_bad_video_options(tmp_path, capsys, args, match):
    rc, _, err = gapmap_here(capsys, "simulate", tmp_path / "o", "--preset", "video", *args)
    assert rc == 2 and match in err, err
    assert not (tmp_path / "o").exists()


def test_the_look_is_gain_offset_noise_rounded():
    """`_Look` (two OpenCV passes over a frame) is the plain formula: blurred frame x light gain x flicker +
    haze offset + the noise field's cut, rounded and saturated to uint8 (within one grey level)."""
    from gapmap._config import load_config
    from gapmap.simulate._video import _Look

    cfg = dict(load_config()["simulate"])
    w, h = 64, 48
    rng = np.random.default_rng(7)
    light = rng.uniform(0.3, 1.1, (h, w)).astype(np.float32)
    look = _Look(w, h, cfg, np.random.default_rng(8), light)
    img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    img[:4] = 255  # saturates
    got = look(img, np.random.default_rng(9))
    r = np.random.default_rng(9)
    flicker = r.uniform(0.92, 1.05)
    dx, dy = r.integers(0, look.pad, 2)
    gain = light[..., None] * np.asarray(cfg["colour_gain_bgr"]) * (1 - cfg["haze"])
    offset = np.asarray(cfg["haze_bgr"]) * 255.0 * cfg["haze"]
    noise = np.random.default_rng(8).normal(0.0, cfg["noise_std"], (h + look.pad, w + look.pad, 3))
    blurred = cv2.GaussianBlur(img, (0, 0), cfg["blur_sigma_px"]).astype(np.float64)
    want = np.clip(blurred * gain * flicker + offset + noise[dy:dy + h, dx:dx + w] + 0.5, 0, 255).astype(np.uint8)
    assert got.dtype == np.uint8 and got.shape == img.shape
    assert np.abs(got.astype(int) - want).max() <= 1 and np.mean(got != want) < 0.01
    assert np.abs(got.astype(int) - blurred).mean() > 5  # the look changes the frame (the check can fail)
