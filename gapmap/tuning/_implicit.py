"""The gradient of an objective of the FINAL correction in the noise model, without differentiating a solver.

`corrected_params` differentiates optimistix's LM through ``optx.ImplicitAdjoint``: exact, but compiling the LM
loops (three continuation stages) under reverse mode took over 20 min per survey shape on the shared 2-core
machine (experiments/README.md). The implicit function theorem needs none of that: at the optimum ``x*(theta)`` of
the weighted cost ``F(x, theta)`` (free frames only) ``g(x*, theta) = dF/dx = 0``, so for an objective
``L(x*)``::

    dL/dtheta = -(dg/dtheta)^T v,   H v = dL/dx,   H = d^2F/dx^2 at (x*, theta)

(``-d/dtheta [v . g(x*, theta)]`` with ``v`` held: one vector-Jacobian product). The optimum comes from the host
solver (`estimator.correct_trajectory`, sparse LM: the mapper's own correction). Each pair's cost touches two
frames, so the exact Hessian ``H`` is block sparse with the correction's own pattern: two small jit programs of
plain JAX give the per-pair ``8x8`` exact Hessians (robust ``rho''`` term included) and the final vector-Jacobian
product, and the host scatters the blocks into a CSC matrix (`NormalPattern`) and solves ``H v = dL/dx`` with
SuperLU. Time and memory follow the pairs and the factor's fill, not the square of the frames.
The host LM stops short of ``g = 0`` (its stopping rule), so Newton steps on the same exact Hessian polish its
optimum to rounding first (`FinalCorrection`): the gradient is then the derivative of the map it is taken at.
Only the last stage's optimum (the robust weighted cost) matters: the continuation stages only bring LM there.

``theta`` is a `NoiseParams`; the pair noise is ``(sigma / sigma0)^2 D C D`` (`_replay._real_noise`), the robust
scale ``exp(log_robust_scale)``; the other fields do not enter the final correction (gradient zero).

`final_correction_of(events, init, ...)` builds it from a recorded run's event log (what `gapmap tune --target
final` does under ``correction.cost = "weighted"``), `FinalMapObjective` is the final-map trajectory error of one
such run against its truth (value on the host, gradient by the implicit function theorem), `mean_value_and_grad`
the mean over runs. What it differentiates: the final correction re-solved under the noise model with the held
frames (the first frame of each unconnected piece) where the recorded run left them; the replay's ``target =
"final"`` would also move the held frames through the online filter, but only by differentiating the mid-run
corrections' LM (the slow compile above). For a survey in one piece the two are the same function.
"""

from __future__ import annotations

from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse.linalg as spla

from .. import geometry
from .._errors import InputError
from .._events import Correction as CorrectionEvent, as_event
from ..estimator import correct_trajectory
from ..estimator.correction import NormalPattern, all_residuals, free_index, pair_fn, robust_rho, whitening
from ._objectives import align_truth, corner_sq_errors
from ._replay import NoiseParams, _real_noise


def _weighted_cost(x_free, p: NoiseParams, base, free, pairs, z, cov0, pts, loss: str, pixel_noise0: float):
    """``sum_m rho(|W_m r_m|^2)`` over the pairs, at the trajectory ``base`` with its free frames ``x_free``."""
    params = base.at[free].set(x_free.reshape(-1, 4))
    white = whitening(z, _real_noise(p, cov0, pixel_noise0), pts)
    r = all_residuals(params, pairs, z, jnp.ones(pairs.shape[0]), pts)  # (M, 16)
    s = jnp.sum(jnp.einsum("mab,mb->ma", white, r) ** 2, -1)
    return jnp.sum(robust_rho(s, loss, jnp.exp(p.log_robust_scale)))


class FinalCorrection:
    """The weighted robust final correction of one recorded survey as a function of the noise model.

    ``init (N, 4)``: the start and the held frames' values (``fixed``: held, frame 0 first); ``pairs (M, 2)``,
    ``z (M, 4)``: the correction's links; ``cov0 (M, 4, 4)``: their recorded covariances without the
    observation scale, at the recording's pixel noise ``pixel_noise0``; ``width, height``; ``robust_loss``.
    `params(p)` solves on the host and polishes; `value_and_grad(objective, p)` gives ``objective(x*(p))`` and its
    gradient in ``p`` (a `NoiseParams`) by the implicit function theorem (module docstring).

    The polish: the implicit gradient is exact only where ``dF/dx = 0``, and the host LM stops short of it (IRLS
    ignores ``rho''``, so along a down-weighted link it converges linearly and stops on ``cost_rtol``). Newton
    steps on the exact Hessian (the one the gradient solves with anyway) take its optimum to rounding in a few steps
    (quadratic convergence), so the gradient is the derivative of what `params` returns, and ``params(p)`` is a
    smooth function of ``p`` (no stopping rule inside a finite difference). ``newton_steps = 0``: the LM's point.
    """

    def __init__(self, init, pairs, z, cov0, width: float, height: float, *, fixed: Sequence[int] = (0,),
                 robust_loss: str = "cauchy", pixel_noise0: float = 1.0, max_steps: int = 100, rtol: float = 1e-8,
                 atol: float = 1e-8, newton_steps: int = 6):
        self.init = np.asarray(init, np.float64)
        self.pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
        self.z = np.asarray(z, np.float64).reshape(-1, 4)
        self.cov0 = np.asarray(cov0, np.float64).reshape(-1, 4, 4)
        self.size = (float(width), float(height))
        self.fixed = tuple(int(f) for f in fixed)
        self.loss, self.sigma0 = str(robust_loss), float(pixel_noise0)
        self.lm = dict(max_steps=int(max_steps), rtol=float(rtol), atol=float(atol))
        self.newton_steps = int(newton_steps)
        mask = np.ones(len(self.init), bool)
        mask[list(self.fixed)] = False
        self.free = np.flatnonzero(mask)
        self.newton_taken = 0  # Newton steps of the last `params` (a diagnostic)
        self._grad = {}
        self._programs = None

    def pair_cov(self, p: NoiseParams) -> np.ndarray:
        return np.asarray(_real_noise(p, jnp.asarray(self.cov0), self.sigma0))

    def host_params(self, p: NoiseParams) -> np.ndarray:
        """``(N, 4)`` the host solver's corrected trajectory under ``p`` (the mapper's correction, unpolished)."""
        return correct_trajectory(self.init, self.pairs, self.z, *self.size, fixed=self.fixed, cost="weighted",
                                  pair_cov=self.pair_cov(p), robust_loss=self.loss,
                                  robust_scale=float(np.exp(np.asarray(p.log_robust_scale))), covariance=False,
                                  **self.lm).params

    def params(self, p: NoiseParams) -> np.ndarray:
        """``(N, 4)`` the corrected trajectory under ``p``: the host solve, polished by Newton (class docstring)."""
        return self._optimum(p)[0]

    def value_and_grad(self, objective: Callable[[jax.Array], jax.Array], p: NoiseParams):
        """``(objective(x*), d objective / d p)``; ``objective(params (N, 4)) -> scalar`` in JAX (compiled once
        per objective, by identity)."""
        x, lu = self._optimum(p)
        fn = self._grad.get(id(objective))
        if fn is None:
            fn = self._grad[id(objective)] = (objective, self._objective_grad(objective))
        value, dl = fn[1](jnp.asarray(x))
        v = lu.solve(np.asarray(dl)) if lu is not None else np.zeros(0)
        return value, self._compiled()[1](jnp.asarray(x), p, jnp.asarray(v))

    # ------------------------------------------------------------------------------------------- internals
    def _compiled(self):
        """``(pair_terms, theta_gradient, pattern)``: two jit programs of this survey's shapes, compiled once."""
        if self._programs is not None:
            return self._programs
        pts = geometry.corners(*self.size)
        free, pairs, z, cov0 = (jnp.asarray(a) for a in (self.free, self.pairs, self.z, self.cov0))
        loss, sigma0 = self.loss, self.sigma0
        mask = np.zeros(len(self.init), bool)
        mask[list(self.fixed)] = True
        pattern = NormalPattern(self.pairs, free_index(mask), len(self.free))

        def pair_cost(x8, zm, white, scale):
            r = white @ pair_fn(x8, zm, pts)
            return robust_rho(jnp.sum(r**2), loss, scale)

        @jax.jit
        def pair_terms(x, p):
            """``(cost, per-pair gradients (M, 8), per-pair exact Hessians (M, 8, 8))`` of the weighted robust
            cost at ``x (N, 4)`` (robust ``rho''`` term included)."""
            white = whitening(z, _real_noise(p, cov0, sigma0), pts)
            x8 = jnp.concatenate([x[pairs[:, 0]], x[pairs[:, 1]]], -1)
            scale = jnp.exp(p.log_robust_scale)
            vals, grads = jax.vmap(jax.value_and_grad(pair_cost), in_axes=(0, 0, 0, None))(x8, z, white, scale)
            blocks = jax.vmap(jax.hessian(pair_cost), in_axes=(0, 0, 0, None))(x8, z, white, scale)
            return jnp.sum(vals), grads, blocks

        @jax.jit
        def theta_gradient(x, p, v):
            """``-d/dtheta [v . dF/dx(x, theta)]`` with ``v`` held: the implicit gradient."""
            cost = lambda xf, pp: _weighted_cost(xf, pp, x, free, pairs, z, cov0, pts, loss, sigma0)  # noqa: E731
            xf = x[free].reshape(-1)
            return jax.grad(lambda pp: -jnp.dot(v, jax.grad(cost)(xf, pp)))(p)

        self._programs = (pair_terms, theta_gradient, pattern)
        return self._programs

    def _objective_grad(self, objective):
        free = jnp.asarray(self.free)

        @jax.jit
        def run(x):
            """``(value, dL/dx_free (4F,))``."""
            xf = x[free].reshape(-1)
            return jax.value_and_grad(lambda xf_: objective(x.at[free].set(xf_.reshape(-1, 4))))(xf)

        return run

    def _optimum(self, p: NoiseParams):
        """``(x (N, 4), LU of the exact Hessian at x over the free variables, or None when nothing is free)``:
        the host solve, then Newton steps on the exact Hessian while they shrink the gradient (class docstring).
        A step that does not lower the gradient's max-norm is not taken (rounding reached: the point before it
        is kept, with its factor)."""
        x = self.host_params(p)
        pair_terms, _, pattern = self._compiled()
        self.newton_taken = 0
        if not pattern.n:
            return x, None
        free = self.free
        best = None
        for k in range(self.newton_steps + 1):
            _, grads, blocks = pair_terms(jnp.asarray(x), p)
            data, g = pattern.assemble(np.asarray(blocks), np.asarray(grads))
            gmax = float(np.max(np.abs(g)))
            if best is not None and not gmax < best[2]:
                self.newton_taken -= 1  # no progress: rounding reached at the previous point
                break
            best = lu = None  # one factor at a time (its fill is the memory of this gradient)
            H = pattern.matrix(data)
            lu = spla.splu(0.5 * (H + H.T).tocsc())
            best = (x, lu, gmax)
            if k == self.newton_steps:
                break
            dx = lu.solve(-g)
            if not (np.all(np.isfinite(dx)) and float(-g @ dx) > 0.0):
                break  # not a descent direction: the exact Hessian is not positive definite here; keep the point
            if float(np.max(np.abs(dx) / (1.0 + np.abs(x[free].reshape(-1))))) <= 1e-15:
                break  # at rounding already
            x = x.copy()
            x[free] = x[free] + dx.reshape(-1, 4)
            self.newton_taken += 1
        return best[0], best[1]


def final_correction_of(events, init, width: float, height: float, cfg: dict) -> FinalCorrection | None:
    """The recorded run's final correction (its last `Correction` event with ``final``) as a `FinalCorrection`, or
    None when the run had none (no real link). ``init (N, 4)``: the run's final trajectory (its held frames stay
    there); ``cfg``: the recorded run's config (its pixel noise, observation scale and correction settings)."""
    corr = [e for e in (as_event(e) for e in events) if isinstance(e, CorrectionEvent) and e.final]
    if not corr:
        return None
    corr = corr[-1]
    init = np.asarray(init, np.float64).reshape(-1, 4)
    if int(corr.frame) + 1 != len(init):
        raise InputError(f"event log: the final correction covers {int(corr.frame) + 1} frames, the run has {len(init)}")
    d0 = np.asarray(cfg["tune"]["observation_scale"], np.float64) if "tune" in cfg else np.ones(4)
    c = cfg["correction"]
    # the event's pair_cov is D0 C D0 at the recording's pixel noise: FinalCorrection wants C (no scale D0)
    cov0 = np.asarray(corr.pair_cov, np.float64).reshape(-1, 4, 4) / (d0[:, None] * d0[None, :])
    return FinalCorrection(init, corr.pairs, corr.z, cov0, width, height, fixed=tuple(int(f) for f in corr.fixed),
                           robust_loss=str(c.get("robust_loss", "cauchy")),
                           pixel_noise0=float(cfg["matching"]["pixel_noise_std_proc_px"]),
                           max_steps=int(c["max_steps"]), rtol=float(c["rtol"]), atol=float(c["atol"]))


class FinalMapObjective:
    """The final-map trajectory error of one recorded run: the mean over frames 1..N-1 of the squared corner error
    (px^2, `corner_sq_errors`, truth aligned to frame 0) of `FinalCorrection.params` (the replay's
    ``trajectory_loss(..., target="final")`` on the same map). ``truth (N, 4)`` in the run's frame order.

    ``obj(p) -> float`` (a host solve); ``obj.value_and_grad(p) -> (value, NoiseParams gradient)``."""

    def __init__(self, fc: FinalCorrection, truth):
        truth = np.asarray(truth, np.float64)
        if truth.shape != fc.init.shape:
            raise InputError(f"ground truth has {truth.shape[0]} frames, the run has {len(fc.init)}")
        t = align_truth(truth)
        w, h = fc.size
        self.fc = fc
        self.loss = lambda x: jnp.mean(corner_sq_errors(x, t, w, h)[1:])  # noqa: E731  (one identity: one compile)

    def __call__(self, p: NoiseParams) -> float:
        return float(self.loss(jnp.asarray(self.fc.params(p))))

    def value_and_grad(self, p: NoiseParams):
        return self.fc.value_and_grad(self.loss, p)


def mean_value_and_grad(objectives: Sequence[FinalMapObjective]) -> Callable:
    """``p -> (mean value, mean gradient)`` over several runs' `FinalMapObjective` (what `tune` takes as
    ``value_and_grad``)."""
    objectives = list(objectives)

    def vg(p):
        vs = [o.value_and_grad(p) for o in objectives]
        return (sum(float(v) for v, _ in vs) / len(vs),
                jax.tree.map(lambda *g: sum(g) / len(g), *[g for _, g in vs]))

    return vg
