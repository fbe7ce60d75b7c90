"""The estimator back-ends on one synthetic observation sequence (issue 14): speed at 1000 / 5000 / 10,000 frames,
fidelity of `ActiveSetEKF` against `DenseEKF` at 1000. Prints, asserts nothing.

    .venv/bin/python benchmarks/bench_backend.py [--frames 1000 5000 10000] [--seed 5] [--active 384]
                                                 [--false-candidates 2] [--final-correction]

The sequence (no images): the `dive` preset's lawnmower (256x192 frames, ~30 % side overlap, 170-frame tracks,
jumps) from `simulate._trajectory` (one draw), footprint overlaps on an 8x8 grid, and, frame by frame, what the
online mapper would do: the consecutive link (noisy truth, R = diag(0.002, 0.002, 0.5, 0.5)^2 scaled per row) or,
across a jump or for a random 0.5 % of frames, a virtual link (identity, ``virtual_std``); the search of up to 10
candidates (the frames overlapping frame k by >= 10 % plus ``--false-candidates`` random earlier frames, as the
visual similarity gives) around ``ref`` = k-1 (or k after a failed consecutive match); up to 5 side links (true
pairs overlapping >= 25 %, each matched with probability 0.8); a correction (`CorrectionProblem` of every real
pair) whenever a virtual link is open and the real links connect every frame. Each (back-end, N) runs in its own
process (its peak RSS is its own); the fidelity run drives both back-ends in lockstep in one process.

Per call: median / p95 / p99 of update, search, correction (ms) and of their sum per frame; peak RSS; XLA
compilations (`gapmap._compile_log.compilations`). Fidelity (1000 frames, every search; before the first correction and
after it): max |d mi| (also split by candidates in / evicted from the active set), the share of the top-5
mutual-information ranking that agrees, the agreement of the 99 % centre gate (d2 <= 9.21), of the set a mapper
would try (gated, then the top 5 by mutual information), the
largest block differences, the means' centre distance (px) between the back-ends over time, and the centre error
against the truth of each back-end's trajectory, before and after the final symmetric-transfer correction
(`correct_trajectory` over every pair from each back-end's means). Shared 2-core machine: timings are noisy
(+-30 % or more); compare back-ends within one invocation.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import subprocess
import sys
import time

import gapmap  # noqa: F401  (float64 + XLA flags before jax)
import numpy as np

from gapmap._compile_log import compilations
from gapmap.estimator import CorrectionProblem, DenseEKF, Observations
from gapmap.estimator._active import ActiveSetEKF
from gapmap.geometry import host
from gapmap.simulate import PRESETS, pose_matrices
from gapmap.simulate._trajectory import _cut_lawnmower

W, H = 256, 192
GEN_STD = np.array([1.0, 3.14159, 1e4, 1e4])
VIRT_STD = np.array([0.3, 0.5, 300.0, 300.0])
R_BASE = np.diag([0.002, 0.002, 0.5, 0.5]) ** 2
R_OMI = np.diag([0.01, 0.01, 2.0, 2.0]) ** 2
IDENT = np.array([1.0, 0.0, 0.0, 0.0])


def _pairs_near(truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs ``i < j`` of frames that overlap, with the fraction of frame j's 8x8 grid inside frame i
    (`overlap_fraction`; a k-d tree on the centres, vectorised: 10,000 frames take seconds)."""
    from scipy.spatial import cKDTree

    c = np.array([(W - 1) / 2, (H - 1) / 2])
    cen = truth[:, 2:] + truth[:, :1] * np.stack([np.cos(truth[:, 1]) * c[0] - np.sin(truth[:, 1]) * c[1],
                                                  np.sin(truth[:, 1]) * c[0] + np.cos(truth[:, 1]) * c[1]], 1)
    r = np.hypot(W, H) * truth[:, 0].max()
    pr = np.array(sorted(cKDTree(cen).query_pairs(r)), np.int64).reshape(-1, 2)
    frac = host.overlap_fraction(host.relative(truth[pr[:, 0]], truth[pr[:, 1]]), W, H, 8)
    keep = frac > 0
    return pr[keep], frac[keep]


def make_sequence(n: int, seed: int, false_candidates: int) -> dict:
    """The observation sequence (see the module docstring), as plain arrays and lists."""
    rng = np.random.default_rng(seed)
    # one draw of the dive's lawnmower (generate_poses redraws until connected: O(N^2) footprint clipping)
    preset = dataclasses.replace(PRESETS["dive"], jumps=max(1, round(20 * n / 10_000)))  # the dive's rate of gaps
    poses, _ = _cut_lawnmower(rng, preset, n, W, H, 1.5)
    G = pose_matrices(poses, W, H)
    truth = host.from_matrix(np.linalg.inv(G[0])[None] @ G)
    pairs, frac = _pairs_near(truth)
    over = {(int(a), int(b)): float(f) for (a, b), f in zip(pairs, frac)}
    by_j: dict = {}
    for (a, b), f in over.items():
        by_j.setdefault(b, []).append((f, a))

    def noisy(i, j):
        R = R_BASE * rng.uniform(0.5, 2.0)
        return host.relative(truth[i], truth[j]) + rng.multivariate_normal(np.zeros(4), R), R

    frames = []
    for k in range(1, n):
        cons_ok = over.get((k - 1, k), 0.0) > 0.3 and rng.random() > 0.005
        cand = sorted(by_j.get(k, []), reverse=True)
        true_c = [a for f, a in cand if a < k - 1 and f >= 0.10]
        false_c = [int(a) for a in rng.choice(k, size=min(k, false_candidates), replace=False)] if k > 2 else []
        others = list(dict.fromkeys(true_c + false_c))[:10]
        loops = [a for f, a in cand if a < k - 1 and f >= 0.25 and rng.random() < 0.8][:5]
        step = {"k": k, "cons": None, "loops": [], "others": others}
        if cons_ok:
            step["cons"] = noisy(k - 1, k)
        step["loops"] = [(a,) + noisy(a, k) for a in loops]
        frames.append(step)
    return {"truth": truth, "frames": frames, "n": n}


class _UF:
    def __init__(self, n):
        self.p = list(range(n))

    def find(self, a):
        while self.p[a] != a:
            self.p[a] = self.p[self.p[a]]
            a = self.p[a]
        return a

    def union(self, a, b):
        self.p[self.find(a)] = self.find(b)


def drive(backends: list, seq: dict, on_search=None) -> dict:
    """Run ``backends`` in lockstep through ``seq`` in the mapper's call order; per-backend timings (s)."""
    n = seq["n"]
    tm = [{"update": [], "search": [], "correct": [], "frame": []} for _ in backends]
    pairs, zs, covs, virtual = [], [], [], []
    uf, linked, n_comp_linked = _UF(n), np.zeros(n, bool), [0]
    flag = 0

    def timed(m, what, fn):
        t = time.perf_counter()
        out = fn()
        dt = time.perf_counter() - t
        tm[m][what].append(dt)
        return out, dt

    for st in seq["frames"]:
        k = st["k"]
        spent = [0.0] * len(backends)
        if st["cons"] is None:  # failed consecutive match: virtual link first (it appends frame k)
            ob = Observations.of([k - 1], [k], [IDENT], [np.diag(VIRT_STD**2)])
            for m, b in enumerate(backends):
                spent[m] += timed(m, "update", lambda b=b: b.update(ob, append=IDENT))[1]
            virtual.append([k - 1, k])
            flag += 1
            ref = k
        else:
            ref = k - 1
        if st["others"]:
            res = []
            for m, b in enumerate(backends):
                r, dt = timed(m, "search", lambda b=b: b.search(ref, st["others"], R_OMI, W, H))
                spent[m] += dt
                res.append(r)
            if on_search:
                on_search(k, ref, st["others"], res)
        rows = ([(k - 1, k) + st["cons"]] if st["cons"] is not None else []) + st["loops"]
        if rows:
            ob = Observations.of([r[0] for r in rows], [r[1] if len(r) == 4 else k for r in rows],
                                 [r[-2] for r in rows], [r[-1] for r in rows])
            for m, b in enumerate(backends):
                app = None if st["cons"] is None else host.compose(b.means()[k - 1], st["cons"][0])
                spent[m] += timed(m, "update", lambda b=b, app=app: b.update(ob, append=app))[1]
            for r in rows:
                a = r[0]
                pairs.append((a, k)), zs.append(r[-2]), covs.append(r[-1])
                uf.union(a, k)
                linked[a] = linked[k] = True
        if flag and rows:
            roots = {uf.find(f) for f in np.flatnonzero(linked[: k + 1])}
            if len(roots) == 1 and linked[0]:
                # frames no real link reaches are held (their own component), as the mapper does
                fixed = [0] + [int(f) for f in np.flatnonzero(~linked[: k + 1]) if f > 0]
                prob = CorrectionProblem(k + 1, np.array(pairs), np.array(zs), np.array(covs), fixed, virtual,
                                         float(W), float(H), {})
                for m, b in enumerate(backends):
                    spent[m] += timed(m, "correct", lambda b=b: b.correct(prob))[1]
                virtual, flag = [], 0
        for m in range(len(backends)):
            tm[m]["frame"].append(spent[m])
    firsts = {}
    for f in range(n):
        firsts.setdefault(uf.find(f), f)
    return {"timings": tm, "pairs": np.array(pairs), "z": np.array(zs), "cov": np.array(covs),
            "fixed": sorted(firsts.values())}


def _pct(v) -> str:
    v = np.asarray(v) * 1e3
    if not len(v):
        return "-"
    return f"{np.median(v):.2f} / {np.percentile(v, 95):.2f} / {np.percentile(v, 99):.2f} ms (n={len(v)})"


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _centre_err(est, truth) -> float:
    from gapmap.evaluation import centre_error

    return float(centre_error(est, truth, W, H)["mean"])


def make_backend(name: str, active: int):
    if name == "dense_ekf":
        return DenseEKF(256, GEN_STD)
    return ActiveSetEKF(256, GEN_STD, active_frames=active)


def run_one(args) -> dict:
    t = time.perf_counter()
    seq = make_sequence(args.frames[0], args.seed, args.false_candidates)
    gen_s = time.perf_counter() - t
    c0 = compilations()
    b = make_backend(args.backend, args.active)
    t = time.perf_counter()
    out = drive([b], seq)
    wall = time.perf_counter() - t
    tm = out["timings"][0]
    res = {"backend": args.backend, "frames": args.frames[0], "pairs": len(out["pairs"]), "wall_s": wall,
           "gen_s": gen_s, "update": _pct(tm["update"]), "search": _pct(tm["search"]),
           "correct": _pct(tm["correct"]), "per_frame": _pct(tm["frame"]), "rss_mib": _rss_mib(),
           "compilations": compilations() - c0, "centre_err_px": _centre_err(b.means(), seq["truth"])}
    if isinstance(b, ActiveSetEKF):
        res.update(evictions=b.evictions, readmissions=b.readmissions)
    if args.final_correction:
        from gapmap.estimator import correct_trajectory

        t = time.perf_counter()
        fin = correct_trajectory(b.means(), out["pairs"], out["z"], float(W), float(H), fixed=out["fixed"],
                                 covariance=False)
        res["final_correction_s"] = time.perf_counter() - t
        res["final_steps"] = int(fin.steps)
        res["final_centre_err_px"] = _centre_err(fin.params, seq["truth"])
        res["rss_mib_after_final"] = _rss_mib()
    return res


def run_fidelity(args) -> dict:
    seq = make_sequence(args.frames[0], args.seed, args.false_candidates)
    c0 = compilations()
    dense, act = DenseEKF(256, GEN_STD), ActiveSetEKF(256, GEN_STD, active_frames=args.active)
    st = {"dmi": [], "top5": [], "gate": [], "dPii": [], "dPik": [], "dPkk": [], "dxi": [], "corrected": [],
          "tried": [], "dmi_active": [], "dmi_evicted": []}

    def tried(r):  # the mapper's choice, approximately: the 99 % centre gate, then the top 5 by mutual information
        ok = np.flatnonzero(r.d2 <= 9.21)
        return set(ok[np.argsort(-r.mi[ok], kind="stable")[:5]].tolist())

    def on_search(k, ref, others, res):
        d, a = res
        st["corrected"].append(act.corrections > 0)
        td, ta = tried(d), tried(a)
        st["tried"].append(len(td & ta) / len(td) if td else float(not ta))
        ev = act._slot[np.asarray(others)] < 0
        dm = np.abs(d.mi - a.mi)
        st["dmi_active"].append(float(np.max(dm[~ev], initial=0.0)))
        st["dmi_evicted"].append(float(np.max(dm[ev], initial=0.0)))
        st["dmi"].append(float(np.max(np.abs(d.mi - a.mi))))
        top = min(5, len(others))
        st["top5"].append(len(set(np.argsort(-d.mi, kind="stable")[:top]) & set(np.argsort(-a.mi, kind="stable")[:top]))
                          / top)
        st["gate"].extend(list((d.d2 <= 9.21) == (a.d2 <= 9.21)))
        rel = lambda u, v: float(np.max(np.abs(u - v)) / (np.max(np.abs(u)) + 1e-300))  # noqa: E731
        st["dPii"].append(rel(d.Pii, a.Pii))
        st["dPik"].append(rel(d.Pik, a.Pik) if np.any(d.Pik) else 0.0)
        st["dPkk"].append(rel(d.Pkk, a.Pkk))
        c = np.array([(W - 1) / 2, (H - 1) / 2])
        st["dxi"].append(float(np.max(np.hypot(*(_cen(d.xi, c) - _cen(a.xi, c)).T))))

    out = drive([dense, act], seq, on_search)
    from gapmap.estimator import correct_trajectory

    res = {"frames": args.frames[0], "active_frames": args.active, "compilations": compilations() - c0,
           "evictions": act.evictions, "readmissions": act.readmissions}
    for name, tm in zip(("dense_ekf", "active_set"), out["timings"]):
        res[name] = {w: _pct(tm[w]) for w in ("update", "search", "correct", "frame")}
    c = np.array([(W - 1) / 2, (H - 1) / 2])
    after = np.array(st["corrected"])
    gate_after = np.repeat(after, [len(o) for o in (f["others"] for f in seq["frames"]) if o])
    for label, sel, gsel in (("before_1st_correction", ~after, ~gate_after), ("after", after, gate_after)):
        if not np.any(sel):
            continue
        r = res[label] = {"searches": int(sel.sum())}
        r["max_abs_dmi"] = float(np.max(np.array(st["dmi"])[sel]))
        r["p99_abs_dmi"] = float(np.percentile(np.array(st["dmi"])[sel], 99))
        r["top5_agreement"] = float(np.mean(np.array(st["top5"])[sel]))
        r["tried_set_agreement"] = float(np.mean(np.array(st["tried"])[sel]))
        r["median/max_abs_dmi(active candidates)"] = [float(np.median(np.array(st["dmi_active"])[sel])),
                                                      float(np.max(np.array(st["dmi_active"])[sel]))]
        r["median/max_abs_dmi(evicted candidates)"] = [float(np.median(np.array(st["dmi_evicted"])[sel])),
                                                       float(np.max(np.array(st["dmi_evicted"])[sel]))]
        r["gate_agreement"] = float(np.mean(np.array(st["gate"])[gsel]))
        r["max_rel_dPii/dPik/dPkk"] = [float(np.max(np.array(st[q])[sel])) for q in ("dPii", "dPik", "dPkk")]
        r["median_rel_dPii/dPik/dPkk"] = [float(np.median(np.array(st[q])[sel])) for q in ("dPii", "dPik", "dPkk")]
        r["search_means_max_centre_diff_px"] = float(np.max(np.array(st["dxi"])[sel]))
    md, ma = dense.means(), act.means()
    res["online_centre_diff_px(max, mean)"] = [float(np.max(np.hypot(*(_cen(md, c) - _cen(ma, c)).T))),
                                                float(np.mean(np.hypot(*(_cen(md, c) - _cen(ma, c)).T)))]
    res["online_centre_err_px(dense, active)"] = [_centre_err(md, seq["truth"]), _centre_err(ma, seq["truth"])]
    fin = [correct_trajectory(x, out["pairs"], out["z"], float(W), float(H), fixed=out["fixed"],
                              covariance=False).params for x in (md, ma)]
    res["final_centre_err_px(dense, active)"] = [_centre_err(f, seq["truth"]) for f in fin]
    res["final_centre_diff_px(max)"] = float(np.max(np.hypot(*(_cen(fin[0], c) - _cen(fin[1], c)).T)))
    res["rss_mib(both)"] = _rss_mib()
    return res


def _cen(x, c):
    return np.array([host.transform_points(p, c[None])[0] for p in np.asarray(x)])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[1000, 5000, 10000])
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--active", type=int, default=384)
    ap.add_argument("--false-candidates", type=int, default=2)
    ap.add_argument("--final-correction", action="store_true", help="time correct_trajectory over every pair")
    ap.add_argument("--one", choices=["dense_ekf", "active_set", "fidelity"], help=argparse.SUPPRESS)
    ap.add_argument("--backend", default="active_set", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        args.backend = args.one
        print(json.dumps(run_fidelity(args) if args.one == "fidelity" else run_one(args)))
        return
    print(f"load average {os.getloadavg()[0]:.1f} (shared 2-core machine: timings are noisy)", flush=True)
    jobs = []
    for n in args.frames:
        if n <= 1000:
            jobs += [("fidelity", n), ("dense_ekf", n)]
        jobs.append(("active_set", n))
    for what, n in jobs:
        cmd = [sys.executable, __file__, "--one", what, "--frames", str(n), "--seed", str(args.seed), "--active",
               str(args.active), "--false-candidates", str(args.false_candidates)]
        if args.final_correction and what != "fidelity":
            cmd.append("--final-correction")
        r = subprocess.run(cmd, capture_output=True, text=True)
        line = r.stdout.strip().splitlines()[-1] if r.stdout.strip() else r.stderr[-2000:]
        print(f"== {what} N={n}", flush=True)
        try:
            for key, v in json.loads(line).items():
                print(f"  {key}: {v}")
        except json.JSONDecodeError:
            print(line)
        sys.stdout.flush()


if __name__ == "__main__":
    main()
