"""The estimator back-end interface: what the online mapper asks of an estimator, and nothing more.

The mapper (`gapmap._mapper`) decides which pairs to try and what to do with the results; a back-end holds the
absolute similarities ``x_k = [s, theta, tx, ty]`` of frames ``0 .. count-1`` (``H_k``: frame k -> mosaic frame =
frame 0, ORIGINAL px) and their uncertainty. Frame 0 is the identity with zero covariance. Implementations:
`DenseEKF` (the paper's square-root EKF, `_dense.py`; differentiable, replayed by `gapmap tune`).

The calls, in the order the mapper makes them for one frame k:

- `update(obs, append)`: one update with a batch of relative observations (`Observations`, unpadded);
  ``append (4,)``: first append frame ``count`` at that mean with the generic std the back-end was built with
  (the paper's augmentation with generic values), so the rows may involve it.
- `search(ref, others, R, width, height)`: `SearchResult`, the joint-covariance blocks of the pairs
  ``(others[m], ref)`` with their observation mutual information ``0.5 ln(|S| |R^-1|)`` (shared ``R``) and the
  squared Mahalanobis distance between the frame centres: what the candidate search ranks and gates with.
- `means()`, `set_mean(k, x)` (the mapper recentres a new frame at its linearisation point).
- `correct(problem)`: replace the trajectory by the correction over the real links (`CorrectionProblem`);
  the back-end decides how (the dense EKF: the symmetric-transfer LM over every pair and its first-order
  covariance). Returns `CorrectionOutcome`, or None when it kept its estimate (a broken solve).
- `marginals(frames)`, `covariance()`: for the outputs.
- `state_dict()` / `load_state_dict(d)`: an exact snapshot for checkpoints (numpy, picklable, unshared).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import numpy as np

from ._observations import Observations


class SearchResult(NamedTuple):
    """Pairs ``(others[m], ref)``, numpy: ``xi (M, 4)``, ``xk (4,)`` means; ``Pii (M, 4, 4)``, ``Pik (M, 4, 4)``,
    ``Pkk (4, 4)`` joint-covariance blocks; ``mi (M,)`` observation mutual information; ``d2 (M,)`` squared
    Mahalanobis distance between the centres."""

    xi: np.ndarray
    xk: np.ndarray
    Pii: np.ndarray
    Pik: np.ndarray
    Pkk: np.ndarray
    mi: np.ndarray
    d2: np.ndarray


@dataclass(frozen=True)
class CorrectionProblem:
    """A trajectory correction over the real links of frames ``0 .. n-1``.

    ``pairs (M, 2)`` int with ``z (M, 4) = params(iHj)`` and their covariances ``pair_cov (M, 4, 4)`` (from the
    front-end); ``fixed``: frames held (frame 0 and the first frame of every other component: its gauge);
    ``removed_virtual``: the virtual links the mapper drops with this correction; ``width, height``: frame size;
    ``options``: the solver's keyword arguments (`estimator.correct_trajectory`).
    """

    n: int
    pairs: np.ndarray
    z: np.ndarray
    pair_cov: np.ndarray
    fixed: list[int]
    removed_virtual: list[list[int]]
    width: float
    height: float
    options: dict


class CorrectionOutcome(NamedTuple):
    cost: float
    initial_cost: float
    steps: int
    converged: bool


class Backend(abc.ABC):
    """The estimator interface of the online mapper (see the module docstring)."""

    name: ClassVar[str]
    # whether `correct` is the paper's correction over every pair; when not (a bounded correction for long
    # surveys) the mapper runs the paper's symmetric-transfer correction after the last frame itself and puts its
    # means in by `set_trajectory`
    exact_correction: ClassVar[bool] = False

    @classmethod
    def config_options(cls, filter_cfg: dict) -> dict:
        """The constructor's own keyword options from the ``[filter]`` settings (none by default)."""
        return {}

    @property
    @abc.abstractmethod
    def count(self) -> int:
        """Frames held (``0 .. count-1``)."""

    @abc.abstractmethod
    def means(self) -> np.ndarray:
        """``(count, 4)`` a host copy of every frame's mean (angles in ``(-pi, pi]``, s may be negative)."""

    @abc.abstractmethod
    def set_mean(self, k: int, x: np.ndarray) -> None:
        """Move frame k's mean to ``x (4,)`` (its covariance unchanged)."""

    @abc.abstractmethod
    def update(self, obs: Observations, append: np.ndarray | None = None) -> None:
        """One update with ``obs``; ``append (4,)``: append frame ``count`` at that mean first."""

    @abc.abstractmethod
    def search(self, ref: int, others, R: np.ndarray, width: float, height: float) -> SearchResult:
        """`SearchResult` of the pairs ``(others[m], ref)``, ``others (M,)`` int (any M)."""

    @abc.abstractmethod
    def marginals(self, frames) -> np.ndarray:
        """``(len(frames), 4, 4)`` marginal covariances."""

    @abc.abstractmethod
    def covariance(self) -> np.ndarray:
        """``(4 count, 4 count)`` joint covariance, frame-major."""

    @abc.abstractmethod
    def correct(self, problem: CorrectionProblem) -> CorrectionOutcome | None:
        """Correct the trajectory (see `CorrectionProblem`); None when the estimate was kept."""

    def set_trajectory(self, params: np.ndarray, marginals: np.ndarray | None = None) -> None:
        """Replace every frame's mean ``params (count, 4)`` (and marginal ``(count, 4, 4)`` when given): the
        result of a correction made outside the back-end. Needed when not `exact_correction`."""
        raise NotImplementedError(f"{type(self).__name__} takes no outside trajectory")

    @abc.abstractmethod
    def state_dict(self) -> dict:
        """An exact, unshared snapshot (numpy / Python values)."""

    @abc.abstractmethod
    def load_state_dict(self, d: dict) -> None:
        """Restore a `state_dict`."""
