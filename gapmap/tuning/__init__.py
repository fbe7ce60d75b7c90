"""Gradient-based tuning of the noise model: replay a recorded run as a pure JAX function of the noise
parameters, score it (trajectory error with ground truth, innovation likelihood without), optimise by Adam.

Known limitation (kept: it is the paper's cost). The trajectory correction minimises the UNWEIGHTED corner
transfer error (Eq. 4) and its covariance is ``corner_noise^2 (J^T J)^-1``: neither depends on the noise model,
so after a correction the trajectory does not depend on the noise values (only through non-zero fixed gauge
frames, whose values the filter set) and tuning cannot move the final map. The default target
(``tune.target = "online"``) is each frame's online estimate, which the noise model does change.

Gradients through a mid-run correction (investigated on the tiny preset, 24 frames, corrections at frames 7
and 9 with fixed frames (0, 6) and (0, 6, 8); online trajectory loss ~467 px^2): reverse mode is right and the
~1e-3 relative gap to central finite differences at h = 1e-3 is the differences' round-off, not the solver:

- the replay's LM converges (``optx.RESULTS.successful`` in 11-30 steps) and its output is insensitive to the
  tolerances: LM rtol = atol from 1e-8 to 1e-14 with CG 1e-10 to 1e-16 changes the corrected trajectory's
  response to a moved start by less than 1e-9 relative; the gradient changes by < 2e-5 relative.
- the implicit adjoint is not the CG solve: ``optx.ImplicitAdjoint`` linearises the exact gradient of the cost
  and solves with ``lx.AutoLinearSolver(well_posed=None)`` (dense LU; an exact dense solve already). CG only
  takes the forward LM steps.
- the finite differences are noise-bound: the loss is reproducible to ~1e-9 relative (the diffuse generic
  prior of 1e4 px costs the filter ~6 digits; the LM endpoint), i.e. ~1e-6 px^2, so the error of a central
  difference is ~1e-6 / (2h) in absolute terms. For ``log_obs_scale[1]`` (gradient -0.1643) the gap is 7e-5
  relative at h = 1e-2 and 3e-3 and 3e-3 at h = 1e-3 and 3e-4; for ``log_pixel_noise`` (gradient -0.0131, small)
  2e-3 to 2e-2 at every h, non-monotonic in h (noise, not truncation); ``log_virtual_std`` (gradient ~1) agrees
  to 3e-5. Tightening the LM tolerances makes the FD noisier (more steps from different starts), not closer.

So check such gradients with h ~ 3e-3 and an absolute tolerance of ~1e-4 (as the correction-free test does).
No test differentiates through a correction: compiling the implicit adjoint inside the replay takes 2-4 min on
the 2-core machine, beyond the test budget.
"""

from ._objectives import (OBJECTIVES, TARGETS, align_truth, corner_sq_errors, evaluate_many, make_objective,
                          nll_loss, sum_objectives, trajectory_loss)
from ._optimise import TuneResult, parse_tunable, trainable_mask, tune
from ._replay import TUNABLE, Correction, NoiseParams, ReplayLog, ReplayResult, Segment, build_log, replay, replay_fn

__all__ = [
    "OBJECTIVES", "TARGETS", "TUNABLE", "align_truth", "corner_sq_errors", "evaluate_many", "make_objective",
    "nll_loss", "sum_objectives", "trajectory_loss", "TuneResult", "parse_tunable", "trainable_mask", "tune",
    "Correction", "NoiseParams", "ReplayLog", "ReplayResult", "Segment", "build_log", "replay", "replay_fn",
]
