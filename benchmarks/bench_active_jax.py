"""The active-set EKF in JAX square-root form (``filter.backend = active_sqrt``) against the numpy covariance form
(``active_set``) through `gapmap run`, as a user types it (subprocesses), on one survey. Prints, asserts nothing.

    .venv/bin/python benchmarks/bench_active_jax.py SURVEY WORK [--set key=value ...] [--rounds 1]

``SURVEY``: a folder from `gapmap simulate` (``--preset large``: 1011 frames, more than ``filter.active_frames``
= 384, so both run at the full active size and evict); ``WORK``: scratch folder for the outputs. Each round runs
both back-ends one after the other (interleaved, the order alternating: the shared machine's load drifts), then
`gapmap eval` on each. Printed per back-end: pairs tried / matched (and whether ``pairs.csv`` is the same set),
final centre error (mean px), the update stage's own time per frame (`report.json` ``update_ms``: median, p95),
the frame latency, the run's wall time and its XLA compilations.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BACKENDS = ("active_set", "active_sqrt")


def _gapmap(*args) -> float:
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "gapmap", *map(str, args)], cwd=REPO, check=True,
                   stdout=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
    return time.perf_counter() - t


def _pairs(out: Path) -> set:
    with open(out / "pairs.csv") as f:
        return {(r["i"], r["j"], r["kind"], r["status"]) for r in csv.DictReader(f)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("survey", type=Path)
    ap.add_argument("work", type=Path)
    ap.add_argument("--set", action="append", default=[], help="extra --set for both runs")
    ap.add_argument("--rounds", type=int, default=1)
    args = ap.parse_args()
    rows = {b: [] for b in BACKENDS}
    for r in range(args.rounds):
        for b in (BACKENDS if r % 2 == 0 else BACKENDS[::-1]):
            out = args.work / f"{b}-{r}"
            sets = [x for s in [f"filter.backend={b}", *args.set] for x in ("--set", s)]
            wall = _gapmap("run", args.survey / "images", "--out", out, "--force", "--quiet", "--no-pictures", *sets)
            _gapmap("eval", out, "--truth", args.survey / "groundtruth.csv")
            rep = json.loads((out / "report.json").read_text())
            met = json.loads((out / "metrics.json").read_text())
            rows[b].append((out, wall, rep, met))
            print(f"round {r} {b}: {wall:.0f} s", flush=True)
    print(f"\n{'':24s}" + "".join(f"{b:>16s}" for b in BACKENDS))
    for r in range(args.rounds):
        a, j = rows[BACKENDS[0]][r], rows[BACKENDS[1]][r]

        def line(name, f):
            print(f"{name:24s}" + "".join(f"{f(x):>16s}" for x in (a, j)))

        line("frames", lambda x: str(x[2]["frames"]))
        line("pairs matched", lambda x: str(x[2]["successfully_matched_pairs"]))
        line("attempts failed", lambda x: str(x[2]["unsuccessful_attempts"]))
        line("corrections", lambda x: str(x[2]["corrections"]))
        line("centre error px (mean)", lambda x: f"{_centre(x[3]):.3f}")
        line("update ms median", lambda x: f"{x[2]['update_ms']['median']:.1f}")
        line("update ms p95", lambda x: f"{x[2]['update_ms']['p95']:.1f}")
        line("update ms max", lambda x: f"{x[2]['update_ms']['max']:.1f}")
        line("latency ms median", lambda x: f"{x[2]['latency_ms']['median']:.1f}")
        line("latency ms p95", lambda x: f"{x[2]['latency_ms']['p95']:.1f}")
        line("wall s", lambda x: f"{x[1]:.0f}")
        line("jit compilations", lambda x: str(x[2]["jit_compilations"]))
        same = _pairs(a[0]) == _pairs(j[0])
        ce = (_centre(j[3]) - _centre(a[3])) / _centre(a[3])
        print(f"round {r}: pairs.csv the same set: {same}; centre error {100 * ce:+.2f} % (JAX vs numpy)")


def _centre(met: dict) -> float:
    return float(met["centre_error"]["mean"])


if __name__ == "__main__":
    main()
