"""The replay of a `gapmap run` (its ``events.npz``) against the map the run wrote. Prints, asserts nothing.

    .venv/bin/python benchmarks/bench_replay.py RUN_DIR [--config FILE] [--set key=value ...]

``RUN_DIR``: the output folder of ``gapmap run INPUT --out RUN_DIR`` (any back-end; ``auto`` maps surveys over
``filter.sparse_above_frames`` with the active set), run with the same ``--config`` / ``--set`` given here. The
event log is read as `gapmap tune` reads it (`read_events`, data only), `build_log` builds the fixed-shape log and
`replay` (the function `gapmap tune --target online` differentiates) replays it at the recorded noise model. Printed:
the log's shape (segments, corrections, the shapes that compile), the time to build, to compile and to run the
replay (a second call, compiled), and the largest difference relative to the largest entry between the replayed and
the written final means (``s theta tx ty``) and standard deviations (``std_*``, the square roots of the online
filter's marginal variances) of every frame in ``trajectory.csv``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import gapmap  # noqa: E402  (float64 before jax)
import jax  # noqa: E402
import numpy as np  # noqa: E402

from gapmap._checkpoint import EVENTS, read_events  # noqa: E402
from gapmap.io import read_trajectory  # noqa: E402
from gapmap.tuning import NoiseParams, build_log  # noqa: E402
from gapmap.tuning._replay import replay  # noqa: E402


def _rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def _marginals(result, n: int) -> np.ndarray:
    st = result.state
    if hasattr(st, "marginals"):  # the active set's `ActiveState`
        return np.asarray(st.marginals(np.arange(n)))
    S = np.asarray(st.sqrt_cov).reshape(-1, 4, np.asarray(st.sqrt_cov).shape[1])[:n]
    return S @ np.swapaxes(S, 1, 2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--config", type=Path)
    ap.add_argument("--set", action="append", default=[])
    args = ap.parse_args()
    from gapmap._config import parse_set

    cfg = gapmap.load_config(args.config, overrides=parse_set(args.set))
    report = json.loads((args.run / "report.json").read_text())
    names, final, extra = read_trajectory(args.run / "trajectory.csv")
    t = time.perf_counter()
    events = read_events(args.run / EVENTS)
    log = build_log(events, *report["image_size"], cfg)
    t_build = time.perf_counter() - t
    n = len(names)
    active = log.active
    print(f"run: {n} frames, backend {report['backend']}, {report['corrections']} corrections, "
          f"{len(events)} events")
    print(f"log: {len(log.segments)} segments (steps {[int(s.augment.shape[0]) for s in log.segments]}), "
          f"K = {int(log.segments[0].i.shape[1])} rows, capacity {log.capacity}"
          + ("" if active is None else f", active {active.active_frames}, "
             f"ops per step {[int(s.ops.shape[1]) for s in active.steps]}"))
    print(f"build_log: {t_build:.1f} s")
    p = NoiseParams.from_config(cfg)
    t = time.perf_counter()
    compiled = replay.lower(p, log).compile()
    t_compile = time.perf_counter() - t
    runs = []
    for _ in range(2):
        t = time.perf_counter()
        r = jax.block_until_ready(compiled(p, log))
        runs.append(time.perf_counter() - t)
    print(f"replay: compile {t_compile:.1f} s, run {runs[0]:.1f} s, again {runs[1]:.1f} s")
    mean = np.asarray(r.mean)[:n]
    std = np.sqrt(np.maximum(np.einsum("fii->fi", _marginals(r, n)), 0.0))
    written_std = np.stack([extra[f"std_{c}"] for c in ("s", "theta", "tx", "ty")], 1)
    print(f"final means vs trajectory.csv: relative {_rel(mean, final):.2e} "
          f"(per column {[f'{_rel(mean[:, k], final[:, k]):.1e}' for k in range(4)]})")
    print(f"marginal std vs trajectory.csv: relative {_rel(std, written_std):.2e} "
          f"(per column {[f'{_rel(std[:, k], written_std[:, k]):.1e}' for k in range(4)]})")
    print(f"nll {float(r.nll):.6f} over {int(r.nll_dims)} innovation components")


if __name__ == "__main__":
    main()
