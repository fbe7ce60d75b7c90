"""Points of an image frame and the overlap of two frames (pure JAX).

Pixel convention (INTERFACE.md): x right, y down, (0, 0) at the centre of the top-left pixel, so a
``width x height`` frame spans ``[0, width-1] x [0, height-1]``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._similarity import transform_points


def _points(rows, concrete: bool, dtype) -> jax.Array:
    # concrete sizes go through numpy + device_put: jnp.asarray of Python numbers compiles an eager
    # convert_element_type program (once per process, but inside the first correction of an online run)
    return jax.device_put(np.asarray(rows, dtype)) if concrete else jnp.asarray(rows, dtype=dtype)


def _concrete(*values) -> bool:
    return all(isinstance(v, (int, float, np.number)) for v in values)


def corners(width: float, height: float, dtype=jnp.float64) -> jax.Array:
    """``(4, 2)`` corners, clockwise from the top-left pixel centre."""
    w, h = width - 1.0, height - 1.0
    return _points([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]], _concrete(width, height), dtype)


def centre(width: float, height: float, dtype=jnp.float64) -> jax.Array:
    """``(2,)`` the frame centre."""
    return _points([(width - 1.0) / 2.0, (height - 1.0) / 2.0], _concrete(width, height), dtype)


def grid_points(width: float, height: float, n: int = 10, dtype=jnp.float64) -> jax.Array:
    """``(n*n, 2)`` a regular grid over the frame, including its border."""
    xs = jnp.linspace(0.0, width - 1.0, n, dtype=dtype)
    ys = jnp.linspace(0.0, height - 1.0, n, dtype=dtype)
    gx, gy = jnp.meshgrid(xs, ys)
    return jnp.stack([gx.ravel(), gy.ravel()], -1)


def overlap_fraction(p_ij: jax.Array, width: float, height: float, n: int = 10) -> jax.Array:
    """Fraction of a grid of frame j that ``iHj = H(p_ij)`` maps inside frame i (paper Sec. 4).

    ``p_ij``: ``(..., 4)``; returns ``(...)`` in ``[0, 1]``. Both frames have the same size.
    """
    q = transform_points(p_ij, grid_points(width, height, n))
    eps = 1e-6  # px: the grid includes the border, so round-off must not push border points outside
    inside = ((q[..., 0] >= -eps) & (q[..., 0] <= width - 1.0 + eps)
              & (q[..., 1] >= -eps) & (q[..., 1] <= height - 1.0 + eps))
    return jnp.mean(inside.astype(q.dtype), axis=-1)
