"""Table 1 of the paper: proposed vs ITI vs offline vs AGA, on simulated analogues of Datasets 1-3 and the real video.

    .venv/bin/python experiments/table1.py [--datasets dense,sparse,large,sparus] [--workers 2] [--out DIR]
        [--costs paper,weighted]

Per dataset and method: matched pairs, unsuccessful attempts, the three errors (px) and the run time.
Errors: ``aga_*`` on the AGA run's correspondences (the paper's way, and the only one on real data: centre
distance to the AGA trajectory, symmetric transfer error (Eq. 4), mosaic-frame error (Eq. 5)); on simulated
data also against the exact truth (``centre_error``, ``transfer_error_truth``, ``mosaic_error``).
``--costs paper,weighted``: the proposed method once per correction cost (``correction.cost``; the paper's
unweighted Eq. 4 is ``proposed``, the noise-weighted robust cost of issue 15 is ``proposed_weighted``).
Writes ``table1.csv``, ``table1.md``, ``trajectories_<dataset>.png``, ``similarity_<dataset>.png`` (Fig. 6) and keeps every run folder (trajectory.csv,
pairs.csv, report.json, mosaic.png, ...) under ``experiments/results/_work/table1``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from _common import (PAPER_TABLE1_STE, RESULTS, SPARUS, WORK, cache, evaluate, load_config, log,  # noqa: E402
                     machine_note, survey, run_method, write_table)

METHODS = ("aga", "proposed", "iti", "offline")  # AGA first: the others are scored on its correspondences
DATASETS = {"dense": "Dataset 1 analogue: 245 frames, 6 jumps", "large": "Dataset 2 analogue: 1011 frames, 4 jumps",
            "sparse": "Dataset 3 analogue: 493 frames, 15 non-overlapping pairs", "sparus": "real AUV video (Sparus)",
            "sidelap": "200 frames, ~30 % side overlap, 6 jumps only side pairs bridge (issue 11)"}


def plot_trajectories(runs: dict[str, Path], truth_csv: Path | None, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gapmap.io import read_json, read_trajectory

    fig, ax = plt.subplots(figsize=(7, 6), dpi=130)
    style = {"aga": ("tab:blue", "-"), "proposed": ("k", "-"), "offline": ("tab:green", "--"),
             "iti": ("tab:red", ":"), "truth": ("tab:orange", "-"), "proposed_weighted": ("tab:purple", "-.")}
    series = dict(runs)
    if truth_csv is not None:
        series = {"truth": truth_csv, **series}
    for name, p in series.items():
        if name == "iti":
            continue  # drifts off the picture (see the table)
        f = p if name == "truth" else p / "trajectory.csv"
        _, t, _ = read_trajectory(f)
        size = read_json(next(iter(runs.values())) / "report.json")["image_size"]
        c = np.array([(size[0] - 1) / 2, (size[1] - 1) / 2])
        s, th, tx, ty = t.T
        x = s * (np.cos(th) * c[0] - np.sin(th) * c[1]) + tx
        y = s * (np.sin(th) * c[0] + np.cos(th) * c[1]) + ty
        col, ls = style[name]
        ax.plot(x, y, ls, color=col, lw=1.0 if name != "truth" else 2.5, alpha=0.6 if name == "truth" else 0.9,
                label=name)
    ax.invert_yaxis()
    ax.set_aspect("equal")
    ax.set_xlabel("x (px, mosaic frame)")
    ax.set_ylabel("y (px)")
    ax.legend()
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(str(path))
    plt.close(fig)


def run_dataset(name: str, args, cfg) -> list[dict]:
    if name == "sparus":
        if not SPARUS.is_file():
            log(f"skipping sparus: {SPARUS} not found")
            return []
        input_, truth = SPARUS, None
    else:
        d = survey(name, args.seed)
        input_, truth = d / "images", d / "groundtruth.csv"
    runs = WORK / "table1" / f"{name}_s{args.seed}"
    cdir = cache(f"{name}_s{args.seed}")
    dirs = {}
    for m in METHODS:
        if m not in args.methods:
            continue
        dirs[m] = runs / m
        run_method(m, input_, dirs[m], cfg, cdir, args.workers, render=not args.no_pictures, reuse=not args.rerun)
    costs = [c for c in args.costs.split(",") if c]
    if "weighted" in costs and "proposed" in args.methods:  # the proposed method with the weighted robust cost
        from gapmap._config import merge

        dirs["proposed_weighted"] = runs / "proposed_weighted"
        run_method("proposed", input_, dirs["proposed_weighted"], merge(cfg, {"correction": {"cost": "weighted"}},
                                                                       where="--costs"),
                   cdir, args.workers, render=not args.no_pictures, reuse=not args.rerun)
    if "paper" not in costs:
        dirs.pop("proposed", None)
    rows = []
    aga_ste = None
    for m, d in dirs.items():
        row = {"dataset": name, "method": m, **evaluate(d, dirs["aga"], truth)}
        if m == "aga":
            aga_ste = row["aga_transfer_error"]["mean"]
        row["ste_vs_aga_pct"] = 100.0 * (row["aga_transfer_error"]["mean"] / aga_ste - 1.0)
        row["paper_ste_mean"] = PAPER_TABLE1_STE.get(name, {}).get(m.split("_")[0])
        rows.append(row)
    args.out.mkdir(parents=True, exist_ok=True)
    if "offline" in dirs and (dirs["offline"] / "similarity.npy").is_file():  # the paper's Fig. 6
        from gapmap.baselines import plot_similarity_matrix

        S = np.load(dirs["offline"] / "similarity.npy")
        plot_similarity_matrix(S, args.out / f"similarity_{name}.png",
                               f"{DATASETS[name]}: initial similarity matrix (max {int(S.max())})")
    plot_trajectories(dirs, truth, args.out / f"trajectories_{name}.png", DATASETS[name])
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--datasets", default="dense,sparus", help="comma list of " + ", ".join(DATASETS))
    p.add_argument("--methods", default=",".join(METHODS), help="comma list (aga is always run: the reference)")
    p.add_argument("--workers", type=int, default=2, help="processes for AGA / offline pair matching")
    p.add_argument("--seed", type=int, default=0, help="survey seed")
    p.add_argument("--out", type=Path, default=RESULTS / "table1")
    p.add_argument("--rerun", action="store_true", help="do not reuse complete runs in the work folder")
    p.add_argument("--no-pictures", action="store_true", help="skip mosaics (faster)")
    p.add_argument("--costs", default="paper", help="correction costs of the proposed method: paper, weighted")
    args = p.parse_args(argv)
    args.methods = set(args.methods.split(",")) | {"aga"}
    cfg = load_config()
    rows = []
    for name in [d.strip() for d in args.datasets.split(",") if d.strip()]:
        if name not in DATASETS:
            p.error(f"unknown dataset {name!r}")
        rows += run_dataset(name, args, cfg)
        cols = ["dataset", "method", "successfully_matched_pairs", "unsuccessful_attempts",
                "aga_centre_error_mean", "aga_centre_error_std", "aga_centre_error_max",
                "aga_transfer_error_mean", "aga_transfer_error_std", "aga_transfer_error_max",
                "aga_mosaic_error_mean", "aga_mosaic_error_std", "aga_mosaic_error_max",
                "centre_error_mean", "centre_error_max", "transfer_error_truth_mean", "mosaic_error_mean",
                "ste_vs_aga_pct", "paper_ste_mean", "runtime_s"]
        write_table(rows, args.out, "table1", cols, title="Table 1: trajectory errors (px)",
                    notes="aga_*: on the AGA correspondences (centre: distance to the AGA trajectory); "
                          "centre_error / transfer_error_truth / mosaic_error: against the exact truth "
                          "(simulated data only). ste_vs_aga_pct: STE of the method relative to AGA's. "
                          "paper_ste_mean: the paper's Table 1 STE on its real Datasets 1-3 (not the same "
                          "images: compare ratios, not values). " + machine_note())
        log(f"table written to {args.out / 'table1.md'}")
    print((args.out / "table1.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
