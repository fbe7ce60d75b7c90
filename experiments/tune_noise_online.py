"""Issue 15, the mis-set noise model in the WHOLE pipeline: does the pixel noise change what the online mapper
decides (which links the corner-std bound, the prior-guided chi-square test and the Mahalanobis gate accept)?

The final correction alone cannot tell pixel noise 10x too small with a robust scale 10x too large from the
defaults (experiments/README.md, tune_noise_host: the weighted cost depends on their product only). The online
mapper reads the pixel noise on its own: ``matching.max_corner_std_proc_px`` bounds the corner std of the
first-order covariance (proportional to the pixel noise), the prior-guided match tests the observation against
the filter's prediction, and the candidate search gates by the filter's covariance. This maps each survey afresh
under each noise model (weighted cost) and compares the accepted links with the defaults' and the final-map
centre error against the truth.

    .venv/bin/python experiments/tune_noise_online.py [--surveys tiny:1,tiny:2,tiny:3,tiny:4] [--frames 24]

Writes ``tune_noise_online.csv`` / ``.md`` / ``.json`` into ``--out`` (default results/tune_noise).
"""

from __future__ import annotations

import argparse
import collections
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

import gapmap
from gapmap._cache import CachedFrontEnd, MatchCache
from gapmap._config import merge
from gapmap.evaluation import centre_error
from gapmap.io import open_frames, read_pairs, read_trajectory
from gapmap.tuning._session import load_truth, record_run

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS, WORK, machine_note, write_table  # noqa: E402
from tune_noise import _survey  # noqa: E402

# name -> (pixel noise factor, robust scale factor)
MODELS = {"default": (1.0, 1.0), "tight": (0.1, 1.0), "loose": (1.0, 10.0), "misset": (0.1, 10.0)}


def _links(out_dir: Path) -> set[tuple[int, int]]:
    return {(r["i"], r["j"]) for r in read_pairs(out_dir / "pairs.csv")
            if r["status"] == "matched" and r["kind"] != "virtual"}


def _refusals(images: Path, extra, cfg, cache_dir: Path) -> str:
    """Why the DEFAULT front-end refuses the links ``extra`` (its plain pair match; reasons with the numbers
    taken out, counted)."""
    fe = CachedFrontEnd(cfg, MatchCache(cache_dir))
    frames = [(f.name, f.image) for f in open_frames(images)]
    c = collections.Counter()
    for i, j in sorted(extra):
        r = fe.match(fe.features(*frames[i]), fe.features(*frames[j]))
        c[re.sub(r"[0-9.]+", "#", r.reason).replace("ok", "ok (not attempted)")] += 1
    return "; ".join(f"{k}: {v}" for k, v in c.most_common())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--surveys", default="tiny:1,tiny:2,tiny:3,tiny:4")
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--models", default="default,tight,loose,misset")
    ap.add_argument("--out", default=str(RESULTS / "tune_noise"))
    ap.add_argument("--work", default=str(WORK / "tune_noise"))
    a = ap.parse_args()
    work, out = Path(a.work), Path(a.out)
    base = gapmap.load_config(overrides={"correction": {"cost": "weighted"}})
    sigma0, scale0 = float(base["matching"]["pixel_noise_std_proc_px"]), float(base["correction"]["robust_scale"])
    t0 = time.perf_counter()
    rows = []
    for spec in a.surveys.split(","):
        d = _survey(work, spec, a.frames, (320, 240))
        ref = None
        for name in a.models.split(","):
            fs, fc = MODELS[name]
            cfg = merge(base, {"matching": {"pixel_noise_std_proc_px": sigma0 * fs},
                               "correction": {"robust_scale": scale0 * fc}}, where=name)
            run = record_run(d / "images", work / "online" / f"{d.name}_{name}", cfg, cache_dir=work / "cache")
            links = _links(run.out_dir)
            names, est, _ = read_trajectory(run.out_dir / "trajectory.csv")
            truth = load_truth(d / "groundtruth.csv", list(names))
            ce = centre_error(est, truth, *run.image_size)
            if name == "default":
                ref = links
            why = _refusals(d / "images", links - ref, base, work / "cache") if links - ref else ""
            rep = run.report
            row = {"survey": spec, "model": name, "pixel_noise": sigma0 * fs, "robust_scale": scale0 * fc,
                   "links": len(links), "links_not_in_default": len(links - ref), "default_links_missing":
                   len(ref - links), "loop_matched": rep.get("loop_matched"), "loop_failed": rep.get("loop_failed"),
                   "prior_guided": f"{rep.get('prior_guided_matched')}/{rep.get('prior_guided_attempts')}",
                   "virtual_links": rep.get("virtual_links_added"), "corrections": rep.get("corrections"),
                   "components": rep.get("components"), "centre_mean_px": float(ce["mean"]),
                   "centre_max_px": float(ce["max"]), "new_links_refused_by_default_as": why}
            rows.append(row)
            print(f"[{time.perf_counter() - t0:5.0f} s] {spec} {name}: {row}", flush=True)
    out.mkdir(parents=True, exist_ok=True)
    (out / "tune_noise_online.json").write_text(json.dumps(rows, indent=1, default=float))
    write_table(rows, out, "tune_noise_online",
                title="Online decisions under a mis-set noise model (weighted cost, fresh maps)",
                notes="tight: pixel noise 10x too small; loose: robust scale 10x too large; misset: both. links: "
                      "matched real links (pairs.csv); links_not_in_default / default_links_missing: set differences "
                      "against the defaults' map of the same survey; new_links_refused_by_default_as: the default "
                      "front-end's verdict on the links the model adds (its plain pair match; 'ok (not attempted)': "
                      "it matches, but the defaults' map never tried it); centre_*: final-map image-centre error "
                      f"against the truth (px). {machine_note()}")
    print((out / "tune_noise_online.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
