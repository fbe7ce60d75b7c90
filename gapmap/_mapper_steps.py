"""The steps of one frame that touch the map: matching a pair, recording its outcome, the consecutive step with its
virtual link, and the stacked EKF update (recentred first). Functions of the mapper ``m`` (`gapmap.OnlineMapper`),
called by its `add_frame` in order (`gapmap._mapper`); the loop search is `gapmap._loop`, the bridges
`gapmap._bridges`, the correction `gapmap._online_correction`.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np

from ._errors import InputError
from ._events import Recentre, Update
from ._records import PairRow
from .estimator import Observations
from .features._types import failed_pair
from .geometry import host

STAGES = ("extract", "match_consecutive", "similarity", "search", "match_loops", "update", "correction")
_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


class Link(NamedTuple):
    """A real link: ``z = params(iHj)`` and its noise covariance ``R`` as the estimator used it."""

    i: int
    j: int
    z: np.ndarray
    R: np.ndarray


class Observed(NamedTuple):
    """A successful match of frame k this frame: the pair, the front-end's result, its kind."""

    i: int
    j: int
    pair: object      # features.PairResult
    kind: str         # "consecutive" | "loop"


def checked_frame(m, image: np.ndarray, name: str | None) -> tuple[str, np.ndarray, tuple[int, int]]:
    """The frame's name, its array and its size ``(w, h)``; `InputError` for a frame the mapper cannot take (not
    an image, another size than the survey's, a finished mapper), before anything changes."""
    name = f"frame_{m.n:06d}" if name is None else str(name)
    img = np.asarray(image)
    if img.ndim < 2 or img.size == 0:
        raise InputError(f"frame {name}: not an image (array of shape {img.shape})")
    size = (int(img.shape[1]), int(img.shape[0]))
    if m.image_size is not None and size != m.image_size:
        raise InputError(f"frame {name}: size {size[0]}x{size[1]} differs from the survey's "
                         f"{m.image_size[0]}x{m.image_size[1]}")
    if m.finished:
        raise InputError("the mapper was finished; start a new one to map more frames")
    return name, img, size


def match(m, i: int, k: int, ff, strong: bool = False, prior=None):
    """The front-end's match of frame ``i`` (mapped) with the new frame ``k`` (``ff``, `FrameFeatures`):
    ``params = iHk``; ``strong``: through the loop path (`CachedFrontEnd.match_strong`); ``prior = (z, P)``: inside
    the gates of that prediction (`CachedFrontEnd.match_prior`). A pair of ``m.forbid_pairs`` fails untried."""
    if (min(i, k), max(i, k)) in m.forbid_pairs:
        return failed_pair("pair forbidden (forbid_pairs)")
    if prior is not None:
        return m.frontend.match_prior(m.frames[i], ff, *prior)
    if strong:
        return m.frontend.match_strong(m.frames[i], ff)
    return m.frontend.match(m.frames[i], ff)


def noise(m, r) -> np.ndarray:
    """``(4, 4)`` the noise of a real observation as the estimator uses it: ``D C D`` of the front-end's
    first-order covariance ``C`` (symmetric up to round-off, symmetrised), ``D = diag(observation_scale)``."""
    C = np.asarray(r.cov, np.float64)
    d = m.params.obs_scale
    return 0.5 * (C + C.T) * d[:, None] * d[None, :]


def record_match(m, i: int, j: int, kind: str, r) -> None:
    """A successful match ``(i, j)``: its ``pairs.csv`` row, a real link of the graph, its `Link`, the counts."""
    m.pairs.append(PairRow(i, j, kind, "matched", int(r.inliers)))
    m.graph.add_link(i, j)
    m._degree += [0] * (max(i, j) + 1 - len(m._degree))
    m._degree[i] += 1
    m._degree[j] += 1
    m._links.append(Link(i, j, np.asarray(r.params, np.float64), noise(m, r)))
    m.counts["successfully_matched_pairs"] += 1
    m.counts[f"{'consecutive' if kind == 'consecutive' else 'loop'}_matched"] += 1


def record_failure(m, i: int, j: int, kind: str) -> None:
    m.pairs.append(PairRow(i, j, kind, "failed", 0))
    m.counts["unsuccessful_attempts"] += 1
    m.counts[f"{'consecutive' if kind == 'consecutive' else 'loop'}_failed"] += 1


def consecutive_step(m, k: int, ff, tm: dict):
    """Match (k-1, k). Returns ``(PairResult or None, overlap)``; a failure places frame k by a virtual link at
    once (it enters the estimator there, at the generic values) and raises Flag."""
    t = time.perf_counter()
    res = match(m, k - 1, k, ff)
    tm["match_consecutive"] += time.perf_counter() - t
    if res.success:
        record_match(m, k - 1, k, "consecutive", res)
        return res, float(res.overlap)
    record_failure(m, k - 1, k, "consecutive")
    t = time.perf_counter()
    p = m.params
    virtual = Observations.of([k - 1], [k], _IDENTITY[None], np.diag(p.virtual_std ** 2)[None])
    m.estimator.update(virtual, append=p.generic_mean)
    tm["update"] += time.perf_counter() - t
    m.graph.add_link(k - 1, k, virtual=True)
    m.pairs.append(PairRow(k - 1, k, "virtual", "failed", 0))
    m.counts["virtual_links_added"] += 1
    m.events.append(Update(k, virtual, ["virtual"], [np.zeros((0, 2))], [np.zeros((0, 2))]))
    m.flag += 1
    return None, 0.0


def update_step(m, k: int, obs: list[Observed], consecutive: bool, tm: dict) -> bool:
    """ONE stacked update with every successful observation of frame k, recentred first (`recentre`). Returns
    whether it updated (False: nothing matched frame k)."""
    if not obs:
        return False
    t = time.perf_counter()
    stacked_update(m, k, obs, recentre(m, k, obs, consecutive))
    tm["update"] += time.perf_counter() - t
    return True


def recentre(m, k: int, obs: list[Observed], consecutive: bool) -> np.ndarray | None:
    """Frame k's linearisation point ``x_a (+) z_ak`` for its stacked update: its mean before the update.

    ``a`` is k-1 when the consecutive match succeeded, else the best loop match (frame k is then placed
    only by its virtual link, far off after a jump or in a shuffled survey). The augmentation stays
    generic (the paper); under the generic (or virtual) covariance the prior mean is immaterial, but the
    point the observations are linearised at is not: from here one EKF iteration is as good as the
    iterated update (``filter.iterations``) and costs one pass over the factor less.

    Returns the point when frame k is not in the estimator yet (it is appended by the update), else moves
    frame k there and returns None.
    """
    o = obs[0] if consecutive else max(obs, key=lambda o: o.pair.inliers)
    means = m.estimator.means()
    pred = host.compose(means[o.i], o.pair.params)
    m.events.append(Recentre(k, pred, int(o.i)))
    if m.estimator.count <= k:
        return pred
    m.estimator.set_mean(k, pred)
    return None


def stacked_update(m, k: int, obs: list[Observed], append: np.ndarray | None) -> None:
    """One EKF update with the rows ``obs`` (each with its `noise`), logged as frame k's ``Update`` event;
    ``append``: frame k's mean when the update appends it (its first)."""
    obs = obs[: m.params.K]  # cannot be longer (K >= 1 + subset_size); guard the static shape anyway
    batch = Observations.of([o.i for o in obs], [o.j for o in obs], [o.pair.params for o in obs],
                            [noise(m, o.pair) for o in obs])
    m.estimator.update(batch, append=append)
    pixel_std = float(m.cfg["matching"]["pixel_noise_std_proc_px"]) / float(m.frames[0].features.scale)
    m.events.append(Update(k, batch, [o.kind for o in obs], [o.pair.points_i for o in obs],
                           [o.pair.points_j for o in obs], pixel_std, m.params.obs_scale.copy()))
