"""Repeated trials on one survey (Tables 2-3, sparse recovery, random order): the online mapper and AGA re-run
from cached matching, so a trial costs estimator time only.

"Removing a consecutive link" (paper Sec. 5.3: "we removed the correspondences of ... overlapping
time-consecutive image pairs") = the mapper's match of that pair fails (it adds a virtual link), and AGA loses
that pair (`OnlineMapper(forbid_pairs=...)`; `PairSet.without` for AGA).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from _common import WORK, cache, errors_vs_truth, log, run_method, survey  # noqa: F401
from gapmap._cache import MatchCache
from gapmap._mapper import OnlineMapper
from gapmap.baselines import global_alignment
from gapmap.evaluation import load_correspondences, rebase, symmetric_transfer_error
from gapmap.io import open_frames, read_pairs, read_trajectory


class Survey:
    """A survey in memory: frames, truth, and its AGA run (pairs, correspondences)."""

    def __init__(self, images: Path, truth_csv: Path, aga_dir: Path):
        self.frames = [(f.name, f.image) for f in open_frames(images)]
        self.names = [n for n, _ in self.frames]
        tn, truth, _ = read_trajectory(truth_csv)
        where = {n: k for k, n in enumerate(tn)}
        self.truth = truth[[where[n] for n in self.names]]
        h, w = self.frames[0][1].shape[:2]
        self.size = (w, h)
        self.corr = load_correspondences(aga_dir)
        assert self.corr["names"] == self.names
        rows = read_pairs(aga_dir / "pairs.csv")
        self.consecutive_matched = [(r["i"], r["j"]) for r in rows
                                    if r["status"] == "matched" and r["j"] == r["i"] + 1]
        # frames no method can join (ruined by blur / no texture) are components of their own: count them
        self.base_components = self._components(self.corr["pairs"])

    def _components(self, pairs: np.ndarray) -> int:
        pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
        g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(self.n, self.n))
        return int(connected_components(g, directed=False)[0])

    @property
    def n(self) -> int:
        return len(self.names)

    def aga_after_removal(self, cfg, removed: set[tuple[int, int]]):
        """AGA without the ``removed`` pairs: ``(params, components, connectable)``; connectable: the removal
        split nothing (as many components as the full AGA graph, whose extra ones are unmatchable frames)."""
        c = self.corr
        keep = np.array([(int(a), int(b)) not in removed for a, b in c["pairs"]], bool)
        pairs = c["pairs"][keep]
        connectable = self._components(pairs) == self.base_components
        w = np.array([len(p) for p in c["points_i"]], float)[keep]
        al = global_alignment(self.n, pairs, c["params"][keep], *self.size, cfg, w, covariance=False)
        return al.params, al.components, connectable

    def run_mapper(self, cfg, cache, forbid: set[tuple[int, int]] = frozenset(), order=None):
        """The online mapper over the frames (in ``order``), with the ``forbid`` pairs failing:
        ``(params in survey order, components, report, runtime_s)``; the mosaic frame is the first frame fed."""
        order = np.arange(self.n) if order is None else np.asarray(order)
        pos = np.empty(self.n, np.int64)  # survey index -> the mapper's frame index (feeding order)
        pos[order] = np.arange(len(order))
        m = OnlineMapper(cfg, cache=cache, forbid_pairs={(int(pos[a]), int(pos[b])) for a, b in forbid})
        t = time.perf_counter()
        for k in order:
            name, img = self.frames[int(k)]
            m.add_frame(img, name)
        m.finish()
        dt = time.perf_counter() - t
        params = np.empty((self.n, 4))
        params[order] = m.trajectory()
        comps = np.empty(self.n, np.int64)
        comps[order] = m.components()
        return params, comps, m.report(), dt

    def errors(self, params, comps=None, first: int = 0) -> dict:
        """Errors vs truth (re-based on frame ``first``) and the STE on every AGA correspondence."""
        e = errors_vs_truth(rebase(params, first), rebase(self.truth, first), *self.size, comps)
        e["aga_transfer_error"] = symmetric_transfer_error(params, self.corr["pairs"], self.corr["points_i"],
                                                           self.corr["points_j"])
        return e


def reference_survey(preset: str, seed: int, cfg, workers: int, recover_px: float | None = None):
    """The simulated survey with its AGA reference run (reused when done) -> ``(Survey, MatchCache, limit)``;
    ``limit``: the centre-error bound (px) of a recovered trial, by default half the frame diagonal."""
    d = survey(preset, seed)
    cdir = cache(f"{preset}_s{seed}")
    aga_dir = WORK / "table1" / f"{preset}_s{seed}" / "aga"
    run_method("aga", d / "images", aga_dir, cfg, cdir, workers, render=False)
    sv = Survey(d / "images", d / "groundtruth.csv", aga_dir)
    limit = recover_px if recover_px is not None else 0.5 * float(np.hypot(*sv.size))
    return sv, MatchCache(cdir), limit


def summarise(trials: list[dict], prefix: str) -> dict:
    """Paper-style statistics over trials: means of means and stds, the max of maxima."""
    out = {}
    for key in ("centre_error", "aga_transfer_error", "mosaic_error"):
        vals = [t[f"{prefix}{key}"] for t in trials if t.get(f"{prefix}{key}") is not None]
        if not vals:
            continue
        out[f"{prefix}{key}_mean"] = float(np.mean([v["mean"] for v in vals]))
        out[f"{prefix}{key}_std"] = float(np.mean([v["std"] for v in vals]))
        out[f"{prefix}{key}_max"] = float(np.max([v["max"] for v in vals]))
    return out
