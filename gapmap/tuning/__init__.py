"""Gradient-based tuning of the noise model: replay a recorded run as a pure JAX function of the noise
parameters, score it (trajectory error with ground truth, innovation likelihood without), optimise by Adam."""

from ._objectives import (OBJECTIVES, TARGETS, align_truth, corner_sq_errors, evaluate_many, make_objective,
                          nll_loss, sum_objectives, trajectory_loss)
from ._optimise import TuneResult, parse_tunable, trainable_mask, tune
from ._replay import TUNABLE, Correction, NoiseParams, ReplayLog, ReplayResult, Segment, build_log, replay, replay_fn

__all__ = [
    "OBJECTIVES", "TARGETS", "TUNABLE", "align_truth", "corner_sq_errors", "evaluate_many", "make_objective",
    "nll_loss", "sum_objectives", "trajectory_loss", "TuneResult", "parse_tunable", "trainable_mask", "tune",
    "Correction", "NoiseParams", "ReplayLog", "ReplayResult", "Segment", "build_log", "replay", "replay_fn",
]
