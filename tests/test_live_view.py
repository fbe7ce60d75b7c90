"""The live view as a user meets it: `gapmap run FOLDER --live 0` in a subprocess, its page and event stream read
over HTTP while the survey is mapped (the frame counter and the mosaic grow, a second connection mid-run works,
the final state equals the report and a run without --live), then the page in a real headless browser (Debian's
chromium), the port-in-use refusal, and the map updates of the Python API (`OnlineMapper.subscribe`).
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import REPO, gapmap_here
from gapmap import load_config
from gapmap.io import read_trajectory
from gapmap.live import read_events

POLL_S = 0.1


def _get(url: str, timeout: float = 10.0) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, b""


def _state(base: str) -> dict:
    return json.loads(_get(base + "state.json")[1])


def _events(base: str, stop_after: int | None = None, timeout: float = 240.0) -> list[dict]:
    """The ``state`` events of one connection to ``/events``: ``stop_after`` of them (the browser goes away),
    else until the server closes the stream (the run is done)."""
    return list(read_events(base, stop_after, timeout))


def _mosaic_pixels(base: str) -> int:
    code, body = _get(base + "mosaic.jpg")
    if code != 200:
        return 0
    img = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_GRAYSCALE)
    return int((img > 12).sum())


def find_chromium() -> str | None:
    """Debian's chromium, installed with apt-get where missing (root only; tried once), or None."""
    exe = shutil.which("chromium")
    if exe is None and not _TRIED_INSTALL and shutil.which("apt-get") and hasattr(__import__("os"), "geteuid") \
            and __import__("os").geteuid() == 0:
        _TRIED_INSTALL.append(True)
        if subprocess.run(["apt-get", "install", "-y", "chromium"], capture_output=True, timeout=600).returncode:
            subprocess.run(["apt-get", "update"], capture_output=True, timeout=600)  # stale package lists
            subprocess.run(["apt-get", "install", "-y", "chromium"], capture_output=True, timeout=600)
        exe = shutil.which("chromium")
    return exe


_TRIED_INSTALL: list = []


def chromium() -> str:
    """`find_chromium`, else the test is skipped."""
    exe = find_chromium()
    if exe is None:
        pytest.skip("chromium is not installed and cannot be installed here (apt-get install -y chromium as root)")
    return exe


def _browser(url: str, *extra: str, timeout: float = 90.0, exe: str | None = None) -> subprocess.CompletedProcess:
    """Headless chromium on ``url``. Its virtual time stops while a request is open, so a page following the event
    stream mid-run never finishes loading: mid-run the page is loaded with ``?once`` (draw the state, no stream);
    after the run the stream ends (204) and the page as served is loaded."""
    cmd = [exe or chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--window-size=1280,860",
           "--virtual-time-budget=4000", *extra, url]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


class LiveRun:
    """A ``gapmap run --live 0`` subprocess and what a watcher saw of it while it ran."""

    def __init__(self, images: Path | str, out: Path, jit_dir: Path, *extra: str):
        self.cmd = [sys.executable, "-m", "gapmap", "run", str(images), "--out", str(out), "--quiet", "--live", "0",
                    "--live-linger", "300", "--set", f"run.jit_cache_dir={jit_dir}", *extra]
        self.proc = subprocess.Popen(self.cmd, cwd=REPO, stderr=subprocess.PIPE, text=True)
        self.stderr: list[str] = []
        self.lines = threading.Thread(target=self._read, daemon=True)
        self.url_ready = threading.Event()
        self.done_line = threading.Event()
        self.base = None
        self.lines.start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.stderr.append(line)
            if "live view at " in line and self.base is None:
                self.base = line.split("live view at ", 1)[1].split()[0]
                self.url_ready.set()
            if "shows the final map" in line:
                self.done_line.set()

    def watch(self, exe: str | None = None) -> dict:
        """Poll the state (frames, tiles, mosaic pixels) until the run is done; meanwhile one event stream is read
        for a few events and dropped, and a second one (a reload) is read to its end; with ``exe`` (chromium),
        a browser loads the page once mid-run."""
        assert self.url_ready.wait(120), "".join(self.stderr)
        seen, first, second = [], [], []
        t_first = threading.Thread(target=lambda: first.extend(_events(self.base, stop_after=3)), daemon=True)
        t_first.start()
        t_second = t_dom = None
        dom: list = []
        next_mosaic = 0.0
        deadline = time.monotonic() + 400
        while time.monotonic() < deadline:
            s = _state(self.base)
            px = None
            if time.monotonic() >= next_mosaic:
                px, next_mosaic = _mosaic_pixels(self.base), time.monotonic() + 0.5
            seen.append({"frames": s["frames"], "tiles": len(s["tiles"]), "pixels": px, "final": s["final"],
                         "done": s["done"]})
            if t_second is None and (not t_first.is_alive() or s["frames"] >= 12):
                t_second = threading.Thread(target=lambda: second.extend(_events(self.base)), daemon=True)
                t_second.start()
            if exe is not None and t_dom is None and s["frames"] >= 8:  # a browser loads the page mid-run
                t_dom = threading.Thread(target=lambda: dom.append(
                    (s["frames"], _browser(self.base + "?once=1", "--dump-dom", exe=exe).stdout)), daemon=True)
                t_dom.start()
            if s["done"] is not None:
                break
            assert self.proc.poll() is None, "".join(self.stderr)
            time.sleep(POLL_S)
        t_first.join(60)
        for t in (t_second, t_dom):
            if t is not None:
                t.join(120)
        return {"seen": seen, "first": first, "second": second, "final": _state(self.base), "dom": dom}

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(__import__("signal").SIGINT)
        try:
            return self.proc.wait(60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


@pytest.fixture(scope="module")
def live(tiny_survey, tmp_path_factory, jit_cache_dir):
    out = tmp_path_factory.mktemp("live") / "run"
    exe = find_chromium()  # before the run: on a fresh machine the install takes longer than the run
    run = LiveRun(tiny_survey / "images", out, jit_cache_dir)
    try:
        run.watched = run.watch(exe)
        run.out = out
        yield run
    finally:
        run.rc = run.stop()


@pytest.fixture(scope="module")
def plain_run(tiny_survey, tmp_path_factory, jit_cache_dir):
    """The same folder mapped without --live (in-process: the same code as the command)."""
    from gapmap._run import run_mapping

    out = tmp_path_factory.mktemp("plain") / "run"
    cfg = load_config(None, [f"run.jit_cache_dir={jit_cache_dir}"])
    run_mapping(tiny_survey / "images", out, cfg, render=False)
    return out


def test_live_run_grows_and_ends_with_the_report(live):
    w = live.watched
    frames = [s["frames"] for s in w["seen"]]
    assert frames == sorted(frames), "the frame counter never goes back"
    assert len(set(frames)) >= 3 and frames[-1] == 36
    pixels = [s["pixels"] for s in w["seen"] if s["pixels"]]
    assert len(pixels) >= 2 and pixels[-1] > pixels[0], "the mosaic grows while frames come"
    rep = json.loads((live.out / "report.json").read_text())
    fin = w["final"]
    assert fin["final"] and fin["done"]["complete"] and rep["complete"]
    assert fin["frames"] == rep["frames"] == 36
    assert fin["piece_count"] == rep["components"] and fin["pieces"] == rep["component_sizes"]
    for key in ("successfully_matched_pairs", "virtual_links_added", "virtual_links_removed", "corrections"):
        assert fin["counters"][key] == rep[key], key
    # the page's trajectory is the run's
    names, params, extra = read_trajectory(live.out / "trajectory.csv")
    assert np.allclose(np.asarray(fin["poses"]), params, atol=1e-9)
    assert fin["components"] == list(extra["component"])
    assert fin["coverage"]["area_px"] > 0 and len(fin["ellipses"]) == 36
    assert (live.out / "coverage.png").is_file()


def test_event_streams_survive_a_reload(live):
    w = live.watched
    assert len(w["first"]) == 3, "the first connection read its events, then went away"
    second = w["second"]
    assert second, "a connection opened mid-run gets the stream"
    assert second[0]["frames"] < 36 or len(second) == 1
    assert second[-1]["final"] and second[-1]["done"]["complete"] and second[-1]["frames"] == 36
    versions = [e["version"] for e in second]
    assert versions == sorted(versions) and len(set(versions)) == len(versions)
    # after the run: the final map stays served, the stream tells browsers to stop reconnecting
    assert _get(live.watched and live.base + "events")[0] == 204
    assert _state(live.base)["frames"] == 36
    tiles = _state(live.base)["tiles"]
    i, j, v = tiles[0]
    code, body = _get(f"{live.base}tile/{i}_{j}.jpg?v={v}")
    assert code == 200 and body[:2] == b"\xff\xd8"
    assert _get(live.base + "coverage.png")[1][:4] == b"\x89PNG"


def test_live_final_state_equals_a_run_without_live(live, plain_run):
    fin = live.watched["final"]
    names, params, extra = read_trajectory(plain_run / "trajectory.csv")
    rep = json.loads((plain_run / "report.json").read_text())
    assert fin["frames"] == len(names) == rep["frames"]
    assert np.allclose(np.asarray(fin["poses"]), params, atol=1e-6)
    assert fin["pieces"] == rep["component_sizes"]
    links = sorted(map(tuple, fin["links"]))
    rows = json.loads((live.out / "report.json").read_text())
    assert len(links) == rows["successfully_matched_pairs"] == rep["successfully_matched_pairs"]


def test_the_page_in_a_headless_browser(live, tmp_path):
    """What a person sees: the counters, the pieces, the mosaic tiles and the latest frame; mid-run and at the end."""
    chromium()
    (at, mid), = live.watched["dom"]
    shown = int(mid.split('<b id="frames">', 1)[1].split("<", 1)[0])
    assert at <= shown <= 36 and 'src="/tile/' in mid and 'src="/latest.jpg?v=' in mid, mid[-2000:]
    p = _browser(live.base, "--dump-dom")
    dom = p.stdout
    assert '<b id="frames">36</b>' in dom, dom[-2000:]
    rep = json.loads((live.out / "report.json").read_text())
    assert f'<b id="pieces">{rep["components"]}</b>' in dom
    assert dom.count('src="/tile/') >= 1 and 'src="/latest.jpg?v=' in dom
    assert "run complete: final map" in dom
    for n, size in enumerate(rep["component_sizes"]):
        assert f"piece {n}: <b>{size}</b>" in dom
    shot = tmp_path / "live.png"
    _browser(live.base, f"--screenshot={shot}")
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (860, 1280)
    map_area = img[40:, : 1280 - 300]
    assert map_area.std() > 10, "the map area shows a picture, not a blank page"


def test_ctrl_c_ends_the_lingering_view(live):
    assert live.done_line.wait(30)
    assert live.stop() == 0
    assert "Traceback" not in "".join(live.stderr)


def test_port_in_use_is_one_line_before_mapping(tiny_survey, tmp_path, capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        out = tmp_path / "out"
        rc, _, err = gapmap_here(capsys, "run", tiny_survey / "images", "--out", out, "--live", port)
    assert rc == 2
    assert err.strip().count("\n") == 0 and f"port {port} on 127.0.0.1 is in use" in err, err
    assert not out.exists()
    rc, _, err = gapmap_here(capsys, "run", tiny_survey / "images", "--out", out, "--live-linger", "3")
    assert rc == 2 and "--live-linger needs --live" in err and not out.exists()


# ------------------------------------------------------------------------------------------ the Python API
@pytest.fixture(scope="module")
def frames(tiny_survey):
    from gapmap import open_frames

    return [(fr.image, fr.name) for fr in open_frames(tiny_survey / "images", end=14)]


def test_subscribe_reader_that_never_reads_loses_nothing(frames, jit_cache_dir):
    from gapmap import OnlineMapper
    from gapmap._run import enable_jit_cache

    cfg = load_config(None, [f"run.jit_cache_dir={jit_cache_dir}"])
    enable_jit_cache(cfg)
    m = OnlineMapper(cfg)
    idle = m.subscribe(preview_px=64)      # never read until the end
    got = []
    slow = m.subscribe(callback=lambda u: (got.append(u), time.sleep(0.2)))
    for image, name in frames:
        m.add_frame(image, name)
    m.finish()
    slow.join(30)
    u = idle.get(timeout=1)
    assert idle.received == len(frames) + 1 and u.coalesced == len(frames)  # one merged update
    assert u.final and list(u.new_frames) == list(range(len(frames)))
    assert sorted(u.previews) == list(range(len(frames))) and max(u.previews[0].shape[:2]) == 64
    assert len(u.new_pairs) == len(m.pairs) and np.array_equal(u.poses, m.trajectory())
    assert u.pieces == np.bincount(m.components()).tolist()
    assert len(u.centre_cov_frames) == len(frames)
    # the slow reader skipped states but no frame or link, and ends with the final one
    assert got[-1].final and np.array_equal(got[-1].poses, m.trajectory())
    assert sorted(int(k) for g in got for k in g.new_frames) == list(range(len(frames)))
    assert sum(len(g.new_pairs) for g in got) == len(m.pairs)
    assert sum(g.coalesced for g in got) + len(got) == len(frames) + 1
    assert list(slow) == [] and idle.get(timeout=0.1) is None
    idle.close()


def test_a_resumed_mapper_gives_its_map_first_then_only_what_is_new(frames, jit_cache_dir):
    from gapmap import OnlineMapper
    from gapmap._run import enable_jit_cache

    cfg = load_config(None, [f"run.jit_cache_dir={jit_cache_dir}"])
    enable_jit_cache(cfg)
    before = OnlineMapper(cfg)
    for image, name in frames[:10]:
        before.add_frame(image, name)
    m = OnlineMapper(cfg)
    m.load_state_dict(before.state_dict())
    sub = m.subscribe()
    u = sub.get(timeout=1)
    assert u is not None and u.frame == -1 and u.frames == 10 and list(u.new_frames) == list(range(10))
    assert len(u.new_pairs) == len(m.pairs) > 0 and np.array_equal(u.poses, m.trajectory())
    assert list(u.centre_cov_frames) == list(range(10)) and u.counters == m.counts
    m.add_frame(*frames[10])
    v = sub.get(timeout=1)
    assert v.frame == 10 and list(v.new_frames) == [10] and len(u.new_pairs) + len(v.new_pairs) == len(m.pairs)
    sub.close()


def test_a_resumed_live_run_shows_the_frames_mapped_before(tiny_survey, tmp_path, jit_cache_dir):
    """``--resume --live``: the page shows the map of the frames mapped before the resume (trajectory, counters,
    and their pictures in the mosaic, read again from the input), then the new ones."""
    from gapmap._run import run_mapping

    out = tmp_path / "run"
    cfg = load_config(None, [f"run.jit_cache_dir={jit_cache_dir}"])
    assert run_mapping(tiny_survey / "images", out, cfg, stop_after=20, render=False)["frames"] == 20
    run = LiveRun(tiny_survey / "images", out, jit_cache_dir, "--resume", "--no-pictures")
    try:
        assert run.url_ready.wait(120), "".join(run.stderr)
        events = _events(run.base)
        final = _state(run.base)
        pixels = _mosaic_pixels(run.base)
    finally:
        assert run.stop() == 0, "".join(run.stderr)
    rep = json.loads((out / "report.json").read_text())
    shown = [e["frames"] for e in events if e["frames"]]
    assert shown and min(shown) >= 20 and final["frames"] == rep["frames"] == 36
    for key in ("successfully_matched_pairs", "unsuccessful_attempts", "virtual_links_added"):
        assert final["counters"][key] == rep[key], key
    assert len(final["links"]) == rep["successfully_matched_pairs"]
    # the mosaic covers what the trajectory covers: the first 20 frames are drawn too
    covered = final["coverage"]["area_px"] * final["scale"] ** 2
    assert pixels >= 0.9 * covered, (pixels, covered)


def test_moved_frames_and_merging():
    from gapmap._updates import moved_frames

    old = np.array([[1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 10.0, 0.0], [1.0, 0.0, 20.0, 0.0]])
    new = old.copy()
    new[1, 2] += 0.3          # under the 0.5 px tolerance
    new[2, 1] += 0.01         # 0.01 rad at a 320 px corner radius: ~3 px
    assert list(moved_frames(old, new, (512, 384))) == [2]
    assert list(moved_frames(old[:2], new, (512, 384))) == []
