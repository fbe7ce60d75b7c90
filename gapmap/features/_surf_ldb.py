"""The paper's feature pairing: SURF fast-Hessian keypoints with SURF orientation, described by LDB.

``SurfLdbDetector(cfg_frontend)`` reads its keys (prefixed ``surf_`` / ``ldb_``, declared in `gapmap._settings`) and
``max_features`` from the ``[frontend]`` config section. Input is the 8-bit grey processing frame (~256x192,
CLAHE already applied by the extractor); output keypoints are in that frame's pixels (pixel centres,
``(0, 0)`` top-left). numpy/OpenCV with serial numba kernels (`_box_responses`, `_fast_hessian`, `_orientation`, `_ldb`): no
torch threads, nothing downloaded.
"""

from __future__ import annotations

import numpy as np

from .._errors import InputError
from .._schema import check_section, section_defaults
from ._box_responses import integral_image
from ._fast_hessian import fast_hessian
from ._orientation import surf_orientation
from ._ldb import full_bit_count, ldb_describe


class SurfLdbDetector:
    """SURF fast-Hessian + LDB, configured by the ``[frontend]`` section (missing keys take the declared
    defaults; the values are checked against the schema)."""

    def __init__(self, cfg_frontend: dict):
        cfg = check_section("frontend", {**section_defaults("frontend"), **cfg_frontend})
        self.max_features = int(cfg["max_features"])
        self.threshold = float(cfg["surf_hessian_threshold"])
        self.octaves = int(cfg["surf_octaves"])
        self.refine = bool(cfg["surf_refine"])
        self.upright = bool(cfg["surf_upright"])
        self.levels = tuple(int(n) for n in cfg["ldb_levels"])
        self.n_bits = int(cfg["ldb_bits"])
        self.seed = int(cfg["ldb_seed"])
        self.patch_sigmas = float(cfg["ldb_patch_sigmas"])
        self.patch_samples = int(cfg["ldb_patch_samples"])
        full = full_bit_count(self.levels)
        self.descriptor_bits = self.n_bits if self.n_bits > 0 else full
        self.descriptor_bytes = (self.descriptor_bits + 7) // 8

    def detect_and_describe_full(self, gray: np.ndarray) -> dict[str, np.ndarray]:
        """``gray (H, W)`` uint8 -> dict over ``K <= max_features`` keypoints, strongest first: ``keypoints (K, 2)``
        float64 x, y; ``descriptors (K, D)`` uint8; ``sigma (K,)`` scale (px); ``orientation (K,)`` rad in
        ``(-pi, pi]`` (0 when upright); ``response (K,)`` det(H); ``laplacian (K,)`` int8 trace sign."""
        img = np.asarray(gray)
        if img.ndim != 2 or img.size == 0:
            raise InputError(f"surf_ldb expects a 2-D grey image, got shape {img.shape}")
        ii = integral_image(img if img.dtype == np.uint8 else img.astype(np.float64))
        det = fast_hessian(img, self.threshold, self.octaves, self.refine)
        n = min(self.max_features, len(det["xy"]))
        det = {k: v[:n] for k, v in det.items()}
        angle = np.zeros(n) if self.upright else surf_orientation(ii, det["xy"], det["sigma"])
        desc = ldb_describe(img, det["xy"], det["sigma"], angle, levels=self.levels, n_bits=self.n_bits,
                            seed=self.seed, patch_sigmas=self.patch_sigmas, patch_samples=self.patch_samples)
        return {"keypoints": det["xy"].astype(np.float64), "descriptors": desc, "sigma": det["sigma"],
                "orientation": angle, "response": det["response"], "laplacian": det["laplacian"]}

    def detect_and_describe(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``gray (H, W)`` uint8 -> ``(keypoints (K, 2) float64 x, y, descriptors (K, D) uint8)``."""
        out = self.detect_and_describe_full(gray)
        return out["keypoints"], out["descriptors"]
