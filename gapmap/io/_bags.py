"""ROS bags as frame sources: a ROS 1 ``.bag`` file, or a ROS 2 bag (its folder with ``metadata.yaml``, or one
``.db3`` / ``.mcap`` storage file), read with `rosbags` (``rosbags.highlevel.AnyReader``: both versions, sqlite3
and MCAP storage).

- One image topic is read: ``sensor_msgs/Image`` (``mono8``, ``mono16``, ``bgr8``, ``rgb8``, ``bgra8``, ``rgba8``,
  their 16-bit forms, ``bayer_*8/16``, ``uyvy`` / ``yuyv``, ``8UC1``-style generic encodings; rows may be padded,
  ``step``) or ``sensor_msgs/CompressedImage`` (PNG / JPEG / any ``cv2.imdecode`` format). Frames come as
  `FrameSource`'s: grey stays grey, colour becomes BGR, 16-bit is scaled by the survey-wide factor.
- Frame names ``frame_000123``: the message's position among ALL messages of the topic (as a video's frame
  number); ``Frame.time_s``: the message's bag time in seconds from the topic's first message.
- ``start`` / ``end``: frame numbers (ints, ``"120"``) or seconds of bag time (floats, ``"12.5"``, ``"12.5s"``);
  ``every``: every k-th selected message, as for a video.
- Camera calibration: the ``sensor_msgs/CameraInfo`` topic beside the image topic (``/camera/image_raw`` ->
  ``/camera/camera_info``, then up the namespaces), or the one named, gives a `Calibration` (``K``, ``D``,
  ``distortion_model``, ``width`` x ``height``; the first message; binning and ROI are not applied). An all-zero
  K (an uncalibrated camera) gives none.

Errors (`InputError`, one line): a bag that cannot be opened (corrupt, truncated, unindexed), no image topic or
several without a choice, a topic the bag lacks (the line lists its image topics) or of another type, an empty
topic, a range beyond its end, and a frame whose size differs from the first selected frame's (a bag that changes
resolution mid-way: one part at a time, with ``--start`` / ``--end``). A corrupt message mid-bag is skipped and
listed in ``skipped`` like a corrupt file in a folder; a bag damaged from some point on ends the frames there.
"""

from __future__ import annotations

import contextlib
import functools
import sys
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from .._errors import ConfigError, InputError
from ._loaders import FrameSource, _position, _quiet_stderr, parse_position

BAG_SUFFIXES = (".bag", ".db3", ".mcap")
IMAGE, COMPRESSED = "sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
IMAGE_TYPES = (IMAGE, COMPRESSED)


def is_bag(path: Path) -> bool:
    """A ROS 1 ``.bag``, a ROS 2 storage file (``.db3``, ``.mcap``) or a ROS 2 bag folder (``metadata.yaml``)."""
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    return path.is_file() and path.suffix.lower() in BAG_SUFFIXES


def _short(t: str | None) -> str:
    """``sensor_msgs/msg/Image`` -> ``sensor_msgs/Image`` (the name users know from both ROS versions)."""
    return "messages of several types" if t is None else str(t).replace("/msg/", "/")


def _why(e: BaseException) -> str:
    """The first line of an exception's message (rosbags passes its causes as several arguments)."""
    text = " ".join(str(a) for a in e.args) if isinstance(e.args, tuple) and all(
        isinstance(a, str) for a in e.args) else str(e)
    return (text.strip().splitlines() or [type(e).__name__])[0][:200]


@functools.lru_cache(maxsize=1)
def _typestore():
    """Message types for bags that carry no definitions (ROS 2 bags of older distros)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.LATEST)


@contextlib.contextmanager
def _reader(path: Path):
    """The bag opened with ``AnyReader``; any failure to open it is one `InputError` line."""
    from rosbags.highlevel import AnyReader

    try:
        reader = AnyReader([path], default_typestore=_typestore())
        reader.open()
    except Exception as e:  # noqa: BLE001 - rosbags raises its own errors, and plain ones for garbage bytes
        hint = " (an unindexed ROS 1 bag needs `rosbag reindex`)" if "index" in _why(e).lower() else ""
        raise InputError(f"cannot read the ROS bag {path}: {_why(e)}{hint}") from None
    try:
        yield reader
    finally:
        reader.close()


def _listing(topics: dict, types=IMAGE_TYPES) -> str:
    names = sorted(t for t, info in topics.items() if info.msgtype in types)
    return ", ".join(names) if names else "none"


def choose_topic(topics: dict, path: Path, topic: str | None) -> str:
    """The image topic to read: ``topic``, or the bag's only image topic (said on stderr); `InputError` otherwise."""
    images = sorted(t for t, info in topics.items() if info.msgtype in IMAGE_TYPES)
    if topic is None:
        if not images:
            others = ", ".join(f"{t} ({_short(i.msgtype)})" for t, i in sorted(topics.items())[:8]) or "none"
            raise InputError(f"the ROS bag {path} has no image topic (sensor_msgs/Image or CompressedImage); "
                             f"its topics: {others}")
        if len(images) > 1:
            raise InputError(f"the ROS bag {path} has {len(images)} image topics, choose one with --topic: "
                             f"{', '.join(images)}")
        print(f"gapmap: reading {images[0]}, the only image topic of {path}", file=sys.stderr, flush=True)
        return images[0]
    if topic not in topics:
        raise InputError(f"the ROS bag {path} has no topic {topic}; its image topics: {_listing(topics)}")
    if topics[topic].msgtype not in IMAGE_TYPES:
        raise InputError(f"topic {topic} of {path} holds {_short(topics[topic].msgtype)}, not sensor_msgs/Image or "
                         f"CompressedImage; its image topics: {_listing(topics)}")
    return topic


def camera_info_topic(topics: dict, image_topic: str, wanted: str | None, path: Path) -> str | None:
    """The CameraInfo topic of ``image_topic``: ``wanted`` (checked), else ``camera_info`` beside it or in a
    namespace above (``/cam/image_raw/compressed`` -> ``/cam/image_raw/camera_info``, ``/cam/camera_info``, ...)."""
    if wanted is not None:
        if wanted not in topics:
            raise InputError(f"the ROS bag {path} has no topic {wanted}; its camera_info topics: "
                             f"{_listing(topics, (CAMERA_INFO,))}")
        if topics[wanted].msgtype != CAMERA_INFO:
            raise InputError(f"topic {wanted} of {path} holds {_short(topics[wanted].msgtype)}, not "
                             "sensor_msgs/CameraInfo")
        return wanted
    parts = [p for p in image_topic.split("/") if p]
    for n in range(len(parts) - 1, -1, -1):
        candidate = "/" + "/".join([*parts[:n], "camera_info"])
        info = topics.get(candidate)
        if info is not None and info.msgtype == CAMERA_INFO:
            return candidate
    return None


def _field(msg, *names):
    for name in names:  # ROS 2 spells k, d; ROS 1 K, D
        if hasattr(msg, name):
            return getattr(msg, name)
    return None


def calibration_from_camera_info(msg, source: str):
    """A `Calibration` from a ``sensor_msgs/CameraInfo`` message, or None for an uncalibrated camera (K all zero).

    ``D`` empty means no distortion; ``distortion_model`` empty means ``plumb_bob`` (<= 5 coefficients) or
    ``rational_polynomial``; ``width`` / ``height`` 0 means the size is unknown. `InputError` when the message
    is not a camera model (`Calibration`'s checks).
    """
    from ._calibration import Calibration

    K = np.asarray(_field(msg, "k", "K"), np.float64).reshape(-1)
    D = np.asarray(_field(msg, "d", "D"), np.float64).reshape(-1)
    if K.size != 9:
        raise InputError(f"the camera_info {source} has {K.size} values in K, not 9")
    if not np.any(K):
        return None
    model = str(_field(msg, "distortion_model") or "").strip()
    if D.size == 0:
        D = np.zeros(4 if model.lower() in ("equidistant", "fisheye") else 5)
    if not model:
        model = "plumb_bob" if D.size <= 5 else "rational_polynomial"
    w, h = int(_field(msg, "width") or 0), int(_field(msg, "height") or 0)
    try:
        return Calibration(K.reshape(3, 3), D, model, (w, h) if w > 0 and h > 0 else None, source)
    except ConfigError as e:
        raise InputError(f"the camera_info {source} is not a usable calibration: {e}") from None


def _first_message(reader, topics: dict, topic: str):
    for conn, _, raw in reader.messages(topics[topic].connections):
        return reader.deserialize(raw, conn.msgtype)
    return None


# -- decoding ------------------------------------------------------------------------------------------------------
def image_from_message(msg) -> tuple[np.ndarray | None, str]:
    """``(image as stored, "")`` of a deserialised Image / CompressedImage message, or ``(None, reason)``.

    Grey ``(H, W)``, colour BGR ``(H, W, 3)`` (BGRA keeps its alpha, which `to_uint8` drops); dtype as encoded
    (uint8, uint16, ...), byte order native.
    """
    if hasattr(msg, "format"):  # CompressedImage
        data = np.frombuffer(memoryview(msg.data), np.uint8)
        if data.size == 0:
            return None, "empty compressed image"
        with _quiet_stderr():
            img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        if img is None or img.size == 0:
            return None, f"not a decodable {msg.format or 'compressed'} image (corrupt or truncated)"
        return img, ""
    from rosbags.image.image import Format, ImageError, convert_color, to_cvtype

    encoding = str(msg.encoding)
    try:
        depth, fmt, typestr, nchan = to_cvtype(encoding)
    except ImageError:
        return None, f"unsupported image encoding {encoding!r}"
    if fmt in (Format.YUV_NV12, Format.YUV_NV21):
        return None, f"unsupported image encoding {encoding!r}"
    h, w = int(msg.height), int(msg.width)
    dtype = np.dtype(typestr).newbyteorder(">" if msg.is_bigendian else "<")
    row = w * nchan * dtype.itemsize
    step = int(msg.step) or row
    buf = np.frombuffer(memoryview(msg.data), np.uint8)
    if h <= 0 or w <= 0 or step < row or buf.size < step * (h - 1) + row:
        return None, f"truncated image message ({buf.size} bytes for {w}x{h} {encoding}, step {step})"
    if buf.size < step * h:  # the last row's padding may be left out
        buf = np.concatenate([buf, np.zeros(step * h - buf.size, np.uint8)])
    rows = buf[: step * h].reshape(h, step)[:, :row]
    img = np.ascontiguousarray(rows).view(dtype).astype(dtype.newbyteorder("="), copy=False)
    img = img.reshape((h, w) if nchan == 1 else (h, w, nchan))
    if fmt in (Format.GENERIC, Format.GRAY, Format.BGR, Format.BGRA):
        return img, ""
    try:  # RGB(A), Bayer, YUV 4:2:2 -> BGR at the same depth
        return np.asarray(convert_color(img, encoding, "bgr16" if depth == 16 else "bgr8")), ""
    except (ImageError, cv2.error) as e:
        return None, f"cannot convert {encoding} to BGR ({_why(e)})"


# -- the source ----------------------------------------------------------------------------------------------------
def _bounds(start, end) -> tuple[int, int | None, int | None, int | None]:
    """``(first frame, end frame or None, first ns or None, end ns or None)`` of a range; ns from the first message."""
    frames, times = [0, None], [None, None]
    for k, (value, what) in enumerate(((start, "start"), (end, "end"))):
        if value is None:
            continue
        value = parse_position(value, what)  # a frame number (int) or seconds (float), checked
        if isinstance(value, float):
            times[k] = _position(value, 1e9, what, video=True)  # seconds -> ns
        else:
            frames[k] = value
    if frames[1] is not None and frames[1] <= frames[0]:
        raise InputError(f"end (frame {frames[1]}) must be after start (frame {frames[0]})")
    if None not in times and times[1] <= times[0]:
        raise InputError(f"end ({times[1] / 1e9:g} s) must be after start ({times[0] / 1e9:g} s)")
    return frames[0] or 0, frames[1], times[0], times[1]


def _storage_files(path: Path) -> list[Path]:
    """The files that hold the bag (what a resumed run checks for change)."""
    if path.is_dir():
        return sorted(p for p in path.iterdir() if p.is_file() and not p.name.startswith("."))
    return [path]


class BagSource(FrameSource):
    """The frames of one image topic of a ROS bag (module docstring); a `FrameSource` of kind ``"bag"``.

    ``bag``: the path; ``topic``; ``msgtype``; ``camera_info``: the `Calibration` of its CameraInfo topic (None:
    none found or asked for); ``camera_info_topic``; ``files``: the bag's storage files. ``len()`` is known
    unless the range is given in seconds.
    """

    def __init__(self, path: Path, topic: str | None = None, every: int = 1, start=None, end=None,
                 camera_info: str | bool | None = None):
        first, stop, self._t_from, self._t_to = _bounds(start, end)
        self.bag = path
        self.camera_info, self.camera_info_topic = None, None
        with _reader(path) as reader:
            topics = reader.topics
            self.topic = choose_topic(topics, path, topic)
            self.msgtype = topics[self.topic].msgtype
            count = int(topics[self.topic].msgcount)
            if count == 0:
                raise InputError(f"topic {self.topic} of {path} has no message")
            if first >= count:
                raise InputError(f"start (frame {first}) is beyond the end of topic {self.topic} of {path} "
                                 f"({count} messages)")
            if camera_info is not False:
                self.camera_info_topic = camera_info_topic(topics, self.topic, camera_info, path)
            if self.camera_info_topic is not None:
                self.camera_info = self._calibration(reader, topics, explicit=camera_info is not None)
        timed = self._t_from is not None or self._t_to is not None  # how many messages fall inside: unknown
        super().__init__("bag", f"topic {self.topic} of {path}", files=_storage_files(path), every=every,
                         start=first, end=stop, frame_count=None if timed else count)

    def _calibration(self, reader, topics: dict, explicit: bool):
        """The calibration of the camera_info topic; a topic found (not named) that holds none is only a warning."""
        topic, source = self.camera_info_topic, f"{self.bag}:{self.camera_info_topic}"
        try:
            msg = _first_message(reader, topics, topic)
            if msg is None:
                raise InputError(f"topic {topic} of {self.bag} has no message")
            return calibration_from_camera_info(msg, source)
        except Exception as e:  # noqa: BLE001 - a corrupt message too
            if explicit:
                raise InputError(str(e) if isinstance(e, InputError) else
                                 f"cannot read the camera_info {source} ({_why(e)})") from None
            print(f"gapmap: warning: {source} not used as the calibration ({_why(e)})", file=sys.stderr, flush=True)
            return None

    def _raw(self) -> Iterator[tuple[int, str, np.ndarray | None, str, float | None]]:
        """``(index, name, image as stored or None, reason, time_s)`` of each selected message, in bag-time order
        (``index``: the message's place among all messages of the topic)."""
        size = getattr(self, "image_size", None)  # None while the first frame is probed
        with _reader(self.bag) as reader:
            conns = reader.topics[self.topic].connections
            messages = reader.messages(conns)
            t0, chosen, k = None, 0, -1
            while True:
                try:
                    conn, t, raw = next(messages)
                except StopIteration:
                    return
                except Exception as e:  # noqa: BLE001 - a damaged chunk: the frames end here, reported
                    yield k + 1, f"frame_{k + 1:06d}", None, f"the bag is damaged from here on ({_why(e)})", None
                    return
                k += 1
                t0 = t if t0 is None else t0
                if k < self.start or (self._t_from is not None and t - t0 < self._t_from):
                    continue
                if (self.end is not None and k >= self.end) or (self._t_to is not None and t - t0 >= self._t_to):
                    return
                chosen += 1
                if (chosen - 1) % self.every:
                    continue
                name, time_s = f"frame_{k:06d}", (t - t0) / 1e9
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                except Exception as e:  # noqa: BLE001 - one corrupt message: skipped and reported
                    yield k, name, None, f"corrupt message ({_why(e)})", time_s
                    continue
                img, reason = image_from_message(msg)
                if img is not None and size is not None and (img.shape[1], img.shape[0]) != tuple(size):
                    raise InputError(
                        f"the frames of topic {self.topic} of {self.bag} change size at {name} ({size[0]}x{size[1]} "
                        f"-> {img.shape[1]}x{img.shape[0]}): map each part on its own, with --end {k} / --start {k}")
                yield k, name, img, reason, time_s

    def __repr__(self) -> str:
        return f"BagSource({self.description}, size={self.image_size})"
