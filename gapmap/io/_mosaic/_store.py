"""Frames kept for a mosaic's several passes (statistics, then tiles), in bounded memory.

The frame source is read once. Every frame is kept as uint8 BGR at the STORE resolution: the original size, or
shrunk by ``pre`` when the canvas is drawn at ``k < 0.5`` (warping a big frame to a few px with bilinear sampling
aliases badly). Pixel-centre convention: ``x_orig = (x_store + 0.5) / pre - 0.5`` (`store_to_frame`). Beyond
``budget_bytes`` the frames live in a temporary file, read and written frame by frame (``pread`` / ``pwrite``), so
resident memory stays bounded for any survey length. Not a memory map: the pages of a map count as the process's
resident memory once touched (a 10,000-frame dive's 1.5 GB store did, on top of the mapper), those of the page
cache do not and the kernel drops them first. A ``(N, th, tw, 3)`` uint8 thumbnail of every frame (about 64 px
wide) is kept in memory for the illumination statistics.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable

import cv2
import numpy as np

from ..._interrupt import poll

THUMB_WIDTH = 64


def to_bgr(img: np.ndarray) -> np.ndarray:
    """Any image (grey, BGR, BGRA; uint8, uint16 or float 0..1 / 0..255) as ``(h, w, 3)`` uint8 BGR."""
    img = np.asarray(img)
    if img.dtype != np.uint8:
        if img.dtype == np.uint16:
            img = (img // 257).astype(np.uint8)
        else:
            f = img.astype(np.float32)
            f = f * 255.0 if f.max(initial=0) <= 1.0 else f
            img = np.clip(f, 0, 255).astype(np.uint8)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.shape[2] == 4:
        return img[:, :, :3]
    if img.shape[2] == 1:
        return cv2.cvtColor(img[:, :, 0], cv2.COLOR_GRAY2BGR)
    return img


SHARPNESS_HALF_PX = 720  # frames at least this high and wide: `frame_sharpness` at half resolution


def frame_sharpness(img: np.ndarray) -> float:
    """Mean squared gradient of the grey frame smoothed at sigma 2 px: detail at the scale of seabed texture,
    insensitive to sensor noise (which dominates the plain Laplacian), low for motion-blurred or hazy frames.

    A frame of at least `SHARPNESS_HALF_PX` on both sides is measured at half resolution (INTER_AREA, sigma 1 px
    there: the same scale of detail; the squared gradient per original px, so the figure stays comparable), a
    quarter of the work on a 1080p frame. Only ever compared between frames of one survey (`blur_penalty`)."""
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    h, w = grey.shape
    d = 2 if min(h, w) >= SHARPNESS_HALF_PX else 1
    if d > 1:
        grey = cv2.resize(grey, (w // d, h // d), interpolation=cv2.INTER_AREA)
    g = cv2.GaussianBlur(grey.astype(np.float32), (0, 0), 2.0 / d)
    gx, gy = cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1)
    return float(np.mean(gx * gx + gy * gy)) / (d * d)


def store_factor(scale: float, image_size: tuple[int, int]) -> float:
    """``pre`` (store px per original px) for a canvas drawn at ``scale``: 1 unless ``scale < 0.5``."""
    if scale >= 0.5:
        return 1.0
    return max(scale * 1.5, 1.0 / max(image_size))


def store_to_frame(pre: float) -> np.ndarray:
    """``(3, 3)`` store px -> original frame px."""
    return np.array([[1.0 / pre, 0.0, 0.5 / pre - 0.5], [0.0, 1.0 / pre, 0.5 / pre - 0.5], [0.0, 0.0, 1.0]])


def thumb_size(image_size: tuple[int, int]) -> tuple[int, int]:
    """``(tw, th)`` of a frame's thumbnail for frames of ``image_size (w, h)`` (`FrameStore.thumbs`)."""
    w, h = image_size
    tw = min(THUMB_WIDTH, w)
    return tw, max(int(round(h * tw / w)), 1)


class FrameFile:
    """Frames of one ``shape (h, w, 3)`` uint8 in a temporary file, slot ``k`` at ``k * nbytes`` (``pread`` /
    ``pwrite``: the page cache holds them, not the process). The store's file, and the spool's it adopts."""

    def __init__(self, shape: tuple[int, int, int], prefix: str):
        self.shape = tuple(int(v) for v in shape)
        self.nbytes = int(np.prod(self.shape))
        self._tmp = tempfile.TemporaryDirectory(prefix=prefix)
        self._fd = os.open(os.path.join(self._tmp.name, "frames.u8"), os.O_RDWR | os.O_CREAT, 0o600)

    def write(self, k: int, img: np.ndarray) -> None:
        data = memoryview(np.ascontiguousarray(img, np.uint8)).cast("B")
        offset, done = k * self.nbytes, 0
        while done < len(data):  # a short write is possible in principle: go on from where it stopped
            done += os.pwrite(self._fd, data[done:], offset + done)

    def read(self, k: int) -> tuple[np.ndarray, bool]:
        """Frame ``k`` and whether it was all there (never written: a hole reads as zeros, beyond the end the rest
        is zeros too)."""
        out = np.empty(self.shape, np.uint8)
        view, offset, done = memoryview(out).cast("B"), k * self.nbytes, 0
        while done < self.nbytes:
            got = os.preadv(self._fd, [view[done:]], offset + done)
            if got <= 0:
                view[done:] = bytes(self.nbytes - done)
                return out, False
            done += got
        return out, True

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None


class FrameStore:
    """Frames ``0..n-1`` (``present[k]`` false for those never given) at the store resolution.

    ``get(k) -> (h, w, 3) uint8``; ``thumbs (n, th, tw, 3) uint8``; ``thumb_to_frame (3, 3)`` thumb px ->
    original frame px; ``sharpness (n,)`` `frame_sharpness` of every frame (for the seams)."""

    def __init__(self, n: int, image_size: tuple[int, int], pre: float, budget_bytes: int = 512 << 20,
                 kept=None):
        w, h = (int(v) for v in image_size)
        self.image_size = (w, h)
        self.pre = float(pre)
        self.size = (max(int(round(w * pre)), 1), max(int(round(h * pre)), 1)) if pre != 1.0 else (w, h)
        sw, sh = self.size
        self.thumb_size = tw, th = thumb_size((w, h))
        self.thumb_to_frame = np.array([[w / tw, 0.0, 0.5 * w / tw - 0.5], [0.0, h / th, 0.5 * h / th - 0.5],
                                        [0.0, 0.0, 1.0]])
        self.present = np.zeros(n, bool)
        self.sharpness = np.zeros(n, np.float32)
        self.thumbs = np.zeros((n, th, tw, 3), np.uint8)
        self._file: FrameFile | None = None
        if n * sh * sw * 3 > budget_bytes:
            self._frames = None
            if self._adopts(kept):  # the spool's file is laid out as ours: its frames stay where they are
                for k in (k for k in kept.names if k < n):
                    self.thumbs[k], self.sharpness[k], self.present[k] = kept.thumbs[k], kept.sharpness[k], True
                self._file = kept.release()
                return
            self._file = FrameFile((sh, sw, 3), "gapmap-mosaic-")
        else:
            self._frames = np.zeros((n, sh, sw, 3), np.uint8)

    def _adopts(self, kept) -> bool:
        """Whether the store takes over the file of ``kept`` (a `FrameSpool`): frames at the original size."""
        return (kept is not None and self.pre == 1.0 and self.size == self.image_size
                and tuple(kept.image_size) == self.image_size and (kept.thumb_size == self.thumb_size))

    @property
    def on_disk(self) -> bool:
        """Whether the frames live in the temporary file (beyond the memory budget)."""
        return self._file is not None

    def _write(self, k: int, img: np.ndarray) -> None:
        if self._file is None:
            self._frames[k] = img
        else:
            self._file.write(k, img)

    def put(self, k: int, image: np.ndarray) -> None:
        img = to_bgr(image)
        w, h = self.image_size
        if img.shape[1] != w or img.shape[0] != h:  # a frame of another size: the trajectory is for image_size
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        if self.size != (w, h):
            img = cv2.resize(img, self.size, interpolation=cv2.INTER_AREA)
        self._write(k, img)
        self.thumbs[k] = cv2.resize(img, self.thumb_size, interpolation=cv2.INTER_AREA)
        self.sharpness[k] = frame_sharpness(img)
        self.present[k] = True

    def get(self, k: int) -> np.ndarray:
        """Frame ``k`` ``(h, w, 3)`` uint8 (in memory: a view of the store; else a fresh array read from the file)."""
        if self._file is None:
            return np.asarray(self._frames[k])
        return self._file.read(k)[0]  # a frame never written reads as zeros

    def correct(self, illum) -> None:
        """Replace every frame by ``illum.apply(frame, k)`` (an `Illumination`), once before compositing: tiles
        visit a frame several times."""
        for k in np.nonzero(self.present)[0]:
            self._write(int(k), illum.apply(self.get(int(k)), int(k)))

    def close(self) -> None:
        self._frames = None
        if self._file is not None:
            self._file.close()
            self._file = None

    @classmethod
    def from_images(cls, images: Iterable[tuple[int, np.ndarray]], n: int, image_size: tuple[int, int], pre: float,
                    valid: np.ndarray, budget_bytes: int = 512 << 20, kept=None) -> FrameStore:
        """Read ``(index, image)`` pairs once; indices out of range or with ``valid[k]`` false are skipped.
        ``kept``: a `FrameSpool` (`_spool`) holding more of the frames (``images`` then gives the others): on disk
        at the original size the store adopts its file, else its frames are put like the others."""
        store = cls(n, image_size, pre, budget_bytes, kept)
        if kept is not None and kept.holding:  # not adopted: copied
            for k in sorted(kept.names):
                poll()
                if 0 <= k < n and valid[k]:
                    store.put(k, kept.get(k))
        drop = store.present & ~np.asarray(valid, bool)[:n]  # an adopted frame whose state has no finite pose
        store.present[drop], store.thumbs[drop], store.sharpness[drop] = False, 0, 0.0
        for k, image in images:
            poll()  # a signal stops the reading here (`gapmap._interrupt.stoppable`)
            if 0 <= k < n and valid[k]:
                store.put(int(k), image)
        return store
