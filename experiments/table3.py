"""Table 3 of the paper: a survey of two unconnected transects (its Dataset 4), proposed vs AGA, per transect.

    .venv/bin/python experiments/table3.py [--seed 0] [--out DIR]

Per transect and method: matched pairs and unsuccessful attempts inside the transect (plus the attempts between
the two transects, the paper's footnote a), and the errors on the transect's frames alone, its first frame
aligned onto the truth (the relative placement of the two parts is unobservable: only a virtual link joins
them). STE on the AGA correspondences inside the transect. Writes ``table3.csv``, ``table3.md``, ``table3.png``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from _common import (RESULTS, WORK, cache, errors_vs_truth, load_config, log, machine_note,  # noqa: E402
                     run_method, survey, write_table)
from gapmap.evaluation import load_correspondences, rebase, symmetric_transfer_error  # noqa: E402
from gapmap.io import read_json, read_pairs, read_trajectory  # noqa: E402

PAPER = {(1, "proposed"): (152, 72, 28.00, 6.86, 5.38), (1, "aga"): (293, 742, None, 7.84, 4.30),
         (2, "proposed"): (207, 59, 4.13, 7.39, 6.00), (2, "aga"): (366, 669, None, 7.20, 3.65)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, default=RESULTS / "table3")
    args = p.parse_args(argv)
    cfg = load_config()
    d = survey("transects", args.seed)
    meta = read_json(d / "meta.json")
    cut = int(meta["jump_pairs"][0][1])  # first frame of the second transect
    cdir = cache(f"transects_s{args.seed}")
    runs = WORK / "table3" / f"transects_s{args.seed}"
    dirs = {m: runs / m for m in ("aga", "proposed")}
    for m, rd in dirs.items():
        run_method(m, d / "images", rd, cfg, cdir, args.workers)
    corr = load_correspondences(dirs["aga"])
    tn, truth_all, _ = read_trajectory(d / "groundtruth.csv")
    rows = []
    for m, rd in dirs.items():
        names, est, extra = read_trajectory(rd / "trajectory.csv")
        where = {n: k for k, n in enumerate(tn)}
        truth = truth_all[[where[n] for n in names]]
        pr = read_pairs(rd / "pairs.csv")
        w, h = read_json(rd / "report.json")["image_size"]
        between = sum(1 for r in pr if r["kind"] != "virtual" and (r["i"] < cut) != (r["j"] < cut))
        for t, idx in ((1, np.arange(0, cut)), (2, np.arange(cut, len(names)))):
            inside = [r for r in pr if r["kind"] != "virtual" and r["i"] in set(idx) and r["j"] in set(idx)]
            e = errors_vs_truth(rebase(est[idx]), rebase(truth[idx]), w, h)
            sel = [k for k, (a, b) in enumerate(corr["pairs"]) if idx[0] <= a <= idx[-1] and idx[0] <= b <= idx[-1]]
            ste = symmetric_transfer_error(est, corr["pairs"][sel], [corr["points_i"][k] for k in sel],
                                           [corr["points_j"][k] for k in sel])
            pp = PAPER.get((t, m), (None,) * 5)
            rows.append({"transect": t, "method": m, "frames": len(idx),
                         "successfully_matched": sum(r["status"] == "matched" for r in inside),
                         "unsuccessful_attempts": sum(r["status"] == "failed" for r in inside),
                         "attempts_between_transects": between, **e, "aga_transfer_error": ste,
                         "paper_matched": pp[0], "paper_unsuccessful": pp[1], "paper_centre_mean": pp[2],
                         "paper_ste_mean": pp[3], "paper_mosaic_mean": pp[4]})
        log(f"{m}: {rows[-1]}")
    cols = ["transect", "method", "frames", "successfully_matched", "unsuccessful_attempts",
            "attempts_between_transects", "centre_error_mean", "centre_error_std", "centre_error_max",
            "aga_transfer_error_mean", "aga_transfer_error_std", "aga_transfer_error_max", "mosaic_error_mean",
            "mosaic_error_std", "mosaic_error_max", "paper_matched", "paper_unsuccessful", "paper_centre_mean",
            "paper_ste_mean", "paper_mosaic_mean"]
    write_table(rows, args.out, "table3", cols, title="Table 3: two unconnected transects (errors in px)",
                notes="Errors per transect, its first frame aligned onto the truth; STE on the AGA correspondences "
                      "inside the transect. paper_*: the paper's Table 3 (real Dataset 4, other images). "
                      + machine_note())
    _plot(dirs, d, cut, args.out / "table3.png")
    print((args.out / "table3.md").read_text())
    return 0


def _plot(dirs, d, cut, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    _, truth, _ = read_trajectory(d / "groundtruth.csv")
    w, h = read_json(d / "meta.json")["image_size"]
    c = np.array([(w - 1) / 2, (h - 1) / 2])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), dpi=130)
    for ax, (t, sl) in zip(axes, ((1, slice(0, cut)), (2, slice(cut, None)))):
        for name, p, st in [("truth", truth, "-")] + [(m, read_trajectory(rd / "trajectory.csv")[1], "--")
                                                      for m, rd in dirs.items()]:
            q = _rebase(p[sl])
            s, th, tx, ty = q.T
            ax.plot(s * (np.cos(th) * c[0] - np.sin(th) * c[1]) + tx, s * (np.sin(th) * c[0] + np.cos(th) * c[1]) + ty,
                    st, label=name, lw=2.0 if name == "truth" else 1.0)
        ax.invert_yaxis()
        ax.set_aspect("equal")
        ax.set_title(f"transect {t} (first frame aligned)")
        ax.legend()
    fig.tight_layout()
    fig.savefig(str(path))
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
