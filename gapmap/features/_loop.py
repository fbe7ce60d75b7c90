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

# the [loop] keys that override the [frontend] / [matching] keys of the same name in the loop path's config
LOOP_FRONTEND_KEYS = ("backend", "max_features", "sift_contrast_threshold")
LOOP_MATCHING_KEYS = ("ratio", "mutual", "msac_iterations", "min_inliers", "min_inlier_ratio",
                      "guided_radius_proc_px", "guided_min_seed_inliers", "guided_distance_factor",
                      "max_corner_std_proc_px")

def loop_config(cfg: dict) -> dict:
    """A whole config for the loop path: ``cfg`` with the ``[loop]`` overrides of ``[frontend]`` and
    ``[matching]`` applied (preprocessing keys untouched, so both paths see one processing frame)."""
    out = copy.deepcopy(cfg)
    lp = cfg["loop"]
    out["frontend"].update({k: lp[k] for k in LOOP_FRONTEND_KEYS})
    out["matching"].update({k: lp[k] for k in LOOP_MATCHING_KEYS})
    return out
