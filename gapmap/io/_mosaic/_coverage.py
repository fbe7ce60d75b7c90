"""Coverage of the seafloor: how many frames saw each point, and the holes inside the surveyed region.

On a canvas of the mosaic's geometry (`_layout`: canvas px = ``S @ mosaic px``), every frame's footprint (the
quadrilateral of its pixel AREA, corners at ``-0.5`` and ``w - 0.5``, mapped by ``H_i``) adds one to the pixels
whose centre it contains. A hole is a connected set of uncovered
pixels (4-connected) that does not reach the canvas border: enclosed by the survey, so the vehicle could have gone
back there; an uncovered notch that opens to the outside is not a hole. Holes under ``min_hole_px`` canvas pixels
(slivers where two footprints meet) are left out.

``coverage.png`` (BGRA, the size and world file of ``mosaic.png``, so the two overlay): covered pixels coloured by
count (viridis, 1 .. the 99th percentile of the counts), uncovered pixels transparent, holes shaded and outlined in
red.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .._png import write_png
from ._layout import canvas_matrix, world_file, write_world_file

MAX_PIXELS = 8_000_000  # a larger mosaic gets its coverage at a reduced scale (its own world file)
HOLE_BGRA = (40, 40, 230, 255)


def area_footprints(params: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """``(N, 4, 2)`` mosaic-frame corners of every frame's pixel area (pixel centres at integers: the area reaches
    half a pixel past the corner centres)."""
    w, h = image_size
    c = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    p = np.asarray(params, np.float64).reshape(-1, 4)
    s, t, tx, ty = (p[:, k][:, None] for k in range(4))
    x = s * (np.cos(t) * c[:, 0] - np.sin(t) * c[:, 1]) + tx
    y = s * (np.sin(t) * c[:, 0] + np.cos(t) * c[:, 1]) + ty
    return np.stack([x, y], -1)


def coverage_counts(params: np.ndarray, image_size: tuple[int, int], S: np.ndarray, size: tuple[int, int],
                    frames=None) -> np.ndarray:
    """``(H, W) uint16``: the number of frames (all, or ``frames``) whose pixel area contains each canvas pixel
    centre; ``S (3, 3)`` mosaic px -> canvas px (a scale and a shift, `canvas_matrix`), ``size (W, H)``.

    Exact per pixel over each footprint's bounding box (the centre mapped back into the frame), where a polygon
    filler rounds the edges outwards by up to half a pixel and so counts an overlap that is not there."""
    W, H = size
    w, h = image_size
    k, ox, oy = float(S[0, 0]), float(S[0, 2]), float(S[1, 2])
    counts = np.zeros((H, W), np.uint16)
    quads = area_footprints(params, image_size)
    p = np.asarray(params, np.float64).reshape(-1, 4)
    for n in range(len(quads)) if frames is None else frames:
        q = quads[n]
        if not (np.all(np.isfinite(q)) and p[n, 0] > 0):
            continue
        c = q * k + [ox, oy]
        x0, y0 = np.maximum(np.floor(c.min(0)).astype(int), 0)
        x1, y1 = np.minimum(np.ceil(c.max(0)).astype(int) + 1, [W, H])
        if x1 <= x0 or y1 <= y0:
            continue
        s, t, tx, ty = p[n]
        cs, sn = np.cos(t) / s, np.sin(t) / s
        dx = ((np.arange(x0, x1) - ox) / k - tx)[None, :]
        dy = ((np.arange(y0, y1) - oy) / k - ty)[:, None]
        u = cs * dx + sn * dy   # inv(H_n): mosaic -> frame n
        v = cs * dy - sn * dx
        counts[y0:y1, x0:x1] += (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)
    return counts


def coverage_holes(counts: np.ndarray, min_hole_px: int = 4) -> tuple[np.ndarray, list[np.ndarray]]:
    """``(holes (H, W) bool, outlines)``: the uncovered pixels enclosed by covered ones (module docstring) and one
    outline per hole (``(P, 2)`` int canvas px, `cv2.findContours`)."""
    H, W = counts.shape
    empty = np.zeros((H + 2, W + 2), np.uint8)
    empty[1:-1, 1:-1] = counts == 0
    empty[0, :] = empty[-1, :] = empty[:, 0] = empty[:, -1] = 1  # the outside: one component with the border
    n, labels, stats, _ = cv2.connectedComponentsWithStats(empty, connectivity=4)
    outside = labels[0, 0]
    keep = np.zeros(n, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= max(int(min_hole_px), 1)
    keep[outside] = False
    holes = keep[labels[1:-1, 1:-1]]
    contours, _ = cv2.findContours(holes.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    return holes, [c.reshape(-1, 2) for c in contours]


def coverage_summary(counts: np.ndarray, holes: np.ndarray, outlines: list, scale: float) -> dict:
    """The numbers for report.json: ``area_px`` (mosaic-frame px^2 seen by at least one frame), ``holes`` (count),
    ``hole_area_px``, ``max_count``, ``mean_count`` (over the covered area), ``canvas_scale``."""
    covered = counts > 0
    px = 1.0 / (scale * scale)  # mosaic-frame px^2 per canvas px
    return {"area_px": float(covered.sum() * px), "holes": len(outlines), "hole_area_px": float(holes.sum() * px),
            "max_count": int(counts.max()) if counts.size else 0,
            "mean_count": float(counts[covered].mean()) if covered.any() else 0.0, "canvas_scale": float(scale)}


def coverage_picture(counts: np.ndarray, holes: np.ndarray, outlines: list, line_px: int = 2) -> np.ndarray:
    """``(H, W, 4) uint8`` BGRA picture of the coverage (module docstring)."""
    covered = counts > 0
    top = max(float(np.percentile(counts[covered], 99)) if covered.any() else 1.0, 1.0)
    level = np.clip((counts.astype(np.float32) - 1.0) / max(top - 1.0, 1.0), 0.0, 1.0)
    bgr = cv2.applyColorMap((level * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    out = np.zeros((*counts.shape, 4), np.uint8)
    out[..., :3] = bgr
    out[..., 3] = np.where(covered, 255, 0)
    out[holes] = (40, 40, 230, 90)
    if outlines:
        cv2.drawContours(out, [c.reshape(-1, 1, 2) for c in outlines], -1, HOLE_BGRA, max(int(line_px), 1))
    return out


def min_hole_px(image_size: tuple[int, int], scale: float) -> int:
    """Holes smaller than 0.1 % of a frame's area (canvas px), at least 4 px, are slivers."""
    return max(4, int(1e-3 * image_size[0] * image_size[1] * scale * scale))


def write_coverage(path: str | Path, params: np.ndarray, image_size: tuple[int, int], scale: float,
                   origin: np.ndarray, size: tuple[int, int], max_pixels: int = MAX_PIXELS) -> dict:
    """Write ``coverage.png`` and its world file (``.pgw``) on the mosaic's canvas (``scale``, ``origin``, ``size``;
    reduced to at most ``max_pixels``) and return `coverage_summary` with the file names."""
    f = min(1.0, float(np.sqrt(max_pixels / max(size[0] * size[1], 1))))
    scale_c = scale * f
    size_c = (max(int(np.ceil(size[0] * f)), 1), max(int(np.ceil(size[1] * f)), 1))
    counts = coverage_counts(params, image_size, canvas_matrix(scale_c, origin), size_c)
    holes, outlines = coverage_holes(counts, min_hole_px(image_size, scale_c))
    path = Path(path)
    write_png(path, coverage_picture(counts, holes, outlines))
    write_world_file(path.with_suffix(".pgw"), world_file(scale_c, origin))
    return coverage_summary(counts, holes, outlines, scale_c) | {
        "size": [int(size_c[0]), int(size_c[1])], "files": [path.name, path.with_suffix(".pgw").name]}
