"""Putting two trajectories of the same frames in one frame before comparing them (numpy, `geometry.host`).

- `rebase`: a trajectory re-expressed in the pixel frame of one of its frames (``inv(H_first) H_i``), e.g. the
  truth in a run's mosaic frame (its first frame);
- `align_first`: an estimate moved so that its frame 0 lies on the truth's frame 0 (``H_0,truth inv(H_0) H_i``);
- `align_components`: the same, part by part: an unconnected run has no relative placement between its
  connected components, so each is moved onto the reference at its first frame.
"""

from __future__ import annotations

import numpy as np

from .._errors import InputError
from ..geometry import host


def check_trajectories(est, truth) -> tuple[np.ndarray, np.ndarray]:
    """Both as float64 ``(N, 4)`` of the same N >= 1, or an `InputError`."""
    est, truth = np.asarray(est, np.float64), np.asarray(truth, np.float64)
    if est.ndim != 2 or est.shape[1] != 4 or est.shape != truth.shape or len(est) == 0:
        raise InputError(f"metrics: estimate {est.shape} and truth {truth.shape} must both be (N, 4), N >= 1")
    return est, truth


def rebase(params, first: int = 0) -> np.ndarray:
    """``(N, 4)`` the trajectory in the pixel frame of its frame ``first``: ``inv(H_first) H_i``."""
    H = host.to_matrix(params)
    return host.from_matrix(np.linalg.inv(H[first]) @ H)


def align_first(est, truth) -> np.ndarray:
    """``(N, 4)`` estimate re-expressed so that its frame 0 coincides with the truth's frame 0:
    ``H_i' = H_0,truth inv(H_0,est) H_i``."""
    est, truth = check_trajectories(est, truth)
    G = host.to_matrix(truth[0]) @ np.linalg.inv(host.to_matrix(est[0]))
    return host.from_matrix(G @ host.to_matrix(est))


def align_components(est, ref, components) -> np.ndarray:
    """``(N, 4)`` estimate with each connected component (``components (N,)`` ids) moved onto ``ref`` at the
    component's first frame: ``H_i' = H_f,ref inv(H_f,est) H_i`` for the frames i of the component of f."""
    He, Hr = host.to_matrix(est), host.to_matrix(ref)
    components = np.asarray(components)
    for c in np.unique(components):
        idx = np.flatnonzero(components == c)
        He[idx] = Hr[idx[0]] @ np.linalg.inv(He[idx[0]]) @ He[idx]
    return host.from_matrix(He)
