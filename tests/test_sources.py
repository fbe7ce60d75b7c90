"""Live input through `gapmap run`, as a user runs it (subprocesses): an MJPEG stream over HTTP that this test
serves itself from 127.0.0.1, the drop policy under a source faster than the mapper, a folder written while the
run maps it (``--follow``), a live run ended by SIGINT, and the bad-input lines. The reader thread's own
behaviour (order, drops, errors) is tested in-process on small frames.

The stream is the first 20 frames of the ``tiny`` survey (conftest), JPEG-encoded once; the folder run maps the
same JPEG files, so both runs see the same pixels up to the two JPEG decoders (FFmpeg's and libjpeg's).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import REPO, gapmap_here
from mjpeg_server import MJPEGServer

from gapmap.io import Frame, read_trajectory
from gapmap.io._sources import FrameReader, live_kind

N = 20


def gapmap(*args, jit_dir=None, timeout=300, check=True):
    cmd = [sys.executable, "-m", "gapmap", *map(str, args)]
    if jit_dir is not None:
        cmd += ["--set", f"run.jit_cache_dir={jit_dir}"]
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout)
    if check and p.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} -> {p.returncode}\n{p.stderr[-3000:]}")
    return p


@pytest.fixture(scope="module")
def jpegs(tiny_survey, tmp_path_factory):
    """The first N frames of the tiny survey as JPEG files (what the stream serves, byte for byte)."""
    d = tmp_path_factory.mktemp("jpegs")
    for src in sorted((tiny_survey / "images").iterdir())[:N]:
        cv2.imwrite(str(d / f"{src.stem}.jpg"), cv2.imread(str(src)), [cv2.IMWRITE_JPEG_QUALITY, 95])
    return d


def _traj(out: Path) -> dict:
    """``trajectory.csv`` as columns: ``filename``, ``s``, ``theta``, ``tx``, ``ty``, ``frame``, ..."""
    names, params, extra = read_trajectory(out / "trajectory.csv")
    return {"filename": names, **dict(zip(("s", "theta", "tx", "ty"), params.T)), **extra}


def test_mjpeg_stream_maps_like_the_folder(jpegs, tmp_path, jit_cache_dir):
    files = sorted(jpegs.iterdir())
    with MJPEGServer(files, cut=True) as server:  # the stream stops in the middle of a frame
        p = gapmap("run", server.url, "--out", tmp_path / "live", "--set", "live.drop_policy=keep_all",
                   "--set", "live.read_timeout_s=3", "--set", "keyframes.mode=off", jit_dir=jit_cache_dir)
    rep = json.loads((tmp_path / "live" / "report.json").read_text())
    assert rep["complete"] and rep["frames"] == N and rep["frames_received"] == N and rep["frames_dropped"] == 0
    assert rep["drop_policy"] == "keep_all" and "stream" in rep["input_ended"]
    assert f"frames received {N}, mapped {N}, dropped 0" in p.stderr
    said = [line for line in p.stderr.splitlines() if "frames that arrived" in line]
    assert len(said) == 1 and "the stream stopped" in said[0] and "mapping the 20 frames" in said[0]
    # the mapped frames are kept (the stream cannot be read again), in order, the mosaic drawn from them
    recorded = sorted((tmp_path / "live" / "frames").iterdir())
    assert [f.name for f in recorded] == [f"frame_{k:06d}.png" for k in range(N)]
    for got, sent in zip(recorded, files):  # FFmpeg's JPEG decoder and colour conversion differ by a few levels
        assert np.abs(cv2.imread(str(got)).astype(int) - cv2.imread(str(sent))).mean() < 2.0
    assert (tmp_path / "live" / "mosaic.png").stat().st_size > 0
    # the same frames from a folder map to the same trajectory
    gapmap("run", tmp_path / "live" / "frames", "--out", tmp_path / "folder", "--quiet", "--no-pictures",
           jit_dir=jit_cache_dir)
    live, folder = _traj(tmp_path / "live"), _traj(tmp_path / "folder")
    np.testing.assert_array_equal(live["frame"], folder["frame"])
    np.testing.assert_array_equal(live["component"], folder["component"])
    assert live["time_s"][0] == 0.0 and (np.diff(live["time_s"]) >= 0).all()
    for k in ("s", "theta"):
        np.testing.assert_allclose(live[k], folder[k], atol=1e-6)
    for k in ("tx", "ty"):
        np.testing.assert_allclose(live[k], folder[k], atol=1e-3)


def test_fast_stream_drops_and_the_newest_wins(jpegs, tmp_path, jit_cache_dir):
    files = sorted(jpegs.iterdir()) * 3  # 60 frames at 60 fps: one second, faster than the mapper's first frames
    with MJPEGServer(files, fps=60) as server:
        gapmap("run", server.url, "--out", tmp_path / "r", "--quiet", "--no-pictures", "--set", "keyframes.mode=off",
               jit_dir=jit_cache_dir)
    rep = json.loads((tmp_path / "r" / "report.json").read_text())
    frames = _traj(tmp_path / "r")["frame"]
    assert rep["drop_policy"] == "newest" and rep["frames_received"] == len(files)
    assert rep["frames_dropped"] > 0
    assert rep["frames"] + rep["frames_dropped"] + len(rep["skipped_frames"]) == rep["frames_received"]
    assert len(frames) == rep["frames"] and (np.diff(frames) >= 1).all()
    assert len(set(range(len(files))) - set(frames)) == rep["frames_dropped"]  # a dropped frame keeps its number
    assert frames[-1] == len(files) - 1  # the last frame that arrived is mapped: the newest wins


def test_a_resumed_live_run_counts_the_frames_and_drops_of_every_session(jpegs, tmp_path, jit_cache_dir):
    """The checkpoint keeps the input's counts: after ``--resume`` on the same stream URL, report.json counts the
    frames received and dropped by both sessions (a checkpoint without them reads as none)."""
    files = sorted(jpegs.iterdir()) * 3  # 60 frames at 60 fps, twice
    out, args = tmp_path / "r", ("--quiet", "--no-pictures", "--set", "keyframes.mode=off")
    with MJPEGServer(files, fps=60) as server:
        gapmap("run", server.url, "--out", out, *args, jit_dir=jit_cache_dir)
    first = json.loads((out / "report.json").read_text())
    assert first["frames_received"] == len(files)
    with MJPEGServer(files, fps=60, port=int(server.url.split(":")[2].split("/")[0])) as again:
        assert again.url == server.url
        gapmap("run", server.url, "--out", out, "--resume", *args, jit_dir=jit_cache_dir)
    rep = json.loads((out / "report.json").read_text())
    assert rep["frames_received"] == 2 * len(files) and rep["frames_dropped"] >= first["frames_dropped"]
    assert rep["frames"] + rep["frames_dropped"] + len(rep["skipped_frames"]) == rep["frames_received"]
    assert rep["frames"] > first["frames"]


def test_follow_maps_files_as_they_are_written(jpegs, tmp_path, jit_cache_dir):
    watched = tmp_path / "incoming"
    watched.mkdir()
    files = sorted(jpegs.iterdir())[:8]

    def writer():
        for f in files:  # each file written in three parts, as a camera's recorder does
            data = f.read_bytes()
            with open(watched / f.name, "wb") as out:
                for part in np.array_split(np.frombuffer(data, np.uint8), 3):
                    out.write(part.tobytes())
                    out.flush()
                    time.sleep(0.04)
            time.sleep(0.2)

    t = threading.Thread(target=writer)
    t.start()
    try:
        p = gapmap("run", watched, "--follow", "--out", tmp_path / "r", "--no-pictures", "--set", "live.quiet_s=4",
                   "--set", "live.poll_s=0.1", jit_dir=jit_cache_dir)
    finally:
        t.join()
    rep = json.loads((tmp_path / "r" / "report.json").read_text())
    traj = _traj(tmp_path / "r")
    assert rep["complete"] and rep["skipped_frames"] == []
    assert rep["frames_received"] == len(files) == rep["frames"] + rep["frames_dropped"]
    assert list(traj["filename"]) == sorted(traj["filename"])  # name order
    assert "no new file in" in p.stderr and "for 4 s" in p.stderr
    assert not (tmp_path / "r" / "frames").exists()  # the files stay where they are


def test_sigint_ends_a_live_run_with_every_output(jpegs, tmp_path, jit_cache_dir):
    watched = tmp_path / "incoming"
    watched.mkdir()
    for f in sorted(jpegs.iterdir())[:5]:
        shutil.copy(f, watched / f.name)
    cmd = [sys.executable, "-m", "gapmap", "run", str(watched), "--follow", "--out", str(tmp_path / "r"),
           "--set", "live.quiet_s=0", "--set", "live.poll_s=0.1", "--set", "live.drop_policy=keep_all",
           "--set", f"run.jit_cache_dir={jit_cache_dir}"]
    env = {**os.environ, "GAPMAP_TEST_PAUSE_AT": "frame@5"}  # held after the 5th frame until the signal
    proc = subprocess.Popen(cmd, cwd=REPO, stderr=subprocess.PIPE, text=True, env=env)
    try:
        for line in proc.stderr:
            if "gapmap-test: paused at frame@5" in line:
                break
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=240)
    finally:
        proc.kill()
    assert proc.returncode == 0, err[-2000:]
    assert "SIGINT: the live input ends here" in err
    rep = json.loads((tmp_path / "r" / "report.json").read_text())
    assert rep["complete"] and rep["frames"] == 5 and rep["input_ended"] == "SIGINT"
    for name in ("trajectory.csv", "pairs.csv", "mosaic.png", "trajectory.png"):
        assert (tmp_path / "r" / name).is_file()
    assert (tmp_path / "r" / "checkpoint" / "mapper.npz").is_file()
    # --resume keeps the map and goes on with the files that came since
    for f in sorted(jpegs.iterdir())[5:8]:
        shutil.copy(f, watched / f.name)
    gapmap("run", watched, "--follow", "--out", tmp_path / "r", "--resume", "--quiet", "--no-pictures",
           "--set", "live.quiet_s=2", "--set", "live.poll_s=0.1", "--set", "live.drop_policy=keep_all",
           jit_dir=jit_cache_dir)
    traj = _traj(tmp_path / "r")
    assert list(traj["frame"]) == list(range(8))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("args, line", [
    (["http://127.0.0.1:{port}/stream.mjpg"], "stream cannot be opened: http://127.0.0.1:"),
    (["/dev/video97"], "camera device /dev/video97 not found"),
    (["{tmp}/nowhere", "--follow"], "--follow: folder not found:"),
    (["gst:videotestsrc ! appsink"], None),
    (["{tmp}/still.png", "--realtime"], "--realtime reads a video at its frame rate"),
    (["camera:0", "--every", "2"], "--every selects frames of a finished input"),
])
def test_bad_live_input_is_one_line(capsys, tmp_path, args, line):
    """Through the CLI entry point in-process (the same code as the command, without a start-up per case)."""
    from gapmap.io._sources import gstreamer_available

    if line is None:
        if gstreamer_available():
            pytest.skip("this OpenCV has GStreamer: the line for its absence cannot show")
        line = "gst: pipelines need OpenCV built with GStreamer"
    cv2.imwrite(str(tmp_path / "still.png"), np.zeros((48, 64), np.uint8))
    args = [a.format(port=_free_port(), tmp=tmp_path) for a in args]
    rc, _, err = gapmap_here(capsys, "run", *args, "--out", tmp_path / "out", "--set", "live.open_timeout_s=5")
    err = err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and line in err[0], err
    assert not (tmp_path / "out").exists()


# -- the reader thread, in-process ----------------------------------------------------------------------------

class _Slow:
    """A source of ``n`` tiny frames, each after ``dt`` seconds (a stand-in for a camera)."""

    live = True

    def __init__(self, n, dt=0.0):
        self.n, self.dt = n, dt
        self.stopped = False

    def stop(self):
        self.stopped = True

    def __iter__(self):
        for k in range(self.n):
            if self.stopped:
                return
            time.sleep(self.dt)
            yield Frame(k, f"frame_{k:06d}", np.full((2, 2), k % 256, np.uint8), k * self.dt)


def test_reader_keeps_every_frame_in_order_when_asked():
    got = [fr.index for fr in FrameReader(_Slow(50), depth=3, policy="keep_all")]
    assert got == list(range(50))


def test_reader_drops_all_but_the_newest_under_a_slow_consumer():
    reader = FrameReader(_Slow(40, 0.002), policy="newest")
    got = []
    for fr in reader:
        got.append(fr.index)
        time.sleep(0.02)  # a mapper ten times slower than the source
    assert got[-1] == 39 and got == sorted(got)
    assert reader.received == 40 and reader.dropped == 40 - len(got) > 0


def test_a_resumed_reader_counts_on_from_the_checkpoint_and_an_older_one_reads_as_none():
    counts = {"frames_received": 7, "frames_dropped": 3}
    live = FrameReader(_Slow(5), policy="newest")
    live.continue_after([], [], counts)
    old = FrameReader(_Slow(5), policy="newest")
    old.continue_after([], [], None)  # a checkpoint from before the counts were kept
    replayed = FrameReader(type("Finished", (_Slow,), {"live": False})(5), depth=0)
    replayed.continue_after([], [], counts)  # a finished input is read again from its start: counted again
    for r in (live, old, replayed):
        list(r)
    assert live.counts()["frames_received"] == 12 and live.counts()["frames_dropped"] >= 3
    assert old.counts()["frames_received"] == 5 and replayed.counts() == {"frames_received": 5, "frames_dropped": 0}


def test_reader_raises_the_source_error_in_the_consumer():
    def broken():
        yield Frame(0, "a", np.zeros((2, 2), np.uint8), None)
        raise OSError("disk gone")

    class Src:
        def __iter__(self):
            return broken()

    with pytest.raises(OSError, match="disk gone"):
        list(FrameReader(Src()))


def test_live_kinds():
    assert live_kind("/dev/video0") == live_kind("camera:2") == "camera"
    assert live_kind("rtsp://cam/1") == live_kind("http://h/x.mjpg") == live_kind("udp://@:5000") == "stream"
    assert live_kind("gst:videotestsrc ! appsink") == "gstreamer"
    assert live_kind("dive.mp4") is None and live_kind("frames/", follow=True) == "follow"


def test_force_moves_a_live_runs_frames_aside_and_never_a_users_file(tmp_path):
    from gapmap._outdir import OutputFolder
    from gapmap._run import RUN_FILES

    for extra in (None, "notes.txt"):
        out = tmp_path / f"r-{extra}"
        first = OutputFolder(out, "run", {"run": 1}, RUN_FILES, claims=True)
        first.claim("frames")
        (out / "frames").mkdir()
        cv2.imwrite(str(out / "frames" / "frame_000000.png"), np.zeros((4, 4), np.uint8))
        if extra:
            (out / "frames" / extra).write_text("mine")
        first.release()
        again = OutputFolder(out, "run", {"run": 2}, RUN_FILES, force=True, claims=True)
        assert (out / "frames").exists() == bool(extra)  # gapmap's frames go aside; a folder with a user's file stays
        again.restore()  # the new run mapped nothing: everything is back
        assert (out / "frames" / "frame_000000.png").is_file()


def test_the_live_view_of_an_mjpeg_stream_shows_what_the_run_reports(jpegs, tmp_path, jit_cache_dir):
    """The issue's whole path: a stream the test serves, `gapmap run URL --live`, the page's state while the frames
    arrive and at the end against report.json and trajectory.csv; Ctrl-C ends the lingering view (exit 0)."""
    from test_live_view import LiveRun

    out = tmp_path / "live"
    with MJPEGServer(sorted(jpegs.iterdir()), fps=10) as server:
        run = LiveRun(server.url, out, jit_cache_dir, "--set", "live.drop_policy=keep_all", "--set",
                      "live.read_timeout_s=3", "--set", "keyframes.mode=off")
        try:
            watched = run.watch()
            assert run.done_line.wait(60), "".join(run.stderr)
        finally:
            code = run.stop()
    assert code == 0 and "Traceback" not in "".join(run.stderr), "".join(run.stderr)
    grew = [s["frames"] for s in watched["seen"]]
    assert grew == sorted(grew) and len(set(grew)) > 2  # the page followed the frames as they arrived
    rep = json.loads((out / "report.json").read_text())
    names, params, _ = read_trajectory(out / "trajectory.csv")
    fin = watched["final"]
    assert rep["frames"] == N == fin["frames"] == len(names) and rep["frames_received"] == N
    assert fin["pieces"] == rep["component_sizes"]
    assert np.allclose(np.asarray(fin["poses"]), params, atol=1e-6)
