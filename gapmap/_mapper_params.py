"""The settings the online mapper reads, once, from a validated config (`gapmap._schema` checks every range)."""

from __future__ import annotations

import dataclasses

import numpy as np

from ._config import Config


def _vec(v) -> np.ndarray:
    return np.asarray(v, np.float64)


@dataclasses.dataclass(frozen=True)
class MapperParams:
    """`OnlineMapper`'s settings. Vectors are ``(4,)`` over ``[s, theta, tx, ty]``; ``R_omi`` ``(4, 4)``."""

    overlap_threshold: float     # search.overlap_threshold: below it, frame k searches for loops
    subset_size: int             # search.subset_size: candidates matched per frame (the top by mutual information)
    min_matches: int             # search.similarity_min_matches
    similarity_ratio: float      # search.similarity_ratio
    max_candidates: int          # search.similarity_max_candidates
    max_descriptors: int         # search.similarity_max_descriptors (0: all)
    chi2: float                  # search.spatial_chi2
    radius_frac: float           # search.spatial_radius_frac
    R_omi: np.ndarray            # diag(search.omi_R_std ** 2): the one R of the mutual-information ranking
    generic_mean: np.ndarray     # filter.generic_mean
    generic_std: np.ndarray      # filter.generic_std
    virtual_std: np.ndarray      # filter.virtual_std
    obs_scale: np.ndarray        # tune.observation_scale: real noise R = D C D, D = diag(obs_scale)
    K: int                       # rows of a stacked update: max(filter.max_observations_per_frame, subset + 1)
    iterations: int              # filter.iterations
    capacity0: int               # filter.initial_capacity (at least 2)
    max_second: int              # loop.max_second_chances when loop.second_chance, else 0
    defer: int                   # loop.defer_frames (0: second chances inline)
    prior_guided: bool           # loop.prior_guided
    skip_isolated: bool          # correction.skip_isolated
    refresh_frames: int          # correction.refresh_frames

    @classmethod
    def from_config(cls, cfg: Config) -> MapperParams:
        s, f, lp, c = cfg["search"], cfg["filter"], cfg["loop"], cfg["correction"]
        subset = int(s["subset_size"])
        return cls(
            float(s["overlap_threshold"]), subset, int(s["similarity_min_matches"]), float(s["similarity_ratio"]),
            int(s["similarity_max_candidates"]), int(s["similarity_max_descriptors"]), float(s["spatial_chi2"]),
            float(s["spatial_radius_frac"]), np.diag(_vec(s["omi_R_std"]) ** 2), _vec(f["generic_mean"]),
            _vec(f["generic_std"]), _vec(f["virtual_std"]), _vec(cfg["tune"]["observation_scale"]),
            max(int(f["max_observations_per_frame"]), subset + 1), int(f["iterations"]),
            max(int(f["initial_capacity"]), 2), int(lp["max_second_chances"]) if lp["second_chance"] else 0,
            int(lp["defer_frames"]), bool(lp["prior_guided"]), bool(c["skip_isolated"]),
            int(c["refresh_frames"]))
