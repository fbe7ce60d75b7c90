"""Diagnose the proposed method against AGA on one Table 1 survey, offline (no mapper rerun).

    .venv/bin/python experiments/diagnose_large.py [--run experiments/results/_work/table1/large_s0] [--proposed NAME]

Loads the proposed run's events.npz (its real pairs, their z and inlier correspondences, the final correction's
cost / steps) and the AGA run's correspondences, and prints: per-pair STE on AGA correspondences (worst
pairs), the pairs AGA has that the proposed lacks, and the final LM over the SAME pairs from the filter's start
and from a spanning-tree chain (`chain_trajectory`).

Finding (Table 1 `large`, the run made with the code of commit 4f8b988, kept as ``proposed_stale_4f8b988``): the
final LM is not stuck (same cost from the chain), no accepted pair is an outlier; the +85 % STE came from 274
AGA pairs the mapper never attempted (frames ~30-82 against ~200-209, per-pair STE ~45-55 px): between the jump
at 112/113 and the correction at 227 the filter of that version had drifted by thousands of px (it updated
new frames from their generic values), so the spatial gate rejected those visually similar loop candidates.
With the current code (recentring before every stacked update) the run matches them: STE 0.761 vs AGA 0.761.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from _common import WORK, load_config, load_correspondences  # noqa: E402
from gapmap._checkpoint import read_events  # noqa: E402
from gapmap.baselines import chain_trajectory  # noqa: E402
from gapmap.estimator.correction import correct_trajectory  # noqa: E402
from gapmap.evaluation import apply_matrices as _apply, correspondences_for  # noqa: E402
from gapmap.geometry.host import to_matrix as _matrix  # noqa: E402
from gapmap.io import read_trajectory  # noqa: E402


def per_pair_ste(params, pairs, pi, pj):
    """``(M,)`` mean symmetric transfer error of every pair."""
    H = _matrix(np.asarray(params, np.float64))
    out = np.zeros(len(pairs))
    for m, (a, b) in enumerate(pairs):
        Hij = np.linalg.inv(H[a]) @ H[b]
        ei = np.linalg.norm(_apply(Hij[None], pj[m][:, None])[:, 0] - pi[m], axis=-1)
        ej = np.linalg.norm(_apply(np.linalg.inv(Hij)[None], pi[m][:, None])[:, 0] - pj[m], axis=-1)
        out[m] = 0.5 * (ei.mean() + ej.mean())
    return out


def ste(params, pairs, pi, pj):
    e = per_pair_ste(params, pairs, pi, pj)
    k = np.array([len(p) for p in pi])
    return float((e * k).sum() / k.sum())


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--run", type=Path, default=WORK / "table1" / "large_s0")
    p.add_argument("--proposed", default="proposed", help="the proposed run's folder name under --run")
    args = p.parse_args(argv)
    cfg = load_config()
    prop, aga = args.run / args.proposed, args.run / "aga"
    events = read_events(prop / "events.npz")
    names, est, extra = read_trajectory(prop / "trajectory.csv")
    _, agat, _ = read_trajectory(aga / "trajectory.csv")
    corr = load_correspondences(aga)
    w, h = corr["image_size"]
    apairs, pi, pj = correspondences_for(names, corr)
    n = len(names)
    corrs = [e for e in events if e["type"] == "correction"]
    for e in corrs:
        print(f"correction @{e['frame']:4d} final={e['final']} pairs={len(e['pairs'])} cost={e['cost']:.1f} "
              f"cost/pair={e['cost'] / max(len(e['pairs']), 1):.2f} steps={e['steps']} removed={e['removed_virtual']}")
    fin = corrs[-1]
    pairs, z = np.asarray(fin["pairs"]), np.asarray(fin["z"])
    print(f"\nSTE on AGA correspondences: proposed {ste(est, apairs, pi, pj):.3f}  AGA {ste(agat, apairs, pi, pj):.3f}")

    ep, ea = per_pair_ste(est, apairs, pi, pj), per_pair_ste(agat, apairs, pi, pj)
    pset = {(min(a, b), max(a, b)) for a, b in pairs}
    have = np.array([(min(a, b), max(a, b)) in pset for a, b in apairs])
    print(f"AGA pairs {len(apairs)}, in proposed {have.sum()}, missing {(~have).sum()}; proposed pairs not in AGA "
          f"{len(pset - {(min(a, b), max(a, b)) for a, b in apairs})}")
    print(f"per-pair STE proposed: on shared pairs {ep[have].mean():.3f}, on missing pairs {ep[~have].mean():.3f}; "
          f"AGA: {ea[have].mean():.3f} / {ea[~have].mean():.3f}")
    worst = np.argsort(-(ep - ea))[:15]
    print("worst pairs (i, j, proposed, aga, in proposed, |i-j|):")
    for m in worst:
        a, b = apairs[m]
        print(f"  ({a:4d},{b:4d}) {ep[m]:7.2f} {ea[m]:6.2f} {bool(have[m])} {abs(a - b)}")
    bad = ep > 3 * np.median(ea) + 2
    frames = np.unique(apairs[bad])
    print(f"pairs with proposed STE > bound: {bad.sum()}, frames involved: {len(frames)} "
          f"range {frames.min() if len(frames) else '-'}..{frames.max() if len(frames) else '-'}")

    # the same LM from a spanning-tree chain over the SAME pairs
    c = cfg["correction"]
    kw = dict(fixed=fin["fixed"], solver=c["solver"], max_steps=int(c["max_steps"]), rtol=float(c["rtol"]),
              atol=float(c["atol"]), corner_noise_px=float(c["corner_noise_px"]), covariance=False)
    inl = {}
    for e in events:
        if e["type"] == "update":
            for a, b, pts in zip(e["i"], e["j"], e["points_i"]):
                inl[(a, b)] = len(pts)
    wts = np.array([inl.get((int(a), int(b)), 1) for a, b in pairs], np.float64)
    init, _, _ = chain_trajectory(n, pairs, z, wts)
    est_raw = est.copy()
    r0 = correct_trajectory(est_raw, pairs, z, float(w), float(h), **kw)
    print(f"\nLM from the final trajectory: cost {float(r0.cost):.1f} steps {int(r0.steps)} converged {bool(r0.converged)}")
    r1 = correct_trajectory(init, pairs, z, float(w), float(h), **kw)
    print(f"LM from the chain:            init cost {float(r1.initial_cost):.1f} cost {float(r1.cost):.1f} "
          f"steps {int(r1.steps)} converged {bool(r1.converged)}")
    print(f"STE on AGA correspondences: final {ste(np.asarray(r0.params), apairs, pi, pj):.3f}, "
          f"chain+LM {ste(np.asarray(r1.params), apairs, pi, pj):.3f}")
    # residual at the optimum per proposed pair: outliers?
    zz = _matrix(z)
    H = _matrix(np.asarray(est))
    corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
    res = []
    for m, (a, b) in enumerate(pairs):
        Hij = np.linalg.inv(H[a]) @ H[b]
        res.append(np.linalg.norm(_apply(Hij[None], corners[:, None])[:, 0] - _apply(zz[m][None], corners[:, None])[:, 0], axis=-1).mean())
    res = np.array(res)
    o = np.argsort(-res)[:10]
    print("largest corner residuals of proposed pairs at its optimum:", [(int(pairs[m][0]), int(pairs[m][1]), round(float(res[m]), 1)) for m in o])
    print("median corner residual", float(np.median(res)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
