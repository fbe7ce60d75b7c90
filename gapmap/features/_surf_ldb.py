"""The paper's feature pairing: SURF fast-Hessian keypoints with SURF orientation, described by LDB.

``SurfLdbDetector(cfg_frontend)`` reads its keys (prefixed ``surf_`` / ``ldb_``, defaults below) and
``max_features`` from the ``[frontend]`` config section. Input is the 8-bit grey processing frame (~256x192,
CLAHE already applied by the extractor); output keypoints are in that frame's pixels (pixel centres,
``(0, 0)`` top-left). Pure numpy/OpenCV: no torch threads, nothing downloaded.
"""

from __future__ import annotations

import numpy as np

from .._errors import ConfigError, InputError
from ._box_responses import integral_image
from ._fast_hessian import fast_hessian
from ._orientation import surf_orientation
from ._ldb import full_bit_count, ldb_describe

DEFAULTS = {
    "max_features": 250,
    "surf_hessian_threshold": 15.0,  # det(H) on the 0..255 scale, OpenCV hessianThreshold units
    "surf_octaves": 3,
    "surf_refine": True,
    "surf_upright": False,
    "ldb_levels": [2, 3, 4, 5],
    "ldb_bits": 256,
    "ldb_seed": 0,
    "ldb_patch_sigmas": 20.0,
    "ldb_patch_samples": 24,
}


class SurfLdbDetector:
    """SURF fast-Hessian + LDB, configured by the ``[frontend]`` section (missing keys take `DEFAULTS`)."""

    def __init__(self, cfg_frontend: dict):
        cfg = {k: cfg_frontend.get(k, v) for k, v in DEFAULTS.items()}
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
        if self.max_features < 1:
            raise ConfigError(f"frontend.max_features must be positive, got {self.max_features}")
        if self.threshold < 0:
            raise ConfigError(f"frontend.surf_hessian_threshold must be >= 0, got {self.threshold}")
        if not 1 <= self.octaves <= 6:
            raise ConfigError(f"frontend.surf_octaves must be in 1..6, got {self.octaves}")
        if not self.levels or min(self.levels) < 2 or max(self.levels) > self.patch_samples // 2:
            raise ConfigError("frontend.ldb_levels must be grid sizes in 2..ldb_patch_samples/2, "
                              f"got {list(self.levels)}")
        full = full_bit_count(self.levels)
        if self.n_bits > 0 and (self.n_bits % 8 or self.n_bits > full):
            raise ConfigError(f"frontend.ldb_bits must be a multiple of 8 and at most {full} for levels "
                              f"{list(self.levels)} (0: all), got {self.n_bits}")
        if self.patch_sigmas <= 0 or self.patch_samples < 4:
            raise ConfigError("frontend.ldb_patch_sigmas must be > 0 and ldb_patch_samples >= 4")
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
