"""Benchmark of the trajectory correction (symmetric transfer error on 4 corners): prints measured numbers.

    .venv/bin/python benchmarks/bench_correction.py [--sizes 250:1100,1000:3300] [--optx-sizes 250:1100]
        [--weighted-sizes 250:1100,1000:3300]

For each size: a synthetic lawnmower survey (256x192 frames, heading reversed on alternate legs) with N frames
and M pairs (all consecutive pairs + random overlapping loop pairs), noisy relative motions z, started from the
chained trajectory with every 10th consecutive link replaced by an identity (virtual) link, those pairs dropped.
Prints compile time (first call) and run time after compilation (median of repeats), steps, initial/final
cost, gradient max-norm, RMS corner error vs truth, and the covariance hand-over to the filter, before
(dense inverse ``cov``, then `set_trajectory(cov)` refactors it: potrf + potri + psd_sqrt's Cholesky) and after
(``sqrt_covariance=True``: potrf + trtri, `set_trajectory(sqrt_cov=...)` takes it as it is). Then the XLA
compilations of an online-like series of corrections (growing N and M, padded capacities 1024 x4). Then the
weighted robust cost (issue 15: each pair whitened by its own covariance, Cauchy loss, scale 3) on the same
problems with two wrong loop links, beside the paper's cost: run time, steps and RMS corner error. Timings
on a shared 2-core machine are noisy (+-30 % or more): minima of repeats are printed with the load average.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import gapmap  # noqa: E402,F401  (float64 + XLA flags before jax)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from gapmap._compile_log import compilations
from gapmap import estimator as E  # noqa: E402

from gapmap.estimator.correction import correct_trajectory  # noqa: E402
from gapmap.geometry import corners, transform_points  # noqa: E402
from gapmap.simulate import lawnmower_problem  # noqa: E402

W, H = 256, 192


def lawnmower(n: int, m: int, seed: int = 0, virtual_every: int = 10):
    """``(truth (N,4), pairs (M,2), z (M,4), init (N,4))`` (`gapmap.simulate.lawnmower_problem`): N = n frames
    on legs of ~sqrt(10 n), every working consecutive pair plus random loop pairs up to m, every 10th
    consecutive link failed (identity in the chained start)."""
    per_leg = max(10, int(round(np.sqrt(n * 10))))
    while n % per_leg:  # legs of equal length that make exactly n frames
        per_leg += 1
    return lawnmower_problem(n // per_leg, per_leg, virtual_every=virtual_every, max_pairs=m, width=W, height=H,
                             seed=seed)


def rms_corner_error(est, truth):
    c = corners(W, H)
    d = np.asarray(transform_points(jnp.asarray(est), c) - transform_points(jnp.asarray(truth), c))
    return float(np.sqrt(np.mean(np.sum(d**2, -1))))


def bench(n, m, solver, repeats):
    truth, pairs, z, init = lawnmower(n, m)
    t0 = time.perf_counter()
    res = correct_trajectory(init, pairs, z, W, H, solver=solver, covariance=False)
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = correct_trajectory(init, pairs, z, W, H, solver=solver, covariance=False)
        times.append(time.perf_counter() - t0)
    run = float(np.min(times))
    print(
        f"{solver:10s} N={n:5d} M={len(pairs):5d}  run min {run:7.3f} s / median {np.median(times):.3f} s of {repeats}  "
        f"compile+first {first:7.3f} s  steps {res.steps:3d}  converged {res.converged}  "
        f"cost {res.initial_cost:.3e} -> {res.cost:.4e}  |grad|max {res.grad_norm:.2e}  "
        f"RMS corner err vs truth: init {rms_corner_error(init, truth):8.2f} px -> {rms_corner_error(res.params, truth):.3f} px",
        flush=True,
    )
    if solver != "sparse":
        return
    state = E.init_filter(1 << int(np.ceil(np.log2(n + 1))))
    for label, kw in (("before: cov + set_trajectory(cov)", dict(sqrt_covariance=False)),
                      ("after:  sqrt_cov + set_trajectory(sqrt_cov=)", dict(sqrt_covariance=True))):
        best = []
        for _ in range(2 if n <= 250 else 1):
            t0 = time.perf_counter()
            r = correct_trajectory(init, pairs, z, W, H, covariance=True, **kw)
            t1 = time.perf_counter()
            st = (E.set_trajectory(state, r.params, sqrt_cov=r.sqrt_cov) if kw["sqrt_covariance"]
                  else E.set_trajectory(state, r.params, r.cov))
            jax.block_until_ready(st.sqrt_cov)
            t2 = time.perf_counter()
            best.append((t2 - t0, t1 - t0 - run, t2 - t1))
        tot, cov_t, set_t = min(best)
        print(f"    {label:46s} total {tot:7.2f} s (correction {tot - cov_t - set_t:.2f} + covariance {cov_t:.2f} "
              f"+ filter hand-over {set_t:.2f})", flush=True)


def compile_series(n_final, m_final, steps=6):
    """XLA compilations over ``steps`` corrections of the first n frames (n growing to ``n_final``) with the
    pairs among them: an online run corrects repeatedly with ever more frames and pairs."""
    truth, pairs, z, init = lawnmower(n_final, m_final, seed=1)
    c0, t0 = compilations(), time.perf_counter()
    per = []
    for n in np.linspace(n_final / steps, n_final, steps).astype(int):
        sel = (pairs < n).all(1)
        c1 = compilations()
        correct_trajectory(init[:n], pairs[sel], z[sel], W, H, covariance=True, sqrt_covariance=True)
        per.append(f"N={n} M={int(sel.sum())}: {compilations() - c1}")
    print(f"compilations, {steps} corrections up to N={n_final} M={len(pairs)}: total {compilations() - c0} "
          f"({'; '.join(per)}) in {time.perf_counter() - t0:.1f} s", flush=True)




def bench_weighted(n, m, repeats):
    """The paper's cost vs the weighted Cauchy cost, per-pair noise varying 400x and two wrong loop links."""
    truth, pairs, z, init = lawnmower(n, m)
    rng = np.random.default_rng(1)
    f = np.exp(rng.uniform(np.log(0.05), np.log(20.0), len(pairs)))
    base = np.array([0.002, 0.002, 0.5, 0.5])
    cov = f[:, None, None] * np.diag(base**2)[None]
    z = z + (np.sqrt(f) - 1.0).clip(0)[:, None] * base * rng.standard_normal(z.shape)
    loops = np.flatnonzero(pairs[:, 1] - pairs[:, 0] > 1)
    for k in loops[[1, len(loops) // 2]]:
        z[k] = z[k] + np.array([0.0, 0.03, 15.0, -12.0])
    for label, kw in (("paper", {}), ("weighted cauchy", dict(cost="weighted", pair_cov=cov, robust_loss="cauchy",
                                                               robust_scale=3.0))):
        correct_trajectory(init, pairs, z, W, H, covariance=False, **kw)  # compile
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            res = correct_trajectory(init, pairs, z, W, H, covariance=False, **kw)
            times.append(time.perf_counter() - t0)
        print(f"{label:16s} N={n:5d} M={len(pairs):5d}  run min {min(times):7.3f} s  steps {res.steps:3d}  "
              f"converged {res.converged}  RMS corner err vs truth {rms_corner_error(res.params, truth):.3f} px",
              flush=True)


def bench_ab(n, m, rounds, virtual_every=10):
    """The hand-written LM (``solver="sparse"``) against optimistix LM with the sparse lineax solver
    (``solver="optimistix"``) on one problem, interleaved A/B/A/B in this process: compile+first call each,
    then ``rounds`` timed calls each, steps, final cost, gradient max-norm, the largest
    parameter difference between the two, RMS corner error vs truth. ``virtual_every`` 0: the chained start
    without failed links (drift only), what a filter's estimate looks like rather than a broken chain."""
    truth, pairs, z, init = lawnmower(n, m, virtual_every=virtual_every)
    failed = f"every {virtual_every}th consecutive link failed" if virtual_every else "no failed link"
    print(f"A/B N={n} start: chained, {failed}", flush=True)
    kinds = ("sparse", "optimistix")
    first, times, res = {}, {k: [] for k in kinds}, {}

    def line(k, label, t):
        r = res[k]
        print(f"A/B {k:10s} N={n:5d} M={len(pairs):5d}  {label} {t:8.3f} s  steps {r.steps:3d}  converged "
              f"{r.converged}  cost {r.initial_cost:.3e} -> {r.cost:.6e}  |grad|max {r.grad_norm:.2e}  "
              f"RMS corner err vs truth {rms_corner_error(r.params, truth):.4f} px  load {os.getloadavg()[0]:.1f}",
              flush=True)

    for k in kinds:  # each line printed as it comes: a 10,000-frame call takes minutes on a loaded machine
        t0 = time.perf_counter()
        res[k] = correct_trajectory(init, pairs, z, W, H, solver=k, covariance=False)
        first[k] = time.perf_counter() - t0
        line(k, "compile+first", first[k])
    for _ in range(rounds):
        for k in kinds:
            t0 = time.perf_counter()
            res[k] = correct_trajectory(init, pairs, z, W, H, solver=k, covariance=False)
            times[k].append(time.perf_counter() - t0)
            line(k, "run", times[k][-1])
    if not rounds:
        times = {k: [first[k]] for k in kinds}
    a, b = res["sparse"], res["optimistix"]
    d = np.abs(a.params - b.params)
    d[:, 1] = np.abs(np.angle(np.exp(1j * (a.params[:, 1] - b.params[:, 1]))))
    print(f"A/B N={n} optimistix / hand-written time (min of runs, or compile+first without rounds): "
          f"{min(times['optimistix']) / min(times['sparse']):.2f}x  "
          f"cost rel diff {abs(a.cost - b.cost) / a.cost:.2e}  max |param diff| s {d[:, 0].max():.2e} "
          f"theta {d[:, 1].max():.2e} tx,ty {d[:, 2:].max():.2e} px  load {os.getloadavg()[0]:.1f}", flush=True)


def _sizes(text):
    return [tuple(int(v) for v in item.split(":")) for item in text.split(",") if item]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="250:1100,1000:3300")
    ap.add_argument("--optx-sizes", default="250:1100")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--compile-sizes", default="250:1100,1000:3300")
    ap.add_argument("--weighted-sizes", default="250:1100,1000:3300")
    ap.add_argument("--ab-sizes", default="", help="hand-written vs optimistix-sparse, interleaved, e.g. "
                    "1000:3300,10000:33000")
    ap.add_argument("--ab-rounds", type=int, default=2)
    ap.add_argument("--ab-virtual-every", type=int, default=10)
    a = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.1f}", flush=True)
    for n, m in _sizes(a.compile_sizes):  # first: a fresh process, so counts start from nothing
        compile_series(n, m)
    for n, m in _sizes(a.sizes):
        bench(n, m, "sparse", a.repeats)
    for n, m in _sizes(a.optx_sizes):
        bench(n, m, "optimistix", 1)
    for n, m in _sizes(a.weighted_sizes):
        bench_weighted(n, m, a.repeats)
    for n, m in _sizes(a.ab_sizes):
        bench_ab(n, m, a.ab_rounds, a.ab_virtual_every)


if __name__ == "__main__":
    main()
