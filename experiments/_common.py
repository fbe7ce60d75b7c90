"""Shared pieces of the paper's experiments (Elibol et al. 2016, Sec. 5): surveys, method runs, errors, tables.

Every experiment writes into ``--out`` (default ``experiments/results/<name>``) a table as CSV and Markdown and
its figures; bulky intermediate data (simulated surveys, run folders, the match cache) goes to
``experiments/results/_work`` (git-ignored), shared by all experiments so that matching is done once.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

import gapmap  # noqa: F401  (float64 + XLA flags before jax)
from gapmap import load_config
from gapmap._cache import MatchCache
from gapmap.evaluation import correspondences_for, errors_against_truth, evaluate_against_aga, load_correspondences
from gapmap.evaluation import truth_for
from gapmap.io import read_json, read_trajectory

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
WORK = RESULTS / "_work"
REPO = HERE.parent
SPARUS = REPO.parent / "shared" / "data" / "sparus" / "sparus_snippet.mp4"

# The paper's numbers (Table 1, STE mean on AGA correspondences; Table 2), for the tables' side columns.
PAPER_TABLE1_STE = {"dense": {"proposed": 5.81, "iti": 4947.29, "offline": 5.92, "aga": 5.96},
                    "large": {"proposed": 8.41, "iti": 131.36, "offline": 6.96, "aga": 7.14},
                    "sparse": {"proposed": 29.16, "iti": 2255.50, "offline": 138.41, "aga": 25.90}}


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def survey(preset: str, seed: int = 0, **kw) -> Path:
    """A simulated survey in the work folder (simulated once, reused)."""
    from gapmap.simulate import simulate_survey

    d = WORK / "surveys" / f"{preset}_s{seed}"
    if not (d / "meta.json").is_file():
        log(f"simulating {preset} (seed {seed})")
        simulate_survey(d, preset, seed=seed, overview=True, force=True, **kw)
    return d


def run_method(method: str, input, out: Path, cfg, cache_dir: Path, workers: int, render: bool = True,
               reuse: bool = True, **kw) -> dict:
    """Run ``method`` (proposed | iti | offline | aga) into ``out``; an already complete run is reused."""
    from gapmap._run import run_mapping
    from gapmap.baselines import run_baseline

    rep_path = out / "report.json"
    if reuse and rep_path.is_file():
        rep = read_json(rep_path)
        if rep.get("complete"):
            return rep
    log(f"{method}: {input} -> {out}")
    t = time.perf_counter()
    if method == "proposed":
        rep = run_mapping(input, out, cfg, cache_dir=cache_dir, force=True, render=render, **kw)
    else:
        rep = run_baseline(method, input, out, cfg, cache_dir=cache_dir, force=True, render=render, workers=workers,
                           **kw)
    log(f"{method}: done in {time.perf_counter() - t:.1f} s")
    fixed = canonicalise_scale(out / "trajectory.csv")
    if fixed:
        log(f"WARNING {method}: {fixed} frame(s) with s < 0 in trajectory.csv rewritten as (|s|, theta + pi)")
        rep["negative_scale_rows"] = fixed
        dump(rep, rep_path)
    return rep


def canonicalise_scale(path: Path) -> int:
    """Rewrite rows with ``s < 0`` as the same similarity ``(-s, theta + pi)`` (the estimator's state leaves
    ``s`` unconstrained; INTERFACE.md readers require ``s > 0``). Returns how many rows changed."""
    import pandas as pd

    df = pd.read_csv(path)
    neg = df["s"] < 0
    if not neg.any():
        return 0
    df.loc[neg, "s"] = -df.loc[neg, "s"]
    df.loc[neg, "theta"] = np.angle(np.exp(1j * (df.loc[neg, "theta"] + np.pi)))
    df.to_csv(path, index=False, float_format="%.17g")
    return int(neg.sum())


def errors_vs_truth(params: np.ndarray, truth: np.ndarray, w: int, h: int, comps=None) -> dict:
    """The three errors against the truth (`gapmap eval`'s definitions, `gapmap.evaluation.errors_against_truth`;
    parts aligned one by one)."""
    e = errors_against_truth(params, truth, w, h, comps)
    return {"centre_error": e["centre_error"], "transfer_error_truth": e["transfer_error"],
            "mosaic_error": e["mosaic_error"]}


def evaluate(run_dir: Path, aga_dir: Path, truth_csv: Path | None) -> dict:
    """Counts and run time from ``report.json``; errors on AGA correspondences; errors vs truth if any."""
    rep = read_json(run_dir / "report.json")
    row = {k: rep.get(k) for k in ("frames", "successfully_matched_pairs", "unsuccessful_attempts",
                                   "virtual_links_added", "virtual_links_removed", "corrections", "components")}
    row["runtime_s"] = rep.get("wall_s", rep.get("runtime_s"))
    row.update(evaluate_against_aga(run_dir, aga_dir))
    if truth_csv is not None:
        names, est, extra = read_trajectory(run_dir / "trajectory.csv")
        truth = truth_for(names, truth_csv)  # in the run's mosaic frame
        w, h = rep["image_size"]
        row.update(errors_vs_truth(est, truth, w, h, extra.get("component")))
    return row


def flatten(row: dict) -> dict:
    """``{"centre_error": {"mean": ..}}`` -> ``{"centre_error_mean": ..}`` (CSV columns)."""
    out = {}
    for k, v in row.items():
        if isinstance(v, dict):
            for kk, vv in v.items():
                out[f"{k}_{kk}"] = vv
        else:
            out[k] = v
    return out


def write_table(rows: list[dict], out: Path, name: str, columns: list[str] | None = None,
                title: str = "", notes: str = "") -> None:
    """``out/name.csv`` (every column) and ``out/name.md`` (``columns``, numbers to 2 decimals)."""
    import pandas as pd

    out.mkdir(parents=True, exist_ok=True)
    df = pd.DataFrame([flatten(r) for r in rows])
    df.to_csv(out / f"{name}.csv", index=False)
    cols = [c for c in (columns or list(df.columns)) if c in df.columns]
    sub = df[cols]

    def fmt(v):
        if isinstance(v, float):
            return "" if np.isnan(v) else f"{v:.2f}"
        return "" if v is None else str(v)

    lines = [f"# {title}" if title else "", "", "| " + " | ".join(cols) + " |",
             "|" + "|".join("---" for _ in cols) + "|"]
    lines += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in sub.itertuples(index=False)]
    if notes:
        lines += ["", notes]
    (out / f"{name}.md").write_text("\n".join(lines).strip() + "\n")


def machine_note() -> str:
    return ("Timings: wall-clock seconds on a 2-core machine shared with other jobs (noisy, +-50 %); the match "
            "cache is shared between methods, so a method run after another may reuse its pair results.")


def dump(obj, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def cache(name: str) -> Path:
    d = WORK / "cache" / name
    d.mkdir(parents=True, exist_ok=True)
    return d


__all__ = ["RESULTS", "WORK", "SPARUS", "PAPER_TABLE1_STE", "log", "survey", "run_method", "evaluate",
           "errors_vs_truth", "write_table", "flatten", "machine_note", "dump", "cache", "load_config",
           "MatchCache", "load_correspondences", "correspondences_for"]
