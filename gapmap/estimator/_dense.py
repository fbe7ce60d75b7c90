"""`DenseEKF`: the paper's square-root EKF (`_ekf.py`) behind the `Backend` interface.

Static shapes, so the online loop compiles per filter capacity only (capacity doubles, `ensure_capacity`):
an update with a single row (a consecutive or a virtual link) is its own program, every other update has
``max_rows`` masked rows (masked rows cost full flops); the search (`_search_kernel`) always scores
``search_rows`` pairs (padded with frame 0) and also serves the marginals of held frames and of the outputs.
Host-side arrays go to the device by ``jax.device_put`` (``jnp.asarray`` of a numpy array compiles a program per
shape in this jax).

Correction: the symmetric transfer error over every real pair (`correct_trajectory`), its square-root
covariance put straight into the filter. Frames held in the correction (the first frame of each component but
frame 0's) do not move; their covariance block is their filter marginal before the correction
(`held_covariance`), so a component apart from frame 0's keeps its uncertainty.
"""

from __future__ import annotations

from typing import ClassVar

import jax
import numpy as np

from . import _ekf
from ._backend import Backend, CorrectionOutcome, CorrectionProblem, SearchResult
from .correction import correct_trajectory
from ._observations import Observations


@jax.jit
def _search_kernel(state: _ekf.FilterState, ref, others, R, width, height):
    """``(PairBlocks, mi (M,), d2 (M,))`` of the pairs ``(others[m], ref)``: the covariance blocks gathered from
    their rows of S (no pass over the factor), the observation mutual information with the shared ``R`` and
    the squared Mahalanobis distance between the frame centres. One program per capacity (M is static)."""
    blocks = _ekf.pair_blocks(state, ref, others)
    return (blocks, _ekf.mutual_information_from_blocks(blocks, R),
            _ekf.centre_mahalanobis_from_blocks(blocks, width, height))


def _psd_chol(P: np.ndarray) -> np.ndarray:
    """``(4, 4)`` a square root ``L L^T = P`` of a symmetric PSD ``P`` (Cholesky; eigen-root if singular)."""
    P = 0.5 * (P + P.T)
    try:
        return np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(P)
        return V * np.sqrt(np.clip(w, 0.0, None))[None, :]


def held_covariance(cov: np.ndarray, held: list[int], marg: dict | None) -> np.ndarray:
    """The corrected ``cov (4n, 4n)`` with each held frame's diagonal block set to its filter marginal."""
    if not held:
        return cov
    cov = np.array(cov, copy=True)
    for f in held:
        cov[4 * f : 4 * f + 4, 4 * f : 4 * f + 4] = marg[f]
    return cov


def held_sqrt(S: np.ndarray, held: list[int], marg: dict | None) -> np.ndarray | None:
    """The corrected factor ``S (4n, 4n)`` with each held frame's diagonal block the Cholesky factor of its
    filter marginal, or None when a held frame's columns are in use (then the block would add cross terms).

    A held frame does not move in the correction, so its rows of ``S`` are zero; with its columns zero too,
    the block adds exactly its marginal to ``S S^T`` and nothing else.
    """
    if not held:
        return S
    S = np.array(S, copy=True)
    for f in held:
        if np.any(S[:, 4 * f : 4 * f + 4]) or np.any(S[4 * f : 4 * f + 4]):
            return None
        S[4 * f : 4 * f + 4, 4 * f : 4 * f + 4] = _psd_chol(marg[f])
    return S


class DenseEKF(Backend):
    """The dense square-root EKF. ``capacity``: initial frame capacity (doubles when full); ``generic_std (4,)``:
    the std of an appended frame; ``iterations``: iterated-EKF passes per update; ``max_rows``: the static row
    count of a multi-row update; ``search_rows``: the static pair count of one search program."""

    name: ClassVar[str] = "dense_ekf"
    exact_correction: ClassVar[bool] = True

    def __init__(self, capacity: int, generic_std, iterations: int = 1, max_rows: int = 6, search_rows: int = 10):
        self._capacity0 = max(int(capacity), 2)
        self.generic_std = np.asarray(generic_std, np.float64).reshape(4)
        self.iterations = int(iterations)
        self.max_rows = max(int(max_rows), 1)
        self.search_rows = max(int(search_rows), 1)
        self.state = _ekf.init_filter(self._capacity0)

    # ------------------------------------------------------------------------------------------ filter
    @property
    def count(self) -> int:
        return int(self.state.count)

    @property
    def capacity(self) -> int:
        return int(self.state.capacity)

    def means(self) -> np.ndarray:
        return np.array(self.state.mean)[: self.count]

    def set_mean(self, k: int, x) -> None:
        # numpy + device_put: an eager jax scatter (or jnp.asarray) would compile once per capacity
        mean = np.array(self.state.mean)
        mean[k] = np.asarray(x, np.float64)
        self.state = _ekf.FilterState(jax.device_put(mean), self.state.sqrt_cov, self.state.count)

    def update(self, obs: Observations, append=None) -> None:
        """Two static sizes: a lone row costs one memory-bound pass; ``max_rows`` masked rows cost that many
        times the flops, so they are used only when loop matches join the update. With or without ``append``
        it is the same program: two compilations per capacity."""
        K = 1 if len(obs) <= 1 else self.max_rows
        b = obs.padded(K)
        add = None if append is None else (np.asarray(append, np.float64), self.generic_std)
        self.state = _ekf.update(self.state, b.i, b.j, b.z, b.R, b.mask, iterations=self.iterations, append=add)
        jax.block_until_ready(self.state.mean)

    # ------------------------------------------------------------------------------------------ search
    def search(self, ref: int, others, R, width: float, height: float) -> SearchResult:
        others = np.asarray(others, np.int32).reshape(-1)
        M = self.search_rows
        parts = []
        for a in range(0, max(len(others), 1), M):
            chunk = np.zeros(M, np.int32)  # padded with frame 0 (static M: one program)
            n = len(others[a : a + M])
            chunk[:n] = others[a : a + M]
            blocks, mi, d2 = jax.device_get(_search_kernel(self.state, int(ref), chunk, np.asarray(R, np.float64),
                                                           float(width), float(height)))
            parts.append((blocks, mi[:n], d2[:n], n))
        b0 = parts[0][0]
        cat = lambda f: np.concatenate([getattr(p[0], f)[: p[3]] for p in parts], 0)  # noqa: E731
        return SearchResult(cat("xi"), np.asarray(b0.xk), cat("Pii"), cat("Pik"), np.asarray(b0.Pkk),
                            np.concatenate([p[1] for p in parts]), np.concatenate([p[2] for p in parts]))

    def marginals(self, frames) -> np.ndarray:
        """Through the search program already compiled for this capacity (the frames' rows of the factor)."""
        frames = np.asarray(frames, np.int32).reshape(-1)
        if len(frames) == 0:
            return np.zeros((0, 4, 4))
        return self.search(0, frames, np.eye(4), 1.0, 1.0).Pii

    def covariance(self) -> np.ndarray:
        return np.asarray(_ekf.covariance(self.state)) if self.count else np.zeros((0, 0))

    # -------------------------------------------------------------------------------------- correction
    def correct(self, problem: CorrectionProblem) -> CorrectionOutcome | None:
        p = problem
        held = list(p.fixed[1:])
        marg = dict(zip(held, self.marginals(held))) if held else None
        # the factor straight from the solver: no re-factoring of a dense (semi-definite) 4n x 4n matrix
        res = correct_trajectory(self.means()[: p.n], p.pairs, p.z, float(p.width), float(p.height),
                                 fixed=p.fixed, pair_cov=p.pair_cov, sqrt_covariance=True, **p.options)
        S = np.asarray(res.sqrt_cov, np.float64)
        if not (np.all(np.isfinite(res.params)) and np.all(np.isfinite(S))):
            return None  # keep the filter's estimate rather than a broken correction
        Sh = held_sqrt(S, held, marg)
        if Sh is not None:
            self.state = _ekf.set_trajectory(self.state, res.params, sqrt_cov=Sh)
        else:
            self.state = _ekf.set_trajectory(self.state, res.params, held_covariance(S @ S.T, held, marg))
        return CorrectionOutcome(float(res.cost), float(res.initial_cost), int(res.steps), bool(res.converged))

    # ------------------------------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        n = max(self.count, 1)
        st = self.state
        return {"backend": self.name, "capacity": self.capacity, "count": self.count,
                "mean": np.asarray(st.mean)[:n].copy(), "sqrt_cov": np.asarray(st.sqrt_cov)[: 4 * n, : 4 * n].copy()}

    def load_state_dict(self, d: dict) -> None:
        """Exact: unused filter slots are zero by construction."""
        C = int(d["capacity"])
        mean, S = np.zeros((C, 4)), np.zeros((4 * C, 4 * C))
        m = d["mean"].shape[0]
        mean[:m] = d["mean"]
        S[: 4 * m, : 4 * m] = d["sqrt_cov"]
        self.state = _ekf.FilterState(jax.device_put(mean), jax.device_put(S),
                                      jax.device_put(np.asarray(int(d["count"]), np.int32)))
