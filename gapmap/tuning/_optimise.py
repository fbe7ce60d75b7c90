"""Gradient-based tuning of the noise parameters: Adam (optax) on the log-parameters of a replay objective."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._schema import check
from ._replay import NoiseParams, field_name


def parse_tunable(text: str | Sequence[str]) -> tuple[str, ...]:
    """``"pixel_noise,virtual_std"`` -> ``("pixel_noise", "virtual_std")`` (names declared for ``tune.params``)."""
    text = check("tune.params", text if isinstance(text, str) else ",".join(text))
    return tuple(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))


def trainable_mask(names: Sequence[str]) -> NoiseParams:
    """A `NoiseParams`-shaped pytree of bools: True for the fields being tuned."""
    chosen = {field_name(n) for n in names}
    return NoiseParams(*(f.name in chosen for f in dataclasses.fields(NoiseParams)))


@dataclass
class TuneResult:
    """``params``: the parameters of the SELECTED step ``best_step``; ``history``: the training objective before
    every step (and at the end); ``initial_loss`` = ``history[0]``; ``best_loss`` = ``history[best_step]``;
    ``grad_norms`` per step; ``steps`` taken; ``stopped``: why the run ended (``"steps"``: all steps taken;
    ``"non-finite value at step k"`` / ``"non-finite gradient at step k"``).

    ``selected_by``: ``"training"`` (the step of the lowest training objective, prior included) or
    ``"validation"`` (the lowest ``validation_history`` value, the validation objective at every step's
    parameters; step 0, the start, included, and a later step only when strictly lower: the selected values are
    never worse than the start ON VALIDATION). ``prior_history``: the prior's penalty at every step (zeros without
    one). ``path``: the parameters of every finite step (``path[best_step] == params``). ``best_step == 0`` with
    ``stopped == "steps"`` is no failure: no step improved on the start. ``step_seconds``: wall time of each
    evaluation of the value and gradient (the first includes compilation; validation not included)."""

    params: NoiseParams
    initial: NoiseParams
    history: list[float]
    grad_norms: list[float]
    initial_loss: float
    best_loss: float
    best_step: int
    steps: int
    trainable: tuple[str, ...] = field(default_factory=tuple)
    stopped: str = "steps"
    selected_by: str = "training"
    validation_history: list[float] = field(default_factory=list)
    prior_history: list[float] = field(default_factory=list)
    path: list[NoiseParams] = field(default_factory=list)
    step_seconds: list[float] = field(default_factory=list)

    @property
    def best_validation(self) -> float | None:
        return self.validation_history[self.best_step] if self.validation_history else None


@eqx.filter_jit
def _value_and_grad(objective, d, static):
    """Value and gradient of ``objective(combine(d, static))`` in ``d``: compiled once per objective (a static
    argument, by identity) and trainable set, so tuning again from another start reuses the program."""
    return jax.value_and_grad(lambda d_: objective(eqx.combine(d_, static)))(d)


def tune(objective: Callable[[NoiseParams], jax.Array], p0: NoiseParams, trainable: Sequence[str],
         steps: int = 40, learning_rate: float = 0.1, max_log_change: float = 4.0,
         callback: Callable[[int, float], None] | None = None,
         value_and_grad: Callable[[NoiseParams], tuple] | None = None,
         validate: Callable[[NoiseParams], float] | None = None, prior: float = 0.0) -> TuneResult:
    """Minimise ``objective(p)`` over the ``trainable`` fields of ``p`` by Adam.

    The log-parameters move by about ``learning_rate`` per step and stay within ``+-max_log_change`` of ``p0``
    (a box projection: the noise model is kept physically sensible even where the objective is flat). A
    non-finite value or gradient ends the run.

    ``value_and_grad``: ``p -> (value, gradient as a NoiseParams)`` supplied by the caller instead of reverse mode
    through ``objective`` (e.g. `FinalCorrection.value_and_grad`: a host solve and the implicit function theorem);
    ``objective`` is then unused (pass None).

    ``validate``: ``p -> float``, an objective of surveys NOT tuned on, evaluated at the start and after every
    step; the parameters returned are those of its lowest value (ties keep the earlier step, so the start unless a
    step is strictly better): early stopping by validation, never worse than the start on it. Without it, the
    step of the lowest training objective.

    ``prior`` (>= 0): a Gaussian prior on the trained log-parameters around their start, added to the minimised
    objective as ``prior * |objective(p0)| * sum (d - d0)^2`` (relative to the start's value, so one weight fits
    objectives of any unit: ``prior = 1e-3`` makes a move of 1 log unit (e ~ 2.7x) cost 0.1 % of the objective).
    """
    for key, value in (("steps", steps), ("learning_rate", learning_rate), ("max_log_change", max_log_change),
                       ("prior", prior)):
        check(f"tune.{key}", value)
    trainable = tuple(trainable)
    mask = trainable_mask(trainable)
    diff0, static = eqx.partition(p0, mask)
    lo = jax.tree.map(lambda a: a - max_log_change, diff0)
    hi = jax.tree.map(lambda a: a + max_log_change, diff0)

    if value_and_grad is None:
        vg = lambda d: _value_and_grad(objective, d, static)  # noqa: E731
    else:
        def vg(d):
            v, g = value_and_grad(eqx.combine(d, static))
            return v, eqx.partition(g, mask)[0]

    @jax.jit
    def penalty(d, weight):
        """``(weight * sum (d - d0)^2, its gradient)``."""
        sq = sum(jnp.sum((a - b) ** 2) for a, b in zip(jax.tree.leaves(d), jax.tree.leaves(diff0)))
        return weight * sq, jax.tree.map(lambda a, b: 2.0 * weight * (a - b), d, diff0)

    opt = optax.adam(learning_rate)

    @jax.jit
    def apply(d, g, s):
        upd, s = opt.update(g, s, d)
        d = optax.apply_updates(d, upd)
        return jax.tree.map(jnp.clip, d, lo, hi), s

    d, state = diff0, opt.init(diff0)
    history, gnorms, vhist, phist, chosen, seconds = [], [], [], [], [], []
    weight = 0.0
    stopped = "steps"
    for k in range(int(steps) + 1):
        t0 = time.perf_counter()
        v, g = vg(d)
        v = float(v)
        g = jax.block_until_ready(g)
        seconds.append(time.perf_counter() - t0)
        if k == 0 and prior > 0 and np.isfinite(v):
            weight = float(prior) * abs(v)
        pv, pg = penalty(d, weight)
        g = jax.tree.map(jnp.add, g, pg)
        gn = float(optax.tree.norm(g))
        history.append(v)
        phist.append(float(pv))
        gnorms.append(gn)
        if callback is not None:
            callback(k, v)
        if not (np.isfinite(v) and np.isfinite(gn)):
            stopped = f"non-finite {'value' if not np.isfinite(v) else 'gradient'} at step {k}"
            break
        chosen.append(d)
        if validate is not None:
            vv = float(validate(eqx.combine(d, static)))
            vhist.append(vv if np.isfinite(vv) else np.inf)
        if k == int(steps):
            break
        d, state = apply(d, g, state)
    # the selection: the first minimum (np.argmin: ties go to the earlier step, step 0 = the start first)
    score = vhist if validate is not None else [h + q for h, q in zip(history, phist)][: len(chosen)]
    best_step = int(np.argmin(score)) if chosen else 0
    best_d = chosen[best_step] if chosen else diff0
    return TuneResult(eqx.combine(best_d, static), p0, history, gnorms, history[0],
                      float(history[best_step]) if chosen else float("nan"), best_step, len(history) - 1, trainable,
                      stopped, "validation" if validate is not None else "training", vhist, phist,
                      [eqx.combine(c, static) for c in chosen], seconds)
