"""The fuzz harness (tests/test_fuzz.py) at length: N examples per generator, with shrinking.

    python benchmarks/bench_fuzz.py [N]     (default 200; the suite runs 4-24 a generator)

Prints the outcomes per generator (exit 0 / exit 2 / broken) and the pytest summary; the cases run the CLI in
this process (`gapmap._cli.main`), as the suite does.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 200
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "counts.json"
        env = {**os.environ, "GAPMAP_FUZZ_EXAMPLES": str(n), "GAPMAP_FUZZ_REPORT": str(report)}
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "pytest", "tests/test_fuzz.py", "-q", "-p", "no:cacheprovider"],
                              cwd=REPO, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        counts = json.loads(report.read_text()) if report.is_file() else {}
    print(f"fuzz: {n} examples per generator, {wall:.0f} s, pytest exit {proc.returncode}")
    for gen, c in sorted(counts.items()):
        print(f"  {gen:10s} " + ", ".join(f"{k}: {v}" for k, v in sorted(c.items())) + f" (total {sum(c.values())})")
    print(proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else proc.stderr[-2000:])
    if proc.returncode:
        print(proc.stdout[-6000:])
    return proc.returncode


if __name__ == "__main__":
    sys.exit(main())
