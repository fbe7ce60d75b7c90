"""A lawnmower video cropped from a real seabed photograph, with its truth: the case where near-duplicate frames
crowd a frame's loop candidates (joins in video).

    .venv/bin/python benchmarks/video_survey.py OUT [--size 960x540] [--frames 419] [--scene scene1] [--seed 0]

writes ``OUT/video.mp4`` (OpenCV ``mp4v``, 30 fps), ``OUT/groundtruth.csv`` / ``true_pairs.csv`` / ``meta.json``
(`gapmap.simulate.simulate_survey`'s, frame k of the video is row k) and removes the rendered PNGs. The survey is
a `simulate_survey` custom preset: consecutive frames overlap ~98.5 % (a step of 1.5 % of the frame height, as a
30 fps camera moving slowly), tracks overlap ~30 % at their sides, and 2 gaps (cut in tracks 0 and 1) that only
those side pairs can bridge. ``pieces_allowed(out, 0.25)``: the pieces the truth allows at >= 25 % overlap.

tests/test_video_joins.py imports `make_video_survey` from here for a small version of the same case.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np

HERE = Path(__file__).resolve().parent
DATA = Path(os.environ.get("GAPMAP_SHARED_DATA", HERE.parents[1] / "shared" / "data"))


def video_preset(frames: int, step: float = 0.015, side_overlap: float = 0.3, jump_diagonals: float = 0.6,
                 aspect: float = 16 / 9, turn_frames: int = 15, jumps: int = 2):
    """The `Preset` of a slow lawnmower video: ``step`` of the frame height a frame, tracks ``side_overlap`` of the
    frame width apart at their sides, cuts in tracks 0 and 1 (the first segment re-attaches only through track 1),
    no ruined frames, a video's smooth heading (0.3 degrees of noise a frame, not a still survey's 3)."""
    from gapmap.simulate import Preset

    skip = jump_diagonals * np.hypot(aspect, 1.0) / step  # frames a jump skips
    # ~3 tracks for the frames and the frames the jumps skip, each long enough to hold a cut
    track_frames = int(max(np.ceil((frames + jumps * skip) / 3.0), np.ceil(1.2 * skip) + 10))
    return Preset(frames, jumps, 0, 0, step, 1.0 - side_overlap, track_frames, turn_frames,
                  heading_noise_deg=0.3, altitude_std=0.04, cut_tracks=tuple(range(jumps)), min_loop_overlap=0.2,
                  description="a slow lawnmower video: 98.5 % consecutive overlap, ~30 % side overlap, 2 gaps")


def make_video_survey(out: str | Path, size=(960, 540), frames: int = 419, scene: str = "scene1", seed: int = 0,
                      fps: float = 30.0, step: float = 0.015, side_overlap: float = 0.3,
                      jump_diagonals: float = 0.6) -> dict:
    """Render the survey (`video_preset`) into ``out/video.mp4`` with its truth files; returns the meta.

    ``jump_diagonals``: how far a gap jumps (frame diagonals; the still presets' 1.5 would take a video track
    hundreds of frames): at 0.6 the frames either side of it do not overlap."""
    import gapmap
    from gapmap.simulate import simulate_survey

    out = Path(out)
    cfg = gapmap.load_config()
    cfg["simulate"]["jump_diagonals"] = float(jump_diagonals)
    cfg["simulate"]["png_compression"] = 1
    preset = video_preset(frames, step, side_overlap, jump_diagonals, size[0] / size[1])
    meta = simulate_survey(out, preset=preset, seed=seed,
                           source=DATA / "seabed_pair" / f"{scene}.png", image_size=tuple(size), force=True,
                           config=cfg)
    w, h = meta["image_size"]
    names = sorted((out / "images").glob("frame_*.png"))
    writer = cv2.VideoWriter(str(out / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
    if not writer.isOpened():
        raise RuntimeError("OpenCV cannot write mp4v here")
    for p in names:
        writer.write(cv2.imread(str(p), cv2.IMREAD_COLOR))
    writer.release()
    shutil.rmtree(out / "images")
    meta["video"] = "video.mp4"
    return meta


def true_overlaps(out: str | Path) -> dict[tuple[int, int], float]:
    """``{(i, j): overlap}`` of ``out/true_pairs.csv``: intersection / the SMALLER footprint (bench_recall's)."""
    from gapmap.io import read_trajectory

    _, truth, _ = read_trajectory(Path(out) / "groundtruth.csv")
    import json

    w, h = json.loads((Path(out) / "meta.json").read_text())["image_size"]
    tp = np.genfromtxt(Path(out) / "true_pairs.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    area = truth[:, 0] ** 2 * (w - 1) * (h - 1)
    i, j, x = np.atleast_1d(tp["i"]).astype(int), np.atleast_1d(tp["j"]).astype(int), np.atleast_1d(tp["intersection_px"])
    return {(int(a), int(b)): float(v / min(area[a], area[b])) for a, b, v in zip(i, j, x)}


def pieces_allowed(out: str | Path, min_overlap: float = 0.25) -> int:
    """The pieces of the truth's overlap graph at ``>= min_overlap`` (what a perfect matcher could join)."""
    from gapmap.simulate import components

    ov = true_overlaps(out)
    n = max(max(p) for p in ov) + 1
    pairs = np.array([p for p, o in ov.items() if o >= min_overlap], np.int64).reshape(-1, 2)
    return int(components(n, pairs).max() + 1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out")
    ap.add_argument("--size", default="960x540")
    ap.add_argument("--frames", type=int, default=419)
    ap.add_argument("--scene", default="scene1", choices=["scene1", "scene2"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--step", type=float, default=0.015, help="motion a frame, fraction of the frame height")
    a = ap.parse_args()
    size = tuple(int(v) for v in a.size.lower().split("x"))
    meta = make_video_survey(a.out, size, a.frames, a.scene, a.seed, step=a.step)
    print(f"{a.out}/video.mp4: {meta['frames']} frames {size[0]}x{size[1]}, jumps at {meta['jump_pairs']}, "
          f"truth pieces at >= 25 %: {pieces_allowed(a.out, 0.25)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
