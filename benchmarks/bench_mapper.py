"""Benchmark of the whole online loop (issue 5): per-frame latency, compilations, peak memory. Prints, asserts nothing.

    .venv/bin/python benchmarks/bench_mapper.py [--frames 250 1000] [--size 256x192] [--work /tmp/gapmap_bench]
                                                [--passes 2] [--jit-cache DIR] [--no-match-cache]

Surveys are simulated once and reused: ``WORK/<preset>-<frames>-<WxH>`` (``dense`` preset up to 300 frames,
``large`` beyond; frames rendered at ``--size`` so the front-end processes them at that resolution; 1000
``large`` frames at 256x192 simulate in ~30 s). Each survey is then mapped frame by frame with the
`OnlineMapper` in this process, ``--passes`` times:

- pass 1 is COLD: every kernel is compiled on first use (unless ``--jit-cache`` holds them from an earlier
  invocation: then they are loaded, counted as "cache loads") and every feature / match is computed when
  the survey's match cache (``WORK/.../cache``) is empty;
- later passes are WARM: the compiled programs are in memory and the front-end results come from the
  match cache, so they time the estimator and the search loop as a rerun or a sweep sees it.

Per pass it prints the per-frame latency median / p95 / max (and the p95 of the last 100 frames), per-stage
medians (over the frames where the stage ran), the XLA compilations inside the pass (by function), the peak
resident memory, the corrections and the total time; then what a checkpoint costs (the snapshot taken in the
loop, and the file `gapmap._run` writes in a background thread, `gapmap._checkpoint`).

Targets (issue 5, 2-core machine): p95 < 100 ms per frame at 256x192 up to 1000 frames, <= ~12 compilations,
1000 frames < 2 GiB. Timings on the shared machine are noisy (+-30 % or more under load): the load average
is printed with the figures.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import resource
import tempfile
import time
from pathlib import Path

import gapmap  # noqa: F401  (float64 + XLA flags before jax)
import numpy as np

from gapmap._cache import MatchCache
from gapmap._checkpoint import read_checkpoint, write_checkpoint
from gapmap._compile_log import compilations, compile_cache_hits, compile_log
from gapmap._mapper import STAGES, OnlineMapper
from gapmap.estimator import components_of
from gapmap.evaluation import align_components, centre_error
from gapmap.io import open_frames, read_trajectory
from gapmap.simulate import simulate_survey


def _record(snap: dict, names: list[str]) -> dict:
    """A checkpoint record as `gapmap._run` writes it around the mapper's state."""
    return {"version": 1, "settings": {}, "consumed": len(names), "seen": list(names), "rejected": [],
            "complete": False, "mapper": snap, "wall_s": 0.0}


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def survey(n: int, size: tuple[int, int], work: Path, preset: str = "auto") -> Path:
    """The simulated survey of ``n`` frames (created on first use, then reused)."""
    preset = ("dense" if n <= 300 else "large") if preset == "auto" else preset
    d = work / f"{preset}-{n}-{size[0]}x{size[1]}"
    if not (d / "meta.json").is_file():
        t = time.perf_counter()
        simulate_survey(d, preset=preset, seed=0, n_frames=n, image_size=size, force=True)
        print(f"  simulated {n} frames ({preset}) into {d} in {time.perf_counter() - t:.0f} s")
    return d


def truth_pieces(d: Path, min_overlap: float = 0.2) -> tuple[int, set]:
    """How many pieces the truth allows: components of the frames the simulator did not ruin (blur, no texture)
    through the true pairs overlapping at least ``min_overlap`` (of the smaller footprint); and the ruined set."""
    meta = json.loads((d / "meta.json").read_text())
    n, (w, h) = int(meta["frames"]), meta["image_size"]
    ruined = set(meta["blurred_frames"]) | set(meta["low_texture_frames"])
    _, truth, _ = read_trajectory(d / "groundtruth.csv")
    tp = np.genfromtxt(d / "true_pairs.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    area = truth[:, 0] ** 2 * (w - 1) * (h - 1)
    i, j = tp["i"].astype(int), tp["j"].astype(int)
    ok = tp["intersection_px"] / np.minimum(area[i], area[j]) >= min_overlap
    keep = np.array([k not in ruined for k in range(n)])
    ok &= keep[i] & keep[j]
    comps = components_of(n, np.c_[i[ok], j[ok]])
    return len(set(comps[keep].tolist())), ruined


def map_once(frames, cache: MatchCache | None, sets: list[str] = (), n: int | None = None,
             survey_dir: Path | None = None, per_frame: Path | None = None) -> dict:
    """Map ``frames`` (an iterable: decoded up front or read as they come) with a fresh `OnlineMapper` (defaults +
    ``sets`` overrides, ``filter.backend = auto`` chooses by ``n``); latencies, stage times, compilations, counts,
    pieces against the truth and the final centre error. ``per_frame``: a CSV of every frame's latency and stage
    times (ms) is written there."""
    cfg = gapmap.load_config(None, list(sets))
    m = OnlineMapper(cfg, cache=cache, expected_frames=n)
    c0, h0 = compilations(), compile_cache_hits()
    stage_ms = collections.defaultdict(list)
    rows = []
    t0 = time.perf_counter()
    for fr in frames:  # a streamed source decodes the next PNG here, outside add_frame's latency
        r = m.add_frame(fr.image, fr.name)
        for s, v in r.timings.items():
            if v > 0:
                stage_ms[s].append(v * 1e3)
        if per_frame is not None:
            rows.append([r.index, r.latency_s * 1e3] + [r.timings.get(s, 0.0) * 1e3 for s in STAGES]
                        + [r.candidates, r.attempted, r.loops_matched, int(r.corrected)])
    t_loop = time.perf_counter() - t0
    if per_frame is not None:
        head = ["frame", "latency"] + list(STAGES) + ["candidates", "attempted", "loops_matched", "corrected"]
        np.savetxt(per_frame, np.asarray(rows), fmt="%.3f", delimiter=",", header=",".join(head), comments="")
    t = time.perf_counter()
    m.finish()
    t_finish = time.perf_counter() - t
    lat = np.asarray(m.latencies) * 1e3
    rep = m.report()
    by_fun = collections.Counter(f for f, _ in compile_log(c0))
    compile_s = sum(s for _, s in compile_log(c0))
    # what a checkpoint costs: the snapshot in the loop, the file in the background writer, and reading it back
    t = time.perf_counter()
    snap = m.state_dict()
    t_snap = time.perf_counter() - t
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        ckpt_mib = write_checkpoint(Path(tmp) / "mapper.npz", _record(snap, m.names)) / 2**20
        t_pickle = time.perf_counter() - t
        t = time.perf_counter()
        read_checkpoint(Path(tmp) / "mapper.npz")
        t_read = time.perf_counter() - t
    del snap
    pieces = truth = err = None
    if survey_dir is not None:
        truth, ruined = truth_pieces(survey_dir)
        comps = m.components()
        pieces = len({int(comps[k]) for k in range(m.n) if k not in ruined})
        _, gt, _ = read_trajectory(survey_dir / "groundtruth.csv")
        w, h = m.image_size
        err = centre_error(align_components(m.trajectory(), gt, comps), gt, w, h, align=False)
    return {
        "frames": m.n, "backend": rep["backend"], "pieces": pieces, "truth_pieces": truth,
        "centre_error": err, "p99_ms": float(np.percentile(lat, 99)), "loop_s": t_loop, "finish_s": t_finish,
        "median_ms": float(np.median(lat)), "p95_ms": float(np.percentile(lat, 95)), "max_ms": float(lat.max()),
        "p95_last100_ms": float(np.percentile(lat[-100:], 95)), "slow_frames": int((lat > 100).sum()),
        "stage_ms": {s: (float(np.median(v)), float(np.percentile(v, 95)), len(v)) for s, v in stage_ms.items()},
        "compilations": compilations() - c0, "cache_loads": compile_cache_hits() - h0, "compile_s": compile_s,
        "by_function": by_fun, "peak_rss_mib": _peak_rss_mib(),
        "matched": rep["successfully_matched_pairs"], "failed": rep["unsuccessful_attempts"],
        "virtual": rep["virtual_links_added"], "removed": rep["virtual_links_removed"],
        "corrections": rep["corrections"], "components": rep["components"],
        "second": (rep.get("second_chance_attempts", 0), rep.get("second_chance_matched", 0)),
        "bridge_wait": rep.get("bridge_wait_ms", {}),
        "prior": (rep.get("prior_guided_attempts", 0), rep.get("prior_guided_matched", 0)),
        "correction_s": rep["stage_timings_s"]["correction"],
        "snapshot_s": t_snap, "write_s": t_pickle, "read_s": t_read, "checkpoint_mib": ckpt_mib,
    }


def show(n: int, p: int, r: dict) -> None:
    kind = "cold" if p == 1 else "warm"
    print(f"\n{n} frames, pass {p} ({kind}): total {r['loop_s'] + r['finish_s']:.1f} s (loop {r['loop_s']:.1f} s + "
          f"final correction {r['finish_s']:.2f} s); latency median {r['median_ms']:.1f} ms, p95 "
          f"{r['p95_ms']:.1f} ms (last 100 frames {r['p95_last100_ms']:.1f}), p99 {r['p99_ms']:.1f} ms, max "
          f"{r['max_ms']:.0f} ms; "
          f"{r['slow_frames']} frames > 100 ms")
    if r["pieces"] is not None:
        ce = r["centre_error"]
        print(f"  estimator {r['backend']}; pieces (ruined frames apart) {r['pieces']}, the truth allows "
              f"{r['truth_pieces']}; final centre error mean {ce['mean']:.1f} px, max {ce['max']:.1f} px "
              "(each piece aligned to the truth at its first frame)")
    print(f"  XLA compilations: {r['compilations']} ({r['cache_loads']} loaded from the persistent cache), "
          f"{r['compile_s']:.1f} s; peak RSS {r['peak_rss_mib']:.0f} MiB")
    if r["by_function"]:
        print("    by function: " + ", ".join(f"{f} {c}" for f, c in r["by_function"].most_common()))
    print("  stage median / p95 ms (frames): " + ", ".join(
        f"{s} {r['stage_ms'][s][0]:.1f}/{r['stage_ms'][s][1]:.0f} ({r['stage_ms'][s][2]})"
        for s in STAGES if s in r["stage_ms"]))
    print(f"  pairs matched {r['matched']}, failed attempts {r['failed']}, virtual links {r['virtual']} "
          f"(removed {r['removed']}), corrections {r['corrections']} ({r['correction_s']:.2f} s in all), "
          f"components {r['components']}; loop path second chances {r['second'][0]} ({r['second'][1]} matched), "
          f"prior-guided {r['prior'][0]} ({r['prior'][1]} matched)")
    if r["bridge_wait"]:
        w = r["bridge_wait"]
        print(f"  waits for the bridge worker at the due frames: median {w['median']:.1f} ms, p95 {w['p95']:.1f}, "
              f"max {w['max']:.1f}")
    print(f"  a checkpoint at the end: snapshot in the loop {r['snapshot_s'] * 1e3:.0f} ms, then "
          f"{r['checkpoint_mib']:.0f} MiB written in {r['write_s']:.2f} s (background thread in gapmap run), "
          f"read in {r['read_s']:.2f} s")
    print(f"  load average now {os.getloadavg()[0]:.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[250, 1000])
    ap.add_argument("--size", default="256x192")
    ap.add_argument("--work", default="/tmp/gapmap_bench", help="folder for the simulated surveys (reused)")
    ap.add_argument("--passes", type=int, default=2, help="mappings per survey (1: cold only)")
    ap.add_argument("--jit-cache", default=None, help="JAX persistent compilation cache folder (default: none)")
    ap.add_argument("--no-match-cache", action="store_true", help="compute every feature and match every pass")
    ap.add_argument("--preset", default="auto", help="survey preset (auto: dense up to 300 frames, large beyond; dive: the 10,000-frame lawnmower of issue 14)")
    ap.add_argument("--stream-above", type=int, default=2000, help="read frames from disk as they come above this")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override for the mapper, e.g. loop.second_chance=false (repeatable)")
    ap.add_argument("--per-frame", default=None, metavar="PREFIX",
                    help="write each pass's per-frame latency and stage times (ms) to PREFIX-N-pP.csv")
    args = ap.parse_args()
    size = tuple(int(v) for v in args.size.lower().split("x"))
    work = Path(args.work)
    if args.jit_cache:
        import jax

        Path(args.jit_cache).mkdir(parents=True, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", str(args.jit_cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    print(f"bench_mapper: frames {args.frames} ({args.preset}) at {size[0]}x{size[1]}, settings {args.set or 'defaults'}, load average {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} cores (timings noisy under load); jit cache {args.jit_cache or 'off'}")
    for n in sorted(args.frames):
        d = survey(n, size, work, args.preset)
        # decoded up front below --stream-above frames (the loop times mapping, not PNG decoding); a dive's frames
        # are read as they come (10,000 decoded frames would add 1.4 GB to the peak memory)
        stream = n > args.stream_above
        frames = open_frames(d / "images") if stream else list(open_frames(d / "images"))
        cache = None if args.no_match_cache else MatchCache(d / "cache")
        if cache is not None:
            print(f"\n{n} frames: match cache {d / 'cache'} holds {len(cache)} records before pass 1")
        for p in range(1, max(args.passes, 1) + 1):
            src = open_frames(d / "images") if stream and p > 1 else frames
            pf = Path(f"{args.per_frame}-{n}-p{p}.csv") if args.per_frame else None
            show(n, p, map_once(src, cache, args.set, n=n, survey_dir=d, per_frame=pf))


if __name__ == "__main__":
    main()
