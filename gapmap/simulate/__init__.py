"""Synthetic surveys with exact ground truth: procedural seabed, lawnmower trajectories with gaps,
underwater rendering, exact footprint overlaps, image-free pose-graph problems (numpy, no jax)."""

from ._overlap import (
    clip_convex,
    components,
    consecutive_overlaps,
    footprints,
    intersection_area,
    overlapping_pairs,
    polygon_area,
)
from ._problem import lawnmower_problem
from ._survey import simulate_survey
from ._texture import procedural_seabed
from ._trajectory import PRESETS, Preset, pose_matrices

__all__ = [
    "simulate_survey", "lawnmower_problem", "procedural_seabed", "PRESETS", "Preset", "pose_matrices", "clip_convex",
    "components", "consecutive_overlaps", "footprints", "intersection_area", "overlapping_pairs",
    "polygon_area",
]
