"""`gapmap.tuning.FinalCorrection`: the gradient of a final-map objective in the noise model by the implicit
function theorem at the host solver's optimum, against central differences of the host solve (the weighted
Cauchy cost, pairs of different noise, one wrong link). Small problem: one compilation of a plain JAX program."""

from __future__ import annotations

import dataclasses

import gapmap  # noqa: F401  (before jax)
import jax.numpy as jnp
import numpy as np
import pytest

from gapmap.simulate import lawnmower_problem
from gapmap.tuning import FinalCorrection, NoiseParams, corner_sq_errors
from problems import H, W, heterogeneous, two_wrong_loops


def test_implicit_gradient_of_the_final_correction_matches_finite_differences():
    truth, pairs, z, init, cov = heterogeneous(n_legs=2, per_leg=5, seed=3, virtual_every=4)
    z[np.flatnonzero(pairs[:, 1] - pairs[:, 0] > 1)[0]] += np.array([0.01, 0.05, 12.0, -9.0])  # a wrong link
    p = NoiseParams(jnp.asarray(np.log(0.7)), jnp.asarray([0.1, -0.2, 0.0, 0.3]), jnp.zeros(4), jnp.zeros(4),
                    jnp.array([1.0, 0.0, 0.0, 0.0]), jnp.asarray(np.log(3.0)))
    fc = FinalCorrection(init, pairs, z, cov, W, H, robust_loss="cauchy", pixel_noise0=1.0, max_steps=200,
                         rtol=1e-12, atol=1e-12)
    t = jnp.asarray(truth)
    objective = lambda x: jnp.mean(corner_sq_errors(x, t, W, H)[1:])  # noqa: E731
    value, g = fc.value_and_grad(objective, p)
    assert float(value) == pytest.approx(float(objective(jnp.asarray(fc.params(p)))), rel=1e-12)

    def fd(field, k=None, h=1e-3):
        a = getattr(p, field)
        e = jnp.full_like(a, h) if k is None else jnp.zeros_like(a).at[k].set(h)
        val = lambda q: float(objective(jnp.asarray(fc.params(q))))  # noqa: E731
        return (val(dataclasses.replace(p, **{field: a + e})) - val(dataclasses.replace(p, **{field: a - e}))) / (2 * h)

    checks = [(float(g.log_pixel_noise), fd("log_pixel_noise")), (float(g.log_robust_scale), fd("log_robust_scale")),
              (float(g.log_obs_scale[0]), fd("log_obs_scale", 0)), (float(g.log_obs_scale[3]), fd("log_obs_scale", 3))]
    for ad, num in checks:
        assert abs(ad) > 1e-4  # every checked direction moves the final map here
        assert ad == pytest.approx(num, rel=2e-2, abs=1e-5), checks
    # sigma and the robust scale enter through their product (tests/test_tune_misset.py): equal gradients
    assert float(g.log_pixel_noise) == pytest.approx(float(g.log_robust_scale), rel=1e-2)
    assert float(jnp.abs(g.log_virtual_std).max()) == 0.0 and float(jnp.abs(g.generic_mean).max()) == 0.0


def test_sparse_hessian_solve_equals_the_dense_implicit_gradient():
    """The block-sparse exact Hessian (per-pair 8x8 blocks, SuperLU) gives the gradient the dense ``4F x 4F``
    Hessian of the whole cost gives, to rounding (held frames: frame 0 and one more)."""
    import jax

    from gapmap import geometry
    from gapmap.tuning._implicit import _weighted_cost

    truth, pairs, z, init = lawnmower_problem(width=W, height=H, n_legs=2, per_leg=4, noise=(0, 0, 0, 0),
                                              virtual_every=3, seed=5)
    rng = np.random.default_rng(5)
    base = np.array([0.002, 0.002, 0.5, 0.5])
    cov = np.exp(rng.uniform(-1, 1, len(pairs)))[:, None, None] * np.diag(base**2)[None]
    z = z + base * rng.standard_normal(z.shape)
    p = NoiseParams(jnp.asarray(0.0), jnp.zeros(4), jnp.zeros(4), jnp.zeros(4), jnp.array([1.0, 0.0, 0.0, 0.0]),
                    jnp.asarray(np.log(2.0)))
    fc = FinalCorrection(init, pairs, z, cov, W, H, fixed=(0, 3), robust_loss="cauchy", max_steps=200,
                         rtol=1e-12, atol=1e-12)
    t = jnp.asarray(truth)
    objective = lambda x: jnp.mean(corner_sq_errors(x, t, W, H)[1:])  # noqa: E731
    _, g = fc.value_and_grad(objective, p)

    x = jnp.asarray(fc.params(p))
    free, pts = jnp.asarray(fc.free), geometry.corners(W, H)
    args = (x, free, jnp.asarray(fc.pairs), jnp.asarray(fc.z), jnp.asarray(fc.cov0), pts, "cauchy", 1.0)
    cost = lambda xf, pp: _weighted_cost(xf, pp, *args)  # noqa: E731

    @jax.jit  # one program (op by op, the dense Hessian's hundreds of small ops each compile: ~4x slower)
    def dense_gradient(xf, p):
        dl = jax.grad(lambda y: objective(x.at[free].set(y.reshape(-1, 4))))(xf)
        Hd = jax.hessian(cost)(xf, p)
        v = jnp.linalg.solve(0.5 * (Hd + Hd.T), dl)
        return jax.grad(lambda pp: -jnp.dot(v, jax.grad(cost)(xf, pp)))(p)

    g_dense = dense_gradient(x[free].reshape(-1), p)
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g_dense)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-7, atol=1e-12)


def test_gradient_at_the_mappers_tolerances_matches_central_differences_to_1e_5():
    """At the config's LM tolerances (rtol = atol = 1e-8) and a mis-set pixel noise (0.1 px: every link far out on
    the Cauchy loss, where IRLS converges linearly), the host LM stops well short of ``dF/dx = 0``; the Newton
    polish on the exact Hessian takes it to rounding, so the implicit gradient agrees with central differences of
    what `params` returns to <= 1e-5 relative (h = 1e-4 in log space). Without the polish it misses 1e-4."""
    # two wrong links claiming their usual precision
    truth, pairs, z, init, cov = heterogeneous(n_legs=3, per_leg=10, seed=3, virtual_every=4, wrong=two_wrong_loops)
    p = NoiseParams(jnp.asarray(np.log(0.1)), jnp.zeros(4), jnp.zeros(4), jnp.zeros(4), jnp.array([1.0, 0.0, 0.0, 0.0]),
                    jnp.asarray(np.log(3.0)))
    t = jnp.asarray(truth)
    objective = lambda x: jnp.mean(corner_sq_errors(x, t, W, H)[1:])  # noqa: E731
    h = 1e-4

    def check(fc):
        _, g = fc.value_and_grad(objective, p)
        val = lambda q: float(objective(jnp.asarray(fc.params(q))))  # noqa: E731
        rel = []
        for field, k in (("log_pixel_noise", None), ("log_obs_scale", 2)):
            a = getattr(p, field)
            e = jnp.full_like(a, h) if k is None else jnp.zeros_like(a).at[k].set(h)
            num = (val(dataclasses.replace(p, **{field: a + e})) - val(dataclasses.replace(p, **{field: a - e}))) / (2 * h)
            ad = float(getattr(g, field) if k is None else getattr(g, field)[k])
            assert abs(ad) > 1e-4
            rel.append(abs(num - ad) / abs(ad))
        return rel

    polished = FinalCorrection(init, pairs, z, cov, W, H, robust_loss="cauchy")  # the config's tolerances
    rel = check(polished)
    assert polished.newton_taken >= 1
    assert max(rel) <= 1e-5, rel
    polished.newton_steps = 0  # the host LM's point, through the same compiled programs
    raw = check(polished)
    assert max(raw) > 1e-4, raw  # what the polish mends: the LM's stopping point is no optimum
