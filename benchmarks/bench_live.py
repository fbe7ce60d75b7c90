"""Benchmark of live input through `gapmap run` as a user types it (subprocesses): the reader thread's gain on a
video, and the drops under a stream faster than the mapper.

    .venv/bin/python benchmarks/bench_live.py [--work /tmp/gapmap_bench_live] [--frames 90] [--size 1920x1080]
                                              [--repeats 2] [--fps 60] [--stream-frames 300]

1. The survey ``WORK/survey`` (``gapmap simulate --preset dense --frames N --size WxH``, reused while its
   ``meta.json`` is there) is encoded once as ``WORK/survey.mp4`` (MPEG-4, 30 fps).
2. Reader thread: ``gapmap run WORK/survey.mp4 --out ... --force --quiet`` with ``--set run.read_ahead=0`` (decoded
   in the mapping thread) and with the default (a thread decodes ahead), interleaved ``--repeats`` times (the
   first pair also fills the JIT cache: it is reported, the median taken over the rest when there are any). Measured:
   the process's start to exit, ``report.json``'s ``wall_s`` (start to the last estimate) and ``render_s`` (the
   mosaic, which reads the video again through the same reader).
3. Drops: the survey's frames as JPEG, looped to ``--stream-frames``, served at ``--fps`` as an MJPEG stream from
   127.0.0.1 (`tests/mjpeg_server.py`), mapped by ``gapmap run http://127.0.0.1:PORT/stream.mjpg`` under the
   default ``live.drop_policy = newest``; and the video read with ``--realtime`` (its 30 fps). Measured: frames
   received, mapped, dropped, the per-frame latency.

Prints the machine, its load average before and after, the date and the commit; asserts nothing.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "tests")]  # this checkout's gapmap; the test's MJPEG server

import cv2  # noqa: E402

from mjpeg_server import MJPEGServer  # noqa: E402


def gapmap(*args) -> tuple[float, subprocess.CompletedProcess]:
    t = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "gapmap", *map(str, args)], cwd=REPO, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"gapmap {' '.join(map(str, args))} -> {p.returncode}\n{p.stderr[-2000:]}")
    return time.perf_counter() - t, p


def survey(work: Path, frames: int, size: str) -> tuple[Path, Path]:
    d = work / "survey"
    if not (d / "meta.json").is_file():
        gapmap("simulate", d, "--preset", "dense", "--frames", frames, "--size", size, "--force")
    video = work / "survey.mp4"
    if not video.is_file():
        images = sorted((d / "images").iterdir())
        first = cv2.imread(str(images[0]))
        out = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (first.shape[1], first.shape[0]))
        for f in images:
            out.write(cv2.imread(str(f)))
        out.release()
    return d, video


def report(out: Path) -> dict:
    return json.loads((out / "report.json").read_text())


def reader_gain(work: Path, video: Path, repeats: int) -> dict:
    rows = {0: [], None: []}
    for r in range(repeats):
        for ahead in (0, None):
            out = work / f"run-ahead-{ahead}"
            extra = ["--set", "run.read_ahead=0"] if ahead == 0 else []
            wall, _ = gapmap("run", video, "--out", out, "--force", "--quiet", *extra)
            rep = report(out)
            rows[ahead].append((wall, rep["wall_s"], rep.get("render_s", 0.0)))
            print(f"  repeat {r}: read_ahead={'0 (inline)' if ahead == 0 else 'default (thread)'}: process "
                  f"{wall:.1f} s, wall_s {rep['wall_s']:.1f} s, render_s {rep.get('render_s', 0.0):.1f} s", flush=True)
    keep = slice(1, None) if repeats > 1 else slice(None)
    med = {k: [statistics.median(x[i] for x in v[keep]) for i in range(3)] for k, v in rows.items()}
    return {"inline": med[0], "thread": med[None]}


def drops(work: Path, images: Path, video: Path, fps: float, n: int) -> None:
    jpegs = work / "jpegs"
    jpegs.mkdir(exist_ok=True)
    files = sorted(images.iterdir())
    looped = []
    for k in range(n):
        f = jpegs / f"{files[k % len(files)].stem}.jpg"
        if not f.is_file():
            cv2.imwrite(str(f), cv2.imread(str(files[k % len(files)])), [cv2.IMWRITE_JPEG_QUALITY, 90])
        looped.append(f)
    with MJPEGServer(looped, fps=fps) as server:
        wall, _ = gapmap("run", server.url, "--out", work / "run-stream", "--force", "--quiet", "--no-pictures")
    rep = report(work / "run-stream")
    lat = rep.get("latency_ms", {})
    print(f"  {fps:g} fps MJPEG stream, {n} frames ({n / fps:.1f} s): received {rep['frames_received']}, mapped "
          f"{rep['frames']}, dropped {rep['frames_dropped']} (policy {rep['drop_policy']}); latency median "
          f"{lat.get('median', float('nan')):.0f} ms, p95 {lat.get('p95', float('nan')):.0f} ms; process {wall:.1f} s")
    wall, _ = gapmap("run", video, "--realtime", "--out", work / "run-realtime", "--force", "--quiet", "--no-pictures")
    rep = report(work / "run-realtime")
    print(f"  --realtime on the video (30 fps): received {rep['frames_received']}, mapped {rep['frames']}, dropped "
          f"{rep['frames_dropped']}; process {wall:.1f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="/tmp/gapmap_bench_live")
    ap.add_argument("--frames", type=int, default=90)
    ap.add_argument("--size", default="1920x1080")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--fps", type=float, default=60.0)
    ap.add_argument("--stream-frames", type=int, default=300)
    ap.add_argument("--skip-gain", action="store_true", help="only the drops")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout
    print(f"bench_live {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC, commit {commit.strip()}, "
          f"{os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}")
    d, video = survey(work, args.frames, args.size)
    print(f"video {video} ({args.frames} frames, {args.size}, mp4v 30 fps)")
    if not args.skip_gain:
        g = reader_gain(work, video, args.repeats)
        (pi, wi, ri), (pt, wt, rt) = g["inline"], g["thread"]
        print(f"reader thread: process {pi:.1f} -> {pt:.1f} s ({pi / pt:.2f}x), wall_s {wi:.1f} -> {wt:.1f} s "
              f"({wi / wt:.2f}x), render_s {ri:.1f} -> {rt:.1f} s")
    print("drops:")
    drops(work, d / "images", video, args.fps, args.stream_frames)
    print(f"load after {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
