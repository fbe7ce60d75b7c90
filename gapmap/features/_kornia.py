"""The GPU-capable front-end: kornia's scale-space SIFT (DoG extrema, sub-pixel refinement, RootSIFT).

``KorniaSiftDetector(cfg_frontend)`` reads ``max_features``, ``kornia_device`` and ``kornia_threads`` from the
``[frontend]`` section. Input is the 8-bit grey processing frame (CLAHE already applied by the extractor); output
keypoints are in that frame's pixels, x right / y down, ``(0, 0)`` = centre of the top-left pixel (kornia's LAF
frame; checked by tests/test_kornia_backend.py with a blob at a known sub-pixel position). Weight-free: the
detector and descriptor are hand-made filters, nothing is downloaded. torch/kornia are imported only here.

On CPU it is slow: 256x192 with 250 keypoints, 90-103 ms/frame on one thread of the 2-core machine (OpenCV SIFT
8-13 ms); it is meant for a CUDA device.
"""

from __future__ import annotations

import numpy as np

from .._errors import ConfigError, InputError
from .._schema import check_section, section_defaults


class KorniaSiftDetector:
    """``kornia.feature.SIFTFeatureScaleSpace`` (pyramid backend) on the device chosen once at construction."""

    def __init__(self, cfg_frontend: dict):
        import torch  # lazy: only a kornia_sift front-end pays the torch import
        import kornia.feature as KF

        cfg = check_section("frontend", {**section_defaults("frontend"), **cfg_frontend})
        self.max_features = int(cfg["max_features"])
        want, threads = str(cfg["kornia_device"]), int(cfg["kornia_threads"])
        if want == "cuda" and not torch.cuda.is_available():  # this machine's, not a setting's, limit
            raise ConfigError("frontend.kornia_device = 'cuda' but torch sees no CUDA device (use 'auto' or 'cpu')")
        self.device = torch.device("cuda" if want == "cuda" or (want == "auto" and torch.cuda.is_available())
                                   else "cpu")
        if self.device.type == "cpu" and threads > 0:
            # process-wide. 20 sparus frames, 256x192, 250 kps, shared 2-core machine: 1 thread median 90-103
            # ms/frame; 2 threads 110 ms, or 2.3 s (max 5.9 s) when another process holds a core
            torch.set_num_threads(threads)
        # "pyramid" backend: reuses the detector's Gaussian images for orientation and description; 2x faster
        # than "patch" on CPU at the same sub-pixel accuracy (synthetic corner error 0.01-0.04 proc px)
        self._sift = KF.SIFTFeatureScaleSpace(self.max_features, descriptor_backend="pyramid",
                                              device=self.device).eval()
        self._torch, self._kf = torch, KF

    def detect_and_describe(self, grey: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``grey (h, w)`` uint8 -> ``(pts (K, 2) float64 x, y processing px, desc (K, 128) float32 RootSIFT)``,
        ``K <= max_features``, strongest (largest |DoG|) first. A flat or tiny frame gives ``K = 0``."""
        img = np.ascontiguousarray(grey)
        if img.ndim != 2 or img.size == 0:
            raise InputError(f"kornia_sift expects a 2-D grey image, got shape {img.shape}")
        torch, KF = self._torch, self._kf
        with torch.inference_mode():
            t = torch.from_numpy(img).to(self.device, torch.float32).div_(255.0)[None, None]  # (1, 1, h, w) in [0, 1]
            lafs, resp, desc = self._sift(t)
            keep = KF.laf_is_filled(lafs)[0]  # unfilled slots are zero-LAF padding
            pts = KF.get_laf_center(lafs)[0][keep].double().cpu().numpy()
            resp = resp[0][keep].float().cpu().numpy()
            desc = desc[0][keep].float().cpu().numpy()
        order = np.argsort(-np.abs(resp), kind="stable")[: self.max_features]  # kornia sorts already; pin it
        return pts[order].reshape(-1, 2), np.ascontiguousarray(desc[order], dtype=np.float32).reshape(-1, 128)
