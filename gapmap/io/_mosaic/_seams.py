"""Seams: which frame every mosaic pixel comes from, and the seam-map picture.

Each canvas pixel is given to the frame, among those that cover it, whose CENTRE is nearest in that frame's own
pixels (normalised by the half diagonal): the least vignetted, least distorted part of every frame, and in
canvas coordinates a Voronoi-like partition of the frame centres (exactly Voronoi when all scales are equal).
Blurred frames pay a penalty (`blur_penalty`): their cells shrink to what only they cover.
A pixel covers only where the frame's bilinear footprint lies wholly inside the frame (no border bleeding).
"""

from __future__ import annotations

import cv2
import numba
import numpy as np

_OUTSIDE = 1e6


def centre_distance_map(width: int, height: int) -> np.ndarray:
    """``(h, w, 2)`` float32: squared distance to the frame centre / squared half diagonal, and 1 (coverage)."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    d = ((xx - cx) ** 2 + (yy - cy) ** 2) / max(cx * cx + cy * cy, 1.0)
    return np.stack([d, np.ones_like(d)], -1)


def blur_penalty(sharpness: np.ndarray, present: np.ndarray, weight: float = 0.5) -> np.ndarray:
    """``(N,)`` seam cost added to a frame's normalised squared centre distance (0 at the centre, 1 at a corner):
    ``weight * log2(median / sharpness)`` for frames blurrier than the survey's median frame (0 otherwise,
    at most 4 weights). A motion-blurred or textureless frame then keeps only what no sharper frame covers."""
    s = np.asarray(sharpness, np.float64)
    med = float(np.median(s[present])) if present.any() else 1.0
    ratio = np.where(s > 0, med / np.maximum(s, 1e-12), 16.0)
    return (weight * np.clip(np.log2(np.maximum(ratio, 1.0)), 0.0, 4.0)).astype(np.float32)


def label_box(frames: list[int], affines: dict[int, np.ndarray], boxes: np.ndarray, dmap: np.ndarray,
              box: tuple[int, int, int, int], penalty: np.ndarray | None = None) -> np.ndarray:
    """``(y1 - y0, x1 - x0)`` int32 labels of canvas box ``(x0, y0, x1, y1)``: frame index, -1 uncovered.

    ``affines[k] (3, 3)`` store px -> canvas px; ``boxes (N, 4)`` canvas bounding boxes ``x0, y0, x1, y1`` of
    every frame (exclusive ends); ``dmap`` from `centre_distance_map` at the store resolution; ``penalty (N,)``
    (`blur_penalty`) added to every frame's distance. Ties go to the later frame (drawing order), as last-on-top."""
    x0, y0, x1, y1 = box
    labels = np.full((y1 - y0, x1 - x0), -1, np.int32)
    best = np.full((y1 - y0, x1 - x0), np.inf, np.float32)
    for k in frames:
        bx0, by0 = max(int(boxes[k, 0]), x0), max(int(boxes[k, 1]), y0)
        bx1, by1 = min(int(boxes[k, 2]), x1), min(int(boxes[k, 3]), y1)
        if bx1 <= bx0 or by1 <= by0:
            continue
        T = np.array([[1.0, 0.0, -bx0], [0.0, 1.0, -by0], [0.0, 0.0, 1.0]]) @ affines[k]
        wd = cv2.warpAffine(dmap, T[:2], (bx1 - bx0, by1 - by0), flags=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=(_OUTSIDE, 0.0, 0.0, 0.0))
        _nearer(wd, np.float32(0.0 if penalty is None else penalty[k]), best, labels, np.int64(k),
                np.int64(by0 - y0), np.int64(bx0 - x0))
    return labels


# One pass where numpy made six temporaries of the box and two boolean-index passes (~2 ms of a 1 MP box); the
# same float32 sums and comparisons, so the same labels (tests/test_mosaic.py). No GIL: tiles render on threads.
@numba.njit(cache=True, nogil=True)
def _nearer(wd, pen, best, labels, k, oy, ox):  # pragma: no cover - compiled
    """Frame ``k`` takes the pixels of ``best``/``labels`` (offset ``oy, ox``) it covers (``wd[..., 1] >= 0.9999``)
    at a distance ``wd[..., 0] + pen`` no larger than the best so far (ties: the later frame)."""
    for y in range(wd.shape[0]):
        for x in range(wd.shape[1]):
            if wd[y, x, 1] >= np.float32(0.9999):
                d = wd[y, x, 0] + pen
                if d <= best[oy + y, ox + x] and np.isfinite(d):
                    best[oy + y, ox + x] = d
                    labels[oy + y, ox + x] = k


def label_colours(labels: np.ndarray, rows: int = 256) -> np.ndarray:
    """``(h, w, 3)`` uint8 BGR seam map: one pseudo-random colour per frame (golden-ratio hues, stable for a
    frame index), seams drawn dark, uncovered black."""
    img = np.empty(labels.shape + (3,), np.uint8)
    for r in range(0, labels.shape[0], rows):  # in bands: a dive's overview (32 MP) made 1 GB of float temporaries
        lab = labels[r:r + rows].astype(np.int64)
        hue = ((lab * 0.6180339887) % 1.0 * 180).astype(np.uint8)
        sat = (160 + (lab * 37) % 96).astype(np.uint8)
        val = (170 + (lab * 53) % 86).astype(np.uint8)
        img[r:r + rows] = cv2.cvtColor(np.stack([hue, sat, val], -1), cv2.COLOR_HSV2BGR)
    seam = np.zeros(labels.shape, bool)
    seam[:, 1:] |= labels[:, 1:] != labels[:, :-1]
    seam[1:, :] |= labels[1:, :] != labels[:-1, :]
    img[seam] = (40, 40, 40)
    img[labels < 0] = 0
    return img


def annotate_labels(img: np.ndarray, labels: np.ndarray, min_area: int = 900, step: int = 4) -> None:
    """Write each frame's index at the centroid of its region (regions of at least ``min_area`` px), in place."""
    sub = labels[::step, ::step]
    ks, inv, cnt = np.unique(sub.ravel(), return_inverse=True, return_counts=True)
    ys, xs = np.divmod(np.arange(sub.size), sub.shape[1])
    sx = np.bincount(inv, xs)
    sy = np.bincount(inv, ys)
    for m, k in enumerate(ks):
        if k < 0 or cnt[m] * step * step < min_area:
            continue
        x, y = int(sx[m] / cnt[m] * step), int(sy[m] / cnt[m] * step)
        cv2.putText(img, str(int(k)), (x - 8, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
