"""The first `gapmap run` of a small survey with JAX's persistent cache empty against one filled by `gapmap warmup`.

    .venv/bin/python benchmarks/bench_warmup_jit.py [--rounds 2] [--preset tiny] [--work /tmp/gapmap_bench_warmup_jit]

numba's cache is the tree's own and warm in both cases (``gapmap warmup`` fills it first); only JAX's
(``run.jit_cache_dir``) differs. The survey ``WORK/survey`` (``gapmap simulate --preset PRESET --seed 2``: another
survey than the one the warm-up maps) is simulated once. ``gapmap warmup --set run.jit_cache_dir=WORK/warm`` runs
once (its wall time printed); then, interleaved ``--rounds`` times (the machine's load drifts: A/B in turn),
``python -m gapmap run WORK/survey/images --out ... --quiet --no-pictures`` with a new empty JAX cache folder
(``cold``) and with a copy of ``WORK/warm`` (``after warmup``). Per run: the command's wall seconds, the report's
``runtime_s`` / ``wall_s``, XLA programs built and of those loaded from the cache. Prints the machine's load
average and the date; asserts nothing.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def gapmap(*args: str) -> float:
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "gapmap", *args], cwd=ROOT, check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.PIPE)
    return time.perf_counter() - t


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--preset", default="tiny")
    p.add_argument("--work", default="/tmp/gapmap_bench_warmup_jit")
    args = p.parse_args()
    work = Path(args.work)
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    print(f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC, load average {os.getloadavg()}, "
          f"{os.cpu_count()} cores", flush=True)
    gapmap("simulate", str(work / "survey"), "--preset", args.preset, "--seed", "2")
    w = gapmap("warmup", "--quiet", "--set", f"run.jit_cache_dir={work / 'warm'}")
    print(f"gapmap warmup (numba warm, JAX's cache empty): {w:.1f} s wall", flush=True)
    rows: dict[str, list[dict]] = {"cold": [], "after warmup": []}
    for r in range(args.rounds):
        for case in rows:
            jit = work / f"jit_{case.replace(' ', '_')}{r}"
            if case == "after warmup":
                shutil.copytree(work / "warm", jit)
            out = work / f"out_{case.replace(' ', '_')}{r}"
            t = gapmap("run", str(work / "survey" / "images"), "--out", str(out), "--quiet", "--no-pictures",
                       "--set", f"run.jit_cache_dir={jit}")
            rep = json.loads((out / "report.json").read_text())
            rows[case].append(row := {"wall": t, "runtime_s": rep["runtime_s"], "wall_s": rep["wall_s"],
                                      "programs": rep["jit_compilations_process"],
                                      "loaded": rep["jit_cache_loads_process"]})
            print(f"round {r}: {case:13s} command {row['wall']:6.1f} s, runtime_s {row['runtime_s']:6.1f}, "
                  f"wall_s {row['wall_s']:6.1f}, XLA programs {row['programs']} ({row['loaded']} from the cache)",
                  flush=True)
    print(f"\n{'case':13s} {'command s (min)':>16s} {'runtime_s (min)':>16s}   load after {os.getloadavg()}")
    for case, v in rows.items():
        print(f"{case:13s} {min(x['wall'] for x in v):16.1f} {min(x['runtime_s'] for x in v):16.1f}")


if __name__ == "__main__":
    main()
