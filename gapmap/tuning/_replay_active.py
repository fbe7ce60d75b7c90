"""The replay of a run mapped by an active-set back-end (`ActiveSetEKF`, `ActiveSetSqrtEKF`: the event log's
`Init.backend`), evictions and re-admissions included, in the square-root form of `ActiveSetSqrtEKF`.

Which frame holds which slot, when a frame is evicted or re-admitted, when the factor is compacted, which frames a
bounded correction solves: all of it depends on the log only (the least-recently-used policy sees which frames
each update involves, never a value). `Schedule` finds it by driving the back-end's own bookkeeping
(`ActiveSetSqrtEKF` with its device storage replaced by a record of the operations) through the logged updates
and corrections; the replay then carries out those operations, in fixed shapes, on ``(x (C, 4), marg (C, 4, 4),
S (4 (A + 1), W))`` with the back-end's own kernels (`_active_sqrt.write_block`, `clear_block`,
`compact_factor`; the update `_ekf.update_with_innovation` on the active block, as online). So it is the filter that
ran, not a re-implementation; the numpy covariance form (`active_set`) is the same filter to round-off.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .. import geometry
from .._errors import InputError
from ..estimator import _ekf
from ..estimator._active import _blk
from ..estimator._active_sqrt import ActiveSetSqrtEKF, clear_block, compact_factor, write_block
from ..estimator._observations import Observations

ACTIVE_BACKENDS = ("active_set", "active_sqrt")
_NONE, _EVICT, _COMPACT, _ADMIT = 0, 1, 2, 3


class Schedule(ActiveSetSqrtEKF):
    """`ActiveSetSqrtEKF`'s bookkeeping with no numbers: each storage operation is recorded in ``ops``."""

    def __init__(self, active_frames: int, spare: int = 32):
        ActiveSetSqrtEKF.__bases__[0].__init__(self, 2, np.ones(4), active_frames=2)
        A = max(int(active_frames), 2)
        self.active_frames, self.spare = A, max(int(spare), 1)
        self._slot_frame = np.full(A, -1, np.int64)
        self._stamp = np.zeros(A, np.int64)
        self._P = self._U = self._S = None
        self._colfree = np.ones(A + 1 + self.spare, bool)
        self.compactions = 0
        self.ops: list = []
        self.orders: list[np.ndarray] = []
        self.compact_rows: set[int] = set()  # rows occupied at a compaction: the same each time (when full)
        self._known: set[int] = set()
        self._admitting = -1

    def _evict(self, slot: int) -> None:
        f = int(self._slot_frame[slot])
        self.ops.append((_EVICT, slot + 1, f, 0, False, 0))
        self._slot[f] = -1
        self._slot_frame[slot] = -1
        self.evictions += 1

    def _admit(self, f: int, cov, protect=()) -> None:
        self._admitting = int(f)
        super()._admit(f, cov, protect)

    def _place(self, slot: int, cov) -> None:
        c = self._column()
        f = self._admitting
        self.ops.append((_ADMIT, slot + 1, f, c, f not in self._known, 0))
        self._known.add(f)

    def _compact(self) -> None:
        order, rows = self._compact_order()
        self.orders.append(order)
        self.compact_rows.add(rows)
        self.ops.append((_COMPACT, 0, 0, 0, False, len(self.orders) - 1))

    def _ekf_update(self, i, j, z, R) -> None:
        bi, bj = self._slot[i] + 1, self._slot[j] + 1
        bi[i == 0], bj[j == 0] = 0, 0
        bf = np.full(self.active_frames + 1, -1, np.int64)
        bf[0] = 0
        used = np.flatnonzero(self._slot_frame >= 0)
        bf[used + 1] = self._slot_frame[used]
        self.last_update = (bi, bj, bf)

    def step(self, rows: list[dict], append: bool):
        """The operations and the update's ``(bi, bj, block_frame)`` of one logged update (``rows`` in the
        replay's order)."""
        self.ops, self.last_update = [], None
        obs = Observations.of([r["i"] for r in rows], [r["j"] for r in rows], np.tile([1.0, 0, 0, 0], (len(rows), 1)),
                              np.tile(np.eye(4), (len(rows), 1, 1)))
        self.update(obs, append=np.array([1.0, 0, 0, 0]) if append else None)
        return self.ops, self.last_update

    def correction(self, n: int, pairs: np.ndarray, fixed) -> "ActiveCorrection":
        sel = self._bounded(n, np.asarray(pairs, np.int64).reshape(-1, 2), fixed)
        if sel is None:
            raise InputError(f"event log: the correction at frame {n - 1} has nothing to solve in the active set")
        F, inF, use, sub, loc, held, bound = sel
        used = np.flatnonzero(self._slot_frame >= 0)
        self._reset_columns(used)
        pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
        return ActiveCorrection(jnp.asarray(loc[pairs[use]], jnp.int32).reshape(-1, 2), Selection(
                                tuple(int(f) for f in F), tuple(int(f) for f in sub), tuple(held),
                                tuple(bool(u) for u in use), tuple(int(b) for b in bound),
                                tuple(int(self._slot[b]) + 1 for b in bound), tuple(int(s) + 1 for s in used),
                                tuple(int(self._slot[f]) + 1 for f in F)))


class Selection(NamedTuple):
    """The static selection of one bounded correction (`ActiveSetEKF._bounded`): frames ``F``, ``sub``, the held
    local indices, the pairs ``use``d, the ``bound`` frames and their row blocks (0: evicted), the row blocks of
    every used slot and of F (tuples: hashable)."""

    F: tuple
    sub: tuple
    held: tuple
    use: tuple
    bound: tuple
    bound_blocks: tuple
    used_blocks: tuple
    F_blocks: tuple


class ActiveCorrection(eqx.Module):
    """A bounded correction: ``sub_pairs (m, 2)`` the used pairs in local indices of ``sel.sub``; `Selection`."""

    sub_pairs: jax.Array
    sel: Selection = eqx.field(static=True)


class ActiveSteps(eqx.Module):
    """Per scan step of a `Segment`: ``ops (E, O, 6)`` int (kind, block, frame, column, generic, order index),
    ``block_frame (E, A + 1)`` (-1: free), ``bi, bj (E, K)`` the rows' blocks."""

    ops: jax.Array
    block_frame: jax.Array
    bi: jax.Array
    bj: jax.Array


class ActivePlan(eqx.Module):
    steps: tuple
    corrections: tuple
    orders: jax.Array
    final_blocks: jax.Array  # (C,) each frame's row block at the end (0: evicted or frame 0)
    active_frames: int = eqx.field(static=True)
    spare: int = eqx.field(static=True)
    compact_rows: int = eqx.field(static=True, default=0)  # occupied rows at every compaction


def plan_steps(sched: Schedule, steps: list[dict], K: int) -> ActiveSteps:
    """`ActiveSteps` of one segment's steps (`_replay.build_log`'s), driving ``sched`` through them in order."""
    E = max(len(steps), 1)
    rec, pending = [], getattr(sched, "pending_append", False)  # an append whose update is in the next segment
    for st in steps:
        pending = pending or st["augment"]
        if st["rows"]:
            rec.append(sched.step(st["rows"], pending))
            pending = False
        else:
            rec.append(([], None))
    sched.pending_append = pending
    O = max([len(r[0]) for r in rec] + [1])
    A1 = sched.active_frames + 1
    ops = np.zeros((E, O, 6), np.int64)
    bf = np.full((E, A1), -1, np.int64)
    bi, bj = np.zeros((E, K), np.int32), np.zeros((E, K), np.int32)
    for e, (o, up) in enumerate(rec):
        for m, op in enumerate(o):
            ops[e, m] = [int(v) for v in op]
        if up is not None:
            n = len(up[0])
            bi[e, :n], bj[e, :n], bf[e] = up[0], up[1], up[2]
    return ActiveSteps(jnp.asarray(ops, jnp.int32), jnp.asarray(bf, jnp.int32), jnp.asarray(bi), jnp.asarray(bj))


def run_ops(marg, S, ops, orders, rows: int, gen_std):
    """The recorded storage operations of one step (`Schedule`), unrolled. A masked operation acts on row block 0
    (frame 0: zero rows, and zero it stays), so it changes nothing."""
    for o in range(ops.shape[0]):
        kind, b, f, c, generic, q = (ops[o, m] for m in range(6))
        ev, ad = kind == _EVICT, kind == _ADMIT
        S, m = clear_block(S, jnp.where(ev, b, 0))
        marg = marg.at[f].set(jnp.where(ev, m, marg[f]))
        S = lax.cond(kind == _COMPACT, lambda S: compact_factor(S, orders[q], rows), lambda S: S, S)
        cov = jnp.where(ad & (generic == 0), marg[f], jnp.diag(gen_std**2))
        L = jnp.linalg.cholesky(0.5 * (cov + cov.T))
        S = write_block(S, jnp.where(ad, b, 0), c, jnp.where(ad, L, 0.0))
    return marg, S


def active_update(x, S, block_frame, bi, bj, z, R, mask, iterations: int):
    """The stacked update on the active block (`_ekf.update_with_innovation`, as `ActiveSetSqrtEKF` online)."""
    C = x.shape[0]
    xa = jnp.where((block_frame >= 0)[:, None], x[jnp.maximum(block_frame, 0)], jnp.array([1.0, 0.0, 0.0, 0.0]))
    st = _ekf.FilterState(xa, S, jnp.asarray(block_frame.shape[0], jnp.int32))
    st, inn = _ekf.update_with_innovation(st, bi, bj, z, R, mask, iterations=iterations)
    x = x.at[jnp.where(block_frame > 0, block_frame, C)].set(st.mean, mode="drop")
    return x, st.sqrt_cov, inn


def block_marginals(S, marg, blocks, frames):
    """``(m, 4, 4)`` marginals of ``frames``: their rows of S where ``blocks > 0``, else the kept ``marg``."""
    Sr = S.reshape(S.shape[0] // 4, 4, S.shape[1])[blocks]
    return jnp.where((blocks > 0)[:, None, None], Sr @ jnp.swapaxes(Sr, 1, 2), marg[frames])


def active_correct(x, marg, S, corr: Selection, solve, covariance):
    """The bounded correction (`ActiveSetEKF.correct`) of a static selection: ``solve(x_sub, use)`` gives the sub
    problem's params (held frames fixed), ``covariance(params, use)`` its free frames' ``(4|F|, 4|F|)``."""
    sub, F = np.asarray(corr.sub), np.asarray(corr.F)
    loc = {f: m for m, f in enumerate(corr.sub)}
    lf = np.array([loc[f] for f in corr.F])
    params = solve(x[sub])
    covF = covariance(params)
    if corr.bound:
        B = jnp.mean(block_marginals(S, marg, np.asarray(corr.bound_blocks), np.asarray(corr.bound)), 0)
        covF = covF + jnp.kron(jnp.ones((len(F), len(F))), B)
    covF = 0.5 * (covF + covF.T)
    xF = params[lf]
    x = x.at[F].set(xF.at[:, 1].set(geometry.wrap_angle(xF[:, 1])))
    used = np.asarray(corr.used_blocks)
    Sr = S.reshape(S.shape[0] // 4, 4, S.shape[1])[used]
    D = Sr @ jnp.swapaxes(Sr, 1, 2)
    L = jnp.linalg.cholesky(0.5 * (D + jnp.swapaxes(D, 1, 2)))  # (u, 4, 4), each in its own columns
    r = (4 * used[:, None, None] + np.arange(4)[None, :, None]) + 0 * np.arange(4)[None, None, :]
    c = (4 * used[:, None, None] + np.arange(4)[None, None, :]) + 0 * np.arange(4)[None, :, None]
    S_new = jnp.zeros_like(S).at[r, c].set(L)
    bF = _blk(np.asarray(corr.F_blocks))
    S_new = S_new.at[bF, :].set(0.0).at[np.ix_(bF, bF)].set(jnp.linalg.cholesky(covF))
    return x, marg, S_new


class ActiveState(eqx.Module):
    """The replayed active-set filter at the end: ``mean (C, 4)``, kept marginals ``marg (C, 4, 4)``, the factor
    ``S`` and each frame's row block ``blocks (C,)`` (0: evicted, or frame 0)."""

    mean: jax.Array
    marg: jax.Array
    S: jax.Array
    blocks: jax.Array

    def marginals(self, frames) -> jax.Array:
        """``(m, 4, 4)`` as `ActiveSetEKF.marginals` (frame 0: zero)."""
        frames = np.asarray(frames, np.int64)
        return block_marginals(self.S, self.marg, self.blocks[frames], frames)


def active_plan(sched: Schedule, steps: list, corrections: list, capacity: int) -> ActivePlan:
    """The `ActivePlan` once ``sched`` went through the whole log."""
    orders = np.stack(sched.orders) if sched.orders else np.zeros((1, 4 * (sched.active_frames + 1)), np.int32)
    blocks = np.zeros(capacity, np.int64)
    n = min(len(sched._slot), capacity)
    blocks[:n] = np.where(sched._slot[:n] >= 0, sched._slot[:n] + 1, 0)
    blocks[0] = 0
    if len(sched.compact_rows) > 1:  # cannot happen: a compaction comes with an admission into a full set
        raise InputError(f"event log: compactions of {sorted(sched.compact_rows)} rows; the replay needs one size")
    return ActivePlan(tuple(steps), tuple(corrections), jnp.asarray(orders, jnp.int32), jnp.asarray(blocks, jnp.int32),
                      sched.active_frames, sched.spare, max(sched.compact_rows, default=0))
