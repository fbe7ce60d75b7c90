"""The loop path's settings: a stronger front-end for the pairs that bridge two pieces of the map.

After a gap, the only pairs that can re-attach a segment are side pairs overlapping 20-40 %. The fast
front-end (``[frontend]`` / ``[matching]``, run on every frame) recovers few of them: too few of its
keypoints land in the overlap and its ratio test loses them to look-alikes elsewhere in the frame. The
``[loop]`` section names a stronger front-end (more keypoints, SIFT by default) that describes the SAME
processing frame (same downscale, illumination flattening and CLAHE) and matches with its own thresholds;
the mapper gives it a second chance at a pair only when the fast path failed and the pair would join two
pieces (benchmarks/bench_recall.py measures both paths).
"""

from __future__ import annotations

import copy

# [loop] key -> the [frontend] / [matching] key it overrides in the loop path's config
LOOP_FRONTEND_KEYS = {"backend": "backend", "max_features": "max_features",
                      "sift_contrast_threshold": "sift_contrast_threshold"}
LOOP_MATCHING_KEYS = {"ratio": "ratio", "mutual": "mutual", "msac_iterations": "msac_iterations",
                      "min_inliers": "min_inliers", "min_inlier_ratio": "min_inlier_ratio",
                      "guided_radius_proc_px": "guided_radius_proc_px",
                      "guided_min_seed_inliers": "guided_min_seed_inliers",
                      "max_corner_std_proc_px": "max_corner_std_proc_px"}


def loop_config(cfg: dict) -> dict:
    """A whole config for the loop path: ``cfg`` with the ``[loop]`` overrides of ``[frontend]`` and
    ``[matching]`` applied (preprocessing keys untouched, so both paths see one processing frame)."""
    out = copy.deepcopy(cfg)
    lp = cfg["loop"]
    for src, dst in LOOP_FRONTEND_KEYS.items():
        out["frontend"][dst] = lp[src]
    for src, dst in LOOP_MATCHING_KEYS.items():
        out["matching"][dst] = lp[src]
    return out
