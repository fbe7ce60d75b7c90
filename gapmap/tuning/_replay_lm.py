"""The replay's correction solves in padded shapes: corrections of one padded size share one compiled program.

XLA compiles a jitted program as a whole, so an LM solve traced inside one program of the whole replay is compiled
again at each call site: once per correction, three optimistix loops each under the weighted cost, which was most
of a replay's compilation. Here a correction's problem is padded as the online optimistix correction pads it
(`correct_trajectory`), to geometric capacities ``64 * 4^k``: pairs to ``Mc >= M`` (zero-weight ``(0, 0)``
pairs, identity ``z`` and covariance), frames to ``Nc >= N`` (identity frames, held), free frames to ``Fc >= F``
(dummy variables on a scratch row, `sparse_solution`'s). The host structure of the sparse solvers (free-frame indices,
colourings) is built once, in `build_log`, and carried as arrays (`LMProblem`), so `padded_params` is one
``jax.jit`` program per (capacities, colour counts, settings), whatever the pairs and held frames: called from the
replay's Python loop (not under a jit of the whole replay) it compiles once per size.

The solve is `corrected_params`'s: optimistix LM with the sparse lineax solvers, the weighted cost's continuation
(the paper's cost, the whitened least squares, then the robust loss; only the last stage is differentiated), the
implicit adjoint through the sparse Hessian. Padding changes no real variable's step: a dummy's step is zero, a
zero-weight pair's residuals are zero, and optimistix's convergence test is a max-norm.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ..estimator.correction import free_index, whitening
from ..estimator.correction._lineax_sparse import structure
from ..estimator.correction._optimistix import _sparse_core
from ..geometry import corners

_IDENT = np.array([1.0, 0.0, 0.0, 0.0])
# Capacities 64 * 4^k (the online correction's start at 1024): a replay's LM runs on the padded size at every
# call, and a 24-frame log padded to 1024 frames and pairs took 2.1 s a gradient instead of 0.3 s (measured).
_MIN_CAPACITY = 64


def _capacity(n: int) -> int:
    cap = _MIN_CAPACITY
    while cap < int(n):
        cap *= 4
    return cap


class LMProblem(eqx.Module):
    """A correction's problem in padded shapes (module docstring): ``pairs (Mc, 2)`` int32, ``live (Mc,)`` 1 for
    a real pair, 0 for padding; ``z (Mc, 4)``; ``cov (Mc, 4, 4)`` the recorded covariances without the observation
    scale (`_replay.Correction.cov`; identity for padding); ``free_pad (Fc,)`` the free frames, then the scratch
    row ``Nc``; ``frame_free (Nc,)`` bool; ``a, b (Mc,)``, ``real (Fc,)``, ``colour1, colour2 (Fc,)`` and the
    static colour counts ``ncol1, ncol2``: the solvers' structure (`_lineax_sparse.structure`)."""

    pairs: jax.Array
    live: jax.Array
    z: jax.Array
    cov: jax.Array
    free_pad: jax.Array
    frame_free: jax.Array
    a: jax.Array
    b: jax.Array
    real: jax.Array
    colour1: jax.Array
    colour2: jax.Array
    ncol1: int = eqx.field(static=True)
    ncol2: int = eqx.field(static=True)


def lm_problem(pairs, z, cov, fixed, n: int) -> LMProblem:
    """`LMProblem` (host) of a correction of ``n`` frames over ``pairs (M, 2)`` (frame indices < n), ``z (M, 4)``,
    ``cov (M, 4, 4)``, the frames ``fixed`` held."""
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    m = len(pairs)
    nc, mc = _capacity(n), _capacity(m)
    fixed_mask = np.ones(nc, bool)
    fixed_mask[:n] = False
    fixed_mask[np.asarray(list(fixed), np.int64)] = True
    free = np.flatnonzero(~fixed_mask)
    fc = _capacity(len(free))
    pr = np.zeros((mc, 2), np.int32)
    pr[:m] = pairs
    a, b, real, c1, k1, c2, k2 = structure(pr, free_index(fixed_mask), m, fc, mc)
    free_pad = np.full(fc, nc, np.int32)
    free_pad[: len(free)] = free
    Z = np.tile(_IDENT, (mc, 1))
    Z[:m] = np.asarray(z, np.float64).reshape(-1, 4)
    C = np.tile(np.eye(4), (mc, 1, 1))
    C[:m] = np.asarray(cov, np.float64).reshape(-1, 4, 4)
    live = np.zeros(mc)
    live[:m] = 1.0
    dev = jax.device_put  # not jnp.asarray: no per-shape "stage" program
    return LMProblem(dev(pr), dev(live), dev(Z), dev(C), dev(free_pad), dev(~fixed_mask), dev(a), dev(b), dev(real),
                     dev(c1), dev(c2), k1, k2)


@functools.partial(jax.jit, static_argnames=("max_steps", "rtol", "atol", "weighted", "loss"))
def _solve(P, prob: LMProblem, pair_cov, scale, pts, *, max_steps: int, rtol: float, atol: float, weighted: bool,
           loss: str):
    """``(Nc, 4)`` the optimum from ``P (Nc, 4)`` (held and padded frames keep theirs), as `corrected_params`."""

    def stage(start, white, loss_):
        return _sparse_core(start, prob.pairs, prob.z, prob.live, pts, prob.free_pad, prob.a, prob.b, prob.real,
                            prob.colour1, prob.colour2, prob.ncol1, prob.ncol2, max_steps, rtol, atol, white=white,
                            loss=loss_, scale=scale).params

    if not weighted:
        return stage(P, None, "none")
    white = whitening(prob.z, pair_cov, pts)
    start = P
    for w_, l_ in [(None, "none")] + ([(white, "none")] if loss != "none" else []):
        # continuation (`correct_trajectory`): only the last stage's optimum, and so its adjoint, matters
        start = jnp.where(prob.frame_free[:, None], lax.stop_gradient(stage(start, w_, l_)), start)
    return stage(start, white, loss)


def padded_params(prob: LMProblem, x0, pair_cov, scale, width: float, height: float, *, cost: str, loss: str,
                  max_steps: int, rtol: float, atol: float) -> jax.Array:
    """``(n, 4)`` the corrected frames (angles not wrapped) from ``x0 (n, 4)``: `corrected_params` of the problem
    ``prob`` (`lm_problem`) with ``pair_cov (Mc, 4, 4)`` (the weighted cost's) and ``robust_scale`` ``scale``.
    Differentiable in ``x0`` (its held frames), ``pair_cov`` and ``scale`` (implicit adjoint)."""
    n, nc = x0.shape[0], prob.frame_free.shape[0]
    P = jnp.concatenate([x0, jnp.tile(jnp.asarray(_IDENT, x0.dtype), (nc - n, 1))])
    out = _solve(P, prob, pair_cov, jnp.asarray(scale, jnp.float64), corners(width, height),
                 max_steps=int(max_steps), rtol=float(rtol), atol=float(atol), weighted=cost == "weighted",
                 loss=loss if cost == "weighted" else "none")
    return out[:n]
