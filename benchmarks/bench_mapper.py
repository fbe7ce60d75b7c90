"""Benchmark of the whole online loop (issue 5): per-frame latency, compilations, peak memory. Prints, asserts nothing.

    .venv/bin/python benchmarks/bench_mapper.py [--frames 250 1000] [--size 256x192] [--work DIR]

For each size, simulates a survey (``dense`` preset for <= 300 frames, ``large`` beyond; frames rendered at
``--size`` so the front-end processes them at that resolution), then maps it frame by frame with the
`OnlineMapper` in this process (no match cache: every feature and match is computed) and prints the latency
median / p95 / max, the per-stage totals, the XLA compilations inside the loop and the peak resident memory.
Targets (issue 5, 2-core machine): p95 < 100 ms per frame at 256x192 up to 1000 frames, <= ~12 compilations,
1000 frames < 2 GiB. On the shared machine timings are noisy (+-30 % or more under load): the load average
is printed with the figures.
"""

from __future__ import annotations

import argparse
import os
import pickle
import resource
import tempfile
import time
from pathlib import Path

import gapmap  # noqa: F401  (float64 + XLA flags before jax)
import numpy as np

from gapmap._mapper import STAGES, OnlineMapper, compilations
from gapmap.io import open_frames
from gapmap.simulate import simulate_survey


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench(n: int, size: tuple[int, int], work: Path) -> dict:
    preset = "dense" if n <= 300 else "large"
    d = work / f"{preset}_{n}_{size[0]}x{size[1]}"
    if not (d / "meta.json").is_file():
        t = time.perf_counter()
        simulate_survey(d, preset=preset, seed=0, n_frames=n, image_size=size, force=True)
        print(f"  simulated {n} frames ({preset}) in {time.perf_counter() - t:.0f} s")
    frames = list(open_frames(d / "images"))  # decoded up front: the loop times mapping, not PNG decoding
    cfg = gapmap.load_config()
    m = OnlineMapper(cfg, cache=None)
    c0 = compilations()
    warm_compiles = None
    t0 = time.perf_counter()
    for k, fr in enumerate(frames):
        m.add_frame(fr.image, fr.name)
        if k == 20:
            warm_compiles = compilations() - c0
    t_loop = time.perf_counter() - t0
    t = time.perf_counter()
    m.finish()
    t_finish = time.perf_counter() - t
    t = time.perf_counter()
    blob = pickle.dumps(m.state_dict(), protocol=pickle.HIGHEST_PROTOCOL)  # what a checkpoint writes
    t_ckpt, ckpt_mib = time.perf_counter() - t, len(blob) / 2**20
    del blob
    lat = np.asarray(m.latencies) * 1e3
    rep = m.report()
    return {
        "frames": n, "loop_s": t_loop, "finish_s": t_finish,
        "median_ms": float(np.median(lat)), "p95_ms": float(np.percentile(lat, 95)), "max_ms": float(lat.max()),
        "p95_last100_ms": float(np.percentile(lat[-100:], 95)),
        "compilations": compilations() - c0, "compilations_first_20": warm_compiles,
        "peak_rss_mib": _peak_rss_mib(), "stages_s": rep["stage_timings_s"],
        "matched": rep["successfully_matched_pairs"], "failed": rep["unsuccessful_attempts"],
        "virtual": rep["virtual_links_added"], "removed": rep["virtual_links_removed"],
        "corrections": rep["corrections"], "components": rep["components"],
        "checkpoint_s": t_ckpt, "checkpoint_mib": ckpt_mib,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[250, 1000])
    ap.add_argument("--size", default="256x192")
    ap.add_argument("--work", default=None, help="folder for the simulated surveys (kept; default a temp dir)")
    args = ap.parse_args()
    size = tuple(int(v) for v in args.size.lower().split("x"))
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="bench_mapper_"))
    print(f"bench_mapper: frames {args.frames} at {size[0]}x{size[1]}, load average {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} cores (timings noisy under load)")
    for n in sorted(args.frames):
        r = bench(n, size, work)
        print(f"\n{n} frames: loop {r['loop_s']:.1f} s + final correction {r['finish_s']:.2f} s; latency median "
              f"{r['median_ms']:.1f} ms, p95 {r['p95_ms']:.1f} ms (last 100 frames: {r['p95_last100_ms']:.1f}), "
              f"max {r['max_ms']:.0f} ms")
        print(f"  XLA compilations in the run: {r['compilations']} ({r['compilations_first_20']} in the first 20 "
              f"frames); peak RSS {r['peak_rss_mib']:.0f} MiB")
        print(f"  pairs matched {r['matched']}, failed attempts {r['failed']}, virtual links {r['virtual']} "
              f"(removed {r['removed']}), corrections {r['corrections']}, components {r['components']}")
        print(f"  one checkpoint at the end: {r['checkpoint_mib']:.0f} MiB pickled in {r['checkpoint_s']:.2f} s "
              f"(run.checkpoint_every frames apart)")
        print("  stage totals (s): " + ", ".join(f"{s} {r['stages_s'][s]:.2f}" for s in STAGES))
        print(f"  load average now {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
