"""The tuning experiment of issue 15 on the host solver (what fits the shared 2-core machine): tune the noise model
that moves the final map, on two training surveys, score the final map on two held-out ones.

Same surveys, wrong links and final-correction objective as experiments/tune_noise.py, but each objective value
is the SPARSE solver's weighted robust final correction (`correct_trajectory`, host, compiled once) and the
gradient in ``x = [log pixel_noise, log robust_scale]`` is by central differences (h = 0.05) fed to Adam: the JAX
gradient of the same correction (tests/test_correction.py checks it against these differences) compiled for over
20 min per survey on the loaded machine. Writes ``tune_noise_host.csv`` / ``.md`` / ``.json`` into ``--out``.

    .venv/bin/python experiments/tune_noise_host.py [--steps 6] [--lr 0.5]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

import gapmap
from gapmap.estimator import correct_trajectory
from gapmap.evaluation import centre_error
from gapmap.io import read_trajectory
from gapmap.tuning._inject import inject_wrong_links
from gapmap.tuning._session import load_truth, record_run

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS, WORK, machine_note, write_table  # noqa: E402
from tune_noise import LN10, _survey  # noqa: E402


class HostSurvey:
    def __init__(self, spec, cfg, work, frames, size, cache, wrong, offset, seed):
        d = _survey(work, spec, frames, size)
        run = record_run(d / "images", work / "runs" / f"weighted_{d.name}", cfg, cache_dir=cache)
        self.spec, self.truth, self.size = spec, load_truth(d / "groundtruth.csv", run.names), run.image_size
        events, self.wrong = inject_wrong_links(run.events, wrong, seed=seed, offset=offset)
        self.corr = [e for e in events if e.type == "correction" and e.final][-1]
        _, self.init, _ = read_trajectory(run.out_dir / "trajectory.csv")
        d0 = np.asarray(cfg["tune"]["observation_scale"], np.float64)
        self.C0 = np.asarray(self.corr.pair_cov) / (d0[:, None] * d0[None, :])
        self.sigma0 = float(cfg["matching"]["pixel_noise_std_proc_px"])
        self.loss = cfg["correction"]["robust_loss"]

    def final(self, x):
        pc = np.exp(2.0 * (x[0] - np.log(self.sigma0))) * self.C0
        return correct_trajectory(self.init, self.corr.pairs, self.corr.z, *self.size, fixed=self.corr.fixed,
                                  cost="weighted", pair_cov=pc, robust_loss=self.loss, robust_scale=float(np.exp(x[1])),
                                  covariance=False).params

    def sq(self, x):
        from gapmap.geometry import host
        w, h = self.size
        c = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], float)
        t = host.relative(np.broadcast_to(self.truth[0], self.truth.shape), self.truth)
        e = host.transform_points(self.final(x), np.broadcast_to(c, (len(t), 4, 2))) - \
            host.transform_points(t, np.broadcast_to(c, (len(t), 4, 2)))
        return float(np.mean(np.sum(e**2, -1).mean(-1)[1:]))

    def centre(self, x):
        return float(centre_error(self.final(x), self.truth, *self.size)["mean"])

    def paper(self):
        r = correct_trajectory(self.init, self.corr.pairs, self.corr.z, *self.size, fixed=self.corr.fixed,
                               covariance=False)
        return float(centre_error(r.params, self.truth, *self.size)["mean"])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(RESULTS / "tune_noise"))
    ap.add_argument("--work", default=str(WORK / "tune_noise"))
    ap.add_argument("--train", default="tiny:1,tiny:2")
    ap.add_argument("--test", default="tiny:3,tiny:4")
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--wrong", type=int, default=2)
    ap.add_argument("--starts", default="misset,loose,default")
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--lr", type=float, default=0.5)
    a = ap.parse_args()
    cfg = gapmap.load_config(overrides={"correction": {"cost": "weighted"}})
    work, out = Path(a.work), Path(a.out)
    offset = [0.0, 0.03, 15.0, -12.0]
    t0 = time.perf_counter()
    mk = lambda s, k: HostSurvey(s, cfg, work, a.frames, (320, 240), work / "cache", a.wrong, offset, 100 + k)  # noqa
    train = [mk(s, k) for k, s in enumerate(a.train.split(","))]
    test = [mk(s, 10 + k) for k, s in enumerate(a.test.split(","))]
    x0 = np.array([np.log(cfg["matching"]["pixel_noise_std_proc_px"]), np.log(cfg["correction"]["robust_scale"])])
    starts = {"default": x0, "misset": x0 + [-LN10, LN10], "loose": x0 + [0.0, LN10], "tight": x0 + [-LN10, 0.0]}
    f = lambda x: float(np.mean([s.sq(x) for s in train]))  # noqa: E731
    rows, hist = [], {}
    for name in a.starts.split(","):
        x = starts[name].copy()
        m, v, best, bx, h = np.zeros(2), np.zeros(2), np.inf, x.copy(), []
        for k in range(a.steps + 1):
            fx = f(x)
            h.append(fx)
            if fx < best:
                best, bx = fx, x.copy()
            print(f"[{time.perf_counter() - t0:5.0f} s] {name} step {k}: {fx:.3f} px^2 at sigma "
                  f"{np.exp(x[0]):.4g}, scale {np.exp(x[1]):.4g}", flush=True)
            if k == a.steps:
                break
            g = np.array([(f(x + e) - f(x - e)) / 0.1 for e in (np.array([0.05, 0]), np.array([0, 0.05]))])
            m, v = 0.9 * m + 0.1 * g, 0.999 * v + 0.001 * g**2
            x = np.clip(x - a.lr * (m / (1 - 0.9 ** (k + 1))) / (np.sqrt(v / (1 - 0.999 ** (k + 1))) + 1e-12),
                        starts[name] - 4, starts[name] + 4)
        hist[name] = h
        for role, group in (("train", train), ("held-out", test)):
            for s in group:
                b, af = s.centre(starts[name]), s.centre(bx)
                rows.append({"start": name, "sigma_x_scale_start": float(np.exp(starts[name].sum())), "role": role,
                             "survey": s.spec, "centre_before_px": b, "centre_after_px": af,
                             "change_pct": 100 * (af - b) / b, "paper_cost_px": s.paper(),
                             "sigma_after": float(np.exp(bx[0])), "scale_after": float(np.exp(bx[1]))})
                print(f"    {role} {s.spec}: {b:.3f} -> {af:.3f} px ({rows[-1]['change_pct']:+.1f} %), paper "
                      f"{rows[-1]['paper_cost_px']:.3f}", flush=True)
            sel = [r for r in rows if r["start"] == name and r["role"] == role]
            b, af = np.mean([r["centre_before_px"] for r in sel]), np.mean([r["centre_after_px"] for r in sel])
            rows.append({"start": name, "sigma_x_scale_start": float(np.exp(starts[name].sum())),
                         "role": f"{role} mean", "survey": "", "centre_before_px": b,
                         "centre_after_px": af, "change_pct": 100 * (af - b) / b,
                         "paper_cost_px": float(np.mean([r["paper_cost_px"] for r in sel]))})
    extra = ""
    if "misset" in hist and "default" in hist:  # the two starts the weighted correction cannot tell apart
        hm, hd = np.asarray(hist["misset"]), np.asarray(hist["default"])
        cm = np.array([r["centre_after_px"] for r in rows if r["start"] == "misset"])
        cd = np.array([r["centre_after_px"] for r in rows if r["start"] == "default"])
        extra = (f"Measured: the misset and default training histories agree to "
                 f"{float(np.max(np.abs(hm - hd) / np.abs(hd))):.1e} relative over {len(hd)} values, their tuned "
                 f"centre errors to {float(np.max(np.abs(cm - cd))):.1e} px. ")
    out.mkdir(parents=True, exist_ok=True)
    (out / "tune_noise_host.json").write_text(json.dumps({"rows": rows, "histories": hist}, indent=1, default=float))
    write_table(rows, out, "tune_noise_host", title="Final-map centre error before/after tuning (host solver, FD-Adam)",
                notes=f"{a.wrong} wrong loop links per survey (z + {offset}); training objective: final-map mean "
                      "squared corner error of the weighted Cauchy correction. sigma_x_scale_start: pixel noise x "
                      "robust scale at the start, the only combination of the two the weighted correction depends on "
                      "(experiments/README.md): misset (sigma / 10, scale x 10) has the defaults' product and gives "
                      "the defaults' rows; loose (scale x 10) is the mis-set that moves the final map. "
                      + extra + machine_note())
    print((out / "tune_noise_host.md").read_text())


if __name__ == "__main__":
    main()
