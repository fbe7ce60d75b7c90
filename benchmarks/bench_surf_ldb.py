"""Speed and yield of the SURF fast-Hessian + LDB backend on the real frames, at the processing resolution.

    .venv/bin/python benchmarks/bench_surf_ldb.py [--repeats 3]

Prints, per data set: ms per frame (median / p90 over frames x repeats, and per stage), keypoint counts, and
2-NN Hamming ratio-test matches / RANSAC-similarity inliers between consecutive frames. Target: the paper's
30 ms per frame (Xeon 3.5 GHz). The machine is shared: the 1-minute load average is printed with the numbers.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import gapmap  # noqa: F401  (before anything touches jax)

import cv2
import numpy as np

from gapmap.features._extract import preprocess
from gapmap.features._box_responses import integral_image
from gapmap.features._fast_hessian import fast_hessian
from gapmap.features._orientation import surf_orientation
from gapmap.features._ldb import ldb_describe
from gapmap.features._surf_ldb import SurfLdbDetector

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def sparus_frames(cfg):
    cap = cv2.VideoCapture(str(DATA / "sparus" / "sparus_snippet.mp4"))
    out = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        out.append(preprocess(frame, cfg)[0])
    cap.release()
    return out


def seabed_frames(cfg):
    return [preprocess(cv2.imread(str(DATA / "seabed_pair" / f"scene{i}.png")), cfg)[0] for i in (1, 2)]


def stage_times(det: SurfLdbDetector, img: np.ndarray) -> dict[str, float]:
    t0 = time.perf_counter()
    kp = fast_hessian(img, det.threshold, det.octaves, det.refine)
    kp = {k: v[: det.max_features] for k, v in kp.items()}
    t1 = time.perf_counter()
    ang = surf_orientation(integral_image(img), kp["xy"], kp["sigma"])
    t2 = time.perf_counter()
    ldb_describe(img, kp["xy"], kp["sigma"], ang, levels=det.levels, n_bits=det.n_bits, seed=det.seed,
                 patch_sigmas=det.patch_sigmas, patch_samples=det.patch_samples)
    t3 = time.perf_counter()
    return {"hessian": t1 - t0, "orientation": t2 - t1, "ldb": t3 - t2}


def pair_inliers(a, b) -> tuple[int, int]:
    (ka, da), (kb, db) = a, b
    if len(da) < 2 or len(db) < 2:
        return 0, 0
    knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(da, db, k=2)
    m = [p[0] for p in knn if len(p) == 2 and p[0].distance < 0.8 * p[1].distance]
    if len(m) < 3:
        return len(m), 0
    pa = np.float32([ka[x.queryIdx] for x in m])
    pb = np.float32([kb[x.trainIdx] for x in m])
    _, inl = cv2.estimateAffinePartial2D(pa, pb, method=cv2.RANSAC, ransacReprojThreshold=2.0, maxIters=2000)
    return len(m), int(inl.sum()) if inl is not None else 0


def bench(name: str, frames: list[np.ndarray], det: SurfLdbDetector, repeats: int) -> None:
    det.detect_and_describe(frames[0])  # warm-up (allocations, lru caches)
    totals, stages = [], {"hessian": [], "orientation": [], "ldb": []}
    for _ in range(repeats):
        for img in frames:
            t = time.perf_counter()
            det.detect_and_describe(img)
            totals.append(time.perf_counter() - t)
            for k, v in stage_times(det, img).items():
                stages[k].append(v)
    feats = [det.detect_and_describe(img) for img in frames]
    counts = [len(k) for k, _ in feats]
    pairs = [pair_inliers(a, b) for a, b in zip(feats[:-1], feats[1:])]
    ms = 1e3 * np.asarray(totals)
    print(f"{name}: {len(frames)} frames {frames[0].shape[1]}x{frames[0].shape[0]}, load avg {os.getloadavg()[0]:.1f}")
    print(f"  detect+describe ms/frame: median {np.median(ms):.1f}, p90 {np.percentile(ms, 90):.1f}, "
          f"min {ms.min():.1f}")
    print("  stages (median ms): " + ", ".join(f"{k} {1e3 * np.median(v):.1f}" for k, v in stages.items()))
    print(f"  keypoints: min {min(counts)}, median {int(np.median(counts))}, max {max(counts)} "
          f"(max_features {det.max_features}, {det.descriptor_bits} bits)")
    print(f"  consecutive pairs: ratio matches median {int(np.median([p[0] for p in pairs]))}, "
          f"RANSAC-similarity inliers min {min(p[1] for p in pairs)}, median {int(np.median([p[1] for p in pairs]))}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    cfg = gapmap.default_config()
    det = SurfLdbDetector(cfg["frontend"])
    print(f"surf_ldb: threshold {det.threshold}, octaves {det.octaves}, levels {det.levels}, "
          f"CLAHE {cfg['frontend']['clahe']}, cv2 threads {cv2.getNumThreads()}")
    bench("sparus", sparus_frames(cfg), det, args.repeats)
    bench("seabed_pair", seabed_frames(cfg), det, args.repeats * 5)


if __name__ == "__main__":
    main()
