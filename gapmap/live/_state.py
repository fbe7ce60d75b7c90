"""What the live page shows, kept up to date from the mapper's `MapUpdate`s on a thread of its own.

`LiveState.apply(update)` (the hub thread) folds an update into: the tiles of the live mosaic (`LiveCanvas`), the
latest frame, the trajectory (frame centres, 95 % centre ellipses, pieces), the links (consecutive, loop, virtual
with whether each is still open), the coverage (recomputed at most once a second and at the end, `_coverage`), the
counters (mapper counts, latency, updates merged because the view was busy, the input's drops and skipped
frames where the source counts them). `snapshot()` is the JSON the page draws (``/state.json`` and every
Server-Sent Event); images are encoded on request and cached per version. Readers (the HTTP threads) and the hub
share one lock.
"""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np

from .._records import percentiles_ms
from ..io._mosaic import canvas_matrix
from ..io._mosaic._coverage import coverage_counts, coverage_holes, coverage_picture, coverage_summary, min_hole_px
from ._canvas import TILE, LiveCanvas

_CHI2_95_2DOF = 5.991
COVERAGE_EVERY_S = 1.0


def ellipses(cov: np.ndarray, k: float) -> np.ndarray:
    """``(N, 3)`` ``[rx, ry, angle_deg]`` of the 95 % ellipses of ``cov (N, 2, 2)`` (mosaic px^2) in canvas px."""
    if not len(cov):
        return np.zeros((0, 3))
    vals, vecs = np.linalg.eigh(np.nan_to_num(cov))
    vals = np.clip(vals, 0.0, None)
    r = np.sqrt(_CHI2_95_2DOF * vals) * k
    ang = np.degrees(np.arctan2(vecs[:, 1, 1], vecs[:, 0, 1]))
    return np.stack([r[:, 1], r[:, 0], ang], -1)


def source_counters(source) -> dict:
    """The input's own counters, where it keeps them: frames ``dropped`` (a `FrameReader`'s drop policy) and
    ``skipped`` (unreadable frames)."""
    out = {}
    for name in ("dropped", "drops"):
        v = getattr(source, name, None)
        if isinstance(v, (int, np.integer)):
            out["dropped"] = int(v)
        elif isinstance(v, (list, tuple)):
            out["dropped"] = len(v)
    skipped = getattr(source, "skipped", None)
    if skipped is not None:
        out["skipped"] = len(skipped)
    return out


class LiveState:
    """The page's state (module docstring). ``source``: the run's `FrameSource` (for its counters), or None."""

    def __init__(self, max_pixels: int = 4_000_000, source=None):
        self.lock = threading.Lock()
        self.changed = threading.Condition(self.lock)
        self.canvas = LiveCanvas(max_pixels)
        self.source = source
        self.version = 0
        self.names: list[str] = []
        self.poses = np.zeros((0, 4))
        self.cov = np.zeros((0, 2, 2))
        self.components = np.zeros(0, np.int64)
        self.pieces: list[int] = []
        self.links: list[tuple[int, int, str]] = []       # matched links: (i, j, "consecutive" | "loop")
        self.virtual: list[tuple[int, int]] = []          # every virtual link made
        self.virtual_open: list[tuple[int, int]] = []
        self.failed = 0
        self.counters: dict = {}
        self.latencies: list[float] = []
        self.delays: list[float] = []  # s from a frame reaching the mapper to its update applied here
        self.coalesced = 0
        self.final = False
        self.done: dict | None = None  # the run's report once written (`finish_run`)
        self.frame = -1
        self.t_frame = 0.0
        self.image_size = (0, 0)
        self.latest: np.ndarray | None = None
        self.latest_version = 0
        self.coverage: dict | None = None
        self.coverage_png: bytes | None = None
        self.coverage_version = 0
        self._coverage_at = 0.0
        self._encoded: dict = {}

    # ----------------------------------------------------------------------------------------- the hub
    def apply(self, u) -> None:
        """Fold one `MapUpdate` in (the hub thread). Under the lock: the tiles a reader copies are never half drawn
        (the readers are the page's requests, never the mapping thread)."""
        with self.lock:
            self._apply(u)
            self.version += 1
            self.changed.notify_all()

    def _apply(self, u) -> None:
        n = u.frames
        cov = np.zeros((n, 2, 2))
        cov[: min(len(self.cov), n)] = self.cov[:n]
        if len(u.centre_cov_frames):
            cov[u.centre_cov_frames] = u.centre_cov
        for row in u.new_pairs:
            if row.kind == "virtual":
                self.virtual.append((int(row.i), int(row.j)))
            elif row.status == "matched":
                self.links.append((int(row.i), int(row.j), str(row.kind)))
            else:
                self.failed += 1
        if u.name is not None:
            self.names += [""] * (n - len(self.names))
            self.names[u.frame] = u.name
        for cell in self.canvas.draw(u.poses, u.image_size, u.previews, u.new_frames, u.moved):
            self._encoded.pop(("tile", cell), None)
        self.poses, self.cov, self.components = u.poses, cov, u.components
        self.pieces, self.virtual_open, self.image_size = list(u.pieces), list(u.virtual_open), u.image_size
        self.counters = dict(u.counters, flag=u.flag)
        if u.frame >= 0:
            self.latencies.append(u.latency_s)
            self.delays.append(time.time() - u.t_frame)
            self.frame, self.t_frame = u.frame, u.t_frame
            if u.frame in u.previews:
                self.latest, self.latest_version = u.previews[u.frame], self.latest_version + 1
        self._refresh_coverage(u.final)
        self.coalesced += u.coalesced
        self.final = self.final or u.final

    def _refresh_coverage(self, now: bool) -> None:
        if (now or time.perf_counter() >= self._coverage_at) and self.canvas.k is not None and len(self.poses):
            self.coverage, self.coverage_png = self._coverage(self.poses, self.image_size)
            self.coverage_version += 1
            self._coverage_at = time.perf_counter() + COVERAGE_EVERY_S

    def add_previews(self, previews: dict) -> None:
        """Draw frames mapped before this view began (a resumed run: `LiveServer` reads them again): ``previews``
        ``{state k: (h, w, 3) uint8}``; a frame the poses do not reach yet is drawn with the update that brings it."""
        with self.lock:
            if not len(self.poses):  # the map itself has not come yet: its first update draws them
                self.canvas.previews.update(previews)
                return
            for cell in self.canvas.draw(self.poses, self.image_size, previews, list(previews), ()):
                self._encoded.pop(("tile", cell), None)
            self._refresh_coverage(True)
            self.version += 1
            self.changed.notify_all()

    def _coverage(self, poses: np.ndarray, image_size) -> tuple[dict, bytes]:
        """The coverage of the live canvas' tiles box at its scale: numbers and the BGRA picture (PNG)."""
        k = self.canvas.k
        i0, j0, i1, j1 = self.canvas.bounds() or (0, 0, 0, 0)
        origin = np.array([i0 * TILE / k, j0 * TILE / k])
        size = ((i1 - i0 + 1) * TILE, (j1 - j0 + 1) * TILE)
        counts = coverage_counts(poses, image_size, canvas_matrix(k, origin), size)
        holes, outlines = coverage_holes(counts, min_hole_px(image_size, k))
        ok, png = cv2.imencode(".png", coverage_picture(counts, holes, outlines))
        summary = coverage_summary(counts, holes, outlines, k)
        summary["outlines"] = [(c + [i0 * TILE, j0 * TILE]).tolist() for c in outlines]
        summary["origin_px"], summary["size_px"] = [i0 * TILE, j0 * TILE], list(size)
        return summary, png.tobytes()

    def finish_run(self, report: dict | None) -> None:
        """The run ended (its report, or None when it failed or was interrupted): the page says so."""
        with self.lock:
            self.done = {"complete": bool(report.get("complete")), "frames": report.get("frames"),
                         "components": report.get("components")} if report is not None else {"complete": False}
            self.version += 1
            self.changed.notify_all()

    # ----------------------------------------------------------------------------------------- readers
    def snapshot(self) -> dict:
        """The JSON state of the page (module docstring)."""
        with self.lock:
            poses, cov, comps, k, size = self.poses, self.cov, self.components, self.canvas.k, self.image_size
            state = {
                "version": self.version, "frame": self.frame, "frames": int(len(poses)),
                "name": self.names[self.frame] if 0 <= self.frame < len(self.names) else None,
                "final": self.final, "done": self.done, "pieces": list(self.pieces), "piece_count": len(self.pieces),
                "counters": dict(self.counters, **source_counters(self.source), view_merged=self.coalesced,
                                 failed_attempts=self.failed),
                "latency_ms": percentiles_ms(self.latencies) if self.latencies else None,
                "last_latency_ms": 1e3 * self.latencies[-1] if self.latencies else None,
                "view_delay_ms": percentiles_ms(self.delays) if self.delays else None,
                "t_frame": self.t_frame, "t_state": time.time(),
                "links": [list(v) for v in self.links], "virtual": [list(v) for v in self.virtual],
                "virtual_open": [list(v) for v in self.virtual_open],
                "latest_version": self.latest_version, "coverage": self.coverage,
                "coverage_version": self.coverage_version, "image_size": list(size),
                "tile_px": TILE, "scale": k, "bounds": self.canvas.bounds(),
                "tiles": [[i, j, v] for (i, j), v in self.canvas.versions.items()],
                "tiles_drawn": self.canvas.tiles_drawn,
            }
        n = len(poses)
        if n and k is not None:
            w, h = size
            s, t, tx, ty = poses.T
            cx = s * (np.cos(t) * (w - 1) / 2 - np.sin(t) * (h - 1) / 2) + tx
            cy = s * (np.sin(t) * (w - 1) / 2 + np.cos(t) * (h - 1) / 2) + ty
            state["centres"] = np.round(np.stack([cx, cy], -1) * k, 2).tolist()
            state["ellipses"] = np.round(ellipses(cov, k), 2).tolist()
            state["components"] = comps.tolist()
        else:
            state["centres"], state["ellipses"], state["components"] = [], [], []
        state["poses"] = poses.tolist()
        return state

    def image(self, kind: str, key=None) -> bytes | None:
        """An encoded picture: ``"tile"`` (key ``(i, j)``, JPEG), ``"latest"`` (JPEG), ``"coverage"`` (PNG),
        ``"mosaic"`` (the whole live canvas, JPEG); None when there is none yet."""
        if kind == "coverage":
            with self.lock:
                return self.coverage_png
        with self.lock:
            cached = self._encoded.get((kind, key))
            version = (self.canvas.versions.get(key) if kind == "tile" else
                       self.latest_version if kind == "latest" else self.version)
            if cached is not None and cached[0] == version:
                return cached[1]
            if kind == "tile":
                img = self.canvas.tiles.get(key)
                img = None if img is None else img.copy()
            elif kind == "latest":
                img = self.latest
            else:
                img = self.canvas.mosaic()
        if img is None:
            return None
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
        data = buf.tobytes()
        with self.lock:
            self._encoded[(kind, key)] = (version, data)
        return data
