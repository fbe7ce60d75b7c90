"""Numba kernels of the similarity group on one parameter vector ``p = [s, theta, tx, ty]`` (a ``(4,)`` float64
array): the single host implementation behind `geometry.host`'s array functions, and what other numba kernels
call (``from gapmap.geometry import host`` then ``host.compose_into(a, b, out)`` inside ``@numba.njit``).

Conventions as `_similarity.py`: ``H(p) = [[s cos t, -s sin t, tx], [s sin t, s cos t, ty], [0, 0, 1]]``,
results' angles wrapped to ``(-pi, pi]``. Each kernel reads all of its inputs before it writes ``out`` (so ``out``
may be an input). compose, inverse and relative are the JAX functions' formulas, operation for operation; the
Jacobians are closed forms (``tests/test_geometry.py``: against ``jax.jacfwd`` and finite differences). A zero scale
gives IEEE infinities (``error_model="numpy"``), as numpy.
"""

from __future__ import annotations

import math

import numba
import numpy as np

_TWO_PI = 2.0 * np.pi
_JIT = dict(cache=True, nogil=True, error_model="numpy")


@numba.njit(**_JIT)
def wrap(t):  # pragma: no cover - compiled
    """The angle ``t`` wrapped to ``(-pi, pi]`` (``pi`` and ``-pi`` both map to ``pi``)."""
    return t + _TWO_PI * math.floor((math.pi - t) / _TWO_PI)


@numba.njit(**_JIT)
def compose_into(a, b, out):  # pragma: no cover - compiled
    """``out (4,)`` <- the parameters of ``H(a) @ H(b)`` (apply b first)."""
    sa, ta, xa, ya, sb, tb, xb, yb = a[0], a[1], a[2], a[3], b[0], b[1], b[2], b[3]
    c, s = math.cos(ta), math.sin(ta)
    out[0], out[1] = sa * sb, wrap(ta + tb)
    out[2], out[3] = xa + sa * (c * xb - s * yb), ya + sa * (s * xb + c * yb)


@numba.njit(**_JIT)
def inverse_into(p, out):  # pragma: no cover - compiled
    """``out (4,)`` <- the parameters of ``inv(H(p))``."""
    s, t, x, y = p[0], p[1], p[2], p[3]
    c, si = math.cos(t), math.sin(t)
    out[0], out[1], out[2], out[3] = 1.0 / s, wrap(-t), -(c * x + si * y) / s, -(-si * x + c * y) / s


@numba.njit(**_JIT)
def relative_into(p_i, p_j, out):  # pragma: no cover - compiled
    """``out (4,)`` <- the parameters of ``iHj = inv(H(p_i)) @ H(p_j)`` (maps frame j into frame i)."""
    q = np.empty(4)
    inverse_into(p_i, q)
    compose_into(q, p_j, out)


@numba.njit(**_JIT)
def relative_jacobians_into(p_i, p_j, J_i, J_j):  # pragma: no cover - compiled
    """``J_i, J_j (4, 4)`` <- ``d z / d p_i`` and ``d z / d p_j`` of ``z = relative(p_i, p_j)``, in closed form.

    ``z = [s_j / s_i, t_j - t_i, R(-t_i) (t_j - t_i) / s_i]`` (``R(-t_i)``: the rotation by ``-theta_i``, the
    translations' difference); the angle's wrap has derivative 1."""
    si, ti, sj = p_i[0], p_i[1], p_j[0]
    c, n = math.cos(ti), math.sin(ti)
    dx, dy = p_j[2] - p_i[2], p_j[3] - p_i[3]
    z2, z3 = (c * dx + n * dy) / si, (-n * dx + c * dy) / si
    J_i[:] = 0.0
    J_j[:] = 0.0
    J_i[0, 0] = -sj / si**2
    J_i[1, 1] = -1.0
    J_i[2, 0], J_i[2, 1], J_i[2, 2], J_i[2, 3] = -z2 / si, z3, -c / si, -n / si
    J_i[3, 0], J_i[3, 1], J_i[3, 2], J_i[3, 3] = -z3 / si, -z2, n / si, -c / si
    J_j[0, 0] = 1.0 / si
    J_j[1, 1] = 1.0
    J_j[2, 2], J_j[2, 3] = c / si, n / si
    J_j[3, 2], J_j[3, 3] = -n / si, c / si


@numba.njit(**_JIT)
def compose_jacobians_into(a, b, J_a, J_b):  # pragma: no cover - compiled
    """``J_a, J_b (4, 4)`` <- ``d z / d a`` and ``d z / d b`` of ``z = compose(a, b)``, in closed form."""
    sa, ta, xb, yb = a[0], a[1], b[2], b[3]
    c, s = math.cos(ta), math.sin(ta)
    rx, ry = c * xb - s * yb, s * xb + c * yb  # R(t_a) t_b
    J_a[:] = 0.0
    J_b[:] = 0.0
    J_a[0, 0] = b[0]
    J_a[1, 1] = 1.0
    J_a[2, 0], J_a[2, 1], J_a[2, 2] = rx, -sa * ry, 1.0
    J_a[3, 0], J_a[3, 1], J_a[3, 3] = ry, sa * rx, 1.0
    J_b[0, 0] = sa
    J_b[1, 1] = 1.0
    J_b[2, 2], J_b[2, 3] = sa * c, -sa * s
    J_b[3, 2], J_b[3, 3] = sa * s, sa * c


# ----------------------------------------------- the array forms (one signature each: few first compilations)
@numba.njit(**_JIT)
def pair_rows(kind, a, b):  # pragma: no cover - compiled
    """``kind`` 0: `compose_into`, 1: `relative_into` of the rows of ``a, b (N, 4)``, 2: `inverse_into` of the rows
    of ``a`` (``b`` unused) -> ``(N, 4)``. One kernel for the three: one first compilation."""
    out = np.empty((a.shape[0], 4))
    for k in range(a.shape[0]):
        if kind == 0:
            compose_into(a[k], b[k], out[k])
        elif kind == 1:
            relative_into(a[k], b[k], out[k])
        else:
            inverse_into(a[k], out[k])
    return out


@numba.njit(**_JIT)
def jacobian_rows(kind, a, b):  # pragma: no cover - compiled
    """``kind`` 0: `compose_jacobians_into`, 1: `relative_jacobians_into` of the rows of ``a, b (N, 4)`` ->
    two ``(N, 4, 4)``."""
    J_a, J_b = np.empty((a.shape[0], 4, 4)), np.empty((a.shape[0], 4, 4))
    for k in range(a.shape[0]):
        if kind == 0:
            compose_jacobians_into(a[k], b[k], J_a[k], J_b[k])
        else:
            relative_jacobians_into(a[k], b[k], J_a[k], J_b[k])
    return J_a, J_b
