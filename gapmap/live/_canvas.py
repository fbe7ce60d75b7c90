"""The live view's mosaic: frames kept at preview size, drawn last-on-top into fixed tiles of the mosaic plane.

Canvas px = ``k * mosaic px`` (``k``: the scale, chosen from the first frame so that a preview lands about 1:1);
tile ``(i, j)`` holds canvas px ``[i T, (i + 1) T) x [j T, (j + 1) T)`` (``T = TILE`` px; i, j may be negative), so
a tile never moves when the map grows. A new frame is drawn into the tiles its footprint touches; frames that
moved (a correction, a piece moved by a bridge) have every tile under their old and new footprints redrawn from
the previews, in acquisition order; nothing else is touched. Each tile has a version, bumped when redrawn, that the
page uses to fetch only the tiles that changed. Past ``max_pixels`` of tiles the scale halves and every tile is
redrawn (a survey that keeps growing stays bounded).
"""

from __future__ import annotations

import cv2
import numpy as np

from ..io._mosaic import canvas_matrix, similarity_matrix, store_to_frame
from ..io._mosaic._coverage import area_footprints

TILE = 256


class LiveCanvas:
    """Tiles of the live mosaic (module docstring). ``draw(poses, previews, new, moved)`` after each update;
    ``tiles {(i, j): (T, T, 3) uint8}``, ``versions {(i, j): int}``; ``tiles_drawn``: tile renderings so far."""

    def __init__(self, max_pixels: int = 4_000_000):
        self.max_tiles = max(int(max_pixels) // (TILE * TILE), 4)
        self.k: float | None = None
        self.image_size: tuple[int, int] | None = None
        self.previews: dict[int, np.ndarray] = {}
        self.poses = np.zeros((0, 4))
        self.tiles: dict[tuple[int, int], np.ndarray] = {}
        self.versions: dict[tuple[int, int], int] = {}
        self.tiles_drawn = 0
        self._boxes: dict[int, tuple[int, int, int, int]] = {}  # tile range (i0, j0, i1, j1) inclusive, per frame

    # ------------------------------------------------------------------------------------------- geometry
    def _box(self, k: int) -> tuple[int, int, int, int] | None:
        q = area_footprints(self.poses[k][None], self.image_size)[0] * self.k
        if not np.all(np.isfinite(q)):
            return None
        lo, hi = np.floor(q.min(0)).astype(int), np.ceil(q.max(0)).astype(int)
        return (int(lo[0] // TILE), int(lo[1] // TILE), int(hi[0] // TILE), int(hi[1] // TILE))

    @staticmethod
    def _cells(box) -> list[tuple[int, int]]:
        i0, j0, i1, j1 = box
        return [(i, j) for j in range(j0, j1 + 1) for i in range(i0, i1 + 1)]

    def bounds(self) -> tuple[int, int, int, int] | None:
        """``(i0, j0, i1, j1)`` inclusive tile range drawn so far."""
        if not self.tiles:
            return None
        ij = np.asarray(list(self.tiles))
        return int(ij[:, 0].min()), int(ij[:, 1].min()), int(ij[:, 0].max()), int(ij[:, 1].max())

    # ------------------------------------------------------------------------------------------- drawing
    def _paint(self, cell: tuple[int, int], k: int) -> None:
        img = self.previews.get(k)
        if img is None:
            return
        w, h = self.image_size
        f = img.shape[1] / w
        i, j = cell
        A = canvas_matrix(self.k, np.array([i * TILE / self.k, j * TILE / self.k])) @ similarity_matrix(self.poses[k])
        A = A @ store_to_frame(f)
        tile = self.tiles[cell]
        warped = cv2.warpAffine(img, A[:2], (TILE, TILE), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        mask = cv2.warpAffine(np.full(img.shape[:2], 255, np.uint8), A[:2], (TILE, TILE), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT) >= 255
        tile[mask] = warped[mask]

    def _redraw(self, cells) -> None:
        cells = set(cells)
        for cell in cells:
            self.tiles[cell] = np.zeros((TILE, TILE, 3), np.uint8)
        for k in sorted(self._boxes):  # acquisition order: the last frame on top
            for cell in self._cells(self._boxes[k]):
                if cell in cells:
                    self._paint(cell, k)
        for cell in cells:
            self.versions[cell] = self.versions.get(cell, 0) + 1
        self.tiles_drawn += len(cells)

    def draw(self, poses: np.ndarray, image_size: tuple[int, int], previews: dict, new, moved) -> set:
        """Take the update's poses and previews; draw ``new`` frames, redraw under ``moved`` ones. Returns the
        tiles redrawn."""
        self.poses = np.asarray(poses, np.float64)
        self.image_size = tuple(int(v) for v in image_size)
        self.previews.update(previews)
        if self.k is None and self.previews:
            side = max(next(iter(self.previews.values())).shape[:2])
            self.k = side / max(self.image_size)
        if self.k is None:
            return set()
        dirty: set = set()
        for k in sorted(set(int(v) for v in moved) | set(int(v) for v in new)):
            if k >= len(self.poses):
                continue
            old = self._boxes.pop(k, None)
            if old is not None:
                dirty.update(self._cells(old))
            box = self._box(k)
            if box is not None:
                self._boxes[k] = box
                dirty.update(self._cells(box))
        if len(set(self.tiles) | dirty) > self.max_tiles:
            self._rescale()
            return set(self.tiles)
        self._redraw(dirty)
        return dirty

    def _rescale(self) -> None:
        """Halve the scale until the tiles fit ``max_tiles``, then draw everything again."""
        while True:
            self.k /= 2.0
            self._boxes = {k: b for k in range(len(self.poses)) if (b := self._box(k)) is not None}
            cells = {c for b in self._boxes.values() for c in self._cells(b)}
            if len(cells) <= self.max_tiles or self.k < 1e-4:
                break
        old = dict(self.versions)
        self.tiles.clear()
        self._redraw(cells)
        for cell in cells:  # versions only grow: a page never keeps a stale tile of the old scale
            self.versions[cell] = max(self.versions[cell], old.get(cell, 0) + 1)

    def mosaic(self) -> np.ndarray | None:
        """The whole canvas ``(H, W, 3)`` (the tiles' bounding box), or None before the first frame."""
        b = self.bounds()
        if b is None:
            return None
        i0, j0, i1, j1 = b
        out = np.zeros(((j1 - j0 + 1) * TILE, (i1 - i0 + 1) * TILE, 3), np.uint8)
        for (i, j), t in self.tiles.items():
            out[(j - j0) * TILE:(j - j0 + 1) * TILE, (i - i0) * TILE:(i - i0 + 1) * TILE] = t
        return out
