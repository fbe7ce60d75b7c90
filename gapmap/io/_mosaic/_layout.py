"""Canvas geometry of a mosaic picture and its world file (INTERFACE.md).

Conventions: frame pixel centres at integers (x right, y down, ORIGINAL px), ``H_i`` maps frame i into the mosaic
frame. The canvas is the bounding box of all frame footprints drawn at scale ``k`` (canvas px per mosaic-frame px):
``canvas = k * (mosaic - origin)``, so the centre of canvas pixel ``(col, row)`` is mosaic-frame point
``(origin_x + col / k, origin_y + row / k)``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...geometry import host


def similarity_matrix(p: np.ndarray) -> np.ndarray:
    """``(3, 3)`` ``H`` of one ``[s, theta, tx, ty]``."""
    s, t, tx, ty = p
    return np.array([[s * np.cos(t), -s * np.sin(t), tx], [s * np.sin(t), s * np.cos(t), ty], [0.0, 0.0, 1.0]])


def footprints(params: np.ndarray, width: int, height: int) -> np.ndarray:
    """``(N, 4, 2)`` mosaic coordinates of every frame's corner pixel centres."""
    c = host.corners(width, height)
    s, t, tx, ty = (params[:, k][:, None] for k in range(4))
    x = s * (np.cos(t) * c[:, 0] - np.sin(t) * c[:, 1]) + tx
    y = s * (np.sin(t) * c[:, 0] + np.cos(t) * c[:, 1]) + ty
    return np.stack([x, y], -1)


def mosaic_layout(params: np.ndarray, image_size: tuple[int, int],
                  max_pixels: int) -> tuple[float, np.ndarray, tuple[int, int]]:
    """``(scale k, origin (2,), (W, H))`` of the canvas: canvas px = ``k * (mosaic px - origin)``.

    The canvas is the bounding box of the finite footprints, downscaled (``k < 1``) to hold at most
    ``max_pixels``."""
    w, h = image_size
    quads = footprints(np.asarray(params, np.float64).reshape(-1, 4), w, h).reshape(-1, 2)
    finite = np.all(np.isfinite(quads), axis=1)
    quads = quads[finite] if finite.any() else np.zeros((1, 2))
    lo, hi = np.floor(quads.min(0)), np.ceil(quads.max(0))
    extent = np.maximum(hi - lo + 1.0, 1.0)
    scale = min(1.0, float(np.sqrt(max(int(max_pixels), 1) / (extent[0] * extent[1]))))
    size = (max(int(np.ceil(extent[0] * scale)), 1), max(int(np.ceil(extent[1] * scale)), 1))
    return scale, lo, size


def canvas_matrix(scale: float, origin: np.ndarray) -> np.ndarray:
    """``(3, 3)`` mosaic-frame px -> canvas px."""
    return np.array([[scale, 0.0, -scale * origin[0]], [0.0, scale, -scale * origin[1]], [0.0, 0.0, 1.0]])


def world_file(scale: float, origin: np.ndarray) -> list[float]:
    """The six world-file values ``[A, D, B, E, C, F]`` (INTERFACE.md ``mosaic.pgw``): ``X = A col + B row + C``,
    ``Y = D col + E row + F``, world = mosaic frame with y negated: ``1/k, 0, 0, -1/k, x0, -y0``."""
    k = float(scale)
    return [1.0 / k, 0.0, 0.0, -1.0 / k, float(origin[0]) + 0.0, -float(origin[1]) + 0.0]  # + 0.0: no "-0.0" lines


def tile_world_file(values: list[float], col0: int, row0: int) -> list[float]:
    """The world file of a tile whose top-left pixel is canvas pixel ``(col0, row0)`` of the mosaic ``values``
    describe (a tile of `render_tiles`): the same axes, the origin moved to the tile's first pixel centre."""
    A, D, B, E, C, F = (float(v) for v in values)
    return [A, D, B, E, C + A * col0 + B * row0 + 0.0, F + D * col0 + E * row0 + 0.0]


def write_world_file(path: str | Path, values: list[float]) -> None:
    """Write the six lines (``repr`` precision: a GIS reads them back exactly); atomic rename."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("".join(f"{float(v)!r}\n" for v in values))
    tmp.replace(path)
