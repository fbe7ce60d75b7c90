"""Why a correction cost wins or loses: per-frame centre errors of the maps of two or more costs on the SAME
Table 2 removals, and how well each link's own covariance predicts its error against the truth.

    .venv/bin/python experiments/cost_diagnose.py --removed 200 --trials 0,1,2 \
        --variant paper:correction.cost=paper --variant weighted:correction.cost=weighted

Each ``--variant NAME:KEY=VALUE[,KEY=VALUE...]`` maps the trial once (the removals of experiments/table2.py, seed
``(seed, r, t)``). Printed per trial and variant: the centre error (mean / p90 / max), where the frames that are
worse than in the first variant lie (consecutive-link-less runs), and the links' calibration: the squared
Mahalanobis norm ``e^T R^-1 e`` of each link's error ``e = z - truth`` (4 dof: 4 on average when ``R`` is right),
by predicted std and kind. Writes ``<out>/cost_diagnose.json`` and, per trial and variant, the final links,
trajectory and pieces (``links_r<R>_t<T>_<name>.npz``) to re-solve the final correction offline.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from _common import RESULTS, load_config, log  # noqa: E402
from _trials import reference_survey  # noqa: E402
from gapmap._mapper import OnlineMapper  # noqa: E402
from gapmap.evaluation import align_components, rebase  # noqa: E402
from gapmap.geometry import host  # noqa: E402


def centres(params: np.ndarray, w: int, h: int) -> np.ndarray:
    """``(N, 2)`` the image centre of every frame in the mosaic frame."""
    c = np.array([[(w - 1) / 2.0, (h - 1) / 2.0]])
    return np.stack([host.transform_points(p, c)[0] for p in params])


def link_calibration(links, truth: np.ndarray) -> dict:
    """Squared Mahalanobis norms of the links' errors against the truth, by kind and inlier tercile."""
    rows = []
    for ln in links:
        t = host.relative(truth[ln.i], truth[ln.j])
        e = host.difference(np.asarray(ln.z), t)
        s = float(e @ np.linalg.solve(ln.R, e))
        rows.append((ln.i, ln.j, s, float(np.sqrt(np.trace(ln.R[2:, 2:]))), ln.j - ln.i == 1))
    s = np.array([r[2] for r in rows])
    sd = np.array([r[3] for r in rows])
    cons = np.array([r[4] for r in rows])
    out = {"links": len(rows), "s_mean": float(s.mean()), "s_median": float(np.median(s)),
           "s_mean_consecutive": float(s[cons].mean()) if cons.any() else None,
           "s_mean_loop": float(s[~cons].mean()) if (~cons).any() else None}
    q = np.quantile(sd, [1 / 3, 2 / 3])  # by predicted translation std: precise / middle / loose links
    for name, sel in (("precise", sd <= q[0]), ("middle", (sd > q[0]) & (sd <= q[1])), ("loose", sd > q[1])):
        out[f"s_mean_{name}"] = float(s[sel].mean())
        out[f"t_std_{name}"] = float(np.median(sd[sel]))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="dense")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--removed", type=int, default=200)
    p.add_argument("--trials", default="0")
    p.add_argument("--variant", action="append", required=True, metavar="NAME:K=V,...")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, default=RESULTS / "cost_diagnose")
    args = p.parse_args(argv)
    variants = []
    for v in args.variant:
        name, _, sets = v.partition(":")
        variants.append((name, load_config(sets=[s for s in sets.split(",") if s])))
    cfg = variants[0][1]
    sv, mc, _ = reference_survey(args.preset, args.seed, cfg, args.workers)
    C = sv.consecutive_matched
    w, h = sv.size
    truth = rebase(sv.truth, 0)
    tc = centres(truth, w, h)
    report = []
    for t in [int(x) for x in args.trials.split(",")]:
        rng = np.random.default_rng([args.seed, args.removed, t])
        removed = {C[k] for k in rng.choice(len(C), size=min(args.removed, len(C)), replace=False)}
        errs = {}
        for name, vcfg in variants:
            m = OnlineMapper(vcfg, cache=mc, forbid_pairs=set(removed))
            t0 = time.perf_counter()
            for fname, img in sv.frames:
                m.add_frame(img, fname)
            m.finish()
            params = align_components(rebase(m.trajectory(), 0), truth, m.components())  # as `gapmap eval`
            e = np.linalg.norm(centres(params, w, h) - tc, axis=1)
            errs[name] = e
            cal = link_calibration(m._links, truth)
            ste = sv.errors(m.trajectory(), m.components())["aga_transfer_error"]["mean"]
            row = {"trial": t, "variant": name, "centre_mean": float(e.mean()),
                   "centre_p90": float(np.quantile(e, 0.9)), "centre_max": float(e.max()), "ste": float(ste),
                   "components": int(m.report()["components"]), "corrections": int(m.report()["corrections"]),
                   "mapper_s": time.perf_counter() - t0, **cal}
            report.append(row)
            args.out.mkdir(parents=True, exist_ok=True)
            np.savez(args.out / f"links_r{args.removed}_t{t}_{name}.npz", params=m.trajectory(),
                     comps=m.components(), pairs=np.array([(ln.i, ln.j) for ln in m._links]),
                     z=np.array([ln.z for ln in m._links]), R=np.array([ln.R for ln in m._links]),
                     removed=np.array(sorted(removed)))
            log(json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in row.items()}))
        base = variants[0][0]
        for name, _ in variants[1:]:
            d = errs[name] - errs[base]
            worst = np.argsort(-d)[:10]
            log(f"t={t} {name} - {base}: mean {d.mean():+.3f} px, worse in {int((d > 0.05).sum())} frames, "
                f"better in {int((d < -0.05).sum())}; most worse frames {worst.tolist()} "
                f"(+{d[worst].round(2).tolist()})")
            # error by position along the survey: tenths of the frame sequence
            parts = np.array_split(np.arange(sv.n), 10)
            log("  by tenth of the survey: " + " ".join(f"{errs[base][q].mean():.2f}/{errs[name][q].mean():.2f}"
                                                       for q in parts))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "cost_diagnose.json").write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
