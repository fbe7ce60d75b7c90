"""Gradient-based tuning of the noise parameters: Adam (optax) on the log-parameters of a replay objective."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._errors import ConfigError
from ._replay import TUNABLE, NoiseParams, field_name


def parse_tunable(text: str | Sequence[str]) -> tuple[str, ...]:
    """``"pixel_noise,virtual_std"`` -> ``("pixel_noise", "virtual_std")`` (validated against `TUNABLE`)."""
    names = [n.strip() for n in (text.split(",") if isinstance(text, str) else text) if n.strip()]
    bad = [n for n in names if n not in TUNABLE]
    if bad or not names:
        raise ConfigError(f"tune.params: choose from {', '.join(TUNABLE)} (got {', '.join(bad) or 'nothing'})")
    return tuple(dict.fromkeys(names))


def trainable_mask(names: Sequence[str]) -> NoiseParams:
    """A `NoiseParams`-shaped pytree of bools: True for the fields being tuned."""
    chosen = {field_name(n) for n in names}
    return NoiseParams(*(f.name in chosen for f in dataclasses.fields(NoiseParams)))


@dataclass
class TuneResult:
    """``params``: the best parameters seen; ``history``: the objective before every step (and at the end);
    ``initial_loss`` / ``best_loss``; ``grad_norms`` per step; ``steps`` taken; ``stopped``: why the run ended
    (``"steps"``: all steps taken; ``"non-finite value at step k"`` / ``"non-finite gradient at step k"``).
    ``best_step == 0`` with ``stopped == "steps"`` is no failure: no step improved on the start (Adam's first
    steps move every log-parameter by about the learning rate, which overshoots a start already that close to
    the optimum)."""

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


@eqx.filter_jit
def _value_and_grad(objective, d, static):
    """Value and gradient of ``objective(combine(d, static))`` in ``d``: compiled once per objective (a static
    argument, by identity) and trainable set, so tuning again from another start reuses the program."""
    return jax.value_and_grad(lambda d_: objective(eqx.combine(d_, static)))(d)


def tune(objective: Callable[[NoiseParams], jax.Array], p0: NoiseParams, trainable: Sequence[str],
         steps: int = 40, learning_rate: float = 0.1, max_log_change: float = 4.0,
         callback: Callable[[int, float], None] | None = None,
         value_and_grad: Callable[[NoiseParams], tuple] | None = None) -> TuneResult:
    """Minimise ``objective(p)`` over the ``trainable`` fields of ``p`` by Adam.

    The log-parameters move by about ``learning_rate`` per step and stay within ``+-max_log_change`` of ``p0``
    (a box projection: the noise model is kept physically sensible even where the objective is flat). A
    non-finite value or gradient ends the run; the best parameters seen are returned.

    ``value_and_grad``: ``p -> (value, gradient as a NoiseParams)`` supplied by the caller instead of reverse mode
    through ``objective`` (e.g. `FinalCorrection.value_and_grad`: a host solve and the implicit function theorem);
    ``objective`` is then unused (pass None).
    """
    if steps < 0 or learning_rate <= 0 or max_log_change <= 0:
        raise ConfigError("tune: steps >= 0, learning_rate > 0 and max_log_change > 0 are required")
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

    opt = optax.adam(learning_rate)

    @jax.jit
    def apply(d, g, s):
        upd, s = opt.update(g, s, d)
        d = optax.apply_updates(d, upd)
        return jax.tree.map(jnp.clip, d, lo, hi), s

    d, state = diff0, opt.init(diff0)
    history, gnorms = [], []
    best, best_d, best_step = np.inf, diff0, 0
    stopped = "steps"
    for k in range(int(steps) + 1):
        v, g = vg(d)
        v = float(v)
        gn = float(optax.tree.norm(g))
        history.append(v)
        gnorms.append(gn)
        if callback is not None:
            callback(k, v)
        if not (np.isfinite(v) and np.isfinite(gn)):
            stopped = f"non-finite {'value' if not np.isfinite(v) else 'gradient'} at step {k}"
            break
        if v < best:
            best, best_d, best_step = v, d, k
        if k == int(steps):
            break
        d, state = apply(d, g, state)
    return TuneResult(eqx.combine(best_d, static), p0, history, gnorms, history[0], float(best), best_step,
                      len(history) - 1, trainable, stopped)
