"""What a lens calibration buys on video: `gapmap run video.mp4` with and without ``--calibration``, against the
same survey filmed without distortion, all through the commands a user types (subprocesses).

    .venv/bin/python benchmarks/bench_distortion.py [--size 960x540] [--duration 30] [--seed 0]
                                                    [--strength 0.12] [--work /tmp/gapmap_bench_distortion]
                                                    [--set KEY=VALUE ...] [--jobs 1] [--json OUT]

Simulated once per setting (reused while its ``meta.json`` is there): ``gapmap simulate WORK/lens --preset video
--size S --duration D --distortion K`` and the same survey ``--no-distortion`` (``WORK/pinhole``: same seed, same
trajectory, texture and truth). Mapped from a fresh output folder each:

- ``calibrated``:  ``gapmap run WORK/lens/video.mp4 --calibration WORK/lens/calibration.yaml``
- ``raw``:         ``gapmap run WORK/lens/video.mp4`` (no calibration: what a user gets without one)
- ``pinhole``:     ``gapmap run WORK/pinhole/video.mp4`` (the reference: no lens to undo)

each scored by ``gapmap eval OUT --truth WORK/lens/groundtruth.csv`` (the truth is in undistorted pixels, the
same file for the three). Prints the transfer, centre and mosaic errors (mean / max, px), frames mapped, pieces,
wall time and peak RSS of each run, and the target: calibrated transfer error within 10 % of the pinhole one.
Asserts nothing.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def gapmap(*args) -> subprocess.CompletedProcess:
    """``python -m gapmap ARGS`` from the repository root; exits with its error line when it fails."""
    p = subprocess.run([sys.executable, "-m", "gapmap", *map(str, args)], cwd=REPO, capture_output=True, text=True)
    if p.returncode != 0:
        sys.exit(f"failed: gapmap {' '.join(map(str, args))}\n{p.stderr.strip()}")
    return p


def peak_rss(args) -> tuple[float, int, subprocess.CompletedProcess]:
    """`gapmap` with the wall time and the child's own peak RSS (``os.wait4``): ``(s, bytes, process)``."""
    t0 = time.perf_counter()
    p = subprocess.Popen([sys.executable, "-m", "gapmap", *map(str, args)], cwd=REPO, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    out = p.stdout.read()
    err = p.stderr.read()
    _, status, usage = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        sys.exit(f"failed: gapmap {' '.join(map(str, args))}\n{err.strip()}")
    return wall, usage.ru_maxrss * 1024, subprocess.CompletedProcess(p.args, code, out, err)


def simulate(out: Path, size: str, duration: float, seed: int, strength: float) -> dict:
    meta = out / "meta.json"
    want = {"image_size": [int(v) for v in size.split("x")], "duration_s": duration, "seed": seed}
    if meta.is_file():
        m = json.loads(meta.read_text())
        if all(m.get(k) == v for k, v in want.items()) and m["lens"]["strength"] == strength:
            return m
    args = ["simulate", out, "--preset", "video", "--size", size, "--duration", duration, "--seed", seed, "--force"]
    args += ["--no-distortion"] if strength == 0 else ["--distortion", strength]
    p = gapmap(*args)
    print(f"  {p.stdout.strip()}")
    return json.loads(meta.read_text())


def run_and_eval(name: str, video: Path, out: Path, truth: Path, extra: list, sets: list) -> dict:
    wall, rss, _ = peak_rss(["run", video, "--out", out, "--force", "--quiet", "--no-pictures", *extra,
                             *[a for s in sets for a in ("--set", s)]])
    gapmap("eval", out, "--truth", truth)
    m = json.loads((out / "metrics.json").read_text())
    rep = json.loads((out / "report.json").read_text())
    row = {"name": name, "wall_s": wall, "peak_rss_gib": rss / 2**30, "frames": m["frames"],
           "pieces": rep.get("components"), "camera": (rep.get("camera") or {}).get("model"),
           "transfer_mean": m["transfer_error"]["mean"], "transfer_max": m["transfer_error"]["max"],
           "centre_mean": m["centre_error"]["mean"], "mosaic_mean": m["mosaic_error"]["mean"],
           "keyframes": rep.get("keyframes")}
    print(f"  {name:<11} transfer {row['transfer_mean']:7.3f} px (max {row['transfer_max']:7.2f})  centre "
          f"{row['centre_mean']:7.2f}  mosaic {row['mosaic_mean']:7.2f}  {row['frames']} frames, {row['pieces']} "
          f"piece(s), lens {row['camera']}, {wall:.0f} s, {row['peak_rss_gib']:.2f} GiB", flush=True)
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="960x540")
    ap.add_argument("--duration", type=float, default=30.0, help="seconds of video (default 30)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--strength", type=float, default=0.12, help="barrel strength of the lens (k1 = -strength)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/gapmap_bench_distortion"))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="passed to gapmap run")
    ap.add_argument("--only", nargs="+", choices=["calibrated", "raw", "pinhole"],
                    default=["calibrated", "raw", "pinhole"])
    ap.add_argument("--jobs", type=int, default=1, help="runs at once (their wall times then share the cores)")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    args = ap.parse_args()

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                            text=True).stdout.strip()
    print(f"bench_distortion {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC, commit {commit}, "
          f"{os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}")
    tag = f"{args.size}-{args.duration:g}s-seed{args.seed}"
    lens_dir, pin_dir = args.work / f"lens-{args.strength:g}-{tag}", args.work / f"pinhole-{tag}"
    lens = simulate(lens_dir, args.size, args.duration, args.seed, args.strength)
    simulate(pin_dir, args.size, args.duration, args.seed, 0.0)
    print(f"  video: {lens['frames']} frames {args.size} at {lens['fps']:g} fps, lens {lens['lens']['model']} "
          f"k = {lens['lens']['distortion_coefficients'][:2]} (corners move {lens['lens']['corner_shift_px']:.1f} px), "
          f"{lens['jumps']} jump(s), {lens['components']} truth component(s)")
    truth = lens_dir / "groundtruth.csv"
    runs = {"calibrated": (lens_dir / "video.mp4", ["--calibration", lens_dir / "calibration.yaml"]),
            "raw": (lens_dir / "video.mp4", []), "pinhole": (pin_dir / "video.mp4", [])}
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max(1, args.jobs)) as pool:
        futures = {name: pool.submit(run_and_eval, name, runs[name][0], args.work / f"run-{name}-{tag}", truth,
                                     runs[name][1], args.set) for name in args.only}
        rows = {name: f.result() for name, f in futures.items()}
    if "calibrated" in rows and "pinhole" in rows:
        ratio = rows["calibrated"]["transfer_mean"] / rows["pinhole"]["transfer_mean"]
        print(f"  calibrated / pinhole transfer error: {ratio:.3f} (target <= 1.10: "
              f"{'met' if ratio <= 1.10 else 'NOT met'})")
    if "raw" in rows and "pinhole" in rows:
        print(f"  raw / pinhole transfer error: {rows['raw']['transfer_mean'] / rows['pinhole']['transfer_mean']:.1f}x")
    print(f"  load after {os.getloadavg()[0]:.1f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
