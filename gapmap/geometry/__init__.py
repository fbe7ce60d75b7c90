"""Geometry of 4-DOF similarities and image frames (pure JAX), and `host`: the same on numpy arrays (numba kernels)."""

from . import host
from ._frame import centre, corners, grid_points, overlap_fraction
from ._similarity import (
    compose,
    difference,
    from_matrix,
    identity,
    inverse,
    relative,
    relative_jacobians,
    to_matrix,
    transform_points,
    wrap_angle,
)

__all__ = [
    "centre", "corners", "grid_points", "overlap_fraction", "compose", "difference", "from_matrix",
    "identity", "inverse", "relative", "relative_jacobians", "to_matrix", "transform_points", "wrap_angle",
    "host",
]
