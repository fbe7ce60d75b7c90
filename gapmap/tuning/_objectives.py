"""Objectives of noise tuning on a replayed run (pure JAX, differentiable).

- `trajectory_loss` (needs ground truth): mean squared distance, in ORIGINAL px^2, between the four corners of
  every frame placed in the mosaic by the estimate and by the truth (the corner form of the paper's mosaic-frame
  error, Eq. 5, smooth in the estimate). ``target="online"`` scores each frame's ONLINE estimate (its mean when
  the next frame arrived: what the online map showed), ``"final"`` the filter's trajectory at the end of the
  replay. With the weighted correction (``correction.cost = "weighted"``) the final map depends on the noise
  model and ``"final"`` has a real gradient; with the paper's unweighted cost it is flat in the noise after a final
  correction, and ``"online"`` is what the noise model changes.
- `nll_loss` (no truth): the innovations' negative log-likelihood per innovation component, summed over the
  informative rows of every update (ReplayResult.nll): works on real footage.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .. import geometry
from .._errors import InputError
from ._replay import NoiseParams, ReplayLog, ReplayResult, replay_fn

OBJECTIVES = ("truth", "nll")
TARGETS = ("online", "final")


def align_truth(truth) -> jax.Array:
    """``(F, 4)`` ground truth re-expressed in frame 0's pixel frame (``H_0 = I``, INTERFACE.md)."""
    truth = jnp.asarray(truth, jnp.float64)
    return geometry.relative(jnp.broadcast_to(truth[0], truth.shape), truth)


def corner_sq_errors(est, truth, width: float, height: float) -> jax.Array:
    """``(F,)`` mean over the 4 corners of ``|H_est c - H_true c|^2`` (px^2); ``est, truth (F, 4)``."""
    c = geometry.corners(width, height)
    d = geometry.transform_points(est, jnp.broadcast_to(c, est.shape[:-1] + c.shape)) - \
        geometry.transform_points(truth, jnp.broadcast_to(c, truth.shape[:-1] + c.shape))
    return jnp.mean(jnp.sum(d**2, -1), -1)


def trajectory_loss(result: ReplayResult, log: ReplayLog, truth, target: str = "online") -> jax.Array:
    """Mean squared corner error (px^2) over frames 1..F-1 of the online or final estimates."""
    est = result.online if target == "online" else result.mean[: log.n_frames]
    err = corner_sq_errors(est, jnp.asarray(truth), log.width, log.height)
    return jnp.mean(err[1:])


def nll_loss(result: ReplayResult) -> jax.Array:
    """Innovation negative log-likelihood per innovation component (nats)."""
    return result.nll / jnp.maximum(result.nll_dims, 1)


def make_objective(log: ReplayLog, objective: str, truth=None, target: str = "online") -> Callable:
    """``f(p: NoiseParams) -> scalar`` for one replayed run. ``truth (F, 4)`` for ``objective="truth"``."""
    if objective not in OBJECTIVES:
        raise InputError(f"objective must be one of {', '.join(OBJECTIVES)}, got {objective!r}")
    if target not in TARGETS:
        raise InputError(f"target must be one of {', '.join(TARGETS)}, got {target!r}")
    if objective == "truth":
        if truth is None:
            raise InputError("the trajectory-error objective needs ground truth (--truth)")
        truth = np.asarray(truth, np.float64)
        if truth.shape != (log.n_frames, 4):
            raise InputError(f"ground truth has {truth.shape[0]} frames, the run has {log.n_frames}")
        t = align_truth(truth)
        return lambda p: trajectory_loss(replay_fn(p, log), log, t, target)
    if int(sum(int(np.asarray(s.in_nll).sum()) for s in log.segments)) == 0:
        raise InputError("the likelihood objective needs at least one loop or repeated observation; the run has none")
    return lambda p: nll_loss(replay_fn(p, log))


def sum_objectives(objectives) -> Callable:
    """The mean of several runs' objectives (surveys of different shapes: one compiled replay each)."""
    objectives = list(objectives)
    return lambda p: sum(f(p) for f in objectives) / len(objectives)


def evaluate_many(objective: Callable, params: NoiseParams) -> jax.Array:
    """``(B,)`` the objective at a batch of parameter sets (``NoiseParams`` with a leading axis), by ``vmap``."""
    return jax.jit(jax.vmap(objective))(params)
