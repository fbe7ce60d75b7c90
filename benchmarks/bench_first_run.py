"""The first `gapmap demo` after an install against a warm one: numba's and JAX's compilation, with and without
the warm-up (gapmap._warmup).

Each case is a fresh ``python -m gapmap demo --quiet`` with its own numba cache (``NUMBA_CACHE_DIR``) and JAX
cache (``run.jit_cache_dir``), empty or filled by an earlier case:

- ``cold``: both caches empty, no background warm-up (``GAPMAP_WARMUP=0``): the first run before the warm-up;
- ``cold+background``: both empty, the CLI's background warm-up on (a pip install's first run);
- ``after warmup``: ``gapmap warmup`` first (its own time printed), JAX's cache empty (``make install``'s first run);
- ``warm numba, cold JAX``: JAX's share of a first run;
- ``warm``: both warm.

Wall seconds, and CPU seconds of the demo process and the children it waited for (a background warm-up that
outlives the demo is not counted). Usage: ``python benchmarks/bench_first_run.py [--rounds R] [--preset NAME]``;
run on a quiet machine (`uptime`) and compare minima: a second core busy elsewhere is what a background warm-up
needs.
"""

from __future__ import annotations

import argparse
import fcntl
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _timed(cmd: list[str], env: dict) -> tuple[float, float]:
    t, c = time.perf_counter(), _cpu()
    subprocess.run(cmd, env=env, cwd=ROOT, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t, _cpu() - c


def _wait_background(env: dict) -> None:
    """Block until no background warm-up of this source tree runs (each holds its part's lock)."""
    out = subprocess.run([sys.executable, "-c", "from gapmap._warmup import _lock_path; print(_lock_path())"],
                         env=env, cwd=ROOT, check=True, capture_output=True, text=True).stdout.strip()
    for lock in Path(out).parent.glob(Path(out).name + ".*"):
        with open(lock, "a") as f:
            fcntl.flock(f, fcntl.LOCK_EX)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=1)
    p.add_argument("--preset", default="demo")
    args = p.parse_args()
    print(f"load average: {os.getloadavg()}, {os.cpu_count()} cores", flush=True)
    rows: dict[str, list[tuple[float, float]]] = {}
    with tempfile.TemporaryDirectory(prefix="gapmap-first-run-") as tmp:
        tmp = Path(tmp)
        for r in range(args.rounds):
            def demo(case: str, numba: str, jax: str, warmup: str = "0"):
                env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp / f"{numba}{r}"), "GAPMAP_WARMUP": warmup,
                       "PYTHONPATH": str(ROOT)}
                cmd = [sys.executable, "-m", "gapmap", "demo", "--preset", args.preset, "--quiet", "--force",
                       "--out", str(tmp / f"out_{case.replace(' ', '_')}{r}"),
                       "--set", f"run.jit_cache_dir={tmp / f'{jax}{r}'}"]
                rows.setdefault(case, []).append(_timed(cmd, env))
                print(f"round {r}: {case:24s} {rows[case][-1][0]:7.1f} s wall {rows[case][-1][1]:7.1f} s CPU",
                      flush=True)
                if warmup == "1":
                    _wait_background(env)

            demo("cold", "nb_cold", "jax_cold")
            demo("cold+background", "nb_bg", "jax_bg", warmup="1")
            env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp / f"nb_aot{r}"), "PYTHONPATH": str(ROOT)}
            w = _timed([sys.executable, "-m", "gapmap", "warmup", "--quiet",  # JAX's cache too: the one 'after warmup' reads
                        "--set", f"run.jit_cache_dir={tmp / f'jax_aot{r}'}"], env)
            rows.setdefault("gapmap warmup (itself)", []).append(w)
            print(f"round {r}: {'gapmap warmup (itself)':24s} {w[0]:7.1f} s wall {w[1]:7.1f} s CPU", flush=True)
            demo("after warmup", "nb_aot", "jax_aot")
            demo("warm numba, cold JAX", "nb_aot", "jax_new")
            demo("warm", "nb_aot", "jax_aot")
    warm = min(t for t, _ in rows["warm"])
    warm_cpu = min(c for _, c in rows["warm"])
    print(f"\n{'case':26s} {'wall s (min)':>12s} {'x warm':>7s} {'CPU s (min)':>12s} {'x warm':>7s}")
    for case, v in rows.items():
        t, c = min(x for x, _ in v), min(y for _, y in v)
        print(f"{case:26s} {t:12.1f} {t / warm:7.2f} {c:12.1f} {c / warm_cpu:7.2f}")


if __name__ == "__main__":
    main()
