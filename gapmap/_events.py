"""The event log of an online run: what the mapper observed and decided, in order (``OnlineMapper.events``,
``events.npz``, `gapmap._checkpoint`), and what `gapmap tune` replays. One definition of the log format.

Every decision (which pairs were attempted, which matched, when a correction ran) is frozen here; what depends
on the noise model (means, covariances, innovations) is what a replay recomputes. Arrays are numpy, ORIGINAL px.

- `Init`: frame 0 is the identity with zero covariance; the filter's first capacity; the back-end that ran and
  its active set's size (what a replay must replay).
- `Augment`: frame k appended with the generic values ``mean``, ``std`` (``[s, theta, tx, ty]``).
- `Recentre`: before frame k's stacked update its mean was set to ``x_source (+) z_source,k``. With ``piece =
  (first, last)`` (a bridge integrated frames later, `gapmap._bridges`): the frames ``first..last`` (frame k's piece,
  k among them) were moved rigidly with it, each ``x_f <- T (+) x_f`` with ``T = mean (+) x_k^-1``; frame k itself
  is set to ``mean`` exactly.
- `Update`: ONE update with the rows ``obs`` (`estimator.Observations`, unpadded): ``obs.z[m] = params(iHj)``
  with noise ``obs.R[m]``, exactly what the estimator used. Real rows carry their inlier correspondences
  (``points_i ~ iHj points_j``) and ``obs.R = D C D``: ``C`` the first-order propagation of the correspondences at
  the pixel noise ``pixel_std`` (ORIGINAL px), ``D = diag(obs_scale)`` (``tune.observation_scale``); a virtual row
  has ``z`` the identity, ``R = diag(virtual_std^2)`` and no points.
- `Correction`: the trajectory was corrected over the real ``pairs (M, 2)`` with observations ``z (M, 4)`` and
  their covariances ``pair_cov (M, 4, 4)``, frames ``fixed`` held; ``removed_virtual``: the virtual links dropped
  (inside a component). ``final``: the correction after the last frame.

Logs written before this module (lists of dicts with a ``"type"`` key) are read by `as_event`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import ClassVar, Union

import numpy as np

from .estimator._observations import Observations


@dataclass(frozen=True)
class Init:
    type: ClassVar[str] = "init"
    frame: int
    capacity: int
    backend: str = "dense_ekf"  # the estimator back-end that ran (``filter.backend`` as chosen)
    active_frames: int = 0      # its active set's size (the active-set back-ends; 0: none)


@dataclass(frozen=True)
class Augment:
    type: ClassVar[str] = "augment"
    frame: int
    mean: np.ndarray
    std: np.ndarray


@dataclass(frozen=True)
class Recentre:
    type: ClassVar[str] = "recentre"
    frame: int
    mean: np.ndarray
    source: int
    piece: tuple[int, int] | None = None  # (first, last) frames moved with frame k (None: frame k alone)


@dataclass(frozen=True)
class Update:
    type: ClassVar[str] = "update"
    frame: int                          # the frame being mapped; a deferred bridge: the frame at whose arrival
                                        # it was integrated (before its augmentation), the frame count at the end
    obs: Observations
    kind: list[str]                     # per row: "consecutive" | "loop" | "virtual"
    points_i: list[np.ndarray]          # per row (n, 2), empty for a virtual row
    points_j: list[np.ndarray]
    pixel_std: float | None = None      # ORIGINAL px, the correspondences' noise behind ``obs.R``
    obs_scale: np.ndarray | None = None  # (4,) the std scale D applied to the real rows (None: ones)

    @property
    def virtual(self) -> list[bool]:
        return [k == "virtual" for k in self.kind]


@dataclass(frozen=True)
class Correction:
    type: ClassVar[str] = "correction"
    frame: int
    pairs: np.ndarray                   # (M, 2) int
    z: np.ndarray                       # (M, 4)
    pair_cov: np.ndarray                # (M, 4, 4)
    fixed: list[int]
    final: bool
    removed_virtual: list[list[int]] = field(default_factory=list)
    cost: float = float("nan")
    initial_cost: float = float("nan")
    steps: int = 0
    converged: bool = False


Event = Union[Init, Augment, Recentre, Update, Correction]


def as_event(ev) -> Event:
    """An `Event` from an event or from a legacy dict (``{"type": ..., ...}``, logs before typed events)."""
    if not isinstance(ev, dict):
        return ev
    t = ev["type"]
    if t == "init":
        return Init(int(ev["frame"]), int(ev["capacity"]), str(ev.get("backend", "dense_ekf")),
                    int(ev.get("active_frames", 0)))
    if t == "augment":
        return Augment(int(ev["frame"]), np.asarray(ev["mean"], np.float64), np.asarray(ev["std"], np.float64))
    if t == "recentre":
        piece = ev.get("piece")
        return Recentre(int(ev["frame"]), np.asarray(ev["mean"], np.float64), int(ev.get("source", ev.get("from"))),
                        None if piece is None else (int(piece[0]), int(piece[1])))
    if t == "update":
        n = len(ev["i"])
        virtual = list(ev.get("virtual", [False] * n))
        kind = list(ev.get("kind", ["virtual" if v else "loop" for v in virtual]))
        cov = np.asarray(ev["cov"], np.float64).reshape(n, 4, 4)
        return Update(int(ev["frame"]), Observations.of(ev["i"], ev["j"], ev["z"], cov), kind,
                      [np.asarray(p) for p in ev.get("points_i", [np.zeros((0, 2))] * n)],
                      [np.asarray(p) for p in ev.get("points_j", [np.zeros((0, 2))] * n)],
                      ev.get("pixel_std", ev.get("sigma_orig_px")))
    if t == "correction":
        pairs = np.asarray(ev["pairs"], np.int64).reshape(-1, 2)
        pc = ev.get("pair_cov")
        pc = np.tile(np.eye(4), (len(pairs), 1, 1)) if pc is None else np.asarray(pc, np.float64)
        return Correction(int(ev["frame"]), pairs, np.asarray(ev["z"], np.float64).reshape(-1, 4), pc,
                          [int(f) for f in ev["fixed"]], bool(ev["final"]),
                          [list(map(int, p)) for p in ev.get("removed_virtual", [])],
                          float(ev.get("cost", np.nan)), float(ev.get("initial_cost", np.nan)),
                          int(ev.get("steps", 0)), bool(ev.get("converged", False)))
    raise ValueError(f"unknown event type {t!r}")


def to_dict(ev: Event) -> dict:
    """A plain dict of ``ev`` with its ``"type"`` (for printing or JSON; the log itself keeps the events)."""
    d = {"type": ev.type, **{k: v for k, v in asdict(ev).items() if k != "obs"}}
    if isinstance(ev, Update):
        d.update(i=ev.obs.i.tolist(), j=ev.obs.j.tolist(), z=ev.obs.z, cov=ev.obs.R, virtual=ev.virtual)
    return d
