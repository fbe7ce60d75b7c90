"""`ActiveSetSqrtEKF`: the active-set EKF of `ActiveSetEKF` in square-root form, its update the dense filter's.

The same filter (least-recently-used active set, evicted frames keep their marginal, re-admitted uncorrelated,
the bounded correction: `_active.py`'s docstring), the same bookkeeping (`ActiveSetEKF`'s, inherited); only the
storage of the active covariance differs: a square-root factor ``S`` on the device, ``P = S S^T``, updated by
the dense filter's own jit-compiled update (`_ekf.update`, the block Potter form) with the slots as its frames.

Static shapes: ``S`` is ``(4 (A + 1), W)`` from the first frame, ``A = active_frames``; row block 0 is frame 0
(zero rows, the identity held exactly, as in the dense filter), row block ``s + 1`` the active slot ``s``. So
the online loop compiles each kernel once (the update once per row count: 1 and ``max_rows``).

Why more columns than rows (``W = 4 (A + 1 + spare)``): a frame is admitted, uncorrelated with the rest, by
writing the factor of its covariance into a column block that is zero in every row (the dense filter's
augmentation). Evicting a frame zeroes its rows (marginalising out, in square-root form) but frees no column,
since the update mixes columns. The ``spare`` column blocks absorb admissions; when none is left, `_compact`
re-factors ``S`` by one QR (``S^T = Q R``, ``S <- R^T``, the occupied rows first, so every column past their
count is exactly zero): one ``O((4A)^2 W)`` step every ``spare`` or so admissions. ``spare`` trades the update's
cost (its passes read all ``W`` columns) against how often that step runs.

Means stay on the host (as `ActiveSetEKF`'s: every frame's, ``(N, 4)``); an update sends the active slots'
``(A + 1, 4)`` and reads them back.
"""

from __future__ import annotations

from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from . import _ekf
from ._active import ActiveSetEKF, _blk
from ._dense import _psd_chol
from ._observations import Observations

_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def write_block(S: jax.Array, row, col, L: jax.Array) -> jax.Array:
    """``S`` with row block ``row`` zero but for ``L (4, 4)`` in column block ``col`` (an admission)."""
    r = jnp.zeros((4, S.shape[1]), S.dtype)
    r = jax.lax.dynamic_update_slice(r, L.astype(S.dtype), (jnp.int32(0), 4 * jnp.int32(col)))
    return jax.lax.dynamic_update_slice(S, r, (4 * jnp.int32(row), jnp.int32(0)))


def clear_block(S: jax.Array, row):
    """``(S with row block ``row`` zero, that block's marginal (4, 4))``: marginalising the frame out."""
    r = jax.lax.dynamic_slice(S, (4 * jnp.int32(row), jnp.int32(0)), (4, S.shape[1]))
    return jax.lax.dynamic_update_slice(S, jnp.zeros_like(r), (4 * jnp.int32(row), jnp.int32(0))), r @ r.T


def compact_factor(S: jax.Array, order: jax.Array, rows: int) -> jax.Array:
    """An equal factor (``S' S'^T = S S^T``) whose columns past ``rows`` are zero: ``order`` puts the ``rows``
    rows in use first (the others are zero). The QR of those rows' transpose (full column rank: a differentiable
    QR, unlike one of all rows) gives ``S'[order[:rows], :rows] = R^T``."""
    keep = order[:rows]
    R = jnp.linalg.qr(S[keep].T, mode="r")  # (rows, rows): R^T R = S_keep S_keep^T
    return jnp.zeros_like(S).at[keep, :rows].set(R.T)


_write_block = jax.jit(write_block, donate_argnums=0)
_clear_block = jax.jit(clear_block, donate_argnums=0)
_compact = jax.jit(compact_factor, donate_argnums=0, static_argnums=2)


@jax.jit
def _blocks(S: jax.Array, rows: jax.Array, ref: jax.Array):
    """``(Pii (M, 4, 4), Pik (M, 4, 4), Pkk (4, 4))`` of the row blocks ``rows (M,)`` and ``ref`` (static M)."""
    Sr = S.reshape(S.shape[0] // 4, 4, S.shape[1])
    So, Sk = Sr[rows], Sr[ref]
    return So @ jnp.swapaxes(So, 1, 2), So @ Sk.T, Sk @ Sk.T


class ActiveSetSqrtEKF(ActiveSetEKF):
    """`ActiveSetEKF` (same arguments) with the active covariance a device square-root factor updated by
    `_ekf.update` (see the module docstring); ``spare``: extra column blocks (admissions between two QR
    compactions). ``capacity`` and ``pending_rank`` are ignored: the active set has its full size at once."""

    name: ClassVar[str] = "active_sqrt"

    def __init__(self, capacity: int, generic_std, iterations: int = 1, max_rows: int = 6, search_rows: int = 10,
                 active_frames: int = 384, covariance_frames: int = 2048, pending_rank: int = 0, spare: int = 32):
        super().__init__(2, generic_std, iterations, max_rows, search_rows, 2, covariance_frames, 0)
        A = max(int(active_frames), 2)
        self.active_frames = A
        self.spare = max(int(spare), 1)
        self._slot_frame = np.full(A, -1, np.int64)
        self._stamp = np.zeros(A, np.int64)
        self._P = self._U = None  # the covariance form's storage: unused
        self._S = jax.device_put(np.zeros((4 * (A + 1), 4 * (A + 1 + self.spare))))
        self._colfree = np.ones(A + 1 + self.spare, bool)  # column blocks that are zero in every row
        self._count = jax.device_put(np.int32(A + 1))
        self.compactions = 0

    # ------------------------------------------------------------------------------ storage primitives
    def _grow_slots(self) -> bool:
        return False

    def _flush(self) -> None:
        return None

    def _host_S(self) -> np.ndarray:
        return np.asarray(self._S)

    def _evict(self, slot: int) -> None:
        f = int(self._slot_frame[slot])
        self._S, marg = _clear_block(self._S, np.int32(slot + 1))
        self._marg[f] = np.asarray(marg)
        self._slot[f] = -1
        self._slot_frame[slot] = -1
        self.evictions += 1

    def _column(self) -> int:
        """A free column block for an admission (taken), after a compaction when none is left (host only)."""
        free = np.flatnonzero(self._colfree)
        if not len(free):
            self._compact()
            free = np.flatnonzero(self._colfree)
        c = int(free[0])
        self._colfree[c] = False
        return c

    def _compact_order(self) -> tuple[np.ndarray, int]:
        """The rows' order of a compaction (occupied row blocks first) and how many rows are occupied; the free
        columns after it (host only)."""
        occ = np.zeros(self.active_frames + 1, bool)
        occ[1:] = self._slot_frame >= 0
        blocks = np.concatenate([np.flatnonzero(occ), np.flatnonzero(~occ)])
        self._colfree[:] = True
        self._colfree[: int(occ.sum())] = False
        self.compactions += 1
        return _blk(blocks).astype(np.int32), 4 * int(occ.sum())

    def _reset_columns(self, slots) -> None:
        """After `_reset` of the slots ``slots``: each holds its own column block (host only)."""
        self._colfree[:] = True
        self._colfree[np.asarray(list(slots), np.int64) + 1] = False

    def _place(self, slot: int, cov: np.ndarray) -> None:
        c = self._column()
        self._S = _write_block(self._S, np.int32(slot + 1), np.int32(c), _psd_chol(np.asarray(cov, np.float64)))

    def _compact(self) -> None:
        self._S = _compact(self._S, *self._compact_order())

    def _reset(self, blocks: dict, joint=None) -> None:
        """A new factor, built on the host: each block's factor in its own slot's columns (disjoint columns, so no
        cross terms); ``joint``'s factor over its slots' columns."""
        S = np.zeros(self._S.shape)
        for s, blk in blocks.items():
            b = _blk([s + 1])
            S[np.ix_(b, b)] = _psd_chol(np.asarray(blk, np.float64))
        if joint is not None:
            slots, cov = np.asarray(joint[0], np.int64), np.asarray(joint[1], np.float64)
            b = _blk(slots + 1)
            S[b, :] = 0.0
            S[np.ix_(b, b)] = _psd_chol(cov)
        self._reset_columns(set(blocks) | (set() if joint is None else set(np.asarray(joint[0]).tolist())))
        self._S = jax.device_put(S)

    def _sub(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        rows, cols = np.asarray(rows, np.int64) + 4, np.asarray(cols, np.int64) + 4
        if len(rows) == 4 and len(cols) == 4 and rows[0] % 4 == 0 and cols[0] % 4 == 0:
            _, Pik, _ = _blocks(self._S, np.array([rows[0] // 4], np.int32), np.int32(cols[0] // 4))
            return np.asarray(Pik)[0]
        S = self._host_S()
        return S[rows] @ S[cols].T

    def _diagonal(self, slots) -> dict:
        slots = np.asarray(slots, np.int64)
        S = self._host_S().reshape(self.active_frames + 1, 4, -1)[slots + 1]
        D = S @ np.swapaxes(S, 1, 2)
        return {int(s): D[m] for m, s in enumerate(slots)}

    def _ekf_update(self, i, j, z, R) -> None:
        bi, bj = self._slot[i] + 1, self._slot[j] + 1  # row blocks; frame 0 (slot -1): block 0, zero rows
        bi[i == 0], bj[j == 0] = 0, 0
        used = np.flatnonzero(self._slot_frame >= 0)
        fr = self._slot_frame[used]
        xa = np.tile(_IDENTITY, (self.active_frames + 1, 1))
        xa[used + 1] = self._x[fr]
        K = 1 if len(i) <= 1 else max(self.max_rows, len(i))
        b = Observations(bi.astype(np.int32), bj.astype(np.int32), z, R, np.ones(len(i), bool)).padded(K)
        st = _ekf.update(_ekf.FilterState(jax.device_put(xa), self._S, self._count), b.i, b.j, b.z, b.R, b.mask,
                         iterations=self.iterations)
        self._S, self._count = st.sqrt_cov, st.count  # every leaf was donated
        self._x[fr] = np.asarray(st.mean)[used + 1]

    def _pair_blocks(self, ref: int, others: np.ndarray):
        M = len(others)
        so, sk = self._slot[others], self._slot[ref]
        rows = np.where((so >= 0) & (others > 0), so + 1, 0).astype(np.int32)
        bk = np.int32(sk + 1 if (sk >= 0 and ref > 0) else 0)
        Pii, Pik = np.zeros((M, 4, 4)), np.zeros((M, 4, 4))
        Pkk = None
        m = self.search_rows
        for a in range(0, max(M, 1), m):
            chunk = np.zeros(m, np.int32)
            n = len(rows[a : a + m])
            chunk[:n] = rows[a : a + m]
            pii, pik, pkk = jax.device_get(_blocks(self._S, chunk, bk))
            Pii[a : a + n], Pik[a : a + n], Pkk = pii[:n], pik[:n], pkk
        ev = (so < 0) & (others > 0)
        Pii[ev] = self._marg[others[ev]]
        if ref > 0 and sk < 0:
            Pkk = self._marg[ref].copy()
        return Pii, Pik, (np.zeros((4, 4)) if ref <= 0 else Pkk)

    def marginals(self, frames) -> np.ndarray:
        frames = np.asarray(frames, np.int64).reshape(-1)
        return self._pair_blocks(0, frames)[0] if len(frames) else np.zeros((0, 4, 4))

    # ------------------------------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        return {**self._bookkeeping(), "S": self._host_S().copy(), "colfree": self._colfree.copy(),
                "compactions": self.compactions}

    def load_state_dict(self, d: dict) -> None:
        self._load_bookkeeping(d)
        self._S = jax.device_put(np.array(d["S"], np.float64, copy=True))
        self._colfree = np.array(d["colfree"], bool, copy=True)
        self.compactions = int(d.get("compactions", 0))
