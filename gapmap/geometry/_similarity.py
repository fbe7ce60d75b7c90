"""The 4-DOF similarity group, parameterised as ``p = [s, theta, tx, ty]``.

``H(p) = [[s cos t, -s sin t, tx], [s sin t, s cos t, ty], [0, 0, 1]]`` maps pixel coordinates of a frame
into the mosaic frame (INTERFACE.md). All functions are pure JAX, accept leading batch dimensions
(``(..., 4)``) and are safe under ``jit``/``vmap``/``grad``. ``theta`` is in radians; results wrap it to
``(-pi, pi]``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

IDENTITY = (1.0, 0.0, 0.0, 0.0)


def identity(dtype=jnp.float64) -> jax.Array:
    """``(4,)`` parameters of the identity."""
    return jnp.asarray(IDENTITY, dtype=dtype)


def wrap_angle(theta: jax.Array) -> jax.Array:
    """Angle wrapped to ``(-pi, pi]``; differentiable (gradient 1 almost everywhere)."""
    # floor of (pi - theta) (not of theta + pi) so that pi maps to pi and -pi to pi: the interval is (-pi, pi].
    return theta + 2.0 * jnp.pi * jnp.floor((jnp.pi - theta) / (2.0 * jnp.pi))


def to_matrix(p: jax.Array) -> jax.Array:
    """``(..., 4)`` parameters -> ``(..., 3, 3)`` homogeneous matrices."""
    s, t, tx, ty = jnp.moveaxis(jnp.asarray(p), -1, 0)
    c, si = s * jnp.cos(t), s * jnp.sin(t)
    zero, one = jnp.zeros_like(s), jnp.ones_like(s)
    rows = [jnp.stack([c, -si, tx], -1), jnp.stack([si, c, ty], -1), jnp.stack([zero, zero, one], -1)]
    return jnp.stack(rows, -2)


def from_matrix(H: jax.Array) -> jax.Array:
    """``(..., 3, 3)`` similarity matrices -> ``(..., 4)`` parameters (uses the first column and translation)."""
    H = jnp.asarray(H)
    H = H / H[..., 2:3, 2:3]
    a, b = H[..., 0, 0], H[..., 1, 0]
    return jnp.stack([jnp.hypot(a, b), jnp.arctan2(b, a), H[..., 0, 2], H[..., 1, 2]], -1)


def compose(a: jax.Array, b: jax.Array) -> jax.Array:
    """Parameters of ``H(a) @ H(b)`` (apply b first), in closed form."""
    sa, ta, xa, ya = jnp.moveaxis(a, -1, 0)
    sb, tb, xb, yb = jnp.moveaxis(b, -1, 0)
    c, s = jnp.cos(ta), jnp.sin(ta)
    return jnp.stack([sa * sb, wrap_angle(ta + tb), xa + sa * (c * xb - s * yb), ya + sa * (s * xb + c * yb)], -1)


def inverse(p: jax.Array) -> jax.Array:
    """Parameters of ``inv(H(p))``."""
    s, t, x, y = jnp.moveaxis(p, -1, 0)
    c, si = jnp.cos(t), jnp.sin(t)
    return jnp.stack([1.0 / s, wrap_angle(-t), -(c * x + si * y) / s, -(-si * x + c * y) / s], -1)


def relative(p_i: jax.Array, p_j: jax.Array) -> jax.Array:
    """Parameters of ``iHj = inv(H_i) @ H_j``: maps frame j's pixels into frame i (the observation model)."""
    return compose(inverse(p_i), p_j)


def relative_jacobians(p_i: jax.Array, p_j: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(d relative / d p_i, d relative / d p_j)``, each ``(..., 4, 4)``, by forward-mode autodiff."""
    jac = jax.jacfwd(relative, argnums=(0, 1))
    for _ in range(jnp.ndim(p_i) - 1):
        jac = jax.vmap(jac)
    return jac(p_i, p_j)


def difference(z: jax.Array, z_pred: jax.Array) -> jax.Array:
    """Innovation ``z - z_pred`` with the angle component wrapped to ``(-pi, pi]``."""
    d = z - z_pred
    return d.at[..., 1].set(wrap_angle(d[..., 1]))


def transform_points(p: jax.Array, pts: jax.Array) -> jax.Array:
    """Apply ``H(p)`` ``(..., 4)`` to points ``(..., K, 2)`` -> ``(..., K, 2)``."""
    s, t, tx, ty = (q[..., None] for q in jnp.moveaxis(p, -1, 0))
    c, si = s * jnp.cos(t), s * jnp.sin(t)
    x, y = pts[..., 0], pts[..., 1]
    return jnp.stack([c * x - si * y + tx, si * x + c * y + ty], -1)
