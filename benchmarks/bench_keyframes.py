"""Benchmark of video keyframes through `gapmap run` (a subprocess, as a user types it): keyframes on against off.

    .venv/bin/python benchmarks/bench_keyframes.py [--frames 600] [--size 960x540] [--work /tmp/gapmap_bench_kf]
                                                   [--set KEY=VALUE ...]

The video (`crop_video`): a window of the frame size moved over the real seabed photograph
``../shared/data/seabed_pair/scene1.png`` (1920x1080) in two rows, left to right, the second row half a frame
height below the first, encoded with OpenCV (mp4v, 30 fps); between the rows the window jumps back (a gap:
no overlap with the frame before); two frames are blurred. ``groundtruth.csv``: every input frame's translation
(``frame`` = input index, the window's integer offsets), so ``gapmap eval`` lines the keyframes up with it.

Per mode (``keyframes.mode`` on, then off): ``/usr/bin/time -v python -m gapmap run video.mp4 --out ... --quiet``
from a fresh folder, then ``gapmap eval``; printed: wall time, peak RSS, states, keyframe counts and reasons,
pieces (components in ``trajectory.csv``) against the truth's (1: the rows overlap 50 %), centre error. The
numba kernel cache is warm (``gapmap warmup``) and both modes share one JAX compilation cache, the first run
warming it. Asserts nothing.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
SCENE = Path(os.environ.get("GAPMAP_SHARED_DATA", REPO.parent / "shared" / "data")) / "seabed_pair" / "scene1.png"


def crop_video(out: Path, frames: int, size: tuple[int, int], blurred=(), scene: Path = SCENE, fps: float = 30.0,
               row_gap: float = 0.5) -> Path:
    """Write ``out/video.mp4`` (``frames`` frames of ``size`` cropped from ``scene``) and ``out/groundtruth.csv``.

    Two rows of ``frames // 2`` frames each, left to right across the scene; the second row ``row_gap`` frame
    heights below the first (the jump from the end of row 1 to the start of row 2 is the gap); the frames of
    ``blurred`` (input indices) get a Gaussian blur (sigma 3 px). Truth: ``H_i`` a translation by the window's
    offset from frame 0's, in pixels of the frame (the video is the crop, unscaled). Returns the video's path.
    """
    img = cv2.imread(str(scene), cv2.IMREAD_COLOR)
    if img is None:
        raise SystemExit(f"cannot read {scene}")
    H, W = img.shape[:2]
    w, h = size
    per_row = frames // 2
    xs = np.round(np.linspace(0, W - w, per_row)).astype(int)
    y0 = (H - h - round(row_gap * h)) // 2
    offsets = [(x, y0) for x in xs] + [(x, y0 + round(row_gap * h)) for x in xs]
    offsets += [offsets[-1]] * (frames - len(offsets))
    out.mkdir(parents=True, exist_ok=True)
    path = out / "video.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        raise SystemExit("OpenCV cannot write mp4v video here")
    with open(out / "groundtruth.csv", "w", newline="") as f:
        rows = csv.writer(f)
        rows.writerow(["frame", "filename", "s", "theta", "tx", "ty"])
        for k, (x, y) in enumerate(offsets):
            crop = np.ascontiguousarray(img[y:y + h, x:x + w])
            writer.write(cv2.GaussianBlur(crop, (0, 0), 3.0) if k in blurred else crop)
            rows.writerow([k, f"frame_{k:06d}", 1.0, 0.0, x - offsets[0][0], y - offsets[0][1]])
    writer.release()
    return path


def _peak_rss_mib(stderr: str) -> float:
    m = re.search(r"Maximum resident set size \(kbytes\): (\d+)", stderr)
    return int(m.group(1)) / 1024 if m else float("nan")


def run_mode(video: Path, truth: Path, out: Path, mode: str, jit: Path, sets: list[str]) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    args = ["run", str(video), "--out", str(out), "--quiet", "--set", f"keyframes.mode={mode}",
            "--set", f"run.jit_cache_dir={jit}"] + [a for s in sets for a in ("--set", s)]
    t = time.perf_counter()
    p = subprocess.run(["/usr/bin/time", "-v", sys.executable, "-m", "gapmap", *args], cwd=REPO,
                       capture_output=True, text=True)
    wall = time.perf_counter() - t
    if p.returncode != 0:
        raise SystemExit(f"gapmap run ({mode}) -> {p.returncode}\n{p.stderr[-2000:]}")
    subprocess.run([sys.executable, "-m", "gapmap", "eval", str(out), "--truth", str(truth)], cwd=REPO,
                   capture_output=True, text=True, check=True)
    rep = json.loads((out / "report.json").read_text())
    met = json.loads((out / "metrics.json").read_text())
    comps = set()
    with open(out / "trajectory.csv") as f:
        for row in csv.DictReader(f):
            comps.add(row["component"])
    kf = rep.get("keyframes", {})
    return {"mode": mode, "wall_s": wall, "peak_rss_mib": _peak_rss_mib(p.stderr), "states": rep["frames"],
            "keyframes": kf, "pieces": len(comps), "centre_mean": met["centre_error"]["mean"],
            "centre_max": met["centre_error"]["max"], "transfer_mean": met["transfer_error"]["mean"]}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--size", default="960x540")
    ap.add_argument("--work", type=Path, default=Path("/tmp/gapmap_bench_kf"))
    ap.add_argument("--set", dest="sets", action="append", default=[])
    a = ap.parse_args(argv)
    w, h = (int(v) for v in a.size.lower().split("x"))
    blurred = (a.frames // 8, a.frames // 8 + 1)
    video = crop_video(a.work / "video", a.frames, (w, h), blurred=blurred)
    subprocess.run([sys.executable, "-m", "gapmap", "warmup", "--quiet"], cwd=REPO, check=False)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout
    print(f"# {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC, commit {commit.strip()}, "
          f"{os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}; {a.frames} frames {w}x{h}, blurred {blurred}")
    jit = a.work / "jit"
    for mode in ("on", "off"):
        r = run_mode(video, a.work / "video" / "groundtruth.csv", a.work / f"run-{mode}", mode, jit, a.sets)
        kf = r["keyframes"]
        extra = (f", keyframes {kf['keyframes']} / tracked {kf['tracked']} / untracked {kf['untracked']}, "
                 f"reasons {kf['reasons']}, sharper {kf['sharper_than_latest']}, blurred keyframes "
                 f"{sorted(set(blurred) & set(_keyframe_frames(a.work / f'run-{mode}')))}") if kf.get("enabled") else ""
        print(f"keyframes {mode}: wall {r['wall_s']:.1f} s, peak RSS {r['peak_rss_mib']:.0f} MiB, states "
              f"{r['states']}, pieces {r['pieces']} (truth 1), centre error mean {r['centre_mean']:.2f} px max "
              f"{r['centre_max']:.2f}, transfer {r['transfer_mean']:.2f} px{extra}")
    print(f"load after {os.getloadavg()[0]:.1f}")


def _keyframe_frames(out: Path) -> list[int]:
    with open(out / "trajectory.csv") as f:
        return [int(row["frame"]) for row in csv.DictReader(f)]


if __name__ == "__main__":
    main()
