"""A long 1080p dive video through `gapmap run`, as a user types it: wall time against the video's own duration,
against decoding alone, peak memory, keyframes, pieces against what the truth allows.

    .venv/bin/python benchmarks/bench_video.py [--duration 1200] [--size 1920x1080] [--seed 0]
                                               [--work /tmp/gapmap_bench_video] [--no-pictures]
                                               [--set KEY=VALUE ...] [--json OUT] [--simulate-only]

The video is simulated once per setting and cached (reused while its ``meta.json`` says the same size, duration
and seed): ``gapmap simulate WORK/video-SIZE-Ds-seedN --preset video --size SIZE --duration D`` (30 fps, barrel
lens, calibration.yaml beside it; 20 minutes is 36,000 frames, ~2 GB of mp4v; ``--simulate-only`` stops there, to
fill the cache ahead of a run on a quiet machine). Then:

- decode floor: a plain ``cv2.VideoCapture.read`` loop over the whole file (frames per second; nothing else);
- ``/usr/bin/time -v python -m gapmap run VIDEO --calibration calibration.yaml --out WORK/run-... --force --quiet``
  (``--no-pictures`` passed on when given): wall time and peak RSS from ``time -v``;
- from the outputs: frames in ``trajectory.csv`` (with keyframes, the frames mapped), the keyframe counts of
  ``report.json`` (whatever keys name keyframes), pieces (``components``) against the truth's components of
  frames linked by pairs overlapping >= 25 % (``meta.json``).

Targets (issue): wall time below the video's duration (faster than real time), within 1.5x of the decode floor,
peak RSS <= 4 GiB, pieces = what the truth allows. Prints the machine's load before and after; asserts nothing.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import cv2

REPO = Path(__file__).resolve().parents[1]


def simulate(out: Path, size: str, duration: float, seed: int) -> dict:
    meta = out / "meta.json"
    want = {"image_size": [int(v) for v in size.split("x")], "duration_s": duration, "seed": seed}
    if meta.is_file():
        m = json.loads(meta.read_text())
        if all(m.get(k) == v for k, v in want.items()):
            print(f"  cached: {out}")
            return m
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "gapmap", "simulate", str(out), "--preset", "video", "--size", size,
                        "--duration", str(duration), "--seed", str(seed), "--force"], cwd=REPO, capture_output=True,
                       text=True)
    if p.returncode != 0:
        sys.exit(f"gapmap simulate failed: {p.stderr.strip()}")
    print(f"  {p.stdout.strip()} ({time.perf_counter() - t0:.0f} s wall)")
    return json.loads(meta.read_text())


def decode_floor(video: Path) -> tuple[int, float]:
    """``(frames, seconds)`` of reading every frame with OpenCV and nothing else."""
    cap = cv2.VideoCapture(str(video))
    t0, n = time.perf_counter(), 0
    while True:
        ok, _ = cap.read()
        if not ok:
            break
        n += 1
    cap.release()
    return n, time.perf_counter() - t0


def _time_v(text: str, label: str) -> str | None:
    m = re.search(rf"^\s*{re.escape(label)}:\s*(.+)$", text, re.M)
    return m.group(1).strip() if m else None


def _clock(text: str) -> float:
    """``h:mm:ss`` or ``m:ss.ss`` (time -v's elapsed) -> seconds."""
    parts = [float(v) for v in text.split(":")]
    return sum(v * 60 ** k for k, v in enumerate(reversed(parts)))


def _keyframe_counts(report: dict) -> dict:
    """Every entry of ``report.json`` whose name says keyframe (the keyframe stage's counts, if it ran)."""
    return {k: v for k, v in report.items() if "keyframe" in k.lower()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=1200.0, help="seconds of video (default 1200: 20 minutes)")
    ap.add_argument("--size", default="1920x1080")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", type=Path, default=Path("/tmp/gapmap_bench_video"))
    ap.add_argument("--no-pictures", action="store_true", help="passed to gapmap run (no mosaic.png)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="passed to gapmap run")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    ap.add_argument("--simulate-only", action="store_true", help="only simulate (or find cached) the video")
    args = ap.parse_args()

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                            text=True).stdout.strip()
    print(f"bench_video {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC, commit {commit}, "
          f"{os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}", flush=True)
    tag = f"{args.size}-{args.duration:g}s-seed{args.seed}"
    sim = args.work / f"video-{tag}"
    meta = simulate(sim, args.size, args.duration, args.seed)
    video = sim / "video.mp4"
    print(f"  video: {meta['frames']} frames {args.size} at {meta['fps']:g} fps ({meta['duration_s']:g} s, "
          f"{video.stat().st_size / 2**30:.2f} GiB), {meta['jumps']} jump(s), truth allows {meta['components']} "
          f"piece(s) at >= {meta['component_min_overlap']:.0%} overlap", flush=True)
    if args.simulate_only:
        return 0

    n_dec, t_dec = decode_floor(video)
    print(f"  decode only: {n_dec} frames in {t_dec:.1f} s = {n_dec / t_dec:.0f} fps "
          f"({t_dec / meta['duration_s']:.2f}x real time)", flush=True)

    out = args.work / f"run-{tag}"
    cmd = ["/usr/bin/time", "-v", sys.executable, "-m", "gapmap", "run", str(video), "--calibration",
           str(sim / "calibration.yaml"), "--out", str(out), "--force", "--quiet"]
    cmd += ["--no-pictures"] if args.no_pictures else []
    cmd += [a for s in args.set for a in ("--set", s)]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        sys.exit(f"gapmap run failed ({p.returncode}): {p.stderr.strip()[-2000:]}")
    elapsed = _time_v(p.stderr, "Elapsed (wall clock) time (h:mm:ss or m:ss)")
    rss_kb = _time_v(p.stderr, "Maximum resident set size (kbytes)")
    wall_v = _clock(elapsed) if elapsed else wall
    rss_gib = int(rss_kb) / 2**20 if rss_kb else float("nan")
    report = json.loads((out / "report.json").read_text())
    with open(out / "trajectory.csv") as f:
        mapped = sum(1 for _ in f) - 1
    pieces = report.get("components")
    dur = meta["duration_s"]
    fig = {"frames": meta["frames"], "duration_s": dur, "size": args.size, "wall_s": wall_v,
           "real_time_ratio": wall_v / dur, "decode_s": t_dec, "decode_fps": n_dec / t_dec,
           "pipeline_fps": meta["frames"] / wall_v, "vs_decode": wall_v / t_dec, "peak_rss_gib": rss_gib,
           "frames_mapped": mapped, "keyframes": _keyframe_counts(report), "pieces": pieces,
           "truth_pieces_25": meta["components"], "camera": (report.get("camera") or {}).get("model"),
           "runtime_s": report.get("runtime_s"), "render_s": report.get("render_s"),
           "stage_timings_s": report.get("stage_timings_s"), "latency_ms": report.get("latency_ms"), "commit": commit}
    print(f"  gapmap run: {wall_v:.0f} s for {dur:g} s of video = {wall_v / dur:.2f}x real time "
          f"({'faster' if wall_v < dur else 'SLOWER'} than real time), {fig['pipeline_fps']:.1f} fps; "
          f"{fig['vs_decode']:.2f}x the decode floor (target <= 1.5x)", flush=True)
    print(f"  peak RSS {rss_gib:.2f} GiB (target <= 4), lens {fig['camera']}, {mapped} of {meta['frames']} frames "
          f"in trajectory.csv, keyframes {fig['keyframes'] or 'not reported'}")
    print(f"  pieces {pieces} (sizes {report.get('component_sizes', [])[:8]}), truth allows "
          f"{meta['components']} at >= {meta['component_min_overlap']:.0%}")
    lat = report.get("latency_ms") or {}
    print(f"  of it: mapping {report.get('runtime_s') or 0:.0f} s (report runtime_s), mosaic "
          f"{report.get('render_s') or 0:.0f} s (render_s); latency median / p95 {lat.get('median', 0):.0f} / "
          f"{lat.get('p95', 0):.0f} ms")
    stages = {k: round(v, 1) for k, v in (report.get("stage_timings_s") or {}).items()}
    print(f"  stage timings (s): {json.dumps(stages)}")
    print(f"  load after {os.getloadavg()[0]:.1f}")
    if args.json:
        args.json.write_text(json.dumps(fig, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
