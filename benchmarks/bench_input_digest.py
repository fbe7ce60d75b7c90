"""Cost of the per-frame input digest (`gapmap._input_digest`) against the decoding it rides on.

    .venv/bin/python benchmarks/bench_input_digest.py [--frames 1000] [--hd 200] [--work /tmp/gapmap_bench_digest]

The digest is the blake2b of the bytes the loader reads anyway (`gapmap.io._decode.bytes_digest`); `gapmap run`
has no switch to turn it off, so this times the three steps of reading a frame one by one, interleaved per file
(read the bytes, decode them, hash them), on ``--frames`` 256x192 PNGs (the paper's frame size) and ``--hd``
1920x1080 JPEGs (quality 90), written once under ``--work``; and the pixel digest of a decoded 1080p video frame
(every 4th row and column). Prints the machine's load before and after, the totals and the share of the digest in
reading a frame; asserts nothing.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import cv2
import numpy as np

from gapmap._input_digest import frame_digest
from gapmap.io import Frame
from gapmap.io._decode import bytes_digest


def _frames(work: Path, n: int, size: tuple[int, int], ext: str) -> list[Path]:
    d = work / f"{size[0]}x{size[1]}{ext}"
    d.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.integers(0, 255, (size[1] * 2, size[0] * 2, 3), np.uint8), (0, 0), 3)
    files = []
    for k in range(n):
        p = d / f"f{k:05d}{ext}"
        if not p.exists():
            y, x = (k * 7) % size[1], (k * 13) % size[0]
            quality = [cv2.IMWRITE_JPEG_QUALITY, 90] if ext == ".jpg" else []
            cv2.imwrite(str(p), base[y:y + size[1], x:x + size[0]], quality)
        files.append(p)
    return files


def _time(files: list[Path]) -> dict:
    t = {"read": 0.0, "decode": 0.0, "digest": 0.0, "mb": 0.0}
    for p in files:
        t0 = time.perf_counter()
        data = np.fromfile(str(p), np.uint8)
        t1 = time.perf_counter()
        cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        t2 = time.perf_counter()
        bytes_digest(data)
        t3 = time.perf_counter()
        t["read"] += t1 - t0
        t["decode"] += t2 - t1
        t["digest"] += t3 - t2
        t["mb"] += data.size / 1e6
    return t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--hd", type=int, default=200)
    ap.add_argument("--work", default="/tmp/gapmap_bench_digest")
    a = ap.parse_args()
    work = Path(a.work)
    print(f"load average before: {os.getloadavg()}")
    for label, files in ((f"{a.frames} PNG 256x192", _frames(work, a.frames, (256, 192), ".png")),
                         (f"{a.hd} JPEG 1920x1080", _frames(work, a.hd, (1920, 1080), ".jpg"))):
        _time(files[:20])  # page cache and code warm
        t = _time(files)
        n = len(files)
        print(f"{label}: {t['mb']:.1f} MB; per frame read {t['read'] / n * 1e3:.3f} ms, decode "
              f"{t['decode'] / n * 1e3:.3f} ms, digest {t['digest'] / n * 1e3:.3f} ms "
              f"({100 * t['digest'] / (t['read'] + t['decode']):.1f} % of reading a frame); "
              f"digest total {t['digest']:.3f} s")
    img = cv2.imread(str(_frames(work, 1, (1920, 1080), ".jpg")[0]))
    t0 = time.perf_counter()
    for _ in range(50):
        frame_digest(None, Frame(0, "frame_000000", img))
    print(f"video frame 1920x1080 pixel digest: {(time.perf_counter() - t0) / 50 * 1e3:.3f} ms")
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
