"""Issue 15 on real footage: tune the noise model of the sparus video by the innovation likelihood (no truth), map
again with the tuned values, and score both maps by the symmetric transfer error on the AGA correspondences.

For each correction cost (``paper``: the final map does not depend on the noise values, only the online decisions
can move it; ``weighted``: each link whitened by its own covariance, so the tuned pixel noise and observation
scales move the final map) and each start (``default``: the shipped values; ``small``: pixel noise 10x too small,
the mis-set the likelihood should undo): map the video with the online mapper (event log recorded), replay it as
a JAX function of the noise (`gapmap.tuning`), Adam on the innovation NLL per component (exact JAX gradients
through the replay; the sparus run has no mid-run correction, its final one is left out of the likelihood), map
again with the tuned values (`gapmap.tuning._session.tuned_overrides`), STE of both maps on every AGA
correspondence (`gapmap.evaluation.evaluate_against_aga`).

    .venv/bin/python experiments/tune_noise_sparus.py [--steps 40] [--params pixel_noise,obs_scale]

Writes ``tune_noise_sparus.csv`` / ``.md`` / ``.json`` into ``--out`` (default results/tune_noise).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

import gapmap
from gapmap._config import merge
from gapmap.evaluation import evaluate_against_aga
from gapmap.tuning import NoiseParams, build_log, make_objective, parse_tunable, tune
from gapmap.tuning._session import record_run, tuned_overrides

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS, WORK, cache, machine_note, run_method, write_table  # noqa: E402

VIDEO = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "sparus" / "sparus_snippet.mp4"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--input", default=str(VIDEO.resolve()))
    ap.add_argument("--aga", default=str(WORK / "table1" / "sparus_s0" / "aga"),
                    help="the AGA run of the video (made here when missing)")
    ap.add_argument("--out", default=str(RESULTS / "tune_noise"))
    ap.add_argument("--work", default=str(WORK / "tune_noise" / "sparus"))
    ap.add_argument("--costs", default="paper,weighted")
    ap.add_argument("--starts", default="default,small")
    ap.add_argument("--params", default="pixel_noise,obs_scale")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--lr", type=float, default=0.1)
    a = ap.parse_args()
    work, out, cdir = Path(a.work), Path(a.out), cache("sparus_s0")
    trainable = parse_tunable(a.params)
    t0 = time.perf_counter()
    say = lambda m: print(f"[{time.perf_counter() - t0:6.0f} s] {m}", flush=True)  # noqa: E731
    base = gapmap.load_config()
    run_method("aga", a.input, Path(a.aga), base, cdir, 2, render=False)
    rows, details = [], {}
    for cost in a.costs.split(","):
        for start in a.starts.split(","):
            sigma0 = float(base["matching"]["pixel_noise_std_proc_px"]) * (0.1 if start == "small" else 1.0)
            cfg = merge(base, {"correction": {"cost": cost}, "matching": {"pixel_noise_std_proc_px": sigma0}},
                        where=f"{cost}/{start}")
            tag = f"{cost}_{start}"
            before = record_run(a.input, work / f"{tag}_before", cfg, cache_dir=cdir)
            log = build_log(before.events, *before.image_size, cfg, final_correction=False)
            f = make_objective(log, "nll")
            say(f"{tag}: mapped ({len(before.names)} frames, {before.report['successfully_matched_pairs']} links); "
                f"tuning {','.join(trainable)} for {a.steps} steps")
            res = tune(f, NoiseParams.from_config(cfg), trainable, steps=a.steps, learning_rate=a.lr)
            ov = tuned_overrides(res)
            after = record_run(a.input, work / f"{tag}_after", merge(cfg, ov, where="tuned"), cache_dir=cdir)
            ste = [float(evaluate_against_aga(r.out_dir, a.aga)["aga_transfer_error"]["mean"]) for r in (before, after)]
            v0, v1 = res.initial.values(), res.params.values()
            row = {"cost": cost, "start": start, "nll_before": res.initial_loss, "nll_after": res.best_loss,
                   "best_step": res.best_step, "grad_norm_0": res.grad_norms[0],
                   "sigma_before": v0["pixel_noise"], "sigma_after": v1["pixel_noise"],
                   "obs_scale_after": " ".join(f"{x:.3g}" for x in v1["obs_scale"]),
                   "links_before": before.report["successfully_matched_pairs"],
                   "links_after": after.report["successfully_matched_pairs"],
                   "ste_aga_before_px": ste[0], "ste_aga_after_px": ste[1],
                   "ste_change_pct": 100.0 * (ste[1] - ste[0]) / ste[0]}
            rows.append(row)
            details[tag] = {"history": res.history, "grad_norms": res.grad_norms, "before": v0, "after": v1,
                            "overrides": ov, "report_before": {k: before.report.get(k) for k in
                                                               ("successfully_matched_pairs", "unsuccessful_attempts",
                                                                "corrections", "loop_matched", "loop_failed")},
                            "report_after": {k: after.report.get(k) for k in
                                             ("successfully_matched_pairs", "unsuccessful_attempts", "corrections",
                                              "loop_matched", "loop_failed")}}
            say(f"{tag}: NLL {res.initial_loss:.4f} -> {res.best_loss:.4f} (best step {res.best_step}), sigma "
                f"{v0['pixel_noise']:.3g} -> {v1['pixel_noise']:.3g}, obs_scale {row['obs_scale_after']}; "
                f"STE on AGA {ste[0]:.4f} -> {ste[1]:.4f} px ({row['ste_change_pct']:+.2f} %)")
    out.mkdir(parents=True, exist_ok=True)
    (out / "tune_noise_sparus.json").write_text(json.dumps({"rows": rows, "details": details}, indent=1,
                                                           default=float))
    write_table(rows, out, "tune_noise_sparus",
                title="Sparus video: likelihood tuning, STE on the AGA correspondences before/after (px)",
                notes=f"Tuned: {', '.join(trainable)} by Adam (lr {a.lr}, {a.steps} steps, best value kept) on the "
                      "innovation NLL per component of the replayed run; before = the map with the start values, "
                      "after = a fresh map with the tuned values. small: pixel noise 10x too small at the start. "
                      f"{machine_note()}")
    print((out / "tune_noise_sparus.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
