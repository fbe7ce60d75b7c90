"""Tuned vs default noise: tune on training simulated surveys, score on held-out ones; the likelihood objective
on the real AUV video.

1. Map training surveys (sim:tiny, seeds --train) and held-out surveys (--test) with the default config.
2. Tune ``--params`` by the online trajectory-error objective, summed over the training surveys (one compiled
   replay per survey).
3. Held-out: the replayed online error with default vs tuned noise, and the three paper errors of a fresh
   mapper run with the tuned config vs the default run (`gapmap eval`'s `evaluate_run`).
4. Real video (``--video``, first ``--video-frames`` frames): tune by the innovation NLL (no truth).

Writes ``tune_noise.csv`` / ``tune_noise.md`` (held-out errors, default vs tuned), ``tune_noise.json`` (histories,
values) into ``--out`` (default experiments/results/tune_noise); surveys, runs and the match cache go to ``--work``
(default experiments/results/_work/tune_noise, git-ignored).

Known limitation (gapmap.tuning): the correction's corner cost is unweighted (the paper's Eq. 4), so after a
correction the trajectory does not depend on the noise model; the tuned objective and the headline numbers are
the ONLINE errors (each frame's estimate when the next frame arrived). The final-trajectory errors of the fresh
runs are reported beside them; they change only through decisions (which pairs are attempted) that the
tuned noise alters online.

    .venv/bin/python experiments/tune_noise.py [--frames 36] [--train tiny:1,tiny:2] [--test tiny:3,tiny:4]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import sys

import jax

import gapmap
from gapmap.evaluation import evaluate_run
from gapmap._config import merge
from gapmap.simulate import simulate_survey
from gapmap.tuning import NoiseParams, build_log, make_objective, parse_tunable, sum_objectives, tune
from gapmap.tuning._session import load_truth, record_run, tuned_overrides

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS, SPARUS as VIDEO, WORK, machine_note, write_table  # noqa: E402


def _survey(out: Path, spec: str, frames: int, size) -> Path:
    preset, _, seed = spec.rpartition(":")
    preset = preset or "tiny"
    d = out / "surveys" / f"{preset}_{seed}_{frames}"
    if not (d / "meta.json").is_file():
        simulate_survey(d, preset, seed=int(seed), n_frames=frames, image_size=size, force=True)
    return d


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(RESULTS / "tune_noise"))
    ap.add_argument("--work", default=str(WORK / "tune_noise"))
    ap.add_argument("--train", default="tiny:1,tiny:2", help="PRESET:SEED,... (a bare SEED means tiny)")
    ap.add_argument("--test", default="tiny:3,tiny:4")
    ap.add_argument("--frames", type=int, default=36)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--params", default="pixel_noise,virtual_std")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--lr", type=float, default=0.2)
    ap.add_argument("--video", default=str(VIDEO))
    ap.add_argument("--video-frames", type=int, default=60)
    args = ap.parse_args()
    out, work = Path(args.out), Path(args.work)
    out.mkdir(parents=True, exist_ok=True)
    size = tuple(int(v) for v in args.size.split("x"))
    cfg = gapmap.load_config()
    cache = work / "cache"
    trainable = parse_tunable(args.params)
    p0 = NoiseParams.from_config(cfg)

    def recorded(seed, config, tag):
        d = _survey(work, seed, args.frames, size)
        run = record_run(d / "images", work / "runs" / f"{tag}_{d.name}", config, cache_dir=cache)
        return d, run, load_truth(d / "groundtruth.csv", run.names)

    t0 = time.perf_counter()
    train = [recorded(s, cfg, "default") for s in args.train.split(",")]
    objectives = [make_objective(build_log(r.events, *r.image_size, cfg, final_correction=False), "truth", truth=t)
                  for _, r, t in train]
    res = tune(sum_objectives(objectives), p0, trainable, steps=args.steps, learning_rate=args.lr,
               callback=lambda k, v: print(f"  train step {k:3d}: mean sq. corner error {v:.1f} px^2", flush=True)
               if k % 5 == 0 else None)
    print(f"tuning on {len(train)} surveys: {res.initial_loss:.1f} -> {res.best_loss:.1f} px^2 "
          f"({time.perf_counter() - t0:.0f} s incl. mapping and compilation)")
    for name in trainable:
        print(f"  {name}: {p0.values()[name]} -> {res.params.values()[name]}")
    tuned_cfg = merge(cfg, {k: v for k, v in tuned_overrides(res).items() if k != "tune"}, where="tuned")

    rows = []
    for s in args.test.split(","):
        d, run, truth = recorded(s, cfg, "default")
        f = jax.jit(make_objective(build_log(run.events, *run.image_size, cfg, final_correction=False), "truth",
                                   truth=truth))
        before, after = float(f(p0)), float(f(res.params))
        tuned_run = record_run(d / "images", work / "runs" / f"tuned_{d.name}", tuned_cfg, cache_dir=cache)
        m0, m1 = evaluate_run(run.out_dir, d / "groundtruth.csv"), evaluate_run(tuned_run.out_dir, d / "groundtruth.csv")
        rows.append({"survey": f"{s}:{args.frames}", "online_rms_px_default": before ** 0.5, "online_rms_px_tuned": after ** 0.5,
                     **{f"{e}_{w}": m[e]["mean"] for e in ("centre_error", "mosaic_error", "transfer_error")
                        for w, m in (("default", m0), ("tuned", m1))}})
        print(f"held-out seed {s}: online RMS corner error {before ** 0.5:.1f} -> {after ** 0.5:.1f} px; "
              f"final mosaic error {m0['mosaic_error']['mean']:.3f} -> {m1['mosaic_error']['mean']:.3f} px, "
              f"centre error {m0['centre_error']['mean']:.3f} -> {m1['centre_error']['mean']:.3f} px", flush=True)

    video = {}
    if args.video and Path(args.video).is_file():
        t = time.perf_counter()
        run = record_run(args.video, work / "runs" / "sparus", cfg, cache_dir=cache, end=args.video_frames)
        log = build_log(run.events, *run.image_size, cfg, final_correction=False)
        try:
            f = make_objective(log, "nll")
            r = tune(f, p0, trainable, steps=args.steps, learning_rate=args.lr)
            video = {"frames": len(run.names), "nll_default": r.initial_loss, "nll_tuned": r.best_loss,
                     "tuned": {n: r.params.values()[n] for n in trainable}, "report": {
                         k: run.report.get(k) for k in ("successfully_matched_pairs", "unsuccessful_attempts",
                                                        "virtual_links_added", "corrections")}}
            print(f"sparus video ({len(run.names)} frames): innovation NLL per component {r.initial_loss:.3f} -> "
                  f"{r.best_loss:.3f} ({time.perf_counter() - t:.0f} s); tuned {video['tuned']}")
        except gapmap.GapmapError as e:
            video = {"error": str(e)}
            print(f"sparus video: {e}")
    (out / "tune_noise.json").write_text(json.dumps(
        {"train": args.train, "test": rows, "history": res.history, "before": p0.values(),
         "after": res.params.values(), "video": video}, indent=1, default=float))
    write_table(rows, out, "tune_noise",
                title=f"Tuned vs default noise on held-out surveys ({args.frames} frames, {args.size}); "
                      f"trained on {args.train}, tuned {args.params}",
                notes="online_rms_px: RMS corner error of the ONLINE estimates (replayed, the tuned objective); "
                      "*_error_*: the three paper errors (px, vs truth) of a fresh mapper run with the default / "
                      "tuned config (final trajectory: after a correction it does not depend on the noise model). "
                      + (f"Real video ({video.get('frames')} frames): innovation NLL per component "
                         f"{video.get('nll_default', float('nan')):.3f} -> {video.get('nll_tuned', float('nan')):.3f}. "
                         if "nll_default" in video else "") + machine_note())
    print((out / "tune_noise.md").read_text())
    print(f"written {out / 'tune_noise.json'}")


if __name__ == "__main__":
    main()
