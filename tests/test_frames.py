"""Frame numbers and times in the outputs (INTERFACE.md, Files): ``frame`` is each mapped frame's index among ALL
frames of the input, whatever ``--every`` / ``--start`` / ``--end`` select, ``time_s`` a video frame's
presentation time, and ``--start`` / ``--end`` take frame numbers, seconds and clock times.

Two mapping runs (the tiny survey at ``--every 2``, stopped and resumed; a second of a video written here from its
frames), the rest on the loader and the CLI's refusals.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

import gapmap
from gapmap import load_config
from gapmap._run import run_mapping
from gapmap.evaluation import errors_against_truth, rebase
from gapmap.io import open_frames, read_pairs, read_trajectory
from gapmap.io._loaders import parse_position

from conftest import SPARUS_VIDEO, gapmap_here

FPS = 10.0




@pytest.fixture(scope="module")
def video(tiny_survey, tmp_path_factory):
    """The tiny survey's 36 frames as a 10 fps video (mp4v, else MJPG in an AVI: whichever this OpenCV writes)."""
    d = tmp_path_factory.mktemp("video")
    frames = [f.image for f in open_frames(tiny_survey / "images")]
    h, w = frames[0].shape[:2]
    for name, codec in (("survey.mp4", "mp4v"), ("survey.avi", "MJPG")):
        writer = cv2.VideoWriter(str(d / name), cv2.VideoWriter_fourcc(*codec), FPS, (w, h))
        if writer.isOpened():
            for img in frames:
                writer.write(img if img.ndim == 3 else cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
            writer.release()
            return d / name
    pytest.fail("OpenCV writes neither mp4v nor MJPG video here")


# ---- the loader ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("text, value", [
    ("120", 120), (" 7 ", 7), ("12.5s", 12.5), ("3s", 3.0), ("00:00:01", 1.0), ("01:30", 90.0),
    ("1:02:03.25", 3723.25), ("00:00:01.5", 1.5), ("90:00", 5400.0), (4, 4), (2.5, 2.5)])
def test_positions_are_frames_seconds_or_clock_times(text, value):
    got = parse_position(text, "start")
    assert got == value and type(got) is type(value)


@pytest.mark.parametrize("text, match", [
    ("infs", "finite"), ("1e400s", "finite"), ("nans", "finite"), (float("inf"), "finite"),
    ("-1", "negative"), ("-2s", "negative"), (-3, "negative"), ("12.5", "write 12.5s"),
    ("00:61", "below 60"), ("1:60:00", "below 60"), ("abc", "frame number"), ("1:2:3:4", "frame number")])
def test_bad_positions_are_one_line(text, match):
    with pytest.raises(gapmap.InputError, match=match) as e:
        parse_position(text, "start")
    assert "\n" not in str(e.value)


def test_index_counts_every_file_of_a_folder(tiny_survey):
    src = open_frames(tiny_survey / "images", every=3, start=4, end=20)
    frames = list(src)
    assert [f.index for f in frames] == list(range(4, 20, 3))
    assert [f.name for f in frames] == [f"frame_{k:05d}.png" for k in range(4, 20, 3)]
    assert all(f.time_s is None for f in frames)


def test_video_frames_carry_their_index_and_time(video):
    frames = list(open_frames(video, every=4, start=3))
    assert [f.index for f in frames] == list(range(3, 36, 4))
    assert [f.name for f in frames] == [f"frame_{k:06d}" for k in range(3, 36, 4)]
    assert np.allclose([f.time_s for f in frames], np.arange(3, 36, 4) / FPS, atol=1e-3, rtol=0)
    # a time range: [1 s, 2 s) at 10 fps is frames 10..19
    assert [f.index for f in open_frames(video, start="00:00:01", end="00:02")] == list(range(10, 20))
    assert [f.index for f in open_frames(video, start="1.5s", end=25)] == list(range(15, 25))
    with pytest.raises(gapmap.InputError, match="after start"):
        open_frames(video, start="00:00:02", end="00:00:01")


@pytest.mark.real_data(SPARUS_VIDEO)
def test_real_video_times_are_the_containers_time_stamps():
    """The AUV video's time stamps: 5 fps (200 ms apart) up to frame 19, then 400 ms apart (what OpenCV's FFmpeg
    reads from the container, not ``k / fps``)."""
    t = np.array([f.time_s for f in open_frames(SPARUS_VIDEO)])
    assert len(t) == 22 and t[0] == 0.0 and np.all(np.diff(t) > 0)
    assert np.allclose(np.diff(t[:20]), 0.2, atol=1e-3) and np.allclose(np.diff(t[19:]), 0.4, atol=1e-3)


# ---- runs ---------------------------------------------------------------------------------------------------

def test_every_second_frame_keeps_the_input_numbers_through_a_resume(tiny_survey, tmp_path, capsys):
    """``--every 2``: rows 0, 2, 4 ...; pairs in the same numbers; stopped after 7 frames and resumed from the
    checkpoint; ``gapmap eval`` against the FULL truth gives the errors of the matching truth rows."""
    out, cfg = tmp_path / "every2", load_config()
    part = run_mapping(tiny_survey / "images", out, cfg, every=2, stop_after=7, render=False)
    assert part["complete"] is False
    names, _, extra = read_trajectory(out / "trajectory.csv")
    assert list(extra["frame"]) == list(range(0, 14, 2))  # the partial table too
    rc, _, err = gapmap_here(capsys, "run", tiny_survey / "images", "--out", out, "--every", 2, "--resume", "--quiet",
                          "--no-pictures")
    assert rc == 0, err
    names, est, extra = read_trajectory(out / "trajectory.csv")
    assert list(extra["frame"]) == list(range(0, 36, 2)) and "time_s" not in extra
    assert names == [f"frame_{k:05d}.png" for k in range(0, 36, 2)]
    pairs = read_pairs(out / "pairs.csv")
    assert pairs and all(p["i"] % 2 == 0 and p["j"] % 2 == 0 and 0 <= p["i"] < 36 and 0 <= p["j"] < 36
                         for p in pairs)
    consecutive = {(p["i"], p["j"]) for p in pairs if p["kind"] == "consecutive"}
    assert consecutive == {(k, k + 2) for k in range(0, 34, 2)}
    rep = json.loads((out / "report.json").read_text())
    for piece in rep.get("unattached", []):
        assert all(k % 2 == 0 for k in piece["members"])

    assert gapmap_here(capsys, "eval", out, "--truth", tiny_survey / "groundtruth.csv")[0] == 0
    metrics = json.loads((out / "metrics.json").read_text())
    tnames, truth, textra = read_trajectory(tiny_survey / "groundtruth.csv")
    rows = np.searchsorted(textra["frame"], extra["frame"])
    assert [tnames[k] for k in rows] == names
    w, h = rep["image_size"]
    expect = errors_against_truth(est, rebase(truth[rows]), w, h, extra["component"])
    assert metrics["frames"] == 18
    for key in ("centre_error", "transfer_error", "mosaic_error"):
        for stat in ("mean", "max"):
            assert metrics[key][stat] == pytest.approx(expect[key][stat], rel=1e-9, abs=1e-9)


def test_a_second_of_video_maps_its_frames_with_their_numbers_and_times(video, tiny_survey, tmp_path, capsys):
    out = tmp_path / "second"
    rc, _, err = gapmap_here(capsys, "run", video, "--out", out, "--start", "00:00:01", "--end", "00:00:02",
                          "--quiet", "--no-pictures", "--set", "keyframes.mode=off")  # every frame a state
    assert rc == 0, err
    names, _, extra = read_trajectory(out / "trajectory.csv")
    header = (out / "trajectory.csv").read_text().splitlines()[0].split(",")
    assert header[:7] == ["frame", "filename", "s", "theta", "tx", "ty", "time_s"]
    assert list(extra["frame"]) == list(range(10, 20))
    assert names == [f"frame_{k:06d}" for k in range(10, 20)]
    assert np.allclose(extra["time_s"], extra["frame"] / FPS, atol=1e-3, rtol=0)
    assert all(10 <= p["i"] < 20 and 10 <= p["j"] < 20 for p in read_pairs(out / "pairs.csv"))
    # the video's names are not the truth's: gapmap eval lines the rows up by frame
    assert gapmap_here(capsys, "eval", out, "--truth", tiny_survey / "groundtruth.csv")[0] == 0
    assert json.loads((out / "metrics.json").read_text())["frames"] == 10


@pytest.mark.parametrize("start, end", [("infs", None), ("1e400s", None), ("-1", None), ("-0.5s", None),
                                        ("00:00:02", "00:00:01"), ("2.5", None), ("00:99", None), (None, "0s")])
def test_bad_ranges_of_a_video_are_one_line_exit_2(video, tmp_path, capsys, start, end):
    args = ["run", video, "--out", tmp_path / "out"]
    args += ["--start", start] if start is not None else []
    args += ["--end", end] if end is not None else []
    rc, _, err = gapmap_here(capsys, *args)
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("gapmap: ") and "Traceback" not in err, err
    assert not (tmp_path / "out").exists()
