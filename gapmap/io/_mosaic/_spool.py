"""The mapped frames of a video kept for its mosaic as they are mapped, so the mosaic does not decode the video again.

Why: with keyframes, the mosaic draws a few frames of many (2,561 of a 20-minute dive's 36,000), but re-reading
them decodes the whole video once more (the codec needs every frame before a keyframe): as long as the decode floor
itself (153 s of 1080p). A keyframe's undistorted full-size image is made anyway while mapping (its features), so it
is written here then, by a background thread, uint8 BGR at the original size into a temporary file: slot ``k`` (the
frame's state index) at ``k * h * w * 3`` bytes, the layout of `FrameStore`'s own file, which then adopts this file
instead of copying it (`FrameStore.from_images`, ``kept``). The thumbnail and `frame_sharpness` the store keeps of
every frame are made here too, from the same image: the same values the store's `put` makes at ``pre = 1``.

A frame not kept (one mapped before a ``--resume``'s checkpoint) is read again from the input as before.
The file lives in the system's temporary folder (~6 MB a 1080p frame): disk, not resident memory (`FrameStore`).
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from ._store import FrameFile, frame_sharpness, thumb_size, to_bgr

_QUEUED = 8  # frames waiting to be written, at most (~50 MB at 1080p)


class FrameSpool:
    """Frames by state index, at the original size ``image_size (w, h)``, written by one background thread.

    ``add(k, name, image)`` queues frame ``k`` (any image `to_bgr` takes; a frame of another size is not kept);
    ``wait()`` returns once every queued frame is written; ``select(names)`` drops what the map does not hold at
    that state; ``names[k]``, ``thumbs[k] (th, tw, 3) uint8``,
    ``sharpness[k]`` of the kept frames; ``get(k) (h, w, 3) uint8``; ``release() -> FrameFile`` hands the file
    to a `FrameStore` (the spool is then empty; ``holding`` false); ``close()`` deletes it."""

    def __init__(self, image_size: tuple[int, int]):
        self.image_size = (int(image_size[0]), int(image_size[1]))
        w, h = self.image_size
        self.shape = (h, w, 3)
        self.thumb_size = thumb_size(self.image_size)
        self.names: dict[int, str] = {}
        self.thumbs: dict[int, np.ndarray] = {}
        self.sharpness: dict[int, float] = {}
        self._file: FrameFile | None = FrameFile(self.shape, "gapmap-spool-")
        self._writer = ThreadPoolExecutor(1, thread_name_prefix="gapmap-spool")
        self._lock = threading.Lock()
        self._pending: list = []
        self.error: BaseException | None = None

    def add(self, k: int, name: str, image: np.ndarray) -> None:
        if self._file is None:
            return
        self._pending = [f for f in self._pending if not f.done()]
        if len(self._pending) >= _QUEUED:  # a slow disk: the mapping waits rather than holding frames in memory
            self._pending.pop(0).result()
        self._pending.append(self._writer.submit(self._write, int(k), str(name), image))

    def _write(self, k: int, name: str, image: np.ndarray) -> None:
        try:
            img = to_bgr(image)
            if img.shape != self.shape:  # the trajectory is for image_size: such a frame is read again
                return
            self._file.write(k, img)
            thumb = cv2.resize(img, self.thumb_size, interpolation=cv2.INTER_AREA)
            sharp = frame_sharpness(img)
            with self._lock:
                self.thumbs[k], self.sharpness[k], self.names[k] = thumb, sharp, name
        except BaseException as e:  # noqa: BLE001 - a frame not kept is read again; the error is kept to say so
            self.error = e

    def wait(self) -> None:
        """Every frame queued so far is written (or failed: then not kept)."""
        for f in self._pending:
            f.result()
        self._pending = []

    def select(self, names: list[str]) -> set[str]:
        """Keep only the frames that are state ``k`` of ``names`` (the map's frames, state order); their names."""
        self.wait()
        for k in [k for k, n in self.names.items() if k >= len(names) or names[k] != n]:
            del self.names[k], self.thumbs[k], self.sharpness[k]
        return set(self.names.values())

    @property
    def holding(self) -> bool:
        """Whether the spool still has its file (not yet released or closed)."""
        return self._file is not None

    def get(self, k: int) -> np.ndarray:
        out, whole = self._file.read(k)
        if not whole:
            raise OSError(f"the mosaic's frame spool ended at frame {k}")
        return out

    def release(self) -> FrameFile:
        """The file, now the caller's to close; the spool keeps nothing."""
        self.wait()
        self._writer.shutdown(wait=True)
        file, self._file = self._file, None
        self.names, self.thumbs, self.sharpness = {}, {}, {}
        return file

    def close(self) -> None:
        self._writer.shutdown(wait=True)
        if self._file is not None:
            self._file.close()
            self._file = None
