"""Screenshots of the live page (`gapmap run --live`) in Debian's headless chromium, as a person sees it.

    .venv/bin/python experiments/live_view_screenshot.py [--preset demo] [--work /tmp/gapmap_live_shot]

Simulates the survey once (``gapmap simulate``), runs ``gapmap run IMAGES --live 0 --live-linger 120``, takes one
screenshot while it maps (``live_view_midrun.png``) and, once the run is done, the final map
(``live_view.png``) and the same with the coverage layer (``live_view_coverage.png``), into
``experiments/results/live/``; prints what the page said (frames, pieces) beside the run's report.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "experiments" / "results" / "live"


def shot(url: str, path: Path) -> None:
    subprocess.run([shutil.which("chromium") or "chromium", "--headless", "--no-sandbox", "--disable-gpu",
                    "--window-size=1280,860", "--virtual-time-budget=4000", f"--screenshot={path}", url],
                   capture_output=True, timeout=120, check=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--work", default="/tmp/gapmap_live_shot")
    args = ap.parse_args()
    work = Path(args.work)
    survey = work / args.preset
    if not (survey / "meta.json").is_file():
        subprocess.run([sys.executable, "-m", "gapmap", "simulate", survey, "--preset", args.preset, "--seed", "1"],
                       cwd=REPO, check=True, capture_output=True)
    OUT.mkdir(parents=True, exist_ok=True)
    p = subprocess.Popen([sys.executable, "-m", "gapmap", "run", survey / "images", "--out", work / "run", "--force",
                          "--quiet", "--live", "0", "--live-linger", "120"], cwd=REPO, stderr=subprocess.PIPE, text=True)
    url = None
    for line in p.stderr:
        if "live view at " in line:
            url = line.split("live view at ", 1)[1].split()[0]
            break
    state = lambda: json.loads(urllib.request.urlopen(url + "state.json", timeout=30).read())  # noqa: E731
    while state()["frames"] < 40:
        time.sleep(0.5)
    shot(url + "?once=1", OUT / "live_view_midrun.png")  # headless: no open stream while its virtual time runs
    while state()["done"] is None:
        time.sleep(1)
    shot(url, OUT / "live_view.png")
    shot(url + "?show=coverage,trajectory,links", OUT / "live_view_coverage.png")
    s = state()
    rep = json.loads((work / "run" / "report.json").read_text())
    print(f"page: {s['frames']} frames, {s['piece_count']} pieces {s['pieces']}, coverage holes "
          f"{s['coverage']['holes']}; report: {rep['frames']} frames, {rep['components']} pieces "
          f"{rep.get('component_sizes')}, coverage {rep['mosaic'].get('coverage')}")
    p.send_signal(2)
    p.wait(60)


if __name__ == "__main__":
    main()
