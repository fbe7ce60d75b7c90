"""``correspondences.npz``: the inlier correspondences of every pair an AGA run matched, what a trajectory
without ground truth is scored on (`evaluate_against_aga`). Written by `gapmap baseline aga|offline`."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .._errors import InputError

CORRESPONDENCES = "correspondences.npz"


def save_correspondences(path: str | Path, names: list[str], ps, image_size: tuple[int, int]) -> None:
    """Write the matched pairs' inlier correspondences of ``ps`` (a `gapmap.baselines.PairSet`): ``names (N,)``,
    ``pairs (M, 2)``, ``offsets (M+1,)``, ``points_i`` / ``points_j`` ``(sum K, 2)`` (rows
    ``offsets[m]:offsets[m+1]`` belong to pair m), ``params (M, 4)``, ``image_size (2,)``."""
    ok = np.flatnonzero(ps.success)
    counts = np.array([len(ps.points_i[m]) for m in ok], np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    cat = lambda xs: np.concatenate([xs[m] for m in ok]) if len(ok) else np.zeros((0, 2))  # noqa: E731
    tmp = Path(str(path) + ".tmp.npz")
    np.savez_compressed(tmp, names=np.asarray(names, dtype=str), pairs=ps.pairs[ok], offsets=offsets,
                        points_i=cat(ps.points_i), points_j=cat(ps.points_j), params=ps.params[ok],
                        image_size=np.asarray(image_size, np.int64))
    os.replace(tmp, path)


def load_correspondences(path: str | Path) -> dict:
    """Read `save_correspondences` output (a file, or the run folder holding it): ``names`` list, ``pairs
    (M, 2)``, ``points_i`` / ``points_j`` lists of ``(K_m, 2)``, ``params (M, 4)``, ``image_size (w, h)``.
    A missing or broken file is an `InputError`."""
    p = Path(path)
    if p.is_dir():
        p = p / CORRESPONDENCES
    if not p.is_file():
        raise InputError(f"no AGA correspondences at {p} (run `gapmap baseline aga` first)")
    try:
        with np.load(p) as d:
            off = d["offsets"]
            pi, pj = d["points_i"], d["points_j"]
            return {"names": [str(s) for s in d["names"]], "pairs": d["pairs"].astype(np.int64),
                    "points_i": [pi[off[m]:off[m + 1]] for m in range(len(off) - 1)],
                    "points_j": [pj[off[m]:off[m + 1]] for m in range(len(off) - 1)],
                    "params": d["params"], "image_size": tuple(int(v) for v in d["image_size"])}
    except (OSError, KeyError, ValueError) as e:
        raise InputError(f"cannot read the correspondences in {p}: {e}") from None


def correspondences_for(traj_names: list[str], corr: dict) -> tuple[np.ndarray, list, list]:
    """Re-index the AGA correspondences to a trajectory's frames (by file name): ``(pairs (M', 2), points_i,
    points_j)`` over the pairs whose two frames both appear in ``traj_names``."""
    where = {n: k for k, n in enumerate(traj_names)}
    names = corr["names"]
    rows, pi, pj = [], [], []
    for m, (a, b) in enumerate(corr["pairs"]):
        ka, kb = where.get(names[a]), where.get(names[b])
        if ka is None or kb is None:
            continue
        rows.append((ka, kb))
        pi.append(corr["points_i"][m])
        pj.append(corr["points_j"][m])
    if not rows:
        raise InputError("no AGA correspondence joins two frames of this trajectory (different surveys?)")
    return np.asarray(rows, np.int64), pi, pj
