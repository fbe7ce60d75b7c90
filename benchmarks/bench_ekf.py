"""Benchmark of the square-root EKF (issue 2): prints a table of measured times, asserts nothing.

    .venv/bin/python benchmarks/bench_ekf.py [--frames 250 1000] [--repeat 7] [--sequence 1000]
                                             [--initial 128] [--growth 2] [--no-before]

"before" is the previous form of the same kernels, kept here for the comparison: the update with a pass over S
for ``S A`` per iteration plus a blocked rank update (three passes at 2 iterations), and the search from two
passes (marginals, then ``S S_ref^T``) per query. "after" is the estimator's: one fused pass per update whatever
the iterations, one pass for the search statistics shared by the MI ranking and the Mahalanobis gate; and the
mapper's search, which gathers the candidates' rows of S only (`pair_blocks`, no pass over the factor).

Times are min / median of repeats after compilation, on whatever the machine is doing: on the shared 2-core
machine they are noisy (+-30 % or more under load; the min is the better estimate of the uncontended time).
Targets (issue 2): one update under 20 ms at 1000 frames; at most ~12 compilations over a 1000-frame run.
"""

from __future__ import annotations

import argparse
import os
import time
from functools import partial

import gapmap  # noqa: F401  (float64 + XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from gapmap._compile_log import compilations
from gapmap import estimator as E
from gapmap import geometry
from gapmap._config import default_config
from gapmap.estimator import _ekf
from gapmap.geometry import host



# --------------------------------------------------------------------------------- "before": the old kernels
def _legacy_rank_update(S, U, V):
    bs = _ekf._row_block(S.shape[0], 128)

    def body(b, S):
        rows = lax.dynamic_slice_in_dim(S, b * bs, bs, 0)
        u = lax.dynamic_slice_in_dim(U, b * bs, bs, 0)
        return lax.dynamic_update_slice_in_dim(S, rows - u @ V, b * bs, 0)

    return lax.fori_loop(0, S.shape[0] // bs, body, S)


@partial(jax.jit, donate_argnums=0, static_argnums=6)
def _legacy_update(state, i, j, z, R, mask, iterations):
    """The previous update: ``S @ A`` (a read of S) per iteration, then the blocked rank-4K correction."""
    S, x0 = state.sqrt_cov, state.mean
    K, C4 = z.shape[0], S.shape[0]
    m = mask[:, None, None]
    R = jnp.where(m, R, jnp.eye(4))
    Lr = (jnp.eye(K)[:, None, :, None] * jnp.linalg.cholesky(R)[:, :, None, :]).reshape(4 * K, 4 * K)
    x = x0
    Sr = S.reshape(C4 // 4, 4, C4)
    for _ in range(iterations):
        xi, xj = x[i], x[j]
        Ji, Jj = geometry.relative_jacobians(xi, xj)
        Ji, Jj = jnp.where(m, Ji, 0.0), jnp.where(m, Jj, 0.0)
        dx = geometry.difference(x0, x)
        y = (geometry.difference(z, geometry.relative(xi, xj))
             - jnp.einsum("kab,kb->ka", Ji, dx[i]) - jnp.einsum("kab,kb->ka", Jj, dx[j]))
        y = jnp.where(mask[:, None], y, 0.0).reshape(-1)
        At = (jnp.einsum("kab,kbn->kan", Ji, Sr[i]) + jnp.einsum("kab,kbn->kan", Jj, Sr[j])).reshape(-1, C4)
        L = jnp.linalg.cholesky(At @ At.T + Lr @ Lr.T)
        SA = S @ At.T
        x = x0 + (SA @ jax.scipy.linalg.cho_solve((L, True), y)).reshape(x0.shape)
        x = x.at[:, 1].set(geometry.wrap_angle(x[:, 1]))
    FAt = jax.scipy.linalg.solve_triangular(L, jax.scipy.linalg.solve_triangular(L + Lr, At, lower=True),
                                            lower=True, trans="T")
    return E.FilterState(x, _legacy_rank_update(S, SA, FAt), state.count)


# --------------------------------------------------------------------------------- helpers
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
    return E.FilterState(jax.device_put(mean), jax.device_put(S), jax.device_put(np.int32(n)))


def _times_ms(fn, repeat: int) -> tuple[float, float]:
    """(min, median) in ms after one warm-up call."""
    jax.block_until_ready(fn())
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.min(ts)), 1e3 * float(np.median(ts))


def _obs(rng, n, K):
    i = np.r_[n - 2, rng.integers(0, n - 2, K - 1)][:K].astype(np.int32)
    j = np.full(K, n - 1, np.int32)
    z = np.tile([1.0, 0.01, 20.0, -10.0], (K, 1))
    R = np.tile(np.diag([1e-4, 1e-4, 4.0, 4.0]), (K, 1, 1))
    return i, j, z, R, np.ones(K, bool)


def bench_sizes(frames, repeat, rng, cfg, before: bool):
    """Rows ``(operation, frames, capacity, (min, median) before or None, (min, median) after)``."""
    rows = []
    R = np.diag(np.asarray(cfg["search"]["omi_R_std"], np.float64) ** 2)
    for n in frames:
        capacity = 1 << int(np.ceil(np.log2(n + 1)))
        holder = [_random_state(n, capacity, rng)]
        K_loop = max(int(cfg["filter"]["max_observations_per_frame"]), int(cfg["search"]["subset_size"]) + 1)
        for K in (1, K_loop):  # the mapper's two update sizes
            for iterations in (1, 2):
                args = _obs(rng, n, K)

                def new(args=args, iterations=iterations):
                    holder[0] = E.update(holder[0], *args, iterations=iterations)  # donated: in place
                    return holder[0].sqrt_cov

                def old(args=args, iterations=iterations):
                    holder[0] = _legacy_update(holder[0], *(jax.device_put(a) for a in args), iterations)
                    return holder[0].sqrt_cov

                t_old = _times_ms(old, repeat) if before else None
                rows.append((f"update, K={K}, {iterations} iteration(s)", n, capacity, t_old, _times_ms(new, repeat)))
        st = holder[0]
        k = n - 1
        others = rng.integers(0, n - 1, 16).astype(np.int32)  # the mapper ranks <= search.max_candidates

        M = int(cfg["search"]["similarity_max_candidates"])
        scores = jax.jit(lambda st, k, o: (E.mutual_information_from_blocks(E.pair_blocks(st, k, o), R),
                                           E.centre_mahalanobis_from_blocks(E.pair_blocks(st, k, o), 256.0, 192.0)))
        rows.append((f"search as the mapper does it: pair_blocks of {M} cand. + MI + gate", n, capacity, None,
                     _times_ms(lambda: scores(st, k, others[:M]), repeat)))
    return rows


def bench_sequence(n_frames, rng, cfg, initial: int, growth: int):
    """A simulated online run, the mapper's calls: per frame the search (`pair_blocks` of the candidates, MI
    ranking + gate, around frame k-1) and one update that appends frame k at its recentred mean: 1 row (the
    consecutive link; a virtual link every 37th frame) or ``K = max(max_observations_per_frame, subset_size + 1)``
    masked rows (plus a loop link every 10th frame). Counts every compilation (jit programs and eager ops).
    Truth: a straight line, 30 px per frame, exact observations."""
    fc = cfg["filter"]
    K = max(int(fc["max_observations_per_frame"]), int(cfg["search"]["subset_size"]) + 1)
    it = int(fc["iterations"])
    M = int(cfg["search"]["similarity_max_candidates"])
    scores = jax.jit(lambda st, k, o: (E.mutual_information_from_blocks(E.pair_blocks(st, k, o), R_omi),
                                       E.centre_mahalanobis_from_blocks(E.pair_blocks(st, k, o), 256.0, 192.0)))
    R_omi = np.diag(np.asarray(cfg["search"]["omi_R_std"], np.float64) ** 2)
    gm, gs, vs = (np.asarray(fc[k], np.float64) for k in ("generic_mean", "generic_std", "virtual_std"))
    c0 = compilations()
    per_capacity: dict[int, int] = {}
    state = E.init_filter(initial)
    truth = np.c_[np.ones(n_frames), np.zeros(n_frames), np.arange(n_frames) * 30.0, np.zeros(n_frames)]
    R1 = np.diag([1e-4, 1e-4, 4.0, 4.0])
    t_frame = []
    t0 = time.perf_counter()
    for n in range(2, n_frames + 1):
        c1 = compilations()
        ta = time.perf_counter()
        k = n - 1
        others = (np.arange(M) % max(k - 1, 1)).astype(np.int32)
        jax.device_get(scores(state, k - 1, others))
        if n % 37 == 0:
            state = E.update(state, [k - 1], [k], [[1.0, 0.0, 0.0, 0.0]], np.diag(vs**2)[None], [True], it,
                             append=(gm, gs), growth=growth)
        else:
            # the mapper's recentring: the new frame enters at x_{k-1} (+) z
            prior = host.compose(np.asarray(state.mean)[k - 1], np.array([1.0, 0.0, 30.0, 0.0]))
            rows = K if n % 10 == 0 and n > 4 else 1
            i, j = np.zeros(rows, np.int32), np.full(rows, k, np.int32)
            z = np.tile([1.0, 0.0, 0.0, 0.0], (rows, 1))
            R = np.tile(np.eye(4), (rows, 1, 1))
            mask = np.zeros(rows, bool)
            i[0], z[0], R[0], mask[0] = k - 1, [1.0, 0.0, 30.0, 0.0], R1, True
            if rows > 1:
                i[1], z[1], R[1], mask[1] = k - 3, [1.0, 0.0, 90.0, 0.0], R1, True
            state = E.update(state, i, j, z, R, mask, it, append=(prior, gs), growth=growth)
        state.sqrt_cov.block_until_ready()
        t_frame.append(time.perf_counter() - ta)
        per_capacity[state.capacity] = per_capacity.get(state.capacity, 0) + compilations() - c1
    total = time.perf_counter() - t0
    err = float(np.abs(np.asarray(state.mean[:n_frames, 2]) - truth[:, 2]).max())
    return compilations() - c0, per_capacity, total, np.asarray(t_frame), state.capacity, err


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[250, 1000])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--sequence", type=int, default=1000, help="frames of the simulated run (0: skip)")
    ap.add_argument("--initial", type=int, default=None, help="initial capacity (default: filter.initial_capacity)")
    ap.add_argument("--growth", type=int, default=2, help="capacity growth factor")
    ap.add_argument("--no-before", action="store_true", help="skip the old kernels")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    cfg = default_config()
    initial = int(args.initial or cfg["filter"]["initial_capacity"])
    load = os.getloadavg()
    print(f"jax {jax.__version__}, devices {jax.devices()}, float64, load average {load[0]:.1f} {load[1]:.1f}")
    if args.sequence:  # first, so that its compilation counts start from nothing
        total_c, per_cap, total, t_f, cap, err = bench_sequence(args.sequence, rng, cfg, initial, args.growth)
        print(f"simulated run of {args.sequence} frames, capacity {initial} x{args.growth} -> {cap} "
              f"(per frame: augment, search stats + MI + centre gate, one stacked K="
              f"{cfg['filter']['max_observations_per_frame']} update, virtual links through the same K; "
              f"{cfg['filter']['iterations']} iteration(s)): {total:.1f} s in all")
        print(f"compilations: total {total_c}; by capacity " + ", ".join(f"{c}: {v}" for c, v in per_cap.items()))
        last = t_f[-100:]
        print(f"estimator time per frame over the last 100 frames: median {1e3 * np.median(last):.1f} ms, "
              f"max {1e3 * last.max():.1f} ms; max |tx error| {err:.3g} px\n")
    print(f"{'operation':44s} {'frames':>6s} {'cap':>5s} {'before min/med ms':>18s} {'after min/med ms':>17s}")
    for name, n, cap, old, new in bench_sizes(args.frames, args.repeat, rng, cfg, not args.no_before):
        o = f"{old[0]:8.1f} {old[1]:8.1f}" if old else f"{'-':>8s} {'-':>8s}"
        print(f"{name:44s} {n:6d} {cap:5d} {o:>18s} {new[0]:8.1f} {new[1]:8.1f}", flush=True)


if __name__ == "__main__":
    main()
