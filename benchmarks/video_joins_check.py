"""Check a `gapmap run` of a `video_survey.py` video against its truth: pieces (and the truth's at >= 25 %), the
corner error of every matched pair under the run's trajectory, and `gapmap eval`'s errors.

    .venv/bin/python benchmarks/video_joins_check.py SURVEY_DIR RUN_DIR
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from video_survey import pieces_allowed  # noqa: E402


def check(survey: Path, run: Path) -> dict:
    from gapmap.geometry import corners, host
    from gapmap.io import read_trajectory

    _, truth, _ = read_trajectory(survey / "groundtruth.csv")
    names, est, extra = read_trajectory(run / "trajectory.csv")
    frames = np.asarray(extra["frame"], int) if "frame" in extra else np.arange(len(names))
    row = {int(f): r for r, f in enumerate(frames)}
    w, h = json.loads((survey / "meta.json").read_text())["image_size"]
    c = np.asarray(corners(w, h))
    rep = json.loads((run / "report.json").read_text())
    errs = []
    with open(run / "pairs.csv") as f:
        for p in csv.DictReader(f):
            if p["status"] != "matched":
                continue
            fi, fj = int(p["i"]), int(p["j"])  # input frame numbers (INTERFACE.md), keyframes or not
            true = host.relative(truth[fi], truth[fj])
            got = host.relative(est[row[fi]], est[row[fj]])
            errs.append(float(np.linalg.norm(host.transform_points(true, c) - host.transform_points(got, c),
                                             axis=1).max()))
    ev = subprocess.run([sys.executable, "-m", "gapmap", "eval", str(run), "--truth", str(survey / "groundtruth.csv")],
                        capture_output=True, text=True)
    metrics = json.loads((run / "metrics.json").read_text()) if (run / "metrics.json").exists() else {}
    return dict(frames=len(names), pieces=rep.get("components"), truth25=pieces_allowed(survey, 0.25),
                matched=len(errs), max_pair_corner_err_px=max(errs), p99_pair_corner_err_px=float(np.percentile(errs, 99)),
                runtime_s=rep.get("runtime_s"), eval_rc=ev.returncode,
                transfer_mean_px=metrics.get("transfer_error", {}).get("mean"),
                centre_mean_px=metrics.get("centre_error", {}).get("mean"))


if __name__ == "__main__":
    print(json.dumps(check(Path(sys.argv[1]), Path(sys.argv[2])), indent=1, default=float))
