"""Sweep of search.overlap_threshold x search.subset_size on a dense and a sparse simulated survey.

Writes into ``--out`` (default experiments/results/sweep): ``sweep.csv`` / ``sweep.md`` (means per grid point
and survey), ``timing.csv`` / ``timing.md`` (wall time of the same sweep three ways: serial with a cold match
cache, feature work included; serial with a warm cache; a local Dask cluster of ``--workers`` processes with a
warm cache) and ``plots/`` (metric vs parameter). The runs and the match cache go to ``--work`` (default
experiments/results/_work/sweep, git-ignored). Timings on a shared machine are noisy: read them as such.

    .venv/bin/python experiments/sweep_overlap_subset.py [--frames 80] [--size 320x240]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import gapmap
from _common import RESULTS, WORK, log, machine_note, write_table
from gapmap._sweep import SweepSpec, expand_grid, make_tasks, run_sweep


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(RESULTS / "sweep"))
    ap.add_argument("--work", default=str(WORK / "sweep"))
    ap.add_argument("--frames", type=int, default=80)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--thresholds", default="0.7,0.8,0.9")
    ap.add_argument("--subsets", default="1,3,5")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    out, work = Path(args.out), Path(args.work)
    out.mkdir(parents=True, exist_ok=True)
    grid = {"search.overlap_threshold": [float(v) for v in args.thresholds.split(",")],
            "search.subset_size": [int(v) for v in args.subsets.split(",")]}
    surveys = [f"sim:dense:{args.frames}:{args.size}", f"sim:sparse:{args.frames}:{args.size}"]
    tasks = make_tasks(gapmap.load_config(), SweepSpec(points=expand_grid(grid), surveys=surveys, seeds=[0]))
    timing = []
    progress = lambda row: log(f"{row['survey']} {row.get('search.overlap_threshold')} "  # noqa: E731
                               f"{row.get('search.subset_size')}: {row['status']} ({row['wall_s']:.1f} s)")
    for mode, workers, warm in (("serial_cold", 1, False), ("serial_warm", 1, True),
                                ("parallel_warm", args.workers, True)):
        d = work / mode
        if d.exists():
            shutil.rmtree(d)  # a timing run: nothing reused from an earlier sweep
        d.mkdir(parents=True)
        if warm:
            shutil.copytree(work / "serial_cold" / "cache", d / "cache")      # same features and pair results
            shutil.copytree(work / "serial_cold" / "surveys", d / "surveys")  # same simulated surveys
        log(f"sweep {mode}: {len(tasks)} runs on {workers} worker(s)")
        t = time.perf_counter()
        res = run_sweep(tasks, d, workers=workers, progress=progress, plots=(mode == "serial_cold"))
        wall = time.perf_counter() - t
        timing.append({"mode": mode, "workers": res.workers, "match_cache": "warm" if warm else "cold",
                       "runs": len(tasks), "failed": res.failed, "wall_s": wall,
                       "sum_run_wall_s": float(res.table["wall_s"].sum())})
        if mode == "serial_cold":
            table = res.table
            if (out / "plots").exists():
                shutil.rmtree(out / "plots")
            shutil.copytree(d / "plots", out / "plots")
    ok = table[table["status"] == "ok"]
    cols = ["centre_error_mean", "mosaic_error_mean", "transfer_error_mean", "successfully_matched_pairs",
            "unsuccessful_attempts", "corrections", "runtime_s"]
    cols = [c for c in cols if c in ok and ok[c].notna().any()]
    summary = ok.groupby(["survey", *grid])[cols].mean(numeric_only=True).reset_index()
    summary = summary.rename(columns={"search.overlap_threshold": "overlap_threshold",
                                      "search.subset_size": "subset_size"})
    write_table(summary.to_dict("records"), out, "sweep",
                title=f"Sweep: overlap threshold x subset size ({args.frames} frames, {args.size}, seed 0)",
                notes="Errors in px vs ground truth (final trajectory); runtime_s: the mapper's own time. "
                      f"Failed runs: {int((table['status'] != 'ok').sum())} of {len(table)}.")
    write_table(timing, out, "timing", title="Sweep wall time: serial vs parallel", notes=machine_note())
    print((out / "sweep.md").read_text())
    print((out / "timing.md").read_text())


if __name__ == "__main__":
    main()
