"""Exact correspondences from a ground-truth trajectory and a run's truth in its own mosaic frame."""

from __future__ import annotations

import numpy as np

from .._errors import InputError
from ..geometry import host
from ._align import rebase


def truth_correspondences(truth: np.ndarray, pairs: np.ndarray, w: int, h: int, grid: int = 10
                          ) -> tuple[list, list]:
    """For every pair ``(a, b)`` of ``pairs (M, 2)``: the points of a ``grid x grid`` lattice of frame b that the
    true ``aHb`` maps inside frame a, ``(points_a, points_b)``, each a list of M ``(K_m, 2)`` arrays."""
    g = np.stack(np.meshgrid(np.linspace(0, w - 1.0, grid), np.linspace(0, h - 1.0, grid)), -1).reshape(-1, 2)
    Ht = host.to_matrix(truth)
    pi, pj = [], []
    for a, b in pairs:
        H_ab = np.linalg.inv(Ht[a]) @ Ht[b]
        q = g @ H_ab[:2, :2].T + H_ab[:2, 2]
        ok = (q[:, 0] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] >= 0) & (q[:, 1] <= h - 1)
        pi.append(q[ok])
        pj.append(g[ok])
    return pi, pj


def truth_for(names: list[str], truth_path, frames=None) -> np.ndarray:
    """``(N, 4)`` the truth of the frames ``names`` (matched by file name, any acquisition order), re-expressed
    in the run's mosaic frame (its first frame, `rebase`), so a shuffled run compares directly. When the names
    are not the truth's (a video of a simulated survey: ``frame_000012`` for ``frame_00012.png``), ``frames
    (N,)``, the run's ``frame`` column (input frame indices, INTERFACE.md), is matched with the truth's instead.
    A frame missing from the truth is an `InputError`."""
    from ..io import read_trajectory

    tnames, truth_all, textra = read_trajectory(truth_path)
    where = {n: k for k, n in enumerate(tnames)}
    missing = [n for n in names if n not in where]
    if missing and frames is not None:
        by_frame = {int(f): k for k, f in enumerate(textra["frame"])}
        if all(int(f) in by_frame for f in frames):
            return rebase(truth_all[[by_frame[int(f)] for f in frames]])
    if missing:
        raise InputError(f"{len(missing)} frame(s) of the run are not in {truth_path} (first: {missing[0]})")
    return rebase(truth_all[[where[n] for n in names]])
