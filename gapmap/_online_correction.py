"""The mapper's trajectory correction: when (`maybe_correct`, after every update of the online loop) and how
(`correct`: the symmetric transfer error over every real pair, the paper's step 12). Functions of the mapper ``m``.
"""

from __future__ import annotations

import time

import numpy as np

from . import estimator as est
from ._events import Correction


def maybe_correct(m, k: int, tm: dict) -> bool:
    """The correction after an update of the first k+1 frames, when virtual links are open (Flag >= 1) and the
    real links connect everything (`correctable`). When every open virtual link touches a frame no real link
    reaches (``correction.skip_isolated``) and the last correction is less than ``correction.refresh_frames``
    frames back, Flag = 0 without a correction. Returns whether it corrected."""
    if m.flag >= 1 and correctable(m, k + 1):
        p = m.params
        if p.skip_isolated and open_virtual_isolated(m) and k - m._last_correction < p.refresh_frames:
            m.flag = 0  # nothing to correct: the open virtual links only place frames no real link reaches
            m.counts["corrections_skipped_isolated"] += 1
            return False
        t = time.perf_counter()
        correct(m, k, final=False)
        tm["correction"] += time.perf_counter() - t
        return True
    return False


def open_virtual_isolated(m) -> bool:
    """Whether every open virtual link has an end that no real link reaches (a blurred or textureless frame
    between two frames that other links place): such links distort no linked frame, a correction would
    leave the linked frames where the filter has them (``correction.skip_isolated``)."""
    return all(m._degree[a] == 0 or m._degree[b] == 0 for a, b in m.graph.virtual_links)


def correctable(m, n: int) -> bool:
    """Whether every frame that has a real link is reachable from frame 0 through real links alone.

    The paper's "topology connected" test (`LinkGraph.is_connected`), except that frames no real link
    reaches at all (a blurred or textureless frame that nothing could match) do not block it: such a
    frame can never be placed by a correction, and would otherwise stop every correction of the run.
    """
    if m.graph.is_connected(n):
        return True
    comps = m.graph.components(n)
    linked = np.asarray(m._degree[:n]) > 0
    return bool(np.all(comps[linked] == 0))


def correct(m, k: int, final: bool) -> None:
    """Correct the trajectory over every real pair; fixed: the first frame of every component.

    Frames outside frame 0's component keep their estimate relative to their component's first frame, which
    keeps its place and uncertainty (`estimator.DenseEKF.correct`). Virtual links inside a component are
    dropped; those between components stay (they alone place one part against another). Flag = 0.
    """
    n = m.n if final else k + 1
    comps = m.graph.components(n)
    fixed = [int(f) for f in np.unique(comps, return_index=True)[1]]
    pairs = np.array([(ln.i, ln.j) for ln in m._links], np.int64).reshape(-1, 2)
    z = np.array([ln.z for ln in m._links], np.float64).reshape(-1, 4)
    pair_cov = np.array([ln.R for ln in m._links], np.float64).reshape(-1, 4, 4)
    virtual = m.graph.virtual_links
    removed = [[a, b] for a, b in virtual if comps[a] == comps[b]]
    w, h = m.image_size
    problem = est.CorrectionProblem(n, pairs, z, pair_cov, fixed, removed, float(w), float(h),
                                    est.correction_options(m.cfg))
    out = m.estimator.correct(problem)
    if out is None:
        return  # the estimator kept its estimate rather than a broken correction
    if final and not m.estimator.exact_correction:
        # a bounded correction online; the paper's over every pair once the survey is complete (its means;
        # the marginals stay the estimator's: a dense 4n x 4n covariance is what long surveys cannot hold)
        full = est.correct_trajectory(m.estimator.means()[:n], pairs, z, float(w), float(h), fixed=fixed,
                                      pair_cov=pair_cov, covariance=False, **problem.options)
        if np.all(np.isfinite(full.params)):
            m.estimator.set_trajectory(full.params)
            out = est.CorrectionOutcome(float(full.cost), out.initial_cost, out.steps + int(full.steps),
                                        bool(full.converged))
    m.graph.remove_virtual_links()
    for a, b in virtual:
        if comps[a] != comps[b]:
            m.graph.add_link(a, b, virtual=True)
    m.counts["virtual_links_removed"] += len(removed)
    m.counts["corrections"] += 1
    m._last_correction = k
    m.flag = 0
    m.events.append(Correction(k, pairs, z, pair_cov, fixed, final, removed, out.cost, out.initial_cost,
                               out.steps, out.converged))
