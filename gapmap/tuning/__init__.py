"""Gradient-based tuning of the noise model: replay a recorded run as a pure JAX function of the noise
parameters, score it (trajectory error with ground truth, innovation likelihood without), optimise by Adam.

What the noise model moves. The online estimates always (the filter's gains). The final map only with the
weighted correction (``correction.cost = "weighted"``, `estimator.correct_trajectory`): each link whitened by the
covariance its correspondences give (pixel noise, observation scale) under a robust loss of scale
``correction.robust_scale``; the replay's corrections go through `estimator.corrected_params` (optimistix LM,
implicit adjoint), so ``target="final"`` has a real gradient. The paper's unweighted cost (``"paper"``) has an
optimum that depends on no noise value: the corrected trajectory is then flat in the noise (only the held frames
of an unconnected survey move), and the online target is what tuning can change.

Every tunable is a value the mapper reads (`_replay.CONFIG_KEYS`): ``matching.pixel_noise_std_proc_px``,
``tune.observation_scale`` (applied online, ``R = D C D``), ``filter.virtual_std`` / ``generic_std`` /
``generic_mean`` and ``correction.robust_scale``.

Gradients through a correction: reverse mode through the scans, the square-root updates and the implicit
adjoint (``optx.ImplicitAdjoint`` linearises the exact gradient of the cost and solves with a dense LU; CG only
takes the forward LM steps). Finite differences of the replay are noise-bound (the diffuse generic prior of 1e4
px costs the filter ~6 digits; the LM endpoint): check with h ~ 3e-3 and an absolute tolerance of ~1e-4.
tests/test_correction.py checks the weighted robust correction's gradient against finite differences of the
independent sparse solver; compiling the implicit adjoint inside a whole replay takes minutes on the 2-core
machine, so the replay's gradient tests stay correction-free. `FinalCorrection` (`_implicit`) differentiates
an objective of the FINAL correction without differentiating a solver: the host solver's optimum, then the
implicit function theorem in one small plain-JAX program (tests/test_tune_implicit.py checks it against finite
differences); `gapmap tune --target final` under the weighted cost and experiments/tune_noise.py tune through
it (`final_correction_of`, `FinalMapObjective`: a recorded run's final correction, held frames as recorded).

Keeping what generalises: `tune(validate=...)` keeps the step of the lowest validation objective (surveys not
tuned on), the start included, so the kept values are never worse than the start on validation
(`TuneResult.selected_by`, ``validation_history``); ``prior=`` adds a Gaussian prior around the start.
"""

from ._objectives import (OBJECTIVES, TARGETS, align_truth, corner_sq_errors, evaluate_many, make_objective,
                          nll_loss, sum_objectives, trajectory_loss)
from ._implicit import FinalCorrection, FinalMapObjective, final_correction_of, mean_value_and_grad
from ._optimise import TuneResult, parse_tunable, trainable_mask, tune
from ._replay import TUNABLE, Correction, NoiseParams, ReplayLog, ReplayResult, Segment, build_log, replay, replay_fn

__all__ = [
    "FinalCorrection", "FinalMapObjective", "final_correction_of", "mean_value_and_grad", "OBJECTIVES", "TARGETS", "TUNABLE", "align_truth", "corner_sq_errors", "evaluate_many", "make_objective",
    "nll_loss", "sum_objectives", "trajectory_loss", "TuneResult", "parse_tunable", "trainable_mask", "tune",
    "Correction", "NoiseParams", "ReplayLog", "ReplayResult", "Segment", "build_log", "replay", "replay_fn",
]
