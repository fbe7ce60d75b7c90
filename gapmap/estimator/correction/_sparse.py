"""`SparseLM`: Levenberg-Marquardt on the assembled block-sparse normal matrix, factorised by SuperLU.

After optimistix's ``_solver/levenberg_marquardt.py`` (a solver object with its tolerances; Nielsen's damping
update) and ``_solution.py`` (a named solution). The residuals' per-pair normal blocks come from one jit program
(`_normal.linearise` or `linearise_weighted`) over padded pair/frame arrays, are scattered into scipy CSC data
(`NormalPattern`, structure computed once per call) and the damped system is solved with SuperLU. Cost: O(M) per
step plus the sparse factorisation. Host-side (numpy + scipy): not differentiable (`corrected_params` is).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

from ._normal import NormalPattern, factor

# (P (Npad, 4)) -> (cost, CSC data of the normal matrix, gradient over the free variables)
Linearise = Callable[[np.ndarray], tuple[float, np.ndarray, np.ndarray]]


class SparseSolution(NamedTuple):
    """``params (N, 4)`` (angles not wrapped), ``cost`` at the end, ``steps`` (accepted and rejected),
    ``converged``, ``history`` (cost after every accepted step, the initial cost first), ``grad_norm`` (max-norm
    of the gradient at the end), ``normal_data`` (CSC data of the normal matrix at the end, over ``pattern``)."""

    params: np.ndarray
    cost: float
    steps: int
    converged: bool
    history: list[float]
    grad_norm: float
    normal_data: np.ndarray
    pattern: NormalPattern


class SparseLM:
    """LM with Marquardt damping relative to ``diag(J^T J)`` (Nielsen's update). Converged when an accepted
    step changes the cost by at most ``atol + rtol * cost`` and every variable by at most ``atol + rtol * |x|``,
    when the gradient's max-norm is at most ``atol``, or when the model predicts no decrease beyond that.
    ``cost_rtol`` (None: off): also converged when an accepted step lowers the cost by at most ``cost_rtol * cost``
    (for IRLS with a robust loss: Gauss-Newton at the IRLS weights ignores ``rho''``, so along the flat directions
    of a down-weighted link it converges linearly, in ever smaller decreases of the cost while the step stays
    above ``atol + rtol |x|``)."""

    def __init__(self, max_steps: int, rtol: float, atol: float, cost_rtol: float | None = None):
        self.max_steps, self.rtol, self.atol = int(max_steps), float(rtol), float(atol)
        self.cost_rtol = cost_rtol

    def solve(self, linearise: Linearise, P: np.ndarray, n: int, free: np.ndarray, pattern: NormalPattern,
              m: int) -> SparseSolution:
        """From the padded start ``P (Npad, 4)`` of ``n`` frames, ``free`` the free frames, ``m`` real pairs."""
        rtol, atol = self.rtol, self.atol
        cost, data, g = linearise(P)
        history = [cost]
        x = P[free].reshape(-1)
        mu, nu = 1e-3, 2.0
        steps, converged = 0, False
        if len(free) == 0 or m == 0:
            return SparseSolution(P[:n], cost, 0, True, history, 0.0, data, pattern)
        if np.max(np.abs(g)) <= atol:
            converged = True
        while not converged and steps < self.max_steps:
            steps += 1
            diag = data[pattern.diag_slots]
            damp = np.maximum(diag, 1e-12 * max(diag.max(), 1.0))
            damped = data.copy()
            damped[pattern.diag_slots] += mu * damp
            dx = factor(pattern.matrix(damped)).solve(-g)
            predicted = float(-g @ dx + mu * dx @ (damp * dx))  # Gauss-Newton model decrease of the cost
            P_new = P.copy()
            P_new[free] = (x + dx).reshape(-1, 4)
            small_step = np.all(np.abs(dx) <= atol + rtol * np.abs(x))
            if predicted <= atol + rtol * cost and small_step:
                P, x, converged = P_new, x + dx, True  # the model says nothing is left to gain
                cost, data, g = linearise(P)
                history.append(cost)
                break
            # the trial point is linearised at once (one program for cost and normal blocks, ~ms): an accepted
            # step needs it next, and one kernel means one compilation per capacity
            cost_new, data_new, g_new = linearise(P_new)
            rho = (cost - cost_new) / predicted if predicted > 0 else -1.0
            if rho > 0:
                decrease = cost - cost_new
                P, x = P_new, x + dx
                cost, data, g = cost_new, data_new, g_new
                history.append(cost)
                mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                converged = (decrease <= atol + rtol * cost and small_step) or np.max(np.abs(g)) <= atol
                if self.cost_rtol is not None and decrease <= self.cost_rtol * cost:
                    converged = True
            else:
                mu *= nu
                nu *= 2.0
                if mu > 1e16:  # no descent left at machine precision: a stationary point
                    converged = True
        return SparseSolution(P[:n], cost, steps, converged, history, float(np.max(np.abs(g))), data, pattern)
