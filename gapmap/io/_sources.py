"""Frame sources that are still arriving, and the reader thread every `gapmap run` reads its frames through.

Live inputs of ``gapmap run INPUT`` (`live_kind` tells them from files):

- a camera: ``/dev/video0`` (a V4L2 device) or ``camera:0`` (OpenCV's camera index, any platform);
- a network stream OpenCV's FFmpeg backend opens: ``rtsp://``, ``rtsps://``, ``rtmp://``, ``udp://``, ``tcp://``,
  ``srt://``, ``http(s)://`` (an MJPEG ``multipart/x-mixed-replace`` stream, HLS, ...);
- a GStreamer pipeline ``gst:PIPELINE`` ending in ``appsink``, where this OpenCV is built with GStreamer
  (`gstreamer_available`; else one line says so);
- ``--follow FOLDER``: a folder frames are still being written into. Files are taken in name order once fully
  written (their size held still over one ``live.poll_s`` and they decode); the input ends after
  ``live.quiet_s`` without a new file.

Each is a `LiveSource`: a `FrameSource` (same ``Frame(index, name, image, time_s)``, calibration, size checks,
``skipped``) that is read once, as it arrives. ``index`` counts every frame the source delivered, the dropped
ones too; ``name`` is ``frame_000123`` (that index; ``--follow``: the file name); ``time_s`` is the arrival time
in seconds from the first frame. The first frame is read at opening, so a camera, URL or pipeline that cannot be
opened, or gives nothing within ``live.open_timeout_s``, is one `InputError` line before anything is written. A
stream that gives no frame for ``live.read_timeout_s`` (or ends) has stopped: ``ended`` says why, and the run maps
what arrived. `LiveSource.stop` ends it from another thread (Ctrl-C: `FrameReader.end_on_signal`).

`FrameReader` decodes ahead in a thread (``run.read_ahead`` frames, so decoding overlaps mapping) for every input,
and applies the drop policy of a live input (``live.drop_policy``; ``--realtime`` reads a video at its own frame
rate the same way): ``newest`` keeps one frame waiting and a newer one replaces it (the replaced frame is dropped
and counted), ``keep_all`` makes the reader wait. Iterating a `FrameReader` gives the same frames as the source,
less the dropped ones: a display can drive itself from it (``for fr in FrameReader(open_source(...))``).
"""

from __future__ import annotations

import collections
import itertools
import re
import signal
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from .._errors import InputError
from ._png import write_png
from ._loaders import (IMAGE_EXTENSIONS, Frame, FrameSource, _bits, _decode, _quiet_stderr, natural_key, open_frames,
                       to_uint8)

STREAM_SCHEMES = ("rtsp", "rtsps", "rtmp", "rtmps", "udp", "tcp", "rtp", "srt", "http", "https", "mms", "mmsh")
RECORDED = "frames"  # OUT/frames: the mapped frames of a camera, stream or pipeline (for the mosaic and a resume)
_CAMERA = re.compile(r"(?:camera:(\d+)|/dev/video(\d+))")


def gstreamer_available() -> bool:
    """Whether this OpenCV has the GStreamer backend (its build information says ``GStreamer: YES``)."""
    return bool(re.search(r"GStreamer:\s*YES", cv2.getBuildInformation()))


def live_kind(input, follow: bool = False) -> str | None:
    """``"follow"``, ``"camera"``, ``"gstreamer"``, ``"stream"``, or None for a finished file or folder."""
    if follow:
        return "follow"
    text = str(input)
    if _CAMERA.fullmatch(text):
        return "camera"
    if text.lower().startswith("gst:"):
        return "gstreamer"
    scheme, sep, _ = text.partition("://")
    return "stream" if sep and scheme.lower() in STREAM_SCHEMES else None


def open_source(input, cfg, *, follow: bool = False, realtime: bool = False, every: int = 1, start=None, end=None,
                calibration=None, topic=None, camera_info=None) -> FrameSource:
    """`open_frames` for finished inputs, a `LiveSource` for a camera, stream, pipeline or ``follow`` folder.

    ``realtime``: a video is read at its own frame rate under ``live.drop_policy`` (a rehearsal of a live run).
    Options that select frames of a finished input (``every``, ``start``/``end``, a bag's topic) are refused for a
    live one, with one line."""
    kind = live_kind(input, follow)
    if kind is None:
        source = open_frames(input, every=every, start=start, end=end, calibration=calibration, topic=topic,
                             camera_info=camera_info)
        if realtime:
            if source.kind != "video" or not source.fps:
                raise InputError(f"--realtime reads a video at its frame rate; {source.description} is "
                                 + ("a video without a frame rate" if source.kind == "video" else "not a video"))
            source.realtime = True
        return source
    if realtime:
        raise InputError(f"--realtime applies to a video file; {input} is live already")
    given = [name for name, v in (("--every", every != 1), ("--start", start is not None),
                                  ("--end", end is not None), ("--topic", topic is not None)) if v]
    if given:
        raise InputError(f"{given[0]} selects frames of a finished input; a live input ({input}) maps what arrives")
    source = (FollowSource if kind == "follow" else CaptureSource)(kind, str(input), cfg["live"])
    if calibration is not None:
        if not hasattr(calibration, "camera_matrix"):
            from ._calibration import load_calibration

            calibration = load_calibration(calibration)
        source.undistort_with(calibration)
    return source


def live_setting(source) -> dict:
    """What a run's manifest records of a live input or ``--realtime`` (a resume must read the input the same way)."""
    if getattr(source, "live", False):
        return {"live": source.kind}
    return {"realtime": True} if getattr(source, "realtime", False) else {}


class LiveSource(FrameSource):
    """A `FrameSource` read once, as it arrives (module docstring). ``ended``: why it ended by itself (None: it
    was stopped, or has not ended); ``recorded``: whether the run keeps its mapped frames in ``OUT/frames`` (the
    input cannot be read again)."""

    live, recorded = True, True

    def __init__(self, kind: str, spec: str, settings: dict):
        self.spec, self.settings = spec, settings
        self.ended: str | None = None
        self._stop = threading.Event()
        self.index0, self.time0 = 0, 0.0  # a resumed run numbers on from the checkpoint's last frame
        super().__init__(kind, self._describe(kind, spec))

    @staticmethod
    def _describe(kind: str, spec: str) -> str:
        return {"camera": f"camera {spec}", "gstreamer": "GStreamer pipeline", "stream": f"stream {spec}",
                "follow": f"folder {spec}"}[kind]

    def stop(self) -> None:
        """End the input at the next frame (any thread)."""
        self._stop.set()

    def continue_after(self, frames: list, seen: list) -> None:
        """A resumed run: number the frames on after the checkpoint's last one (``frames``: ``(index, time_s)``)."""
        if frames:
            k, t = frames[-1]
            self.index0, self.time0 = int(k) + 1, float(t or 0.0)

    def __len__(self) -> int:
        raise TypeError("a live input has no known length")


class CaptureSource(LiveSource):
    """A camera, a network stream or a GStreamer pipeline, through ``cv2.VideoCapture``."""

    def _probe(self) -> tuple[int, int]:
        self._cap = cap = self._open()
        ok, img = _read(cap)
        if not ok:
            cap.release()
            raise InputError(f"{self.description} opened but gave no frame within "
                             f"{self.settings['open_timeout_s']:g} s")
        self._first, self._t0 = img, time.monotonic()
        self._bits = None
        return int(img.shape[1]), int(img.shape[0])

    def _open(self):
        s, kind = self.settings, self.kind
        opening = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, int(s["open_timeout_s"] * 1000),
                   cv2.CAP_PROP_READ_TIMEOUT_MSEC, int(s["read_timeout_s"] * 1000)]
        if kind == "camera":
            a, b = _CAMERA.fullmatch(self.spec).groups()
            if b is not None and not Path(self.spec).exists():
                found = sorted(p.name for p in Path("/dev").glob("video*"))
                raise InputError(f"camera device {self.spec} not found "
                                 f"({'cameras here: ' + ', '.join(found) if found else 'no /dev/video* device here'})")
            backend = cv2.CAP_V4L2 if b is not None else cv2.CAP_ANY
            with _quiet_stderr():
                cap = cv2.VideoCapture(int(a if a is not None else b), backend)
        elif kind == "gstreamer":
            if not gstreamer_available():
                raise InputError(f"gst: pipelines need OpenCV built with GStreamer; this OpenCV ({cv2.__version__}) "
                                 "has none (cv2.getBuildInformation()); its FFmpeg backend opens rtsp://, udp:// "
                                 "and http:// streams")
            with _quiet_stderr():
                cap = cv2.VideoCapture(self.spec[4:].strip(), cv2.CAP_GSTREAMER)
        else:
            with _quiet_stderr():
                cap = cv2.VideoCapture(self.spec, cv2.CAP_FFMPEG, opening)
        if not cap.isOpened():
            cap.release()
            what = {"camera": "camera", "gstreamer": "GStreamer pipeline", "stream": "stream"}[kind]
            raise InputError(f"{what} cannot be opened: {self.spec if kind != 'gstreamer' else self.spec[4:].strip()}"
                             + (" (nothing answers there, or OpenCV's FFmpeg backend cannot read it)"
                                if kind == "stream" else ""))
        return cap

    def _raw(self) -> Iterator[tuple[int, str, np.ndarray | None, str, float | None]]:
        cap, img, t0 = self._cap, self._first, self._t0
        self._first, t = None, t0  # the first frame arrived at opening: time 0
        k = self.index0
        try:
            if img is None:  # read again (a second iteration): the stream goes on where it was
                ok, img = _read(cap)
                t = time.monotonic()
                if not ok:
                    self.ended = "the stream had ended"
                    return
            while True:
                yield k, f"frame_{k:06d}", img, "", self.time0 + (t - t0)
                k += 1
                if self._stop.is_set():
                    return
                ok, img = _read(cap)
                t = time.monotonic()  # its arrival
                if self._stop.is_set():
                    return
                if not ok:
                    self.ended = (f"the {'camera' if self.kind == 'camera' else 'stream'} stopped: no frame for "
                                  f"{self.settings['read_timeout_s']:g} s, or the stream ended")
                    return
        finally:
            cap.release()


def _read(cap) -> tuple[bool, np.ndarray | None]:
    with _quiet_stderr():  # FFmpeg's "Stream ends prematurely" and packet complaints; we say it once
        ok, img = cap.read()
    return bool(ok and img is not None and img.size), img


class FollowSource(LiveSource):
    """A folder frames are still being written into (``--follow``; module docstring). ``root``: the folder."""

    recorded = False  # the files stay where they are: the mosaic reads them again

    def __init__(self, kind: str, spec: str, settings: dict):
        self.root = Path(spec)
        if not self.root.is_dir():
            raise InputError(f"--follow: folder not found: {spec}" if not self.root.exists()
                             else f"--follow needs a folder, got a file: {spec}")
        self._taken: set[str] = set()
        self._after: list | None = None  # natural key of the last file a checkpoint mapped (resume)
        self._early: list[tuple[str, str]] = []  # unreadable files met before the first readable one
        self._first: tuple[Path, np.ndarray] | None = None
        super().__init__(kind, spec, settings)

    def _new(self, name: str) -> bool:
        return name not in self._taken and (self._after is None or natural_key(name) > self._after)

    def continue_after(self, frames: list, seen: list) -> None:
        super().continue_after(frames, seen)
        if seen:  # the files the previous run mapped, and the ones it dropped before its last
            self._taken.update(seen)
            self._after = max(natural_key(n) for n in seen)
            self._early = [e for e in self._early if self._new(e[0])]
            if self._first is not None and not self._new(self._first[0].name):
                self._first = None  # opening read it to learn the frame size; it is mapped already

    def _candidates(self) -> list[Path]:
        try:
            entries = list(self.root.iterdir())
        except OSError as e:
            raise InputError(f"--follow: cannot list {self.root}: {e.strerror or e}") from None
        files = [p for p in entries if not p.name.startswith(".") and p.suffix.lower() in IMAGE_EXTENSIONS
                 and self._new(p.name)]
        return sorted(files, key=lambda p: natural_key(p.name))

    def _arrivals(self) -> Iterator[tuple[Path, np.ndarray | None, str]]:
        """``(path, raw image or None, reason)`` of each new file once written, in name order, until quiet."""
        s = self.settings
        sizes: dict[str, int] = {}
        stuck: dict[str, float] = {}  # name -> when it last changed (a file that never decodes is skipped)
        last_new = time.monotonic()
        while not self._stop.is_set():
            for p in self._candidates():
                try:
                    size = p.stat().st_size
                except OSError:
                    continue  # renamed or removed meanwhile
                now = time.monotonic()
                if size == 0 or sizes.get(p.name) != size:
                    sizes[p.name], stuck[p.name] = size, now
                    break  # still being written: later names wait (name order)
                img, reason = _decode(p)
                if img is None and now - stuck[p.name] < max(s["quiet_s"], 4 * s["poll_s"]):
                    break  # complete in size but not yet decodable: try again
                self._taken.add(p.name)
                sizes.pop(p.name, None)
                last_new = now
                yield p, img, reason
                if self._stop.is_set():
                    return
            quiet = time.monotonic() - last_new
            if s["quiet_s"] > 0 and quiet >= s["quiet_s"]:
                self.ended = f"no new file in {self.root} for {s['quiet_s']:g} s"
                return
            self._stop.wait(s["poll_s"])

    def _probe(self) -> tuple[int, int]:
        self._arriving = self._arrivals()
        self._t0 = time.monotonic()
        for p, img, reason in self._arriving:
            if img is None:
                self._early.append((p.name, reason))
                continue
            self._first = (p, img)
            self._bits = _bits(img) if img.dtype in (np.uint16, np.int16, np.uint32, np.int32) else None
            return int(img.shape[1]), int(img.shape[0])
        raise InputError(f"--follow: no readable image appeared in {self.root} within "
                         f"{self.settings['quiet_s']:g} s (live.quiet_s)")

    def _raw(self) -> Iterator[tuple[int, str, np.ndarray | None, str, float | None]]:
        k = self.index0
        early, self._early = self._early, []
        for name, reason in early:
            yield k, name, None, reason, None
            k += 1
        first, self._first = self._first, None
        for p, img, reason in itertools.chain([(*first, "")] if first else [], self._arriving):
            yield k, p.name, img, reason, self.time0 + time.monotonic() - self._t0
            k += 1


class FrameReader:
    """The frames of ``source``, decoded ahead by a thread (module docstring); iterate it once.

    ``depth``: frames kept waiting (``keep_all``; 0: no thread, the consumer decodes); ``policy``: ``"keep_all"`` or ``"newest"`` (one frame waits, a
    newer one replaces it); ``pace``: offer each frame at its ``time_s`` from the first (``--realtime``).
    ``received``, ``dropped``: frames the source gave, and those a newer one replaced. ``signals``: a
    `gapmap._interrupt.SignalState`: under a live input its first signal ends the input (`end_on_signal`).
    Any other attribute is the source's (``skipped``, ``file_digests``, ``camera``, ...), so a reader stands in
    for its source wherever one is read.
    """

    def __init__(self, source, depth: int = 8, policy: str = "keep_all", pace: bool = False, signals=None):
        self.live = bool(getattr(source, "live", False) or pace)
        self.source, self.policy, self.pace, self.signals = source, policy, pace, signals
        self.depth = max(1 if self.live or policy != "keep_all" else 0, int(depth))  # 0: decoded inline
        self.received = self.dropped = 0
        self.stopped_by: str | None = None
        self._queue: collections.deque = collections.deque()
        self._cv = threading.Condition()
        self._done, self._closing, self._error = False, False, None
        self._thread: threading.Thread | None = None
        self._recorder: ThreadPoolExecutor | None = None
        self._recorded: Path | None = None
        self.kept = None  # `keep_for_mosaic`

    def __getattr__(self, name):
        if name.startswith("_") or name == "source":  # not set yet (or private): never the source's
            raise AttributeError(name)
        return getattr(self.source, name)

    @classmethod
    def for_run(cls, source, cfg, signals=None) -> "FrameReader":
        """The reader `gapmap run` uses: ``run.read_ahead`` deep; a live input or ``--realtime`` under
        ``live.drop_policy``."""
        live = getattr(source, "live", False) or getattr(source, "realtime", False)
        return cls(source, cfg["run"]["read_ahead"], cfg["live"]["drop_policy"] if live else "keep_all",
                   pace=getattr(source, "realtime", False), signals=signals)

    @property
    def replays(self) -> bool:
        """Whether a resumed run reads the input again from its start (a finished input read in full): else it
        continues after the checkpoint's last frame (`continue_after`)."""
        return not self.live

    def continue_after(self, frames: list, seen: list, counts: dict | None = None) -> None:
        """A resumed run: a live input numbers on after ``frames[-1]``; a ``--realtime`` video starts after it.
        ``counts``: the checkpoint's ``frames_received`` / ``frames_dropped`` (None: an older one, none): an input
        that goes on counts on from them (one that `replays` counts its frames again)."""
        if counts and not self.replays:
            self.received += int(counts.get("frames_received", 0))
            self.dropped += int(counts.get("frames_dropped", 0))
        if hasattr(self.source, "continue_after"):
            self.source.continue_after(frames, seen)
        elif self.pace and frames:
            self.source.start = max(self.source.start, int(frames[-1][0]) + 1)

    # -- the thread ------------------------------------------------------------------------------------------
    def _work(self) -> None:
        try:
            origin = None
            for fr in self.source:
                if self._closing:
                    break
                if self.pace and fr.time_s is not None:
                    origin = time.monotonic() - fr.time_s if origin is None else origin
                    wait = origin + fr.time_s - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)
                with self._cv:
                    self.received += 1
                    if self.policy == "newest":
                        self.dropped += len(self._queue)
                        self._queue.clear()
                    else:
                        while len(self._queue) >= self.depth and not self._closing:
                            self._cv.wait()
                    self._queue.append(fr)
                    self._cv.notify_all()
        except BaseException as e:  # noqa: BLE001 - raised in the consumer
            self._error = e
        finally:
            with self._cv:
                self._done = True
                self._cv.notify_all()

    def __iter__(self) -> Iterator[Frame]:
        if self.depth == 0:
            for fr in self.source:
                self.received += 1
                yield fr
            return
        self._thread = threading.Thread(target=self._work, name="gapmap-reader", daemon=True)
        self._thread.start()
        try:
            while True:
                with self._cv:
                    while not self._queue and not self._done and not self._closing:
                        self._cv.wait(0.1)
                        if self.signals is not None and self.signals.requested is not None:
                            self.end_on_signal(self.signals)
                    if not self._queue:
                        break
                    fr = self._queue.popleft()
                    self._cv.notify_all()
                yield fr
            if self._error is not None:
                raise self._error
        finally:
            self.close()

    def close(self) -> None:
        """Stop the thread (a live input at its next frame; a stalled stream is left to end by itself)."""
        with self._cv:
            self._closing = True
            self._cv.notify_all()
        if hasattr(self.source, "stop"):
            self.source.stop()
        if self._thread is not None:
            self._thread.join(timeout=None if not self.live else 1.0)

    def end_on_signal(self, signals) -> bool:
        """Under a live input, the first SIGINT / SIGTERM ends the input: the run then finishes the map and writes
        every output (a second signal interrupts that, with progress saved). ``signals.requested`` is cleared.
        False (nothing done) for a finished input: the signal interrupts the run."""
        if not self.live or signals.requested is None:
            return False
        self.stopped_by = signal.Signals(signals.requested).name
        signals.requested = None
        print(f"gapmap: {self.stopped_by}: the live input ends here; finishing the map and writing every output "
              "(again to stop at once, progress saved)", file=sys.stderr, flush=True)
        with self._cv:
            self._closing = True
            self._cv.notify_all()
        if hasattr(self.source, "stop"):
            self.source.stop()
        return True

    # -- what the run reports and keeps ----------------------------------------------------------------------
    def counts(self) -> dict:
        """``report.json``'s input counts: frames received from the source and dropped by the policy (a resumed
        live run's earlier sessions included: `continue_after`), the policy, and why a live input ended."""
        out = {"frames_received": self.received, "frames_dropped": self.dropped}
        if self.live:
            ended = getattr(self.source, "ended", None)
            out.update(drop_policy=self.policy, input_ended=ended if self.stopped_by is None else self.stopped_by)
        return out

    def record_into(self, folder) -> None:
        """Keep the mapped frames of an input that cannot be read again in ``OUT/frames`` (PNG, as mapped:
        undistorted with a calibration), written by a thread; ``folder``: the run's `OutputFolder`."""
        if not getattr(self.source, "recorded", False):
            return
        folder.claim(RECORDED)
        self._recorded = folder.path / RECORDED
        self._recorded.mkdir(exist_ok=True)
        self._recorder = ThreadPoolExecutor(1, thread_name_prefix="gapmap-record")

    def keep_for_mosaic(self) -> None:
        """Keep every frame of a video as it enters the map, for the mosaic (`gapmap.io._mosaic._spool`):
        `replay` then reads only the frames not kept, and a run mapped in one go does not decode the video again
        (`gapmap._run` asks it when keyframes are on: a few frames of many)."""
        if not self.live and getattr(self.source, "kind", None) == "video":
            from ._mosaic._spool import FrameSpool

            self.kept = FrameSpool(self.source.image_size)

    def mapped(self, fr: Frame, k: int | None = None) -> None:
        """``fr`` entered the map as state ``k``: record it (`record_into`), keep it (`keep_for_mosaic`)."""
        if self.kept is not None and k is not None:
            self.kept.add(k, fr.name, fr.image)
        if self._recorder is not None:
            path = self._recorded / f"{fr.name}.png"
            self._recorder.submit(write_png, path, fr.image, (cv2.IMWRITE_PNG_COMPRESSION, 1), False)

    def replay(self, names: list[str]):
        """The mapped frames again, for the mosaic: a finished input read ahead by a new reader (only the frames
        named, `FrameSource.only`: with keyframes a video's other frames are never made images), a ``--follow``
        folder's files, a recorded input's ``OUT/frames``; those in ``kept`` (`keep_for_mosaic`) left out."""
        if self._recorder is not None:
            self._recorder.shutdown(wait=True)
        if self.kept is not None:
            got = self.kept.select(names)
            names = [n for n in names if n not in got]
        return self.earlier(names)

    def earlier(self, names: list[str]):
        """The frames ``names`` as `replay` reads them, while the run goes on (a resumed run's live view draws the
        frames mapped before: `gapmap.live.LiveServer.attach`); a recorded input's from ``OUT/frames``."""
        src = self.source
        if not getattr(src, "live", False):
            src = src.only(names) if hasattr(src, "only") else src
            return FrameReader(src, self.depth) if self.depth else src
        if isinstance(src, FollowSource):
            return _files(src.root, names, names, src._undistort, src._bits)
        folder = self._recorded or Path()
        return _files(folder, [f"{n}.png" for n in names], names, None, None)


def _files(root: Path, files: list[str], names: list[str], undistort, bits) -> Iterator[Frame]:
    """``Frame(k, names[k], image)`` of ``root / files[k]`` (unreadable ones left out: the mosaic draws the rest)."""
    for k, (file, name) in enumerate(zip(files, names)):
        img, _ = _decode(root / file)
        if img is None:
            continue
        img = to_uint8(img, bits)
        yield Frame(k, name, img if undistort is None else undistort(img), None)


__all__ = ["CaptureSource", "FollowSource", "FrameReader", "LiveSource", "gstreamer_available", "live_kind",
           "live_setting", "open_source", "RECORDED", "STREAM_SCHEMES"]
