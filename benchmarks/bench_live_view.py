"""Benchmark of the live view through `gapmap run` as a user types it: mapper latency with ``--live`` and a client
connected vs without, and the time from a frame's arrival to its appearance in the page's event stream.

    .venv/bin/python benchmarks/bench_live_view.py [--preset tiny] [--repeats 2] [--work /tmp/gapmap_bench_live_view]

The survey ``WORK/<preset>`` is simulated once (``gapmap simulate``). Then, interleaved ``--repeats`` times (the
machine's load drifts: A/B in turn), ``python -m gapmap run IMAGES --out WORK/run --force --quiet`` without and
with ``--live 0 --live-linger 0``; with it, a client connects to ``/events`` as soon as the address is printed and
reads every event (what the page gets), timestamping each on arrival (same machine clock as the server's).

Measured per run: from ``report.json`` the mapper's per-frame latency (median, p95) and ``wall_s`` per frame
(the driver's loop, publication of the updates included); with ``--live``, per event that brought a new frame:
``arrival -> event`` (receive time minus ``t_frame``, when the frame reached the mapper: its mapping included) and
``mapped -> event`` (minus the frame's latency too: what the view itself adds), median and p95; the events and
frames seen. Target: mapper p95 with --live within 10 % of without; a frame on the page within ~1 s.
Prints the machine, its load average, the date and the commit; asserts nothing.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # this checkout's gapmap, whichever is installed
from gapmap.live import read_events  # noqa: E402  (the page's event stream, as the tests read it)


def machine() -> dict:
    cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                if ln.startswith("model name")), "?")
    git = ["git", "-C", str(REPO)]
    commit = subprocess.run(git + ["rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(git + ["status", "--porcelain", "--untracked-files=no"], capture_output=True,
                           text=True).stdout.strip()
    return {"cpu": cpu, "cores": os.cpu_count(), "date": datetime.datetime.now(datetime.timezone.utc).isoformat(
        timespec="minutes"), "commit": commit + ("+dirty" if dirty else ""), "load": os.getloadavg()}


def gapmap(*args) -> list[str]:
    return [sys.executable, "-m", "gapmap", *map(str, args)]


def collect_events(url: str, out: list) -> None:
    """Every ``state`` event of ``/events`` with its arrival time, until the server closes the stream."""
    try:
        for state in read_events(url):
            out.append((time.time(), state))
    except OSError:
        pass  # the run exited (--live-linger 0)


def one_run(images: Path, out: Path, live: bool, extra: list[str]) -> dict:
    cmd = gapmap("run", images, "--out", out, "--force", "--quiet", *extra) + (
        ["--live", "0", "--live-linger", "0"] if live else [])
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, cwd=REPO, stderr=subprocess.PIPE, text=True)
    events: list = []
    reader = None
    err = []
    for line in p.stderr:
        err.append(line)
        if live and reader is None and "live view at " in line:
            url = line.split("live view at ", 1)[1].split()[0]
            reader = threading.Thread(target=collect_events, args=(url, events), daemon=True)
            reader.start()
    rc = p.wait()
    wall = time.perf_counter() - t0
    if rc != 0:
        raise SystemExit(f"{' '.join(cmd)} -> {rc}\n{''.join(err)[-2000:]}")
    if reader is not None:
        reader.join(30)
    rep = json.loads((out / "report.json").read_text())
    row = {"live": live, "frames": rep["frames"], "latency_median_ms": rep["latency_ms"]["median"],
           "latency_p95_ms": rep["latency_ms"]["p95"], "wall_per_frame_ms": 1e3 * rep["wall_s"] / rep["frames"],
           "process_s": wall}
    if live:
        arrival, mapped, last = [], [], -1
        for t, s in events:
            if s["frame"] > last and s["last_latency_ms"] is not None:
                arrival.append(1e3 * (t - s["t_frame"]))
                mapped.append(1e3 * (t - s["t_frame"]) - s["last_latency_ms"])
                last = s["frame"]
        row.update(events=len(events), frames_seen=len(arrival),
                   final_frames=events[-1][1]["frames"] if events else None,
                   arrival_to_event_median_ms=float(np.median(arrival)) if arrival else None,
                   arrival_to_event_p95_ms=float(np.percentile(arrival, 95)) if arrival else None,
                   mapped_to_event_median_ms=float(np.median(mapped)) if mapped else None,
                   mapped_to_event_p95_ms=float(np.percentile(mapped, 95)) if mapped else None)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--work", default="/tmp/gapmap_bench_live_view")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    work = Path(args.work)
    survey = work / args.preset
    if not (survey / "meta.json").is_file():
        subprocess.run(gapmap("simulate", survey, "--preset", args.preset, "--seed", "1"), cwd=REPO, check=True,
                       capture_output=True)
    extra = [a for kv in args.set for a in ("--set", kv)]
    info = machine()
    print(f"# {info['date']} commit {info['commit']}, {info['cpu']} x{info['cores']}, load {info['load']}")
    one_run(survey / "images", work / "warm", False, extra)  # numba / XLA caches filled: not measured
    rows = []
    for r in range(args.repeats):
        for live in (False, True):
            row = one_run(survey / "images", work / "run", live, extra)
            rows.append(row)
            print(json.dumps(row), flush=True)
    on = [r for r in rows if r["live"]]
    off = [r for r in rows if not r["live"]]
    med = lambda rs, k: float(np.median([r[k] for r in rs if r.get(k) is not None]))  # noqa: E731
    summary = {"preset": args.preset, "repeats": args.repeats, **info,
               "p95_off_ms": med(off, "latency_p95_ms"), "p95_on_ms": med(on, "latency_p95_ms"),
               "median_off_ms": med(off, "latency_median_ms"), "median_on_ms": med(on, "latency_median_ms"),
               "wall_per_frame_off_ms": med(off, "wall_per_frame_ms"),
               "wall_per_frame_on_ms": med(on, "wall_per_frame_ms"),
               "arrival_to_event_median_ms": med(on, "arrival_to_event_median_ms"),
               "arrival_to_event_p95_ms": med(on, "arrival_to_event_p95_ms"),
               "mapped_to_event_median_ms": med(on, "mapped_to_event_median_ms"),
               "mapped_to_event_p95_ms": med(on, "mapped_to_event_p95_ms"), "load_after": os.getloadavg()}
    summary["p95_ratio_on_off"] = summary["p95_on_ms"] / summary["p95_off_ms"]
    print(json.dumps(summary, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps({"summary": summary, "runs": rows}, indent=1))


if __name__ == "__main__":
    main()
