"""Benchmark of the square-root EKF (issue 2): prints a table of measured times, asserts nothing.

    .venv/bin/python benchmarks/bench_ekf.py [--frames 250 1000] [--repeat 7] [--sequence 1000]

Times are medians after compilation, on whatever the machine is doing: on the shared 2-core machine they
are noisy (+-30 % or more under load). Targets (issue 2): one update under 20 ms at 1000 frames; at most
~12 compilations over a 1000-frame run.
"""

from __future__ import annotations

import argparse
import time

import gapmap  # noqa: F401  (float64 + XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np

from gapmap import estimator as E
from gapmap._config import default_config
from gapmap.estimator import _ekf


def _random_state(n: int, capacity: int, rng) -> E.FilterState:
    """A state with n frames and a dense factor (timings do not depend on the values, only on the shapes)."""
    mean = np.zeros((capacity, 4))
    mean[:n] = np.c_[1 + 0.05 * rng.standard_normal(n), rng.uniform(-3, 3, n), rng.uniform(-2e3, 2e3, (n, 2))]
    mean[0] = [1, 0, 0, 0]
    scale = np.tile([0.01, 0.02, 5.0, 5.0], capacity)
    S = rng.standard_normal((4 * capacity, 4 * capacity)) * scale[:, None] / np.sqrt(4 * n)
    S[:4] = 0.0
    S[4 * n:] = 0.0
    S[:, 4 * n:] = 0.0
    return E.FilterState(jnp.asarray(mean), jnp.asarray(S), jnp.asarray(n, jnp.int32))


def _median_ms(fn, repeat: int) -> tuple[float, float]:
    """(median, min) in ms; under load the min is the better estimate of the uncontended time."""
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts)), 1e3 * float(np.min(ts))


def _obs(rng, n, K):
    i = np.r_[n - 2, rng.integers(0, n - 2, K - 1)][:K]
    j = np.full(K, n - 1)
    z = np.tile([1.0, 0.01, 20.0, -10.0], (K, 1))
    R = np.tile(np.diag([1e-4, 1e-4, 4.0, 4.0]), (K, 1, 1))
    return jnp.asarray(i), jnp.asarray(j), jnp.asarray(z), jnp.asarray(R), jnp.ones(K, bool)


def bench_sizes(frames, repeat, rng, cfg):
    rows = []
    gm, gs = jnp.asarray(cfg["filter"]["generic_mean"]), jnp.asarray(cfg["filter"]["generic_std"])
    R = jnp.diag(jnp.asarray(cfg["search"]["omi_R_std"]) ** 2)
    for n in frames:
        capacity = 1 << int(np.ceil(np.log2(n + 1)))
        holder = [_random_state(n, capacity, rng)]
        for K in (1, 6):
            for iterations in (1, 2):
                args = _obs(rng, n, K)

                def step(args=args, iterations=iterations):
                    holder[0] = E.update(holder[0], *args, iterations=iterations)  # donated: in place
                    return holder[0].sqrt_cov

                step()
                rows.append((f"update, K={K}, {iterations} iteration(s)", n, capacity, _median_ms(step, repeat)))

        def aug():
            st = E.FilterState(holder[0].mean, holder[0].sqrt_cov, jnp.asarray(n - 1, jnp.int32))
            holder[0] = _ekf._augment(st, gm, gs)
            return holder[0].sqrt_cov

        aug()
        rows.append(("augment", n, capacity, _median_ms(aug, repeat)))
        st = holder[0]
        others = jnp.asarray(rng.integers(0, n - 1, 1000))
        E.mutual_information(st, n - 1, others, R).block_until_ready()
        rows.append(("mutual information, 1000 candidates", n, capacity,
                     _median_ms(lambda: E.mutual_information(st, n - 1, others, R), repeat)))
        E.centre_mahalanobis(st, n - 1, 256.0, 192.0).block_until_ready()
        rows.append(("centre Mahalanobis, all frames", n, capacity,
                     _median_ms(lambda: E.centre_mahalanobis(st, n - 1, 256.0, 192.0), repeat)))
        E.marginal_covs(st).block_until_ready()
        rows.append(("marginal covariances, all frames", n, capacity, _median_ms(lambda: E.marginal_covs(st), repeat)))
    return rows


def bench_sequence(n_frames, rng, cfg):
    """A simulated run: augment + one consecutive update per frame (a virtual one now and then), and a stacked
    loop update of ``max_observations_per_frame`` rows (masked) every 10th frame. Counts compilations.
    Truth: a straight line, 30 px per frame; observations are exact, so the error is the filter's own."""
    fc = cfg["filter"]
    Kmax, it = int(fc["max_observations_per_frame"]), int(fc["iterations"])
    before = {f: f._cache_size() for f in (_ekf._update, _ekf._augment, _ekf._grow)}
    state = E.init_filter(int(fc["initial_capacity"]))
    truth = np.c_[np.ones(n_frames), np.zeros(n_frames), np.arange(n_frames) * 30.0, np.zeros(n_frames)]
    R1 = jnp.asarray(np.diag([1e-4, 1e-4, 4.0, 4.0])[None])
    t_update = []
    t0 = time.perf_counter()
    for n in range(2, n_frames + 1):
        state = E.augment(state, fc["generic_mean"], fc["generic_std"])
        ta = time.perf_counter()
        if n % 37 == 0:
            state = E.virtual_update(state, n - 2, n - 1, fc["virtual_std"], it)
        else:
            z = truth[n - 1] - truth[n - 2] + [0, 0, 0, 0]
            z[0] = 1.0
            state = E.update(state, jnp.asarray([n - 2]), jnp.asarray([n - 1]), jnp.asarray(z[None]), R1,
                             jnp.asarray([True]), it)
        if n % 10 == 0 and n > Kmax + 2:
            i = rng.choice(n - 2, Kmax, replace=False)
            z = np.stack([[1.0, 0.0, (n - 1 - a) * 30.0, 0.0] for a in i])
            mask = np.arange(Kmax) < 1 + (n // 10) % Kmax
            state = E.update(state, jnp.asarray(i), jnp.full(Kmax, n - 1), jnp.asarray(z),
                             jnp.tile(R1, (Kmax, 1, 1)), jnp.asarray(mask), it)
        state.sqrt_cov.block_until_ready()
        t_update.append(time.perf_counter() - ta)
    total = time.perf_counter() - t0
    counts = {name: f._cache_size() - before[f] for name, f in
              (("update", _ekf._update), ("augment", _ekf._augment), ("grow", _ekf._grow))}
    err = float(np.abs(np.asarray(state.mean[:n_frames, 2]) - truth[:, 2]).max())
    return counts, total, np.asarray(t_update), state.capacity, err


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[250, 1000])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--sequence", type=int, default=1000, help="frames of the simulated run (0: skip)")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    cfg = default_config()
    print(f"jax {jax.__version__}, devices {jax.devices()}, float64")
    if args.sequence:  # first, so that its compilation counts start from nothing
        counts, total, t_up, cap, err = bench_sequence(args.sequence, rng, cfg)
        print(f"simulated run of {args.sequence} frames (augment + update each frame, a virtual link every 37th, "
              f"stacked K={cfg['filter']['max_observations_per_frame']} masked loop update every 10th, "
              f"{cfg['filter']['iterations']} iteration(s)): {total:.1f} s in all, final capacity {cap}")
        print(f"max |tx error| {err:.3g} px (no trajectory correction here: the EKF's own linearisation error "
              "after virtual links; the mapper corrects it)")
        print("compilations: " + ", ".join(f"{k} {v}" for k, v in counts.items())
              + f" (total {sum(counts.values())})")
        last = t_up[-100:]
        print(f"update step time over the last 100 frames: median {1e3 * np.median(last):.1f} ms, "
              f"max {1e3 * last.max():.1f} ms (includes the stacked loop updates)\n")
    print(f"{'operation':42s} {'frames':>6s} {'capacity':>8s} {'median ms':>10s} {'min ms':>8s}")
    for name, n, cap, (med, mn) in bench_sizes(args.frames, args.repeat, rng, cfg):
        print(f"{name:42s} {n:6d} {cap:8d} {med:10.2f} {mn:8.2f}")


if __name__ == "__main__":
    main()
