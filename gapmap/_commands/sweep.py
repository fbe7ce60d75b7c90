"""`gapmap sweep SURVEY... --out DIR --grid KEY=V1,V2 ...`: parameter sweeps over configs, surveys and seeds.

Surveys: folders / globs / videos, or ``sim:PRESET[:FRAMES[:WxH]]`` (simulated once per seed into
``DIR/surveys``). The sweep runs on a local Dask cluster (one worker process per core) unless ``--workers 1``
(serial, in-process) or ``--scheduler ADDRESS`` (an existing cluster). Re-running the same command resumes:
finished configurations are read back, never recomputed. Output: ``DIR/results.csv`` (one row per run, every
parameter and metric), ``DIR/plots/*.png``, ``DIR/runs/<key>/`` (each run's outputs), ``DIR/cache`` (the
shared match cache).
"""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("surveys", nargs="*", metavar="SURVEY",
                        help="folder of images, video, or sim:PRESET[:FRAMES[:WxH]] (e.g. sim:dense, sim:tiny:20)")
    parser.add_argument("--out", required=True, metavar="DIR", help="sweep folder (results, plots, runs, cache)")
    parser.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...",
                        help="values of one config key, e.g. --grid search.overlap_threshold=0.7,0.8,0.9 "
                             "(repeatable: the cartesian product is swept)")
    parser.add_argument("--sweep-file", default=None, metavar="FILE",
                        help="TOML: [sweep] surveys/seeds, [grid] \"key\" = [values], [[points]] explicit points")
    parser.add_argument("--seeds", default=None, metavar="S1,S2",
                        help="comma-separated seeds (default: sweep.seeds, or the sweep file's)")
    parser.add_argument("--config", default=None, metavar="FILE", help="base TOML config")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a base config key")
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="run on this Dask distributed scheduler (e.g. tcp://10.0.0.5:8786)")
    parser.add_argument("--workers", type=int, default=None, metavar="N",
                        help="local worker processes (default sweep.workers: 0 = one per core; 1 = serial)")
    parser.add_argument("--no-plots", action="store_true", help="skip the metric-vs-parameter plots")
    parser.add_argument("--quiet", action="store_true", help="no per-run progress lines")


def _seeds(text: str, name: str = "sweep.seeds") -> list[int]:
    from .._schema import check

    return [int(s) for s in check("sweep.seeds", str(text), name).split(",") if s.strip()]


def summarise(table, param_keys: list[str]) -> str:
    """Mean metrics per grid point and survey (over seeds), as text."""
    ok = table[table["status"] == "ok"]
    if not len(ok):
        return "no successful runs"
    cols = [c for c in ("centre_error_mean", "mosaic_error_mean", "successfully_matched_pairs",
                        "unsuccessful_attempts", "corrections", "runtime_s") if ok[c].notna().any()]
    by = ["survey", *param_keys]
    return ok.groupby(by, dropna=False)[cols].mean(numeric_only=True).round(3).to_string()


def main(args: argparse.Namespace) -> int:
    from .._config import load_config
    from .._errors import InputError
    from .._sweep import SweepSpec, expand_grid, load_sweep_file, make_tasks, parse_grid_items, run_sweep

    cfg = load_config(args.config, args.set)
    spec = load_sweep_file(args.sweep_file) if args.sweep_file else SweepSpec()
    if args.grid:
        grid_points = expand_grid(parse_grid_items(args.grid))
        spec.points = grid_points if spec.points == [{}] else [dict(a, **b) for a in spec.points for b in grid_points]
    if args.surveys:
        spec.surveys = list(args.surveys)
    if args.seeds is not None:
        spec.seeds = _seeds(args.seeds, "--seeds (sweep.seeds)")
    elif not args.sweep_file:
        spec.seeds = _seeds(cfg["sweep"]["seeds"])
    if not spec.surveys:
        raise InputError("give at least one SURVEY (a folder, a video, or sim:PRESET), or a --sweep-file with surveys")
    tasks = make_tasks(cfg, spec)
    workers = args.workers if args.workers is not None else int(cfg["sweep"]["workers"])
    if workers < 0:
        raise InputError(f"--workers must be 0 (one per core) or more, got {workers}")

    def progress(row):
        if not args.quiet:
            params = ", ".join(f"{k.split('.')[-1]}={row.get(k)}" for k in tasks[0].params)
            what = "ok" if row["status"] == "ok" else f"FAILED: {row['error'][:120]}"
            print(f"  {row['survey']} seed {row['seed']} {params}: {what} ({row['wall_s']:.1f} s)", file=sys.stderr)

    if not args.quiet:
        print(f"gapmap sweep: {len(tasks)} runs ({len(spec.points)} points x {len(spec.surveys)} surveys x "
              f"{len(spec.seeds)} seeds) into {args.out}", file=sys.stderr)
    from .._outdir import command_folder

    folder = command_folder(args.out, "sweep", legacy=("results.csv", "runs"))
    try:
        res = run_sweep(tasks, args.out, workers=workers, scheduler=args.scheduler, progress=progress,
                        plots=bool(cfg["sweep"]["plots"]) and not args.no_plots)
    finally:
        folder.release()
    keys = list(dict.fromkeys(k for t in tasks for k in t.params))
    if res.failed and "error" in res.table:  # why, on stderr even with --quiet (not only inside results.csv)
        errors = res.table.loc[res.table["status"] != "ok", "error"].astype(str)
        print(f"gapmap: {res.failed} run(s) failed; first: {errors.iloc[0][:300]}" if len(errors) else
              f"gapmap: {res.failed} run(s) failed", file=sys.stderr)
    print(summarise(res.table, keys))
    print(f"{res.computed} run(s) computed, {res.reused} reused, {res.failed} failed, on {res.workers} worker(s), "
          f"{res.wall_s:.1f} s; table {res.paths['csv']}" + (f", plots {res.paths['plots']}" if "plots" in res.paths
                                                              else ""))
    return 1 if res.failed else 0
