"""A second look at the kept values of experiments/tune_noise.py on MORE never-seen surveys (issue 15's "does not
make them worse"): two held-out surveys cannot resolve the sign of a change of a few per cent, so the start values
and each rule's kept values (``values`` of a tune_noise JSON) are scored on ``--surveys`` that no step of that
run saw (not trained on, not validated on, not the reported held-out ones), mapped and given wrong links the same
way (`tune_noise.Survey`). Final-map centre error, px, mean over frames.

    .venv/bin/python experiments/tune_noise_check.py [--json experiments/results/tune_noise/tune_noise_select.json]
        [--surveys tiny:7,tiny:8,tiny:9,tiny:10]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import gapmap
from gapmap.tuning import NoiseParams
from gapmap.tuning._session import load_truth, record_run

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS, WORK, machine_note, write_table  # noqa: E402
from tune_noise import Survey, _survey  # noqa: E402


def _params(p0: NoiseParams, v: dict) -> NoiseParams:
    return dataclasses.replace(p0, log_pixel_noise=jnp.asarray(np.log(v["pixel_noise"])),
                               log_robust_scale=jnp.asarray(np.log(v["robust_scale"])),
                               log_obs_scale=jnp.asarray(np.log(v["obs_scale"])))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default=str(RESULTS / "tune_noise" / "tune_noise_select.json"))
    ap.add_argument("--surveys", default="tiny:7,tiny:8,tiny:9,tiny:10")
    ap.add_argument("--out", default=str(RESULTS / "tune_noise"))
    ap.add_argument("--work", default=str(WORK / "tune_noise"))
    ap.add_argument("--name", default="tune_noise_check")
    args = ap.parse_args()
    src = json.loads(Path(args.json).read_text())
    seen = set(src["train"].split(",")) | set(src["test"].split(",")) | set(src.get("validate", "").split(","))
    specs = args.surveys.split(",")
    if seen & set(specs):
        raise SystemExit(f"{sorted(seen & set(specs))} were seen by that run")
    work, size = Path(args.work), tuple(int(v) for v in src["size"].split("x"))
    cfg = gapmap.load_config(overrides={"correction": {"cost": "weighted"}})
    p0 = NoiseParams.from_config(cfg)
    offset = src["offset"]
    t0 = time.perf_counter()
    surveys = []
    for k, spec in enumerate(specs):
        d = _survey(work, spec, int(src["frames"]), size)
        run = record_run(d / "images", work / "runs" / f"weighted_{d.name}", cfg, cache_dir=work / "cache")
        surveys.append(Survey(spec, d, run, load_truth(d / "groundtruth.csv", run.names), cfg, int(src["wrong"]),
                              offset, seed=30 + k))
        print(f"[{time.perf_counter() - t0:5.0f} s] {spec}: {len(run.names)} frames, wrong links {surveys[-1].wrong}",
              flush=True)
    rows = []
    for key, v in src["values"].items():  # "start / rule": before (the start) and after (the kept step)
        before, after = _params(p0, v["before"]), _params(p0, v["after"])
        b = [s.centre(before) for s in surveys]
        a = [s.centre(after) for s in surveys]
        for s, bb, aa in zip(surveys, b, a):
            rows.append({"run": key, "step": v.get("step"), "survey": s.spec, "centre_before_px": bb,
                         "centre_after_px": aa, "change_pct": 100.0 * (aa - bb) / bb})
        rows.append({"run": key, "step": v.get("step"), "survey": "mean", "centre_before_px": float(np.mean(b)),
                     "centre_after_px": float(np.mean(a)), "change_pct": 100.0 * (np.mean(a) - np.mean(b)) / np.mean(b),
                     "worse_surveys": int(sum(aa > bb for aa, bb in zip(a, b)))})
        print(f"  {key} (step {v.get('step')}): {np.mean(b):.3f} -> {np.mean(a):.3f} px "
              f"({rows[-1]['change_pct']:+.1f} %), worse on {rows[-1]['worse_surveys']} of {len(surveys)}", flush=True)
    (Path(args.out) / f"{args.name}.json").write_text(json.dumps({"source": args.json, "surveys": specs, "rows": rows,
                                                                  "wall_s": time.perf_counter() - t0}, indent=1))
    write_table(rows, Path(args.out), args.name, title=f"Kept values of {Path(args.json).name} on {len(specs)} more "
                f"never-seen surveys ({args.surveys})", notes="Final-map centre error (px, mean over frames), start "
                "values vs each rule's kept values; wrong links injected as in tune_noise. " + machine_note())
    print((Path(args.out) / f"{args.name}.md").read_text())


if __name__ == "__main__":
    main()
