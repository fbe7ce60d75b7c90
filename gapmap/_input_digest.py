"""Whether the frames a run reads are the frames it mapped: per-frame digests for ``--resume`` and the mosaic.

The manifest's ``input_digest`` (`gapmap._run`) covers the selected files' names and sizes, so another survey with
other names or sizes is refused before anything is opened. That misses a survey replaced by one with the same
names and sizes, and frames rewritten in place. So every frame consumed gets a `frame_digest` as it is read
(no extra I/O: it hashes the bytes the loader read anyway), kept in the checkpoint beside its name
(``seen_digests``):

- at ``--resume`` the frames mapped before the checkpoint are read again (they are, to reach the first new one):
  the first whose digest differs is named in one line (`check_resumed`) before the run changes anything;
- the mosaic stage re-reads the mapped frames: one that is gone or changed is not drawn from the new bytes,
  it is warned about (one line) and listed in ``report.json``'s ``mosaic.missing_frames``, and the report is not
  ``complete`` (`MappedFrames`).

Digest of a frame: the blake2b of its image file's bytes (a page of an animated file: with the page number),
`gapmap.io._decode.bytes_digest`; a video's or a bag's frame, the blake2b of its decoded pixels (of every 4th
row and column above 1 MiB). Cost: hashing
the bytes already in memory, about 1 ms per MB on this machine (benchmarks/results/input_digest.md).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np

from ._errors import InputError

_FULL = 1 << 20  # decoded frames up to this many bytes are hashed whole


def frame_digest(source, frame) -> str:
    """The digest of ``frame`` as ``source`` just read it (see the module docstring)."""
    d = getattr(source, "file_digests", {}).get(frame.name) or getattr(frame, "digest", None)
    return d if d is not None else pixels_digest(frame.raw if hasattr(frame, "raw") else frame.image)


def pixels_digest(image: np.ndarray) -> str:
    """The digest of a decoded frame's pixels (as decoded: before any undistortion, `gapmap.io.DeferredFrame`)."""
    img = np.asarray(image)
    h = hashlib.blake2b(repr((img.shape, img.dtype.str)).encode(), digest_size=16)
    # a video's 1080p frame: every 4th row and column (6 MB would cost ~7 ms a frame; its file is in the manifest)
    h.update(memoryview(_subsampled(img)).cast("B"))
    return h.hexdigest()


def _subsampled(img: np.ndarray) -> np.ndarray:
    """``img[::4, ::4]`` contiguous (whole when at most `_FULL` bytes). OpenCV's nearest-neighbour resize by exactly
    1/4 picks the same pixels (``x_src = 4 x_dst``) in a quarter of numpy's strided copy of 3-byte pixels (~0.6 vs
    ~2.5 ms at 1080p), for the uint8 images of 1-4 channels whose sides divide by 4 (tests/test_input_digest.py)."""
    if img.nbytes <= _FULL:
        return np.ascontiguousarray(img)
    h, w = img.shape[:2]
    if (img.dtype == np.uint8 and img.flags.c_contiguous and h % 4 == 0 and w % 4 == 0
            and (img.ndim == 2 or (img.ndim == 3 and img.shape[2] in (1, 3, 4)))):
        out = cv2.resize(img, (w // 4, h // 4), interpolation=cv2.INTER_NEAREST)
        return out.reshape((h // 4, w // 4) + img.shape[2:])
    return np.ascontiguousarray(img[::4, ::4])


def files_digest(root: Path, files: list[Path], chunk: int = 1 << 22) -> str:
    """The blake2b (32 hex digits) of every file's name relative to ``root`` and its bytes, in order: another survey
    with the same names and sizes, or a frame rewritten in place, gives another digest. Reads every file once
    (``chunk`` bytes at a time: a video costs no memory); an unreadable one is an `InputError` line."""
    h = hashlib.blake2b(digest_size=16)
    for f in files:
        h.update(repr((f.relative_to(root).as_posix(), f.stat().st_size)).encode())
        try:
            with open(f, "rb") as fh:
                while block := fh.read(chunk):
                    h.update(block)
        except OSError as e:
            raise InputError(f"cannot read {f}: {e.strerror or e}") from None
    return h.hexdigest()


def recorded_digests(ckpt: dict) -> list[str] | None:
    """The checkpoint's digests of its consumed frames (None: a checkpoint without them, or a malformed list)."""
    d = ckpt.get("seen_digests")
    if isinstance(d, list) and len(d) == len(ckpt.get("seen", ())) and all(isinstance(v, str) for v in d):
        return list(d)
    return None


def check_resumed(digests: list[str] | None, k: int, source, frame) -> None:
    """``--resume``: `InputError` (one line) when the ``k``-th consumed frame is not the one the checkpoint holds."""
    if digests and k < len(digests) and digests[k] and digests[k] != frame_digest(source, frame):
        raise InputError(f"--resume: frame {frame.name} changed since it was mapped (its contents differ from the "
                         "checkpoint's); the input is not the one mapped (use --force to start over)")


class MappedFrames:
    """The mapped frames as the mosaic re-reads them from ``source``: iterating gives ``(state k, image)`` for
    every frame named in ``names`` (state order) whose digest still matches ``expected`` (name -> digest; None:
    not checked). `missing` then lists ``(name, reason)`` of the mapped frames not drawn. ``kept``: names drawn from
    elsewhere (`gapmap.io._mosaic._spool`: frames kept while mapping), never missing."""

    def __init__(self, source, names: list[str], expected: dict[str, str] | None = None, kept=()):
        self.source, self.names, self.expected = source, list(names), expected
        self._index = {name: k for k, name in enumerate(self.names)}
        self._kept = {self._index[n] for n in kept if n in self._index}
        self._changed: dict[int, str] = {}
        self._drawn: set[int] = set()

    def __iter__(self):
        self._drawn.clear()
        self._changed.clear()
        for fr in self.source:
            k = self._index.get(fr.name)
            if k is None:
                continue
            want = None if self.expected is None else self.expected.get(fr.name)
            if want and want != frame_digest(self.source, fr):
                self._changed[k] = "changed since it was mapped"
                continue
            self._drawn.add(k)
            yield k, fr.image

    def missing(self) -> list[tuple[str, str]]:
        skipped = dict(getattr(self.source, "skipped", ()))
        return [(name, self._changed.get(k) or skipped.get(name) or "not found when the mosaic was drawn")
                for k, name in enumerate(self.names) if k not in self._drawn and k not in self._kept]


def note_missing(rep: dict, missing: list[tuple[str, str]], warn) -> None:
    """Put the mapped frames the mosaic lacks into ``rep`` (``mosaic.missing_frames``, not ``complete``) and say so
    in one ``warn`` line."""
    if not missing:
        return
    rep["complete"] = False
    rep.setdefault("mosaic", {})["missing_frames"] = [{"name": n, "reason": r} for n, r in missing]
    name, reason = missing[0]
    warn(f"the mosaic lacks {len(missing)} mapped frame(s) (first: {name}: {reason}); the run is not complete")
