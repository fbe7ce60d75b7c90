"""The correction through optimistix LM with the sparse lineax solvers: their solves against dense ones, the
colourings they read the operators with, the implicit-adjoint gradient, and no recompilation within a capacity."""

import gapmap  # noqa: F401  (before jax)
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import pytest

from gapmap.estimator import correct_trajectory, corrected_params
from gapmap.estimator import correction as C
from gapmap.estimator.correction import _lineax_sparse as LS
from gapmap.geometry import corners
from gapmap.simulate import lawnmower_problem

W, H = 256, 192


def small(seed=3, n_legs=2, per_leg=6):
    truth, pairs, z, init = lawnmower_problem(n_legs, per_leg, virtual_every=5, width=W, height=H, seed=seed)
    return truth, pairs, z, init


def residual_fn(pairs, z, init, fixed=(0,)):
    """``(fn, y0, a, b, real, free)``: the paper's residuals ``(M, 16)`` over the free frames ``y (F, 4)``."""
    n = len(init)
    mask = np.zeros(n, bool)
    mask[list(fixed)] = True
    free = np.flatnonzero(~mask)
    pts = corners(W, H)
    base = jnp.asarray(init)
    pj, zj = jnp.asarray(pairs, jnp.int32), jnp.asarray(z)

    def fn(y):
        return C.all_residuals(base.at[free].set(y), pj, zj, jnp.ones(len(pairs)), pts)

    return fn, jnp.asarray(init[free]), C.free_index(mask), free


def test_colourings_separate_what_the_products_must():
    _, pairs, _, init = lawnmower_problem(4, 10, width=W, height=H, seed=1)
    fi = C.free_index(np.arange(len(init)) == 0)
    a, b = fi[pairs[:, 0]], fi[pairs[:, 1]]
    n = len(init) - 1
    c1 = LS.frame_colours(a, b, n, 1)
    c2 = LS.frame_colours(a, b, n, 2)
    both = (a >= 0) & (b >= 0)
    assert np.all(c1[a[both]] != c1[b[both]])  # distance 1: a pair's two frames differ
    nbrs = [set() for _ in range(n)]
    for i, j in zip(a[both], b[both]):
        nbrs[i].add(j)
        nbrs[j].add(i)
    for v in range(n):  # distance 2: a frame and its neighbours all differ
        group = [v, *nbrs[v]]
        assert len({int(c2[u]) for u in group}) == len(group)
    assert c1.max() < c2.max() + 1 <= LS.colour_capacity(c2.max() + 1)


def test_lm_step_is_the_damped_least_squares_solution():
    """`SparseNormalLM` on optimistix's tall operator ``y -> (J y, sqrt(lam) y)`` against a dense least-squares
    solve of the same stacked system, with two padded dummy variables and a padded pair."""
    _, pairs, z, init = small()
    fn, y0, fi, free = residual_fn(pairs, z, init)
    m, f = len(pairs), len(free)
    padded = np.concatenate([pairs, [[0, 0]]])
    a, b, real, c1, k1, _, _ = LS.structure(padded, fi, m, f + 2, m + 1, adjoint=False)
    lam = 0.37
    _, lin = jax.linearize(fn, y0)

    def op_fn(y):  # what optimistix's damped_newton_step builds (`_Damped`), over the padded variables
        r = jnp.concatenate([lin(y[:f]), jnp.zeros((1, 16))])
        return r, jnp.sqrt(lam) * y

    op = lx.FunctionLinearOperator(op_fn, jax.ShapeDtypeStruct((f + 2, 4), jnp.float64))
    rng = np.random.default_rng(0)
    u = jnp.asarray(rng.standard_normal((m + 1, 16)))
    v = jnp.asarray(rng.standard_normal((f + 2, 4))).at[f:].set(0.0)
    solver = LS.SparseNormalLM(jnp.asarray(a), jnp.asarray(b), jnp.asarray(c1), jnp.asarray(real), k1)
    x = lx.linear_solve(op, (u, v), solver).value
    J = jax.jit(jax.jacfwd(fn))(y0).reshape(16 * m, 4 * f)
    A = np.vstack([J, np.sqrt(lam) * np.eye(4 * f)])
    rhs = np.concatenate([np.asarray(u[:m]).ravel(), np.asarray(v[:f]).ravel()])
    want = np.linalg.lstsq(A, rhs, rcond=None)[0].reshape(f, 4)
    np.testing.assert_allclose(np.asarray(x[:f]), want, rtol=1e-8, atol=1e-10 * np.abs(want).max())
    np.testing.assert_array_equal(np.asarray(x[f:]), 0.0)


def test_hessian_solve_and_its_transpose_against_dense():
    """`SparseHessian` on the Hessian of the cost (as ``optx.ImplicitAdjoint`` hands it: a Jacobian operator of
    the gradient), forward and in reverse mode (lineax's transpose rule), against a dense solve."""
    _, pairs, z, init = small(seed=4)
    fn, y0, fi, free = residual_fn(pairs, z, init)
    m, f = len(pairs), len(free)
    a, b, real, _, _, c2, k2 = LS.structure(pairs, fi, m, f, m)

    def grad(y, _):
        return jax.grad(lambda yy: 0.5 * jnp.sum(fn(yy) ** 2))(y)

    op = lx.JacobianLinearOperator(grad, y0, None, tags=lx.symmetric_tag)
    solver = LS.SparseHessian(jnp.asarray(a), jnp.asarray(b), jnp.asarray(c2), jnp.asarray(real), k2)
    # the dense references in jit: op by op, the Hessian's many small ops each compile
    Hd = np.asarray(jax.jit(jax.hessian(lambda yy: 0.5 * jnp.sum(fn(yy) ** 2)))(y0)).reshape(4 * f, 4 * f)
    rng = np.random.default_rng(1)
    rhs = jnp.asarray(rng.standard_normal((f, 4)))
    x = lx.linear_solve(op, rhs, solver).value
    np.testing.assert_allclose(np.asarray(x).ravel(), np.linalg.solve(Hd, np.asarray(rhs).ravel()), rtol=1e-7,
                               atol=1e-9 * float(np.abs(x).max()))
    w = jnp.asarray(rng.standard_normal((f, 4)))
    g = jax.jit(jax.grad(lambda r: jnp.sum(w * lx.linear_solve(op, r, solver).value)))(rhs)  # H^-T w
    np.testing.assert_allclose(np.asarray(g).ravel(), np.linalg.solve(Hd.T, np.asarray(w).ravel()), rtol=1e-7,
                               atol=1e-9 * float(np.abs(g).max()))


def test_optimistix_sparse_agrees_with_the_hand_written_lm():
    truth, pairs, z, init = lawnmower_problem(3, 12, virtual_every=6, width=W, height=H, seed=5)
    a = correct_trajectory(init, pairs, z, W, H, solver="sparse", covariance=False)
    b = correct_trajectory(init, pairs, z, W, H, solver="optimistix", covariance=False)
    assert a.converged and b.converged and b.steps > 0
    assert b.cost == pytest.approx(a.cost, rel=1e-7)
    np.testing.assert_allclose(b.params[:, :2], a.params[:, :2], atol=1e-7)
    np.testing.assert_allclose(b.params[:, 2:], a.params[:, 2:], atol=1e-4)
    assert b.grad_norm < 1e-5 * a.initial_cost


def test_sparse_adjoint_gradient_against_differences():
    """d loss / d z through `corrected_params` (concrete pairs: the sparse LM and `SparseHessian`) against
    central differences of the forward solve."""
    truth, pairs, z, init = lawnmower_problem(1, 6, virtual_every=4, width=W, height=H, seed=9)
    target = jnp.asarray(truth)
    kw = dict(rtol=1e-13, atol=1e-13)

    def loss_of(params):
        return jnp.sum((params[:, 2:] - target[:, 2:]) ** 2) + 1e4 * jnp.sum((params[:, :2] - target[:, :2]) ** 2)

    def f(zz):
        return loss_of(corrected_params(init, pairs, zz, W, H, **kw))

    g = np.asarray(jax.grad(f)(jnp.asarray(z)))
    for m, comp, eps in ((0, 3, 1e-3), (len(pairs) - 1, 1, 1e-6), (2, 0, 1e-6)):
        dz = np.zeros_like(z)
        dz[m, comp] = eps
        fd = (float(f(z + dz)) - float(f(z - dz))) / (2 * eps)
        assert abs(fd) > 1e-6
        assert g[m, comp] == pytest.approx(fd, rel=1e-4, abs=1e-7 * max(1.0, abs(fd)))


def test_no_recompilation_within_a_capacity():
    """Like the hand-written solver's: optimistix-sparse corrections of 20 to 24 frames compile nothing after
    the first (shapes padded to capacities, colour counts to powers of two)."""
    from gapmap._compile_log import compilations, compile_log

    truth, pairs, z, init = lawnmower_problem(2, 12, width=W, height=H, seed=7)
    sel = {n: (pairs < n).all(1) for n in (20, 21, 22, 24)}
    for n, s in sel.items():
        correct_trajectory(init[:n], pairs[s], z[s], W, H, solver="optimistix", covariance=False)
        if n == 20:
            c1 = compilations()
    assert compile_log(c1) == [], "an optimistix correction recompiled within its capacity"
