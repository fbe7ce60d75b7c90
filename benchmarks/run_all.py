"""Run every benchmark in turn (each prints its own table). Numbers are wall-clock on this machine: run it
on a quiet machine (`uptime`) and compare minima, not single runs."""

import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
BENCHES = ["bench_frontend.py", "bench_surf_ldb.py", "bench_ekf.py", "bench_correction.py", "bench_mapper.py"]

if __name__ == "__main__":
    print(f"load average: {os.getloadavg()}", flush=True)
    failed = []
    for name in BENCHES:
        print(f"\n=== {name} ===", flush=True)
        if subprocess.call([sys.executable, str(HERE / name)]) != 0:
            failed.append(name)
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
        sys.exit(1)
