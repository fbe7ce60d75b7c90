"""Input frames: a folder of images, a glob pattern, a video file, a ROS bag (`gapmap.io._bags`) or one image.

`open_frames` checks the input at once (a missing path, an empty folder, a non-image raise `InputError`
with one line) and returns a re-iterable `FrameSource` of `Frame(index, name, image, time_s)`:

- ``image``: uint8, ``(H, W)`` grey or ``(H, W, 3)`` BGR as stored (alpha dropped). Deeper frames (16-bit
  PNG / TIFF) are scaled by ``255 / (2**D - 1)`` with ``D`` the survey's depth: the bits the first frame and up to
  4 more spread over the survey use, rounded up to a sensor depth (10, 12, 14, 16), so 12-bit data in 16-bit files
  stays bright and brightness is comparable across the survey. A frame that uses more bits than ``D`` is scaled
  by its own container's depth (never saturated), warned about once and listed in `FrameSource.decoding`
  (``report.json``'s ``decoding``). Float images are taken as 0..1 when their maximum is <= 1, else 0..255.
- Animated and multi-page files (GIF, APNG, animated WebP, multi-page TIFF): every page is a frame, in order
  (``cv2.imcount`` at opening, ``cv2.imdecodemulti`` once per file while reading), named ``NAME#K`` (page K).
- ``index``: the frame's 0-based position among ALL frames of the input, whatever ``every``/``start``/``end``
  select and whatever is skipped (INTERFACE.md, ``trajectory.csv``'s ``frame``): for a folder or a glob its
  place in the naturally sorted file list (pages of a file in order), for a video its frame number, for a bag
  the message's place among the topic's messages.
- ``name``: the file name; when a glob gives several files of one name (``a/f0.png``, ``b/f0.png``) every name is
  the path from the files' common folder (``a/f0.png``), so frames are kept apart by their path. Bytes of a name
  that are not UTF-8 are written as ``\\xHH`` (Python's ``backslashreplace``), so every output can hold it
  (`display_name`). A video's or a bag's frame is ``frame_000123`` (that number).
- ``time_s``: for a video the frame's presentation time in seconds from the start of the stream (OpenCV's
  ``CAP_PROP_POS_MSEC`` after the frame is read; ``index / fps`` when the container gives none); for a bag the
  message's bag time from the topic's first message; ``None`` for images.
- ``start``/``end`` (`open_frames`): a frame number (an int, or text of digits), or for a video or a bag a time:
  seconds (a float, or text like ``"12.5s"``) or a clock time ``"HH:MM:SS(.fff)"`` / ``"MM:SS(.fff)"``. For a
  video a time becomes the frame nearest it by the container's frame rate (``round(t * fps)``), so ``[1 s, 2 s)``
  at 30 fps is frames 30..59.
- With a lens calibration (``open_frames(..., calibration=)``, `gapmap.io._calibration`) every frame's ``image``
  is undistorted into the calibration's K at its own size, so every consumer (front-end, mosaic) sees
  undistorted frames; a calibration for another aspect ratio is refused at opening. Such a frame is a
  `DeferredFrame`: undistorted when its ``image`` is first read, so a video frame that is only tracked
  (`FrameSource.prepare_with`) never pays the full-size undistortion.
- Policy for bad frames mid-survey: a corrupt, truncated or unreadable frame, or one whose size differs
  from the first frame's, is SKIPPED and listed in ``FrameSource.skipped`` as ``(name, reason)``; the
  survey goes on. Only when no frame at all can be read is it an error.

Decoding goes through ``cv2.imdecode`` on the file's bytes (any path; the decoders' own complaints about
corrupt files are silenced, the skip is reported once in ``skipped``).
"""

from __future__ import annotations

import copy
import glob as _glob
import hashlib
import math
import os
import re
from pathlib import Path
from typing import Iterator, NamedTuple

import cv2
import numpy as np

from .._errors import InputError
from ._decode import (_bits, _decode, _decode_pages, _quiet_stderr, display_name, frame_names,  # noqa: F401
                      page_count, read_image, sensor_depth, to_uint8)

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm", ".ppm", ".pnm", ".webp",
                    ".jp2", ".exr", ".hdr", ".gif", ".apng")
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".mpg", ".mpeg", ".m4v", ".wmv", ".webm", ".mts",
                    ".ts", ".flv", ".3gp", ".ogv")


class Frame(NamedTuple):
    """One input frame: ``index`` (0-based among all frames of the input), ``name``, ``image`` uint8 (H,W) or
    (H,W,3), ``time_s`` (seconds from the start of the input; None for stills)."""

    index: int
    name: str
    image: np.ndarray
    time_s: float | None = None


class DeferredFrame:
    """A `Frame` of a calibrated input (same ``index``, ``name``, ``image``, ``time_s``) whose ``image`` is undistorted
    when first read (then kept). ``raw``: the frame as decoded (what `gapmap._input_digest` hashes);
    ``small``/``digest``: what the source's ``prepare_with`` hook made of ``raw`` in the reader thread, or None;
    ``image``: the undistorted frame when already made."""

    __slots__ = ("index", "name", "time_s", "raw", "small", "digest", "_undistort", "_image")

    def __init__(self, index: int, name: str, raw: np.ndarray, time_s: float | None, undistort, small=None,
                 digest: str | None = None, image: np.ndarray | None = None):
        self.index, self.name, self.time_s, self.raw = index, name, time_s, raw
        self.small, self.digest, self._undistort, self._image = small, digest, undistort, image

    @property
    def image(self) -> np.ndarray:
        if self._image is None:
            self._image = self._undistort(self.raw)
        return self._image


def natural_key(name: str) -> list:
    """Sort key that orders ``frame2`` before ``frame10`` (digit runs compare as numbers)."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _size(img: np.ndarray) -> tuple[int, int]:
    return int(img.shape[1]), int(img.shape[0])


class FrameSource:
    """Re-iterable frames of a survey (see the module docstring).

    ``image_size``: ``(w, h)`` of the first readable frame; ``kind``: ``"images"``, ``"video"`` or ``"bag"``;
    ``files``: the selected files, ``indices``: their places in the whole sorted list (``Frame.index``);
    ``len()``: the number of selected frames where known (frames skipped while reading still count);
    ``skipped``: ``(name, reason)`` of the frames left out by the last iteration (and at opening);
    ``calibration``: the `Calibration` frames are undistorted with (None: frames as stored).
    """

    def __init__(self, kind: str, description: str, files: list[Path] | None = None,
                 video: Path | None = None, every: int = 1, start: int = 0, end: int | None = None,
                 fps: float | None = None, frame_count: int | None = None, indices: list[int] | None = None,
                 names: list[str] | None = None, pages: list[int | None] | None = None):
        self.kind, self.description = kind, description
        self.files, self.video = files, video
        self.indices = None if files is None else list(range(len(files)) if indices is None else indices)
        self.names = None if files is None else (frame_names(files) if names is None else list(names))
        self.pages = None if files is None else ([None] * len(files) if pages is None else list(pages))
        self.every, self.start, self.end = every, start, end
        self.fps, self.frame_count = fps, frame_count
        self.skipped: list[tuple[str, str]] = []
        self._bits: int | None = None
        self._first_bits: int | None = None
        self._deeper: dict[str, int] = {}  # frames that use more bits than the first: name -> bits
        # the `bytes_digest` of every image file (page) read, by frame name (`gapmap._input_digest`)
        self.file_digests: dict[str, str] = {}
        self._warned_depth = False
        self.calibration, self._undistort = None, None
        self._prepare = None  # `prepare_with`
        self._wanted: frozenset[str] | None = None  # `only`: the names read (None: every selected frame)
        self.image_size = self._probe()

    def only(self, names) -> "FrameSource":
        """This source reading only the frames named in ``names`` (the mosaic's mapped frames, a fraction of a
        video's): a video's other frames are grabbed (decoded by the codec, which later frames need, but never
        converted to an image nor undistorted) and the reading stops after the last named one; a folder's other
        files are not read. Same ``index``, ``name``, ``time_s`` and image for each frame as the whole source gives."""
        sub = copy.copy(self)
        sub._wanted = frozenset(str(n) for n in names)
        sub.skipped = []
        return sub

    def undistort_with(self, calibration) -> None:
        """Undistort every frame with ``calibration`` from now on; `InputError` if it cannot be scaled to the
        frames' size (another aspect ratio)."""
        from ._calibration import Undistorter

        undistort = Undistorter(calibration)
        undistort.check(*self.image_size)  # the refusal comes before any frame is read
        self.calibration, self._undistort = calibration, undistort

    def prepare_with(self, small, digest) -> None:
        """For a calibrated input: each frame read gets ``small(raw, undistorter)`` and ``digest(raw)`` as it is
        decoded (`DeferredFrame`), in the thread that reads it (a `FrameReader`'s, beside the mapping)."""
        self._prepare = (small, digest)

    @property
    def decoding(self) -> dict | None:
        """What ``report.json`` says under ``decoding`` (None: 8-bit single-page files): how frames deeper than 8
        bits were scaled, with the frames read so far that use more bits than the survey's depth; the animated or
        multi-page files whose pages are frames (``multi_page_files``, ``page_frames``)."""
        out = {}
        if self._bits is not None and (self._bits > 8 or self._deeper):
            deeper = sorted(self._deeper.items(), key=lambda kv: natural_key(kv[0]))
            out = {"survey_bits": self._bits, "first_frame_bits": self._first_bits,
                   "scaling": f"255 / (2^{self._bits} - 1); a frame using more bits: by its own container's depth",
                   "frames_deeper_than_survey": len(deeper),
                   "deeper_frames": [{"name": n, "bits": b} for n, b in deeper[:20]]}
        paged = [f for f, page in zip(self.files or (), self.pages or ()) if page is not None]
        if paged:
            out |= {"multi_page_files": len(set(paged)), "page_frames": len(paged),
                    "pages": "every page of an animated or multi-page file is a frame, in order, named NAME#K"}
        return out or None

    @property
    def camera(self) -> dict | None:
        """What ``report.json`` says under ``camera``: the lens model that ran and its file (None: no calibration)."""
        return None if self.calibration is None else self.calibration.describe(self.image_size)

    # -- opening -------------------------------------------------------------------------------------------
    def _probe(self) -> tuple[int, int]:
        """Find the first readable frame (its size and bit depth); nothing readable is an `InputError`."""
        reasons = []
        for _, frame_name, raw, reason, _ in self._raw():
            if raw is None:
                reasons.append((frame_name, reason))
                continue
            self._bits = self._survey_depth(raw) if raw.dtype.kind in "iu" else None  # 8: 8-bit; None: float
            return _size(raw)
        if self.kind == "video":
            raise InputError(f"no frame could be read from video {self.description} in the selected range")
        first = f" (first: {reasons[0][0]}: {reasons[0][1]})" if reasons else ""
        raise InputError(f"no readable image among {self.description}{first}")

    def _survey_depth(self, first: np.ndarray) -> int:
        """The `sensor_depth` of the bits used by ``first`` and by up to 4 more frames spread over a folder."""
        bits = _bits(first)
        if first.dtype.itemsize > 1 and self.kind == "images" and len(self.files) > 1:
            for k in sorted(set(np.linspace(0, len(self.files) - 1, 5).round().astype(int).tolist()) - {0}):
                path, page = self.files[k], self.pages[k]
                img = _decode(path)[0] if page is None else ((_decode_pages(path)[0] or [])[page:page + 1] or [None])[0]
                if img is not None and img.dtype == first.dtype:
                    bits = max(bits, _bits(img))
        self._first_bits = _bits(first)
        if first.dtype.itemsize > 1 and sensor_depth(self._first_bits) < sensor_depth(bits):
            from .._outdir import note

            note(f"the first frame uses {self._first_bits} bits, other frames {bits}: every frame is scaled as "
                 f"{sensor_depth(bits)}-bit data (report.json: decoding)")
        return sensor_depth(bits)

    def _raw(self) -> Iterator[tuple[int, str, np.ndarray | None, str, float | None]]:
        """``(index, name, raw image or None, reason, time_s)`` of every selected frame, in order."""
        if self.kind == "images":
            held: tuple = (None, None, "", None)  # the pages of the file being read, its digest
            for index, path, name, page in zip(self.indices, self.files, self.names, self.pages):
                if self._wanted is not None and name not in self._wanted:
                    continue
                self.file_digests.pop(name, None)
                if page is None:
                    img, reason = _decode(path, self.file_digests, name)
                else:
                    if held[0] != path:
                        held = (path, *_decode_pages(path))
                    pages, reason = held[1], held[2]
                    if held[3] is not None:
                        self.file_digests[name] = hashlib.blake2b(f"{held[3]}#{page}".encode(),
                                                                  digest_size=16).hexdigest()
                    img = pages[page] if pages is not None and page < len(pages) else None
                    reason = reason or ("" if img is not None else f"page {page} cannot be decoded")
                yield index, name, img, reason, None
            return
        with _quiet_stderr():
            cap = cv2.VideoCapture(str(self.video))
        try:
            if not cap.isOpened():
                yield 0, f"frame_{0:06d}", None, "video cannot be opened", None
                return
            k = 0
            while k < self.start:  # grab (no decode) up to the start: exact, unlike seeking
                if not cap.grab():
                    return
                k += 1
            left = None if self._wanted is None else len(self._wanted)  # named frames still to come (`only`)
            while (self.end is None or k < self.end) and left != 0:
                name = f"frame_{k:06d}"
                wanted = left is None or name in self._wanted
                with _quiet_stderr():  # a damaged packet: FFmpeg complains, we skip and report
                    # a frame not wanted (`only`) is grabbed: the codec decodes it, no image is made of it
                    ok, img = cap.read() if wanted else (cap.grab(), True)
                if not ok or img is None:
                    if self.frame_count and k < self.frame_count and (self.end is None or k < self.end):
                        yield k, name, None, "video ended early (truncated or corrupt stream)", None
                    return
                if wanted:
                    left = None if left is None else left - 1
                    yield k, name, img, "", _presentation_time(cap, k, self.fps)
                k += 1
                for _ in range(self.every - 1):
                    if (self.end is not None and k >= self.end) or not cap.grab():
                        return
                    k += 1
        finally:
            cap.release()

    # -- iteration -----------------------------------------------------------------------------------------
    def __iter__(self) -> Iterator[Frame]:
        self.skipped = []
        for index, name, raw, reason, time_s in self._raw():
            if self._wanted is not None and name not in self._wanted:  # a bag's other messages (`only`)
                continue
            if raw is None:
                self.skipped.append((name, reason))
                continue
            if _size(raw) != self.image_size:
                w, h = _size(raw)
                self.skipped.append((name, f"size {w}x{h} differs from the survey's "
                                           f"{self.image_size[0]}x{self.image_size[1]}"))
                continue
            if self._bits is not None and raw.dtype.itemsize > 1 and raw.dtype.kind in "iu":  # 16-bit, 32-bit
                self._note_depth(name, _bits(raw))
            image = to_uint8(raw, self._bits)
            if self._undistort is None:
                yield Frame(index, name, image, time_s)
            elif self._wanted is not None:  # the mosaic's re-read draws every frame: undistorted here (the reader)
                yield DeferredFrame(index, name, image, time_s, self._undistort, image=self._undistort(image))
            elif self._prepare is None:
                yield DeferredFrame(index, name, image, time_s, self._undistort)
            else:
                small, digest = self._prepare
                yield DeferredFrame(index, name, image, time_s, self._undistort, small(image, self._undistort),
                                    digest(image))

    def _note_depth(self, name: str, bits: int) -> None:
        """Count (and warn once about) a frame that uses more bits than the survey's depth."""
        if bits <= self._bits:
            self._deeper.pop(name, None)
            return
        self._deeper[name] = bits
        if not self._warned_depth:
            self._warned_depth = True
            from .._outdir import note

            note(f"frame {name} uses {bits} bits, the survey {self._bits} (its first frame and 4 more): frames of "
                 "different bit depths; each deeper one is scaled by its own depth (report.json: decoding)")

    def __len__(self) -> int:
        if self.kind == "images":
            return len(self.files)
        if not self.frame_count:
            raise TypeError("the number of frames of this video is unknown")
        stop = self.frame_count if self.end is None else min(self.end, self.frame_count)
        return max(0, -(-(stop - self.start) // self.every))

    def __repr__(self) -> str:
        return f"FrameSource({self.kind}: {self.description}, size={self.image_size})"


def _presentation_time(cap, k: int, fps: float | None) -> float | None:
    """Seconds from the start of the stream of frame ``k``, just read from ``cap``: the container's time stamp,
    else ``k / fps`` (a container without time stamps reports 0 for every frame)."""
    ms = float(cap.get(cv2.CAP_PROP_POS_MSEC))
    if math.isfinite(ms) and (ms > 0 or (k == 0 and ms == 0)):
        return ms / 1000.0
    return k / fps if fps else None


_CLOCK = re.compile(r"(?:(\d+):)?(\d+):(\d+(?:\.\d*)?)")
_POSITION_FORMS = "a frame number, seconds like 12.5s or a time like 01:02:03.5 or 02:03"


def parse_position(value, what: str) -> int | float | None:
    """A start/end as given -> a frame number (int) or seconds (float); `InputError` (one line) for anything
    else, a negative value, or a time that is not finite (``infs``, ``1e400s``).

    Accepted: an int or digits (``"120"``: frame 120); a float or ``"12.5s"`` (seconds); ``"HH:MM:SS(.fff)"`` or
    ``"MM:SS(.fff)"`` (minutes and seconds below 60, except the leading field).
    """
    if value is None:
        return None
    shown = value
    if isinstance(value, str):
        text = value.strip().lower()
        clock = _CLOCK.fullmatch(text)
        if clock:
            h, m, sec = clock.groups()
            if float(sec) >= 60 or (h is not None and int(m) >= 60):
                raise InputError(f"{what} {shown!r}: minutes and seconds must be below 60")
            value = (int(h or 0) * 60 + int(m)) * 60 + float(sec)
        elif re.fullmatch(r"[+-]?\d+", text):
            value = int(text)
        elif text.endswith("s"):
            try:
                value = float(text[:-1])
            except ValueError:
                raise InputError(f"{what} must be {_POSITION_FORMS}, got {shown!r}") from None
        elif re.fullmatch(r"[+-]?\d*\.\d*(e[+-]?\d+)?", text) and any(c.isdigit() for c in text):
            raise InputError(f"{what} {shown!r} is not a frame number: write {text}s for seconds")
        else:
            raise InputError(f"{what} must be {_POSITION_FORMS}, got {shown!r}")
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InputError(f"{what} must be {_POSITION_FORMS}, got {shown!r}")
    if isinstance(value, (float, np.floating)) and not math.isfinite(value):
        raise InputError(f"{what} must be a finite time, got {shown!r}")
    if value < 0:
        raise InputError(f"{what} must not be negative, got {shown!r}")
    return int(value) if isinstance(value, (int, np.integer)) else float(value)


def _position(value, fps: float | None, what: str, video: bool) -> int | None:
    """A start/end (`parse_position`) -> a frame number: a time becomes the frame nearest it by the frame rate."""
    value = parse_position(value, what)
    if isinstance(value, float):
        if not video:
            raise InputError(f"{what} as a time ({value:g} s) needs a video input; give a frame number")
        if not fps or fps <= 0:
            raise InputError(f"{what} as a time needs the video's frame rate, which it does not report")
        frames = value * fps
        if frames > 2 ** 62:
            raise InputError(f"{what} ({value:g} s) is beyond any video's length")
        value = math.floor(frames + 0.5)  # the nearest frame: a container's fps is often a rounded figure
    return value


def open_frames(input, every: int = 1, start=None, end=None, calibration=None, topic: str | None = None,
                camera_info: str | bool | None = None) -> FrameSource:
    """Open a folder of images (natural sort), a glob pattern, a video file, a ROS bag or one image.

    ``every``: keep every k-th frame; ``start``/``end``: a frame range ``[start, end)`` (ints, counted in
    the folder / video / bag topic), or for a video or a bag a time range (seconds as floats or ``"12.5s"``, or
    ``"HH:MM:SS.fff"`` / ``"MM:SS"``: `parse_position`). ``Frame.index`` counts every frame of the input whatever
    is selected. ``calibration``: a `Calibration` or the path of a calibration file: frames come undistorted.
    A ROS bag (``.bag``, ``.db3``, ``.mcap``, or a ROS 2 bag folder; `gapmap.io._bags`): ``topic`` is the image
    topic (None: the bag's only one); ``camera_info`` the CameraInfo topic whose calibration undistorts the frames
    when no ``calibration`` is given (None: the one beside the image topic, if any; False: none).
    Raises `InputError` (one line) for a missing path, an empty folder, a folder without images, a file
    that is neither image nor video nor bag, a video or bag that cannot be opened, or nonsense ranges.
    """
    if calibration is not None and not hasattr(calibration, "camera_matrix"):
        from ._calibration import load_calibration

        calibration = load_calibration(calibration)
    try:
        source = _open(input, every, start, end, topic, camera_info)
    except OSError as e:  # a folder without read or search (execute) permission, say
        where = f" ({e.filename})" if e.filename and str(e.filename) != str(input) else ""
        raise InputError(f"cannot read the input {input}: {e.strerror or e}{where}") from None
    calibration = calibration if calibration is not None else getattr(source, "camera_info", None)
    if calibration is not None:
        source.undistort_with(calibration)
    return source


def _open(input, every, start, end, topic=None, camera_info=None) -> FrameSource:
    if isinstance(every, bool) or not isinstance(every, (int, np.integer)) or every < 1:
        raise InputError(f"every must be a whole number >= 1, got {every!r}")
    every = int(every)
    try:
        text = os.fspath(input)
    except TypeError:
        raise InputError(f"input must be a path to a folder, a glob pattern or a video, got {input!r}") from None
    path = Path(text)
    from ._bags import BagSource, is_bag

    if is_bag(path):
        return BagSource(path, topic, every, start, end, camera_info)
    if topic is not None or camera_info not in (None, False):
        what = "topic" if topic is not None else "camera_info topic"
        raise InputError(f"a {what} applies to a ROS bag input (.bag, .db3, .mcap or a ROS 2 bag folder), "
                         f"not to {text}")
    if path.is_dir():
        entries = [p for p in path.iterdir() if not p.name.startswith(".")]
        if not entries:
            raise InputError(f"input folder is empty: {path}")
        files = [p for p in entries if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS]
        if not files:
            raise InputError(f"no image files in {path} (looked for {', '.join(IMAGE_EXTENSIONS[:6])}, ...)")
        return _images(sorted(files, key=lambda p: natural_key(p.name)), f"folder {path}", every, start, end)
    if path.is_file():
        ext = path.suffix.lower()
        if ext in VIDEO_EXTENSIONS:
            return _video(path, every, start, end)
        img, _ = _decode(path)
        if img is not None:
            return _images([path], f"image {path}", every, start, end)
        if ext in IMAGE_EXTENSIONS:
            raise InputError(f"{path} is not a readable image (corrupt, truncated or empty)")
        _utf8_path(path)
        with _quiet_stderr():
            cap = cv2.VideoCapture(str(path))
            ok = cap.isOpened() and cap.read()[0]
            cap.release()
        if ok:
            return _video(path, every, start, end)
        raise InputError(f"{path} is neither an image nor a video OpenCV can read")
    if any(c in text for c in "*?["):
        matches = [Path(m) for m in _glob.glob(text, recursive=True)]
        files = [m for m in matches if m.is_file() and m.suffix.lower() in IMAGE_EXTENSIONS]
        if not files:
            what = "no image files" if matches else "nothing"
            raise InputError(f"pattern {text!r} matches {what}")
        return _images(sorted(files, key=lambda p: natural_key(str(p))), f"pattern {text!r}", every, start, end)
    raise InputError(f"input not found: {text}")


def _images(files: list[Path], description: str, every: int, start, end) -> FrameSource:
    a = _position(start, None, "start", video=False) or 0
    b = _position(end, None, "end", video=False)
    if b is not None and b <= a:
        raise InputError(f"end ({b}) must be after start ({a})")
    names, entries = frame_names(files), []
    for path, name in zip(files, names):  # an animated / multi-page file: one entry per page
        n = page_count(path)
        entries += [(path, name, None)] if n == 1 else [(path, f"{name}#{k}", k) for k in range(n)]
    chosen = range(len(entries))[a:b:every]
    if not chosen:
        raise InputError(f"the range start={a}, end={b} selects no frame of the {len(entries)} in {description}")
    return FrameSource("images", description, files=[entries[k][0] for k in chosen], indices=list(chosen),
                       names=[entries[k][1] for k in chosen], pages=[entries[k][2] for k in chosen])


def _utf8_path(path: Path) -> None:
    """OpenCV's video reader takes a path as UTF-8 (and crashes on one that is not): one line instead."""
    try:
        str(path).encode("utf-8")
    except UnicodeEncodeError:
        raise InputError(f"{display_name(str(path))}: OpenCV cannot open a video whose path is not valid UTF-8; "
                         "rename it") from None


def _video(path: Path, every: int, start, end) -> FrameSource:
    _utf8_path(path)
    with _quiet_stderr():  # FFmpeg's own lines about a broken file; we raise one clear error
        cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        cap.release()
        raise InputError(f"video cannot be opened: {path}")
    fps = float(cap.get(cv2.CAP_PROP_FPS)) or None
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    cap.release()
    a = _position(start, fps, "start", video=True) or 0
    b = _position(end, fps, "end", video=True)
    if b is not None and b <= a:
        raise InputError(f"end (frame {b}) must be after start (frame {a})")
    if count > 0 and a >= count:
        raise InputError(f"start (frame {a}) is beyond the end of {path} ({count} frames)")
    return FrameSource("video", str(path), video=path, every=every, start=a, end=b, fps=fps,
                       frame_count=count if count > 0 else None)
