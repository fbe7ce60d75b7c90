"""Benchmark of `gapmap run` as a user types it (a subprocess, nothing in-process): time, memory, latency, pieces.

    .venv/bin/python benchmarks/bench_run.py [--frames 1000 10000] [--work /tmp/gapmap_bench_run]
                                             [--set KEY=VALUE ...] [--keep-cache] [--no-warmup] [--json OUT]

Per ``--frames N``: the survey ``WORK/dive-N`` is simulated once (``gapmap simulate WORK/dive-N --preset dive
--frames N``, reused while its ``meta.json`` is there), then mapped by ``python -m gapmap run WORK/dive-N/images
--out WORK/run-N --force --quiet`` (``--set`` options passed on) from a fresh ``WORK/run-N`` (``--keep-cache``
keeps its match cache: a rerun's figures, not a first run's), then scored by ``gapmap eval``. Before the first run
``gapmap warmup --quiet`` fills numba's kernel cache, as ``make install`` does (``--no-warmup``: a bare install's
first run). The gapmap that runs is this checkout's (the subprocesses start in the repository root).

Measured: start to exit of the ``gapmap run`` process and start to its last output file (mtimes), its peak RSS
(``os.wait4``: that process alone; /proc polled every 0.25 s gives the peak up to the last estimate, which is
``trajectory.png``'s mtime less ``render_s``), from ``report.json`` the per-frame latency median / p95 / p99
(``latency_ms``), the driver's ``wall_s`` (its start to the last estimate), ``render_s`` (the mosaic, tiled
output included) and the XLA compilations; pieces of the map against what the truth allows (`bench_mapper.truth_pieces`: the frames
the simulator did not ruin, through true pairs overlapping >= 20 %), the centre error from ``metrics.json``.
Targets (10,000-frame dive): p95 <= 100 ms, median <= 40 ms, <= 4 GiB, start to last file < 25 min, tiled mosaic
included. The checkpoints: from ``report.json["checkpoints"]`` how many the run wrote, their bytes, the longest
write (the writer's thread) and the longest pause of the loop for a snapshot; then ``gapmap run ... --resume`` on
the finished folder (it reads and checks the whole checkpoint, then says the run is complete and how long the read
took): the read time of a checkpoint of N frames. Prints the machine, its load average before and after, the date
and the commit; asserts nothing.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # this checkout's gapmap (the editable install may point at another)

from bench_mapper import truth_pieces  # noqa: E402

from gapmap.io import read_trajectory  # noqa: E402


def machine() -> dict:
    """CPU model, cores, memory, date and commit of the checkout (``+dirty`` with uncommitted changes)."""
    cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                if ln.startswith("model name")), "?")
    mem = next(int(ln.split()[1]) for ln in Path("/proc/meminfo").read_text().splitlines() if ln.startswith("MemTotal"))
    git = ["git", "-C", str(REPO)]
    commit = subprocess.run(git + ["rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(git + ["status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True)
    return {"cpu": cpu, "cores": os.cpu_count(), "memory_gib": round(mem / 2**20, 1),
            "date": datetime.datetime.now().isoformat(timespec="seconds"),
            "commit": commit + ("+dirty" if dirty.stdout.strip() else "")}


def _poll_rss(pid: int, p0: float, samples: list, done: threading.Event, every: float = 0.25) -> None:
    """``(seconds since p0, RSS MiB)`` of ``pid`` from /proc every ``every`` s until ``done``: when the peak came."""
    while not done.wait(every):
        try:
            kib = next(int(ln.split()[1]) for ln in Path(f"/proc/{pid}/status").read_text().splitlines()
                       if ln.startswith("VmRSS"))
        except (OSError, StopIteration):  # exited (a zombie has no VmRSS)
            continue
        samples.append((time.perf_counter() - p0, kib / 1024))


def gapmap(args: list, log: Path) -> dict:
    """``python -m gapmap ARGS`` in the repository root, output to ``log``: exit status, seconds from start to
    exit, peak RSS (MiB, this process alone: ``os.wait4``) and the start time (epoch s, for file mtimes)."""
    with open(log, "w") as f:
        t0, p0 = time.time(), time.perf_counter()
        p = subprocess.Popen([sys.executable, "-m", "gapmap", *map(str, args)], cwd=REPO, stdout=f, stderr=f,
                             stdin=subprocess.DEVNULL)
        samples: list[tuple[float, float]] = []
        done = threading.Event()
        threading.Thread(target=_poll_rss, args=(p.pid, p0, samples, done), daemon=True).start()
        _, status, ru = os.wait4(p.pid, 0)
        done.set()
        p.returncode = os.waitstatus_to_exitcode(status)
    r = {"rc": p.returncode, "exit_s": time.perf_counter() - p0, "peak_rss_mib": ru.ru_maxrss / 1024, "t0": t0,
         "rss": samples}
    if r["rc"] != 0:
        sys.exit(f"gapmap {' '.join(map(str, args[:2]))} failed (exit {r['rc']}):\n{log.read_text()[-2000:]}")
    return r


def survey(n: int, work: Path) -> Path:
    d = work / f"dive-{n}"
    if not (d / "meta.json").is_file():
        r = gapmap(["simulate", d, "--preset", "dive", "--frames", n, "--force"], work / f"simulate-{n}.log")
        print(f"  simulated {n} dive frames into {d} in {r['exit_s']:.0f} s", flush=True)
    return d


def last_file(out: Path, t0: float) -> tuple[float, str]:
    """Seconds from ``t0`` to the newest file under ``out`` (metrics.json apart: gapmap eval writes it), its name."""
    files = [p for p in out.rglob("*") if p.is_file() and p.name != "metrics.json"]
    newest = max(files, key=lambda p: p.stat().st_mtime)
    return newest.stat().st_mtime - t0, str(newest.relative_to(out))


def stage_peaks(out: Path, t0: float, last_estimate_s: float | None, rss: list) -> dict:
    """Peak RSS (MiB, /proc samples) per stage after the frames, the stages told apart by the files' mtimes:
    ``mapping`` (to the last estimate), ``mosaic`` (to trajectory.png), ``events`` (to events.npz), ``tables`` (the
    final tables and checkpoint, to the end)."""
    def mtime(name):
        p = out / name
        return p.stat().st_mtime - t0 if p.is_file() else None

    ends = [("mapping", last_estimate_s), ("mosaic", mtime("trajectory.png")), ("events", mtime("events.npz")),
            ("tables", float("inf"))]
    peaks, start = {}, float("-inf")
    for name, end in ends:
        if end is None:
            continue
        peaks[name] = max((m for t, m in rss if start <= t < end), default=None)
        start = end
    return peaks


def pieces(out: Path, d: Path) -> tuple[int, int]:
    """Pieces of the run's map among the frames the simulator did not ruin, and how many the truth allows."""
    truth, ruined = truth_pieces(d)
    _, _, extra = read_trajectory(out / "trajectory.csv")
    comps = {int(c) for f, c in zip(extra["frame"], extra["component"]) if int(f) not in ruined}
    return len(comps), truth


def bench(n: int, work: Path, sets: list[str], keep_cache: bool) -> dict:
    d = survey(n, work)
    out = work / f"run-{n}"
    if not keep_cache and out.exists():
        shutil.rmtree(out)  # a first run: no match cache (--force keeps it)
    load0 = os.getloadavg()
    args = ["run", d / "images", "--out", out, "--force", "--quiet"] + [a for s in sets for a in ("--set", s)]
    r = gapmap(args, work / f"run-{n}.log")
    t0, rss = r.pop("t0"), r.pop("rss")
    r["last_file_s"], r["last_file"] = last_file(out, t0)
    rep = json.loads((out / "report.json").read_text())
    # render_outputs ends with trajectory.png: the mosaic began render_s before it, right after the last estimate
    pic = out / "trajectory.png"
    r["last_estimate_s"] = pic.stat().st_mtime - t0 - rep["render_s"] if "render_s" in rep and pic.is_file() else None
    r["mapping_rss_mib"] = max((m for t, m in rss if r["last_estimate_s"] is None or t < r["last_estimate_s"]),
                               default=None)
    r["stage_rss_mib"] = stage_peaks(out, t0, r["last_estimate_s"], rss)
    gapmap(["eval", out, "--truth", d / "groundtruth.csv"], work / f"eval-{n}.log")
    met = json.loads((out / "metrics.json").read_text())
    mosaic = rep.get("mosaic", {})
    tiled = mosaic.get("tiled")
    r.update(frames=rep["frames"], complete=rep.get("complete"), backend=rep.get("backend"),
             latency_ms=rep.get("latency_ms"), wall_s=rep.get("wall_s"), runtime_s=rep.get("runtime_s"),
             render_s=rep.get("render_s"), compilations=rep.get("jit_compilations"),
             compilations_process=rep.get("jit_compilations_process"), components=rep.get("components"),
             skipped=len(rep.get("skipped_frames", [])), centre_error=met["centre_error"],
             mosaic_size=mosaic.get("size"), mosaic_method=mosaic.get("method"),
             tiled=None if tiled is None else {k: tiled.get(k) for k in ("format", "size", "files", "bytes")},
             load_before=load0, load_after=os.getloadavg(), settings=sets)
    r["pieces"], r["truth_pieces"] = pieces(out, d)
    r["checkpoints"] = rep.get("checkpoints")
    r["checkpoint_read_s"], r["checkpoint_bytes"] = read_back(out, d, sets, work / f"resume-{n}.log")
    return r


def read_back(out: Path, d: Path, sets: list[str], log: Path) -> tuple[float | None, int]:
    """``gapmap run --resume`` on the finished run: the seconds it says reading its checkpoint took, and the
    checkpoint's size on disk (head and chunk log)."""
    args = ["run", d / "images", "--out", out, "--resume"] + [a for s in sets for a in ("--set", s)]
    gapmap(args, log)
    m = re.search(r"read in ([0-9.]+) s", log.read_text())
    size = sum(p.stat().st_size for p in (out / "checkpoint").iterdir() if p.is_file())
    return (float(m.group(1)) if m else None), size


HEAD = ("| survey | latency per frame, median / p95 / p99 | pieces (truth) | centre error, mean | peak memory | "
        "mapping time | start to last file | mosaic | compilations | load before / after |")


def row(n: int, r: dict) -> str:
    lat, ce = r["latency_ms"], r["centre_error"]
    t = r["tiled"]
    mosaic = (f"{r['render_s']:.0f} s, {r['mosaic_size'][0]}x{r['mosaic_size'][1]} PNG"
              + (f" + tiled {t['format']} {t['size'][0]}x{t['size'][1]}, {t['bytes'] / 2**20:.0f} MiB" if t else ""))
    return (f"| `dive`, {n} frames | {lat['median']:.1f} / {lat['p95']:.1f} / {lat['p99']:.1f} ms | "
            f"{r['pieces']} ({r['truth_pieces']}) | {ce['mean']:.1f} px | {r['peak_rss_mib'] / 1024:.2f} GiB | "
            f"{r['wall_s'] / 60:.1f} min | {r['last_file_s'] / 60:.1f} min | {mosaic} | {r['compilations']} | "
            f"{r['load_before'][0]:.1f} / {r['load_after'][0]:.1f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[1000])
    ap.add_argument("--work", default="/tmp/gapmap_bench_run", help="folder for the surveys (reused) and runs")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="passed on to gapmap run")
    ap.add_argument("--keep-cache", action="store_true", help="keep WORK/run-N's match cache (a rerun)")
    ap.add_argument("--no-warmup", action="store_true", help="skip gapmap warmup (a bare install's first run)")
    ap.add_argument("--json", default=None, metavar="OUT", help="also write the figures to this JSON file")
    args = ap.parse_args()
    work = Path(args.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    info = machine() | {"load_start": os.getloadavg()}
    print(f"bench_run: {info['cpu']}, {info['cores']} cores, {info['memory_gib']} GiB; {info['date']}, commit "
          f"{info['commit']}; load average {info['load_start'][0]:.1f}; settings {args.set or 'defaults'}", flush=True)
    if not args.no_warmup:
        w = gapmap(["warmup", "--quiet"], work / "warmup.log")
        print(f"  gapmap warmup: {w['exit_s']:.0f} s", flush=True)
    rows = {}
    for n in sorted(args.frames):
        r = rows[n] = bench(n, work, args.set, args.keep_cache)
        est = r["last_estimate_s"] if r["last_estimate_s"] is not None else float("nan")
        print(f"  {n} frames: exit {r['exit_s']:.0f} s, last file {r['last_file']} at {r['last_file_s']:.0f} s; last "
              f"estimate at {est:.0f} s ({est - r['wall_s']:.0f} s of start-up before the driver's wall_s "
              f"{r['wall_s']:.0f} s; mapper runtime_s {r['runtime_s']:.0f} s), then render {r['render_s']:.0f} s; "
              f"peak RSS {r['mapping_rss_mib'] or float('nan'):.0f} MiB up to the last estimate (/proc), "
              f"{r['peak_rss_mib']:.0f} MiB in all; {r['backend']}, {r['components']} components, {r['skipped']} "
              f"skipped, complete {r['complete']}, compilations {r['compilations']} ({r['compilations_process']} "
              f"in the process), max latency {r['latency_ms']['max']:.0f} ms, centre error max "
              f"{r['centre_error']['max']:.1f} px", flush=True)
        print("  peak RSS by stage (MiB): " + ", ".join(f"{k} {v:.0f}" for k, v in r["stage_rss_mib"].items()
                                                    if v is not None), flush=True)
        c = r["checkpoints"] or {}
        print(f"  checkpoints: {c.get('count')} written in the loop, {c.get('bytes', 0) / 2**20:.0f} MiB in all, "
              f"longest write {c.get('write_s_max', float('nan')):.2f} s (writer thread), longest snapshot pause "
              f"{c.get('snapshot_ms_max', float('nan')):.0f} ms; the final checkpoint "
              f"{r['checkpoint_bytes'] / 2**20:.0f} MiB on disk, read back by --resume in "
              f"{r['checkpoint_read_s'] if r['checkpoint_read_s'] is not None else float('nan'):.2f} s", flush=True)
    info["load_end"] = os.getloadavg()
    print("\n" + HEAD)
    print("|---" * (HEAD.count("|") - 1) + "|")
    for n, r in rows.items():
        print(row(n, r))
    print(f"load average at start {info['load_start'][0]:.1f}, at end {info['load_end'][0]:.1f} "
          f"(1-min; {info['cores']} cores)")
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": info, "runs": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
