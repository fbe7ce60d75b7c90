"""`gapmap.tuning.tune` says why it stopped: all steps taken (also when no step beat the start), or a non-finite
value / gradient (and at which step). The sparus likelihood run of issue 15 ended with ``best_step = 0`` and was
read as a non-finite gradient; its history and gradient norms were finite: Adam's first step (about the learning
rate in every log-parameter) overshot a start within ~0.01 of the optimum. Pure objectives, no mapping: fast."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from gapmap.tuning import NoiseParams, tune

P0 = NoiseParams(jnp.asarray(0.0), jnp.zeros(4), jnp.zeros(4), jnp.zeros(4), jnp.array([1.0, 0.0, 0.0, 0.0]),
                 jnp.asarray(np.log(3.0)))


def test_all_steps_taken_and_a_start_next_to_the_optimum_is_kept():
    # minimum 0.007 from the start in log pixel noise, curvature ~2 (the sparus NLL's shape around the defaults)
    f = lambda p: (p.log_pixel_noise + 0.007) ** 2  # noqa: E731
    res = tune(f, P0, ("pixel_noise",), steps=4, learning_rate=0.1)
    assert res.stopped == "steps" and res.steps == 4
    assert np.all(np.isfinite(res.history)) and np.all(np.isfinite(res.grad_norms))
    assert res.best_step == 0 and res.history[1] > res.history[0]  # the first Adam step (0.1) overshoots
    assert float(res.params.log_pixel_noise) == 0.0


def test_non_finite_value_and_gradient_are_named_with_their_step():
    # finite at the start, NaN once the first step has lowered the pixel noise
    f = lambda p: jnp.where(p.log_pixel_noise < -0.05, jnp.nan, (p.log_pixel_noise + 1.0) ** 2)  # noqa: E731
    res = tune(f, P0, ("pixel_noise",), steps=5, learning_rate=0.1)
    assert res.stopped == "non-finite value at step 1" and res.steps == 1
    assert res.best_step == 0 and float(res.params.log_pixel_noise) == 0.0  # the last finite parameters

    g = lambda p: jnp.sqrt(jnp.abs(p.log_robust_scale - np.log(3.0)))  # noqa: E731  value 0, gradient inf
    res = tune(g, P0, ("robust_scale",), steps=5, learning_rate=0.1)
    assert res.stopped == "non-finite gradient at step 0" and res.steps == 0
    assert np.isfinite(res.history[0]) and not np.isfinite(res.grad_norms[0])


def test_a_supplied_value_and_grad_replaces_reverse_mode():
    """`tune(None, ..., value_and_grad=)`: what `FinalCorrection` feeds it (a host solve + implicit gradient)."""
    target = 0.5

    def vg(p):
        d = p.log_pixel_noise - target
        zero = jnp.zeros(4)
        return d**2, NoiseParams(2.0 * d, zero + 1.0, zero, zero, zero, jnp.asarray(7.0))  # untrained: ignored

    res = tune(None, P0, ("pixel_noise",), steps=40, learning_rate=0.1, value_and_grad=vg)
    assert res.stopped == "steps" and res.best_loss < 0.01 * res.initial_loss
    assert abs(float(res.params.log_pixel_noise) - target) < 0.1
    np.testing.assert_array_equal(np.asarray(res.params.log_obs_scale), np.zeros(4))
    assert float(res.params.log_robust_scale) == float(P0.log_robust_scale)


def test_validation_selects_the_step_and_never_leaves_a_start_it_cannot_beat():
    """`tune(validate=)`: the kept step is the one of the lowest validation value, the start (step 0) included."""
    train = lambda p: (p.log_pixel_noise - 1.0) ** 2  # noqa: E731  training keeps pulling towards 1
    val_mid = lambda p: float((p.log_pixel_noise - 0.3) ** 2)  # noqa: E731  validation prefers 0.3
    res = tune(train, P0, ("pixel_noise",), steps=20, learning_rate=0.1, validate=val_mid)
    assert res.selected_by == "validation" and len(res.validation_history) == 21
    assert res.best_step == int(np.argmin(res.validation_history)) and 0 < res.best_step < 20
    assert abs(float(res.params.log_pixel_noise) - 0.3) < 0.06  # Adam's steps are ~0.1
    assert res.best_loss == res.history[res.best_step] and res.best_loss > min(res.history)  # not the training best
    val_up = lambda p: float(p.log_pixel_noise ** 2)  # noqa: E731  every move is worse on validation
    res = tune(train, P0, ("pixel_noise",), steps=5, learning_rate=0.1, validate=val_up)
    assert res.best_step == 0 and float(res.params.log_pixel_noise) == 0.0 and res.best_validation == 0.0
    flat = lambda p: 1.0  # noqa: E731  a tie keeps the start
    assert tune(train, P0, ("pixel_noise",), steps=5, learning_rate=0.1, validate=flat).best_step == 0


def test_the_prior_pulls_towards_the_start_relative_to_the_start_value():
    """``prior * |f(p0)| * |d - d0|^2``: with f = (x - 1)^2 (f(p0) = 1) the penalised minimum is 1 / (1 + prior)."""
    f = lambda p: (p.log_pixel_noise - 1.0) ** 2  # noqa: E731
    res = tune(f, P0, ("pixel_noise",), steps=300, learning_rate=0.02, prior=1.0)
    assert abs(float(res.params.log_pixel_noise) - 0.5) < 0.02
    assert res.prior_history[0] == 0.0 and res.prior_history[res.best_step] > 0.2
    res0 = tune(f, P0, ("pixel_noise",), steps=300, learning_rate=0.02)
    assert abs(float(res0.params.log_pixel_noise) - 1.0) < 0.02 and max(res0.prior_history) == 0.0
