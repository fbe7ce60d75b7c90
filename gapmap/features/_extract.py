"""Feature extraction: preprocessing (grey, INTER_AREA downscale, CLAHE) and the detector backends.

Every backend sees the same 8-bit grey processing frame that fits inside
``process_width x process_height``; keypoints are mapped back to ORIGINAL pixels with
``x_orig = (x_proc + 0.5) / f - 0.5`` (pixel centres, INTERFACE.md), ``f`` = processing px / original px
per axis (the two differ only by the rounding of the processing size).
"""

from __future__ import annotations

import threading
from typing import Any, Callable

import cv2
import numpy as np

from .._errors import ConfigError, InputError
from .._schema import check_section, choices
from ._types import Features

BACKENDS = choices("frontend.backend")


def _frontend_section(cfg: dict) -> dict:
    return cfg["frontend"] if "frontend" in cfg else cfg


def _cv2_factory(name: str) -> Callable:
    """OpenCV 5 moved AKAZE/BRISK/KAZE to ``cv2.xfeatures2d``; 4.x has them in ``cv2``."""
    xf = getattr(cv2, "xfeatures2d", None)
    for mod in (xf, cv2):
        fn = getattr(mod, name, None) if mod is not None else None
        if fn is not None:
            return fn
    raise ConfigError(f"this OpenCV build ({cv2.__version__}) has no {name}")


def to_grey_u8(image: np.ndarray) -> np.ndarray:
    """Any ``(H, W)`` / ``(H, W, 1|3|4)`` BGR(A) image of uint8/uint16/float -> ``(H, W)`` uint8 grey.

    uint16 is divided by 257 (full range); float images in ``[0, 1]`` are scaled by 255, others clipped.
    """
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (3, 4)) or img.size == 0:
        raise InputError(f"expected a grey or BGR image, got an array of shape {img.shape}")
    if img.dtype == np.bool_ or not (np.issubdtype(img.dtype, np.integer) or np.issubdtype(img.dtype, np.floating)):
        raise InputError(f"unsupported image dtype {img.dtype}")
    if img.dtype not in (np.uint8, np.uint16, np.float32):
        if np.issubdtype(img.dtype, np.floating):
            img = img.astype(np.float32)
        elif img.max(initial=0) <= 255 and img.min(initial=0) >= 0:
            img = img.astype(np.uint8)
        else:
            img = np.clip(img, 0, 65535).astype(np.uint16)
    if img.ndim == 3:  # grey before resizing: a third of the resize work
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if img.dtype == np.uint16:
        img = ((img.astype(np.uint32) + 128) // 257).astype(np.uint8)
    elif img.dtype == np.float32:
        if not np.isfinite(img).all():
            raise InputError("image contains NaN or infinite values")
        top = 255.0 if img.max(initial=0.0) <= 1.0 else 1.0
        img = np.clip(img * top + 0.5, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img)


def preprocess(image: np.ndarray, cfg: dict, small=None) -> tuple[np.ndarray, tuple[float, float], tuple[int, int]]:
    """``image`` -> ``(grey (h, w) uint8 processing frame, (fx, fy), (W, H) original size)``.

    Downscales with INTER_AREA to fit ``process_width x process_height`` (never upscales: `downscale`), removes
    the uneven illumination (`flatten_illumination`, when ``illumination_sigma_proc_px > 0``), then CLAHE.
    ``small``: the `downscale` output of ``image`` when already computed (``image`` is then not read).
    """
    fe = _frontend_section(cfg)
    grey, f, size = downscale(image, cfg) if small is None else small
    sigma = float(fe["illumination_sigma_proc_px"])
    if sigma > 0:
        grey = flatten_illumination(grey, sigma)
    if fe["clahe"]:
        grey = _clahe(float(fe["clahe_clip"]), int(fe["clahe_tiles"])).apply(grey)
    return grey, f, size


def downscale(image: np.ndarray, cfg: dict, halving: bool = False
              ) -> tuple[np.ndarray, tuple[float, float], tuple[int, int]]:
    """The first step of `preprocess`: ``image`` -> ``(grey (h, w) uint8, (fx, fy), (W, H))``, the frame in grey
    downscaled with INTER_AREA to fit ``process_width x process_height`` (never upscaled), before any
    photometric step. Shared by the features and the keyframes' sharpness (`gapmap._keyframes.sharpness`), so a
    1080p frame is converted and resized once.

    ``halving``: first halve the frame (2 x 2 means, INTER_AREA's integer fast path) while it stays at least twice
    the target, then INTER_AREA the rest: 0.3 ms instead of 2.2 ms from 1080p to 256x144, within a few grey
    levels of the direct resize (max 11, mean 0.6 on the video preset). For images that only steer (a video's
    tracked frames), never for those whose features are measured."""
    fe = _frontend_section(cfg)
    grey = to_grey_u8(image)
    H, W = grey.shape
    f = min(fe["process_width"] / W, fe["process_height"] / H, 1.0)
    w, h = max(int(round(W * f)), 1), max(int(round(H * f)), 1)
    while halving and grey.shape[1] >= 2 * w and grey.shape[0] >= 2 * h:
        grey = cv2.resize(grey, (grey.shape[1] // 2, grey.shape[0] // 2), interpolation=cv2.INTER_AREA)
    if (w, h) != grey.shape[::-1]:
        grey = cv2.resize(grey, (w, h), interpolation=cv2.INTER_AREA)
    return grey, (w / W, h / H), (W, H)


def flatten_illumination(grey: np.ndarray, sigma: float) -> np.ndarray:
    """``(h, w)`` uint8 -> ``(h, w)`` uint8: the frame divided by its own Gaussian blur (``sigma`` px), median
    at mid-grey.

    Artificial light and vignetting put a smooth gain over the frame that differs between the two frames of a
    side-overlap pair (their overlap lies at opposite edges); divided out, a descriptor sees the same patch in
    both. Measured on sidelap surveys of real seabed texture, pairs overlapping 20-30 %: correct nearest
    neighbours among repeatable SIFT keypoints 4 of 39 without, 28 of 43 with sigma 8 (16: 21, 32: 12).
    Per frame and stateless (no flat field to learn), so every frame's features are final when extracted.
    """
    g = grey.astype(np.float32)
    h, w = g.shape
    # the background is smooth: blur at a quarter of the resolution and interpolate back (0.2 ms, where a
    # 49-tap blur at full resolution costs 1.5-5 ms a frame)
    d = 4 if min(h, w) >= 16 * 4 and sigma >= 4 else 1
    small = cv2.resize(g, (max(w // d, 1), max(h // d, 1)), interpolation=cv2.INTER_AREA) if d > 1 else g
    bg = cv2.GaussianBlur(small, (0, 0), sigma / d, borderType=cv2.BORDER_REFLECT)
    if d > 1:
        bg = cv2.resize(bg, (w, h), interpolation=cv2.INTER_LINEAR)
    ratio = g / (bg + 1.0)
    med = float(np.median(ratio))
    return np.clip(ratio * (128.0 / max(med, 1e-3)) + 0.5, 0, 255).astype(np.uint8)


_CLAHE_LOCAL = threading.local()  # an OpenCV CLAHE object keeps scratch buffers in itself: one per thread


def _clahe(clip: float, tiles: int):
    cache: dict[tuple[float, int], Any] = _CLAHE_LOCAL.__dict__.setdefault("cache", {})
    key = (clip, tiles)
    if key not in cache:
        cache[key] = cv2.createCLAHE(clipLimit=clip, tileGridSize=(tiles, tiles))
    return cache[key]


def _strongest(kps, n: int) -> list[int]:
    """Indices of the ``n`` OpenCV keypoints ``kps`` with the largest response (stable order: ties keep detection
    order); all of them, in detection order, when there are at most ``n``."""
    if len(kps) <= n:
        return list(range(len(kps)))
    return np.argsort(-np.array([k.response for k in kps]), kind="stable")[:n].tolist()


class _OpenCVBackend:
    """detect -> keep the strongest ``max_features`` -> describe, with one OpenCV Feature2D.

    ``one_pass``: detect and describe in one call, then keep the strongest keypoints' descriptors (SIFT, which
    caps its own keypoint count: the same keypoints, order and descriptors as detect + compute on 60 of 60 dive
    frames, the scale space built once: 38.6 -> 29.9 ms a frame at 256x192)."""

    def __init__(self, detector, max_features: int, binary: bool, one_pass: bool = False):
        self.detector, self.max_features, self.binary = detector, max_features, binary
        self.one_pass = one_pass

    def detect_and_describe(self, grey: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.one_pass:
            kps, desc = self.detector.detectAndCompute(grey, None)
            if len(kps) > self.max_features:
                keep = _strongest(kps, self.max_features)
                kps, desc = [kps[i] for i in keep], desc[keep]
        else:
            kps = self.detector.detect(grey, None)
            kps = [kps[i] for i in _strongest(kps, self.max_features)]
            if kps:
                kps, desc = self.detector.compute(grey, kps)
        if not kps or desc is None:
            d = self.detector.descriptorSize()
            return np.zeros((0, 2)), np.zeros((0, d), np.uint8 if self.binary else np.float32)
        pts = np.array([k.pt for k in kps], dtype=np.float64).reshape(-1, 2)
        return pts, desc


def _make_backend(fe: dict):
    name, n = fe["backend"], int(fe["max_features"])
    if name == "orb":
        det = cv2.ORB_create(nfeatures=n, scaleFactor=float(fe["orb_scale_factor"]), nlevels=int(fe["orb_levels"]),
                             edgeThreshold=int(fe["orb_edge_threshold"]), patchSize=int(fe["orb_edge_threshold"]),
                             fastThreshold=int(fe["orb_fast_threshold"]))
        return _OpenCVBackend(det, n, True), True
    if name == "akaze":
        det = _cv2_factory("AKAZE_create")(threshold=float(fe["akaze_threshold"]))
        return _OpenCVBackend(det, n, True), True
    if name == "sift":
        det = cv2.SIFT_create(nfeatures=n, contrastThreshold=float(fe["sift_contrast_threshold"]))
        return _OpenCVBackend(det, n, False, one_pass=True), False
    if name == "surf_ldb":
        try:
            from ._surf_ldb import SurfLdbDetector  # lazy: numba's kernels compile only when this backend is used
        except ImportError as e:
            raise ConfigError(f"frontend.backend = 'surf_ldb' is not available: {e}") from None
        return SurfLdbDetector(fe), True
    try:  # "kornia_sift" (the schema allows no other name); the constructor imports torch/kornia
        from ._kornia import KorniaSiftDetector
        return KorniaSiftDetector(fe), False  # float RootSIFT: the L2 ratio test
    except ImportError as e:
        raise ConfigError(f"frontend.backend = 'kornia_sift' is not available: {e}") from None


class Extractor:
    """``extract(image) -> Features`` for one configured backend (see `make_extractor`)."""

    def __init__(self, cfg: dict):
        self.cfg = check_section("frontend", _frontend_section(cfg))
        self.backend_name = self.cfg["backend"]
        self._backend, self.binary = _make_backend(self.cfg)

    def extract(self, image: np.ndarray) -> Features:
        """``image (H, W[, C])`` any dtype -> `Features` with keypoints in ORIGINAL pixels."""
        return self.describe(*preprocess(image, self.cfg))

    def describe(self, grey: np.ndarray, f: tuple[float, float], size: tuple[int, int]) -> Features:
        """`Features` of an already preprocessed frame (`preprocess` output: processing frame, ``(fx, fy)``,
        original ``(W, H)``). What `extract` does after preprocessing; a second extractor (the loop path's
        stronger features) describes the same processing frame this way."""
        fx, fy = f
        pts, desc = self._backend.detect_and_describe(grey)
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        desc = np.ascontiguousarray(desc, dtype=np.uint8 if self.binary else np.float32)
        if len(desc) > self.cfg["max_features"]:  # a backend that ignores the cap
            pts, desc = pts[: self.cfg["max_features"]], desc[: self.cfg["max_features"]]
        kp = np.empty_like(pts)
        kp[:, 0] = (pts[:, 0] + 0.5) / fx - 0.5
        kp[:, 1] = (pts[:, 1] + 0.5) / fy - 0.5
        return Features(kp, desc, self.binary, size, float(fx))


def make_extractor(cfg: dict) -> Extractor:
    """An `Extractor` for ``cfg`` (the whole config or its ``[frontend]`` section)."""
    return Extractor(cfg)
