"""Decoding image files for `gapmap.io._loaders`: bytes to a uint8 frame, pages of animated files, frame names.

The conventions (bit depth, pages, names) are the loader's, in its module docstring. Everything here takes a path
through Python's own file I/O (``np.fromfile``) and decodes from memory (``cv2.imdecode`` / ``cv2.imdecodemulti``):
OpenCV's path-taking calls crash (SIGSEGV) on a path that is not valid UTF-8, so only `page_count` calls one, and
only for a path that is. The decoders' own complaints about corrupt files are silenced (`_quiet_stderr`): the loader
reports a skipped frame once.
"""

from __future__ import annotations

import re

import contextlib
import hashlib
import os
from pathlib import Path

import cv2
import numpy as np

from .._errors import InputError

_MULTI_PAGE = (".png", ".apng", ".gif", ".tif", ".tiff", ".webp")  # formats that may hold several frames


_CONTROL = re.compile(r"[\x00-\x1f\x7f]")


def display_name(name: str) -> str:
    """``name`` as every output writes it: a name decoded from bytes that are not UTF-8 (``os.fsdecode`` leaves
    them as lone surrogates, which no UTF-8 file can hold) gets each such byte as ``\\xHH``, and so does each
    control character (a carriage return or a tab in a file name would break a CSV row)."""
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        name = name.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")
    return _CONTROL.sub(lambda m: f"\\x{ord(m.group()):02x}", name)


def frame_names(files: list[Path]) -> list[str]:
    """The frame names of ``files`` (`display_name`): their file names, or when two share one, every file's path
    from the files' common folder (posix separators), so frames of two folders are kept apart."""
    names = [p.name for p in files]
    if len(set(names)) < len(names):
        paths = [os.path.abspath(p) for p in files]
        top = os.path.commonpath([os.path.dirname(p) for p in paths])
        names = [Path(os.path.relpath(p, top)).as_posix() for p in paths]
    return [display_name(n) for n in names]


def _bits(img: np.ndarray) -> int:
    """The bits ``img``'s values use (8 at least; at most its integer type's)."""
    m = int(img.max()) if img.size else 0
    return int(min(8 * img.dtype.itemsize, max(8, m.bit_length())))


_SENSOR_DEPTHS = (8, 10, 12, 14, 16, 24, 32)


def sensor_depth(bits: int) -> int:
    """The smallest common sensor depth that holds ``bits`` bits (11 -> 12, 15 -> 16)."""
    return next((d for d in _SENSOR_DEPTHS if d >= bits), 32)


def to_uint8(img: np.ndarray, bits: int | None = None) -> np.ndarray:
    """Any decoded image -> uint8 with 1 or 3 channels (see the module docstring for the scaling): an integer
    image deeper than 8 bits is scaled by ``255 / (2**b - 1)``, ``b = bits`` (the survey's depth) unless the image
    uses more bits (then its container's), or without ``bits`` the `sensor_depth` of the bits it uses."""
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[..., :3]
    elif img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    elif img.ndim == 3 and img.shape[2] == 2:  # grey + alpha
        img = img[..., 0]
    if img.dtype == np.uint8:
        return np.ascontiguousarray(img)
    if img.dtype in (np.uint16, np.int16, np.uint32, np.int32):
        own = _bits(img)
        b = sensor_depth(own) if bits is None else (bits if own <= bits else 8 * img.dtype.itemsize)
        out = img.astype(np.float32) * (255.0 / (2 ** b - 1))
        return np.clip(out + 0.5, 0, 255).astype(np.uint8)
    if img.dtype.kind == "f":
        f = np.nan_to_num(img.astype(np.float32))
        top = 1.0 if f.size and f.max() <= 1.0 else 255.0
        return np.clip(f * (255.0 / top) + 0.5, 0, 255).astype(np.uint8)
    return np.clip(img, 0, 255).astype(np.uint8)


@contextlib.contextmanager
def _quiet_stderr():
    """Silence C-level stderr (libpng / libjpeg print their own lines for corrupt files; we report once)."""
    try:
        fd = os.dup(2)
    except OSError:
        yield
        return
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(fd, 2)
        os.close(fd)


def bytes_digest(data) -> str:
    """The blake2b digest (32 hex digits) of a file's bytes (``data``: any buffer)."""
    return hashlib.blake2b(memoryview(data), digest_size=16).hexdigest()


def _decode(path: Path, digests: dict | None = None, name: str = "") -> tuple[np.ndarray | None, str]:
    """``(raw decoded image or None, reason)``: never raises for a bad file. ``digests[name]``: the file's
    `bytes_digest` (when ``digests`` is given and the file could be read)."""
    try:
        data = np.fromfile(str(path), np.uint8)
    except OSError as e:
        return None, f"unreadable ({e.strerror or e})"
    if digests is not None:
        digests[name] = bytes_digest(data)
    if data.size == 0:
        return None, "empty file"
    try:
        with _quiet_stderr():
            img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    except cv2.error:  # a header claiming more pixels than OpenCV will allocate (CV_IO_MAX_IMAGE_PIXELS)
        return None, "not a decodable image (its header claims more pixels than can be decoded)"
    if img is None or img.size == 0:
        return None, "not a decodable image (corrupt or truncated)"
    return img, ""


def page_count(path: Path) -> int:
    """How many frames the image file ``path`` holds (an animated GIF / APNG / WebP or a multi-page TIFF: its
    pages; anything else, or a file OpenCV cannot count, 1). Reads headers only (``cv2.imcount``)."""
    if path.suffix.lower() not in _MULTI_PAGE:
        return 1
    try:
        str(path).encode("utf-8")  # OpenCV crashes (SIGSEGV) on a path that is not valid UTF-8
        with _quiet_stderr():
            n = int(cv2.imcount(str(path)))
    except (cv2.error, UnicodeEncodeError, SystemError, OverflowError):  # counted by decoding the file's bytes
        n = len(_decode_pages(path)[0] or [None])
    return max(1, n)


def _decode_pages(path: Path) -> tuple[list[np.ndarray] | None, str, str | None]:
    """``(every page of the file, decoded, or None, reason, the file's bytes_digest or None)``: never raises for a
    bad file."""
    try:
        data = np.fromfile(str(path), np.uint8)
    except OSError as e:
        return None, f"unreadable ({e.strerror or e})", None
    with _quiet_stderr():
        try:
            ok, pages = cv2.imdecodemulti(data, cv2.IMREAD_UNCHANGED) if data.size else (False, [])
        except cv2.error:
            ok, pages = False, []
    pages = [p for p in pages if p is not None and p.size] if ok else []
    return (pages or None), ("" if pages else "not a decodable image (corrupt or truncated)"), bytes_digest(data)


def read_image(path: str | Path) -> np.ndarray:
    """Read one image file as uint8 (grey or BGR); `InputError` if it is missing or not an image."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"image not found: {path}")
    if path.is_dir():
        raise InputError(f"expected an image file, got a folder: {path}")
    img, reason = _decode(path)
    if img is None:
        raise InputError(f"{path} is not a readable image ({reason})")
    return to_uint8(img)
