"""`ActiveSetEKF`: the EKF of `DenseEKF` held on a bounded ACTIVE SET of frames, for surveys of 10,000+ frames.

Why it is exact where the search looks: for a Gaussian, the marginal of a set A of frames after an observation
of frames in A depends only on the marginal of A before it (conditioning on ``z = h(x_A) + v``), and in
covariance form marginalising a frame out is deleting its rows. So an EKF that keeps the joint covariance of the
frames in A only, and drops (evicts) a frame from A by deleting it, gives for A exactly the means and joint
covariance the full EKF has, as long as no later observation involves an evicted frame. A is the least
recently used frames (appended or observed; a search does not count), at most ``active_frames``: on a lawnmower
every side link goes back at most two tracks, so A >= two tracks (the dive preset: 2 x 173 frames) keeps every
consecutive and side-link update, and every search block of those frames, equal to `DenseEKF`'s up to round-off.

An evicted frame keeps its mean and its marginal at eviction (marginals only shrink as links are added, so it
is a conservative bound, as in the exactly sparse delayed-state filters). It is approximate only when it is
used again (a revisit after a jump or a crossing line): a search block of an evicted frame is its kept marginal
with zero cross-covariance with ``ref``; an update row involving it first re-admits it at its kept mean and
marginal, uncorrelated with A. Its mean does not follow later updates (the dense EKF moves every correlated
frame a little at each loop closure); the final correction (`set_trajectory` after `correct_trajectory`) puts
every frame back.

State: ``x (N, 4)`` every frame's mean (angles wrapped), ``marg (N, 4, 4)`` kept marginals, ``P (4S, 4S)`` the
joint covariance of the S slots of A (frame-major 4x4 blocks, lower triangle kept; a free slot's rows are zero),
``slot_frame (S,)`` (-1: free), ``stamp (S,)`` last use. Frame 0 is the identity with zero covariance and never
takes a slot. Cost per update with K rows: O((4S)^2 4K) (one in-place SYRK, memory-bound), independent of the
survey length; memory O(S^2 + N).

Correction (bounded): the paper's symmetric-transfer correction (`correct_trajectory`, the problem's options, as
`DenseEKF`) over the real links with an end in A, the frames at their other end held (the virtual links are
simply not in it: dropped); the solved frames' joint covariance is the solver's, plus the held boundary's mean
marginal as a common-mode term (the solve is relative to the boundary; the dense EKF's is relative to frame 0).
Cost and memory are bounded by A, not by the survey. The full correction over every pair is the caller's, at the
end: `set_trajectory(params, marginals)`.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np
from scipy.linalg import blas, cho_factor, cho_solve, lapack

from .._errors import GapmapError
from ..geometry import host
from ._backend import Backend, CorrectionOutcome, CorrectionProblem, SearchResult
from ._blocks import centre_d2, mutual_information
from .correction import correct_trajectory
from ._observations import Observations

_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def _blk(a: np.ndarray) -> np.ndarray:
    """Scalar indices ``(4 len(a),)`` of the 4x4 blocks of slots / frames ``a``."""
    return (4 * np.asarray(a, np.int64)[:, None] + np.arange(4)).reshape(-1)


class ActiveSetEKF(Backend):
    """The EKF on a least-recently-used active set (see the module docstring).

    ``capacity``: initial slots (doubles up to ``active_frames``); ``generic_std (4,)``: std of an appended frame;
    ``iterations``: iterated-EKF passes per update (as `DenseEKF`); ``max_rows``, ``search_rows``: accepted for
    the `DenseEKF` signature (no static shapes here); ``active_frames``: the most frames held jointly (memory
    ``(4 active_frames)^2`` float64: 19 MB at 384); ``covariance_frames``: `covariance` refuses surveys above it
    (a dense 4n x 4n output); ``pending_rank``: columns of deferred downdates kept before they are applied to P
    (0, the default: every update applies its own; measured at 384 active frames on the loaded 2-core machine,
    256 deferred columns made the update slower, median 106 vs 67 ms, as the column reads copy U's rows).
    """

    name: ClassVar[str] = "active_set"

    @classmethod
    def config_options(cls, filter_cfg: dict) -> dict:
        """``filter.active_frames`` (the declared default when absent)."""
        from .._schema import section_defaults

        return {"active_frames": int({**section_defaults("filter"), **filter_cfg}["active_frames"])}

    def __init__(self, capacity: int, generic_std, iterations: int = 1, max_rows: int = 6, search_rows: int = 10,
                 active_frames: int = 384, covariance_frames: int = 2048, pending_rank: int = 0):
        self.generic_std = np.asarray(generic_std, np.float64).reshape(4)
        self.iterations = max(int(iterations), 1)
        self.max_rows, self.search_rows = int(max_rows), int(search_rows)
        self.active_frames = max(int(active_frames), 2)
        self.covariance_frames = int(covariance_frames)
        S = min(max(int(capacity), 2), self.active_frames)
        self._n = 1
        self._x = np.tile(_IDENTITY, (max(int(capacity), 2), 1))
        self._marg = np.zeros((len(self._x), 4, 4))
        self._slot = np.full(len(self._x), -1, np.int64)  # frame -> slot (-1: evicted, or frame 0)
        self._P = np.zeros((4 * S, 4 * S), order="F")
        # deferred downdates: the covariance is P - U[:, :r] U[:, :r]^T; U is applied to P (one rank-r SYRK) only
        # when full, so an update writes 4K columns instead of reading and writing all of P
        self.pending_rank = max(int(pending_rank), 0)
        self._U = np.zeros((4 * S, self.pending_rank), order="F")
        self._r = 0
        self._slot_frame = np.full(S, -1, np.int64)
        self._stamp = np.zeros(S, np.int64)
        self._clock = 0
        self.evictions = 0  # frames dropped from the active set (a report's figures)
        self.readmissions = 0  # evicted frames an update used again (approximate: uncorrelated with A)
        self.corrections = 0

    # ------------------------------------------------------------------------------------- bookkeeping
    @property
    def count(self) -> int:
        return self._n

    @property
    def active(self) -> np.ndarray:
        """Frames in the active set (ascending)."""
        return np.sort(self._slot_frame[self._slot_frame >= 0])

    def _grow_frames(self, n: int) -> None:
        if n <= len(self._x):
            return
        m = max(n, 2 * len(self._x))
        x, marg, slot = np.tile(_IDENTITY, (m, 1)), np.zeros((m, 4, 4)), np.full(m, -1, np.int64)
        h = self._n
        x[:h], marg[:h], slot[:h] = self._x[:h], self._marg[:h], self._slot[:h]
        self._x, self._marg, self._slot = x, marg, slot

    def _grow_slots(self) -> bool:
        S = len(self._slot_frame)
        if S >= self.active_frames:
            return False
        T = min(2 * S, self.active_frames)
        self._flush()
        self._U = np.zeros((4 * T, self.pending_rank), order="F")
        P = np.zeros((4 * T, 4 * T), order="F")
        P[: 4 * S, : 4 * S] = self._P
        self._P = P
        self._slot_frame = np.concatenate([self._slot_frame, np.full(T - S, -1, np.int64)])
        self._stamp = np.concatenate([self._stamp, np.zeros(T - S, np.int64)])
        return True

    def _flush(self) -> None:
        """Apply the deferred downdates: ``P <- P - U U^T`` (lower triangle)."""
        if self._r:
            self._P = blas.dsyrk(-1.0, self._U[:, : self._r], beta=1.0, c=self._P, lower=1, overwrite_c=1)
            self._r = 0

    def _touch(self, frames) -> None:
        s = self._slot[np.asarray(frames, np.int64)]
        s = s[s >= 0]
        if len(s):
            self._clock += 1
            self._stamp[s] = self._clock

    def _evict(self, slot: int) -> None:
        """Marginalise the slot's frame out (covariance form: delete it), keeping its marginal."""
        f = int(self._slot_frame[slot])
        b = _blk([slot])
        self._marg[f] = self._sub(b, b)
        self._P[b, :] = 0.0
        self._P[:, b] = 0.0
        self._U[b, :] = 0.0
        self._slot[f] = -1
        self._slot_frame[slot] = -1
        self.evictions += 1

    def _admit(self, f: int, cov: np.ndarray, protect=()) -> None:
        """Give frame ``f`` a slot with covariance ``cov (4, 4)``, uncorrelated with the active set (evicting the
        least recently used frame outside ``protect`` when full)."""
        free = np.flatnonzero(self._slot_frame < 0)
        if not len(free) and self._grow_slots():
            free = np.flatnonzero(self._slot_frame < 0)
        if not len(free):
            order = np.argsort(self._stamp, kind="stable")
            keep = set(int(p) for p in protect)
            slot = next(int(s) for s in order if int(self._slot_frame[s]) not in keep)
            self._evict(slot)
        else:
            slot = int(free[0])
        self._place(slot, cov)
        self._slot[f] = slot
        self._slot_frame[slot] = f
        self._clock += 1
        self._stamp[slot] = self._clock

    def _place(self, slot: int, cov: np.ndarray) -> None:
        """Write ``cov (4, 4)`` as the free ``slot``'s block (its cross-covariances are zero already)."""
        b = _blk([slot])
        self._P[np.ix_(b, b)] = cov

    def _reset(self, blocks: dict, joint=None) -> None:
        """Replace the active covariance by the diagonal ``blocks {slot: (4, 4)}`` and, when given, ``joint =
        (slots (m,), cov (4m, 4m))`` over those slots (zero between anything else)."""
        self._r = 0
        self._P[:] = 0.0
        for s, blk in blocks.items():
            b = _blk([s])
            self._P[np.ix_(b, b)] = blk
        if joint is not None:
            bs = _blk(joint[0])
            self._P[np.ix_(bs, bs)] = joint[1]

    def _sub(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """``P[rows][:, cols]`` (scalar indices) of the symmetric P, whose LOWER triangle alone is kept (`dsyrk`)."""
        rows, cols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
        out = np.where(rows[:, None] >= cols[None, :], self._P[np.ix_(rows, cols)], self._P[np.ix_(cols, rows)].T)
        if self._r:
            out -= self._U[rows, : self._r] @ self._U[cols, : self._r].T
        return out

    def _diagonal(self, slots) -> dict:
        """``{slot: (4, 4)}`` the active blocks of ``slots``."""
        return {int(s): self._sub(_blk([s]), _blk([s])) for s in slots}

    def _block(self, f: int) -> np.ndarray:
        """``(4, 4)`` frame f's marginal: its active block, its kept marginal, or zero (frame 0)."""
        s = self._slot[f]
        if s < 0:
            return self._marg[f].copy()
        b = _blk([s])
        return self._sub(b, b)

    # ------------------------------------------------------------------------------------------ filter
    def means(self) -> np.ndarray:
        return self._x[: self._n].copy()

    def set_mean(self, k: int, x) -> None:
        self._x[int(k)] = np.asarray(x, np.float64).reshape(4)

    def update(self, obs: Observations, append=None) -> None:
        """The iterated EKF (as `_ekf.update`) on the active set; rows of frames outside it re-admit them first."""
        o = obs.valid()
        i, j = np.asarray(o.i, np.int64), np.asarray(o.j, np.int64)
        frames = np.unique(np.concatenate([i, j]))
        frames = frames[frames > 0]
        self._touch(frames[frames < self._n])
        if append is not None:
            k = self._n
            self._grow_frames(k + 1)
            self._x[k] = np.asarray(append, np.float64).reshape(4)
            self._x[k, 1] = host.wrap_angle(self._x[k, 1])
            self._n = k + 1
            self._admit(k, np.diag(self.generic_std**2), protect=frames)
        if len(o) == 0:
            return
        if int(frames.max(initial=0)) >= self._n:
            raise GapmapError(f"update: an observation involves frame {int(frames.max())} of {self._n} held")
        for f in frames:
            if self._slot[f] < 0:
                self._admit(int(f), self._marg[f], protect=frames)
                self.readmissions += 1
        self._touch(frames)
        self._ekf_update(i, j, np.asarray(o.z, np.float64), np.asarray(o.R, np.float64))

    def _ekf_update(self, i, j, z, R) -> None:
        K = len(i)
        si, sj = self._slot[i], self._slot[j]  # -1 for frame 0: no covariance, its mean fixed
        si[i == 0], sj[j == 0] = -1, -1
        P = self._P
        n4 = P.shape[0]
        x0i, x0j = self._x[i].copy(), self._x[j].copy()
        xi, xj = x0i, x0j
        # columns of P of the involved slots: P H^T is built from them only
        cols_i = np.where(si[:, None] >= 0, 4 * np.maximum(si, 0)[:, None] + np.arange(4), -1)
        cols_j = np.where(sj[:, None] >= 0, 4 * np.maximum(sj, 0)[:, None] + np.arange(4), -1)
        every = np.arange(n4)
        Pc_i = np.where(cols_i.reshape(-1)[None] >= 0, self._sub(every, np.maximum(cols_i, 0).reshape(-1)),
                        0.0).reshape(n4, K, 4)
        Pc_j = np.where(cols_j.reshape(-1)[None] >= 0, self._sub(every, np.maximum(cols_j, 0).reshape(-1)),
                        0.0).reshape(n4, K, 4)
        rows_i, rows_j = np.maximum(cols_i, 0), np.maximum(cols_j, 0)
        Rbig = np.zeros((4 * K, 4 * K))
        for m in range(K):
            Rbig[4 * m : 4 * m + 4, 4 * m : 4 * m + 4] = R[m]
        for it in range(self.iterations):
            Ji, Jj = host.relative_jacobians(xi, xj)
            Ji[si < 0], Jj[sj < 0] = 0.0, 0.0
            y = (host.difference(z, host.relative(xi, xj)) - np.einsum("kab,kb->ka", Ji, host.difference(x0i, xi))
                 - np.einsum("kab,kb->ka", Jj, host.difference(x0j, xj))).reshape(-1)
            G = (np.einsum("nkb,kab->nka", Pc_i, Ji) + np.einsum("nkb,kab->nka", Pc_j, Jj)).reshape(n4, 4 * K)
            # H P H^T from the rows of G at the involved slots (frame 0's rows: Ji = 0, so they add nothing)
            Gi = G[rows_i.reshape(-1)].reshape(K, 4, 4 * K)
            Gj = G[rows_j.reshape(-1)].reshape(K, 4, 4 * K)
            HG = (np.einsum("kab,kbn->kan", Ji, Gi) + np.einsum("kab,kbn->kan", Jj, Gj)).reshape(4 * K, 4 * K)
            Sig = 0.5 * (HG + HG.T) + Rbig
            cf = cho_factor(Sig, lower=True)
            u = cho_solve(cf, y)
            if it + 1 < self.iterations:
                dx_i = np.where(si[:, None] >= 0, Gi.reshape(K, 4, 4 * K) @ u, 0.0)
                dx_j = np.where(sj[:, None] >= 0, Gj.reshape(K, 4, 4 * K) @ u, 0.0)
                xi, xj = x0i + dx_i, x0j + dx_j
                xi[:, 1], xj[:, 1] = host.wrap_angle(xi[:, 1]), host.wrap_angle(xj[:, 1])
        dx = (G @ u).reshape(-1, 4)
        used = np.flatnonzero(self._slot_frame >= 0)
        fr = self._slot_frame[used]
        self._x[fr] += dx[used]
        self._x[fr, 1] = host.wrap_angle(self._x[fr, 1])
        # P <- P - G Sig^-1 G^T = P - W W^T, W = G L^-T: one in-place SYRK on the lower triangle of the
        # Fortran-ordered P (memory-bound: half the traffic of a full GEMM)
        W = np.asfortranarray(lapack.dtrtrs(cf[0], G.T, lower=1)[0].T)  # (n4, 4K): solves L W^T = G^T
        if 4 * K > self.pending_rank:
            self._P = blas.dsyrk(-1.0, W, beta=1.0, c=self._P, lower=1, overwrite_c=1)
            return
        if self._r + 4 * K > self.pending_rank:
            self._flush()
        self._U[:, self._r : self._r + 4 * K] = W
        self._r += 4 * K

    # ------------------------------------------------------------------------------------------ search
    def _pair_blocks(self, ref: int, others: np.ndarray):
        M = len(others)
        Pii = np.zeros((M, 4, 4))
        Pik = np.zeros((M, 4, 4))
        so, sk = self._slot[others], self._slot[ref]
        act = so >= 0
        if np.any(act):
            rows = _blk(so[act])
            r4 = rows.reshape(-1, 4)
            D = self._P[r4[:, :, None], r4[:, None, :]]  # (m, 4, 4) diagonal blocks, their lower triangles valid
            Pii[act] = np.where(np.tri(4, dtype=bool), D, np.swapaxes(D, 1, 2))
            if self._r:
                Ur = self._U[r4, : self._r]  # (m, 4, r)
                Pii[act] -= Ur @ np.swapaxes(Ur, 1, 2)
            if sk >= 0:
                Pik[act] = self._sub(rows, _blk([sk])).reshape(-1, 4, 4)
        if np.any(~act):
            Pii[~act] = self._marg[others[~act]]
        Pii[others == 0] = 0.0
        Pik[others == 0] = 0.0
        Pkk = self._block(ref) if ref > 0 else np.zeros((4, 4))
        return Pii, Pik, Pkk

    def search(self, ref: int, others, R, width: float, height: float) -> SearchResult:
        """Exact blocks for frames in the active set; an evicted frame: its kept marginal, no cross-covariance."""
        others = np.asarray(others, np.int64).reshape(-1)
        ref = int(ref)  # no touch: a candidate is not a link (false visual candidates would crowd A out)
        Pii, Pik, Pkk = self._pair_blocks(ref, others)
        xi, xk = self._x[others].copy(), self._x[ref].copy()
        if len(others) == 0:
            return SearchResult(xi, xk, Pii, Pik, Pkk, np.zeros(0), np.zeros(0))
        R = np.asarray(R, np.float64)
        return SearchResult(xi, xk, Pii, Pik, Pkk, mutual_information(Pii, Pik, Pkk, xi, xk, R),
                            centre_d2(Pii, Pik, Pkk, xi, xk, float(width), float(height)))

    def marginals(self, frames) -> np.ndarray:
        frames = np.asarray(frames, np.int64).reshape(-1)
        out = np.zeros((len(frames), 4, 4))
        for m, f in enumerate(frames):
            if f > 0:
                out[m] = self._block(int(f))
        return out

    def covariance(self) -> np.ndarray:
        """``(4n, 4n)``: the active set's joint blocks, kept marginals of evicted frames, zero between evicted frames
        and anything else (exactly `DenseEKF`'s while nothing was evicted). Raises `GapmapError` above
        ``covariance_frames`` frames (a dense output the caller should not ask for at that size)."""
        n = self._n
        if n > self.covariance_frames:
            raise GapmapError(f"covariance: {n} frames is more than this back-end's covariance_frames "
                              f"({self.covariance_frames}); use marginals() for long surveys")
        C = np.zeros((4 * n, 4 * n))
        for f in range(1, n):
            if self._slot[f] < 0:
                b = _blk([f])
                C[np.ix_(b, b)] = self._marg[f]
        used = np.flatnonzero((self._slot_frame >= 0) & (self._slot_frame < n))
        if len(used):
            bs, bf = _blk(used), _blk(self._slot_frame[used])
            C[np.ix_(bf, bf)] = self._sub(bs, bs)
        return C

    # -------------------------------------------------------------------------------------- correction
    def _bounded(self, n: int, pairs: np.ndarray, fixed):
        """The bounded correction's problem (None: nothing to solve): ``F`` the solved frames (active, linked,
        not fixed; ascending), ``inF (count,)``, ``use (M,)`` the pairs with an end in F, ``sub`` F and its
        boundary (ascending), ``loc (count,)`` their local index, ``held`` the boundary's local indices,
        ``bound`` the boundary frames not in ``fixed`` (their mean marginal is the common-mode term)."""
        if not len(pairs):
            return None
        fixed = set(int(f) for f in fixed) | {0}
        linked = np.zeros(self._n, bool)
        linked[pairs.reshape(-1)] = True
        act = self._slot_frame[self._slot_frame >= 0]
        F = np.sort(np.array([f for f in act if f < n and linked[f] and f not in fixed], np.int64))
        if not len(F):
            return None
        inF = np.zeros(self._n, bool)
        inF[F] = True
        use = inF[pairs[:, 0]] | inF[pairs[:, 1]]
        sub = np.unique(pairs[use])  # F and its boundary
        loc = np.full(self._n, -1, np.int64)
        loc[sub] = np.arange(len(sub))
        held = [int(loc[f]) for f in sub if not inF[f]]
        bound = [int(f) for f in sub if not inF[f] and f not in fixed]
        return F, inF, use, sub, loc, held, bound

    def correct(self, problem: CorrectionProblem) -> CorrectionOutcome | None:
        """The paper's correction (`correct_trajectory` with ``problem.options``) bounded to the active frames:
        every real link with an end in A; the frames at the other end, and ``problem.fixed``, held. None if the
        solve fails (the estimate is kept)."""
        p = problem
        pairs = np.asarray(p.pairs, np.int64).reshape(-1, 2)
        sel = self._bounded(p.n, pairs, p.fixed)
        if sel is None:
            return None
        F, inF, use, sub, loc, held, bound = sel
        opts = {k: v for k, v in dict(p.options).items() if k not in ("fixed", "covariance", "sqrt_covariance")}
        if opts.get("cost") == "weighted":
            opts["pair_cov"] = np.asarray(p.pair_cov, np.float64).reshape(-1, 4, 4)[use]
        else:
            opts.pop("pair_cov", None)
        try:
            res = correct_trajectory(self._x[sub], loc[pairs[use]], np.asarray(p.z, np.float64).reshape(-1, 4)[use],
                                     float(p.width), float(p.height), fixed=held, covariance=True, **opts)
        except GapmapError:
            return None
        lf = loc[F]
        params, cov = np.asarray(res.params), np.asarray(res.cov)
        if not (np.all(np.isfinite(params[lf])) and np.all(np.isfinite(cov))):
            return None
        bF = _blk(lf)
        covF = cov[np.ix_(bF, bF)]
        # The held boundary frames are uncertain too: their mean kept marginal as a common-mode term (the piece
        # moves with them). It cancels in the relative quantities the search uses.
        if bound:
            B = np.mean([self._block(f) for f in bound], axis=0)
            covF = covF + np.kron(np.ones((len(F), len(F))), B)
        self._x[F] = params[lf]
        self._x[F, 1] = host.wrap_angle(self._x[F, 1])
        # the solved frames' joint covariance; every other active frame keeps its marginal, uncorrelated
        used = np.flatnonzero(self._slot_frame >= 0)
        self._reset(self._diagonal(used), (self._slot[F], 0.5 * (covF + covF.T)))
        self.corrections += 1
        return CorrectionOutcome(float(res.cost), float(res.initial_cost), int(res.steps), bool(res.converged))

    def set_trajectory(self, params, marginals=None) -> None:
        """Replace every frame's mean ``params (n, 4)`` (a correction over all pairs, e.g. `correct_trajectory`)
        and, if given, its marginal ``marginals (n, 4, 4)``; the active set's cross-covariances become zero when
        marginals are given (they came from another solve)."""
        params = np.asarray(params, np.float64).reshape(-1, 4)
        n = len(params)
        if n > self._n:
            self._grow_frames(n)
        self._x[:n] = params
        self._x[:n, 1] = host.wrap_angle(self._x[:n, 1])
        self._x[0] = _IDENTITY
        if marginals is None:
            return
        marginals = np.asarray(marginals, np.float64).reshape(n, 4, 4)
        self._marg[1:n] = marginals[1:n]
        used = np.flatnonzero((self._slot_frame >= 0))
        self._reset({int(s): marginals[f] if f < n else self._marg[f]
                     for s, f in zip(used, self._slot_frame[used].tolist())})

    # ------------------------------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        return {**self._bookkeeping(), "P": np.array(self._P, copy=True),
                "U": np.array(self._U[:, : self._r], copy=True)}

    def _bookkeeping(self) -> dict:
        """The state but the active covariance's storage (shared with `ActiveSetSqrtEKF`)."""
        n = self._n
        return {"backend": self.name, "count": n, "x": self._x[:n].copy(), "marg": self._marg[:n].copy(),
                "slot": self._slot[:n].copy(), "slot_frame": self._slot_frame.copy(), "stamp": self._stamp.copy(),
                "clock": self._clock, "evictions": self.evictions, "readmissions": self.readmissions,
                "corrections": self.corrections}

    def _load_bookkeeping(self, d: dict) -> None:
        n = int(d["count"])
        self._n = 1
        self._x, self._marg, self._slot = np.tile(_IDENTITY, (2, 1)), np.zeros((2, 4, 4)), np.full(2, -1, np.int64)
        self._grow_frames(n)
        self._n = n
        self._x[:n], self._marg[:n], self._slot[:n] = d["x"], d["marg"], d["slot"]
        self._slot_frame, self._stamp = d["slot_frame"].copy(), d["stamp"].copy()
        self._clock, self.evictions, self.readmissions = int(d["clock"]), int(d["evictions"]), int(d["readmissions"])
        self.corrections = int(d.get("corrections", 0))

    def load_state_dict(self, d: dict) -> None:
        self._load_bookkeeping(d)
        self._P = np.asfortranarray(np.array(d["P"], np.float64, copy=True))
        U = np.asarray(d.get("U", np.zeros((len(self._P), 0))), np.float64)
        self._U = np.zeros((len(self._P), self.pending_rank), order="F")
        self._r = U.shape[1]
        self._U[:, : self._r] = U
