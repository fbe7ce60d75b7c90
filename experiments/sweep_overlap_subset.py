"""Sweep of search.overlap_threshold x search.subset_size on a dense and a sparse simulated survey.

Prints the tidy table's means per point and the wall time of the same sweep three ways: serial with a cold
match cache (feature work included), serial with a warm cache, and on a local Dask cluster (2 worker processes)
with a warm cache. Plots land in OUT/<mode>/plots. Timings on a shared machine are noisy: read them as such.

    .venv/bin/python experiments/sweep_overlap_subset.py --out /tmp/sweep_exp [--frames 60] [--size 320x240]
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import gapmap
from gapmap._sweep import SweepSpec, expand_grid, make_tasks, run_sweep


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--thresholds", default="0.7,0.8,0.9")
    ap.add_argument("--subsets", default="1,3,5")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    out = Path(args.out)
    grid = {"search.overlap_threshold": [float(v) for v in args.thresholds.split(",")],
            "search.subset_size": [int(v) for v in args.subsets.split(",")]}
    surveys = [f"sim:dense:{args.frames}:{args.size}", f"sim:sparse:{args.frames}:{args.size}"]
    tasks = make_tasks(gapmap.load_config(), SweepSpec(points=expand_grid(grid), surveys=surveys, seeds=[0]))
    times = {}
    t = time.perf_counter()
    cold = run_sweep(tasks, out / "serial_cold", workers=1)
    times["serial, cold cache"] = time.perf_counter() - t
    for mode, workers in (("serial_warm", 1), ("parallel_warm", args.workers)):
        d = out / mode
        if d.exists():
            shutil.rmtree(d)
        d.mkdir(parents=True)
        shutil.copytree(out / "serial_cold" / "cache", d / "cache")      # same features and pair results
        shutil.copytree(out / "serial_cold" / "surveys", d / "surveys")  # same simulated surveys
        t = time.perf_counter()
        res = run_sweep(tasks, d, workers=workers)
        times[f"{mode.replace('_', ', ')} cache ({res.workers} worker(s))"] = time.perf_counter() - t
    ok = cold.table[cold.table["status"] == "ok"]
    cols = ["centre_error_mean", "mosaic_error_mean", "successfully_matched_pairs", "unsuccessful_attempts",
            "corrections", "runtime_s"]
    print(ok.groupby(["survey", *grid])[cols].mean().round(3).to_string())
    print(f"\n{len(tasks)} runs; failed: {int((cold.table['status'] != 'ok').sum())}")
    for k, v in times.items():
        print(f"sweep wall time, {k}: {v:.1f} s")
    print(f"plots: {out / 'serial_cold' / 'plots'}")


if __name__ == "__main__":
    main()
