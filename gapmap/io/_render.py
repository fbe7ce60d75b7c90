"""Pictures of a mapping run: the mosaic and the trajectory (the paper's Fig. 3).

`render_mosaic`: every frame warped into the mosaic frame by its ``H_i`` (INTERFACE.md, ORIGINAL px), then
composited by one of `METHODS`:

- ``"multiband"`` (the config default): seams (each pixel from the frame whose centre is nearest,
  `_mosaic._seams`) and multi-band blending across them (`_mosaic._tiles`), rendered tile by tile;
- ``"nearest"``: the same seams, no blending;
- ``"feather"``: overlapping frames averaged with distance-to-border weights (ghosts where frames disagree);
- ``"last_on_top"``: in acquisition order, the last frame on top (the paper's mosaics).

Before compositing, ``illumination`` (``"overlaps"`` | ``"affine"`` | ``"multiplicative"`` | ``"none"``) removes the
light fall-off estimated from the survey itself and ``frame_gain`` equalises the exposure of every frame
(`_mosaic._illumination`). With ``illumination="none"``, ``frame_gain=False`` the last-on-top and feather
renderings are the plain ones. The canvas is the bounding box of all frame footprints; when
it would exceed ``max_pixels`` it is downscaled to fit (a warning is returned and the caller prints it): memory
stays bounded by ``max_pixels`` whatever the trajectory (a diverged estimate spanning 1e6 px still gives a small
picture, never an out-of-memory). Beside ``mosaic.png``: ``mosaic.pgw`` (world file, INTERFACE.md) always, and
on request the seam map (which frame each pixel came from) and the flat field.

The mosaic of a whole dive (``tiled``, `_mosaic._tiled`): ``"tiff"`` / ``"dzi"`` / ``"both"`` also write the
FULL-resolution canvas as a tiled multi-resolution output (``mosaic.tif`` + ``mosaic.tfw``: pyramidal BigTIFF for
QGIS; ``mosaic.dzi`` + ``mosaic_files/`` + ``mosaic.html``: Deep Zoom and a browser viewer), streamed tile row by
tile row from `render_tiles` (seam methods only), memory independent of the canvas size; ``mosaic.png`` is then the
same tiles box-reduced by the smallest power of two that fits ``max_pixels`` (its ``.pgw`` describes it), one
rendering pass. ``"auto"``: ``"tiff"`` when the full-resolution canvas exceeds ``max_pixels`` (a small survey keeps
the one PNG), ``"off"``: never. The tiled canvas is itself capped by ``tiled_max_pixels``
(a diverged trajectory must not fill the disk).

`render_trajectory`: frame centres (coloured by connected component), consecutive links (grey), non-consecutive
links (dotted blue), failed consecutive pairs / gaps (dashed red), and the 95 % uncertainty ellipse of every
frame centre from its marginal covariance. Image axes: x right, y down.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterable, Iterator
from pathlib import Path

import cv2
import numpy as np

from .._errors import ConfigError
from .._interrupt import poll
from .._schema import check_section, choices
from ._mosaic import (
    FrameStore,
    annotate_labels,
    blur_penalty,
    canvas_matrix,
    estimate_illumination,
    footprints,
    label_colours,
    mosaic_layout,
    render_tiles,
    similarity_matrix,
    store_factor,
    store_to_frame,
    to_bgr,
    world_file,
    write_coverage,
    write_world_file,
)
from ._mosaic._tiled import Overview, require_pyvips, write_tiled
from ._mosaic._tiles import check_tile_work
from ._png import write_png

_CHI2_95_2DOF = 5.991
METHODS = choices("mosaic.method")


def _write_png(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_png(path, img)


def _shrunk(images: Iterable[tuple[int, np.ndarray]], pre: float) -> Iterator[tuple[int, np.ndarray]]:
    """Frames as BGR at the store resolution (`_mosaic._store`), one at a time."""
    for k, image in images:
        img = to_bgr(image)
        if pre != 1.0:
            ih, iw = img.shape[:2]
            img = cv2.resize(img, (max(int(round(iw * pre)), 1), max(int(round(ih * pre)), 1)),
                             interpolation=cv2.INTER_AREA)
        yield k, img


def _composite_classic(frames: Iterable[tuple[int, np.ndarray]], params: np.ndarray, image_size, pre: float,
                       S: np.ndarray, origin: np.ndarray, scale: float, size: tuple[int, int], blend: bool,
                       want_labels: bool):
    """Last-on-top or feather canvas ``(H, W, 3) uint8``, labels ``(H, W) int32`` or None, frames drawn."""
    w, h = image_size
    W, H = size
    if blend:
        acc = np.zeros((H, W, 3), np.float32)
        wsum = np.zeros((H, W), np.float32)
        wmax = np.zeros((H, W), np.float32) if want_labels else None
    else:
        canvas = np.zeros((H, W, 3), np.uint8)
    labels = np.full((H, W), -1, np.int32) if want_labels else None
    # Feather weight: distance to the frame border (blending only), computed once per frame size.
    feather = None
    P = store_to_frame(pre)  # pixel-centre convention: x_orig = (x_pre + 0.5) / pre - 0.5
    drawn = 0
    for k, img in frames:
        poll()  # a signal stops the rendering here (`gapmap._interrupt.stoppable`)
        p = params[k]
        if not np.all(np.isfinite(p)):
            continue
        A = S @ similarity_matrix(p) @ P
        quad = footprints(p[None], w, h)[0]
        cq = (quad - origin) * scale
        x0, y0 = np.maximum(np.floor(cq.min(0)).astype(int) - 1, 0)
        x1, y1 = np.minimum(np.ceil(cq.max(0)).astype(int) + 2, [W, H])
        if x1 <= x0 or y1 <= y0:
            continue
        T = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]]) @ A
        bsize = (int(x1 - x0), int(y1 - y0))
        warped = cv2.warpAffine(img, T[:2], bsize, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        ones = np.full(img.shape[:2], 255, np.uint8)
        # only pixels whose bilinear footprint lies wholly inside the frame: no dark seams at frame borders
        mask = cv2.warpAffine(ones, T[:2], bsize, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT) >= 255
        if blend:
            if feather is None or feather.shape != img.shape[:2]:
                border = np.zeros((img.shape[0] + 2, img.shape[1] + 2), np.uint8)
                border[1:-1, 1:-1] = 1
                feather = cv2.distanceTransform(border, cv2.DIST_L2, 3)[1:-1, 1:-1].astype(np.float32)
            wt = cv2.warpAffine(feather, T[:2], bsize, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            wt = np.where(mask, wt, 0.0).astype(np.float32)
            acc[y0:y1, x0:x1] += warped.astype(np.float32) * wt[..., None]
            wsum[y0:y1, x0:x1] += wt
            if want_labels:
                top = wt > wmax[y0:y1, x0:x1]
                wmax[y0:y1, x0:x1][top] = wt[top]
                labels[y0:y1, x0:x1][top] = k
        else:
            roi = canvas[y0:y1, x0:x1]
            roi[mask] = warped[mask]  # last on top
            if want_labels:
                labels[y0:y1, x0:x1][mask] = k
        drawn += 1
    if blend:
        canvas = np.where(wsum[..., None] > 0, acc / np.maximum(wsum, 1e-6)[..., None], 0).astype(np.uint8)
        del acc, wsum
    return canvas, labels, drawn


def render_mosaic(path: str | Path, params: np.ndarray, image_size: tuple[int, int],
                  images: Iterable[tuple[int, np.ndarray]], max_pixels: int = 40_000_000,
                  blend: bool = False, *, method: str | None = None, illumination: str = "none",
                  frame_gain: bool = False, bands: int = 4, tile_px: int = 1024, memory_mb: int = 512,
                  seams_path: str | Path | None = None, flat_path: str | Path | None = None,
                  tiled: str = "off", tiled_compression: str = "jpeg", tiled_max_pixels: int = 4_000_000_000,
                  coverage_path: str | Path | None = None, config: dict | None = None, kept=None) -> dict:
    """Write the mosaic to ``path`` (PNG) and its world file beside it (``path`` with suffix ``.pgw``).

    ``images`` yields ``(frame index, image)`` in drawing order, read once. ``method`` (one of `METHODS`; None:
    ``"feather"`` if ``blend`` else ``"last_on_top"``). ``illumination``/``frame_gain``:
    module docstring. ``bands``: pyramid levels of ``"multiband"``; ``tile_px``: tile side of the seam methods;
    ``memory_mb``: frames beyond this are kept in a memory-mapped temporary file. ``seams_path``,
    ``flat_path``: optional PNGs of the seam map and of the flat field (grey, brightest = 255). ``tiled``,
    ``tiled_compression``, ``tiled_max_pixels``: the tiled full-resolution output (module docstring).
    ``coverage_path``: ``coverage.png`` (+ ``.pgw``), how many frames saw each point and the holes
    (`_mosaic._coverage`), its numbers in ``report["coverage"]``. ``config``: a ``[mosaic]`` section
    (gapmap/data/default.toml): its keys replace the keyword arguments, and with ``pictures = true`` the seam map
    and flat field go beside ``path`` as ``seams.png`` and ``flatfield.png``, with ``coverage = true`` the coverage as
    ``coverage.png``. ``kept``: a `FrameSpool` (`_mosaic._spool`) holding more frames by state index, kept while
    mapping (``images`` then gives the others): they are drawn as if ``images`` had given them.

    Returns ``{"size": (W, H), "scale": mosaic px -> canvas px, "frames": drawn, "warning": str | None,
    "report": the dict for report.json (size, scale, origin, world_file, method, illumination, ...; with a tiled
    output also ``"tiled"``: format, size, scale, origin, world_file of the full level, levels, files, bytes)}``;
    size, scale, origin and world_file always describe the PNG.
    """
    if config is not None:
        c = config
        max_pixels, blend = int(c.get("max_pixels", max_pixels)), bool(c.get("blend", blend))
        method = "feather" if blend else c.get("method", method)
        illumination, frame_gain = c.get("illumination", illumination), bool(c.get("frame_gain", frame_gain))
        bands, tile_px, memory_mb = c.get("bands", bands), c.get("tile_px", tile_px), c.get("memory_mb", memory_mb)
        tiled, tiled_compression = c.get("tiled", tiled), c.get("tiled_compression", tiled_compression)
        tiled_max_pixels = int(c.get("tiled_max_pixels", tiled_max_pixels))
        if c.get("pictures", False):
            seams_path, flat_path = Path(path).with_name("seams.png"), Path(path).with_name("flatfield.png")
        if c.get("coverage", False):
            coverage_path = Path(path).with_name("coverage.png")
    method = method or ("feather" if blend else "last_on_top")
    # bad settings fail here, before any frame is read (the tiled output's method too: gapmap._settings.RULES)
    check_section("mosaic", {"method": method, "illumination": illumination, "bands": int(bands),
                             "tiled": str(tiled), "tiled_compression": str(tiled_compression)})
    params = np.asarray(params, np.float64).reshape(-1, 4)
    n = len(params)
    w, h = (int(v) for v in image_size)
    _, _, (FW, FH) = mosaic_layout(params, (w, h), tiled_max_pixels)
    fmt, note = _tiled_format(str(tiled), str(tiled_compression), method, FW * FH, int(max_pixels))
    if fmt is not None:
        info = _render_tiled(Path(path), params, (w, h), images, int(max_pixels), method, illumination,
                             bool(frame_gain), int(bands), int(tile_px), int(memory_mb), seams_path, flat_path,
                             fmt, str(tiled_compression), int(tiled_max_pixels), kept)
        return _with_coverage(coverage_path, params, (w, h), info)
    scale, origin, (W, H) = mosaic_layout(params, (w, h), max_pixels)
    if method in ("multiband", "nearest"):  # before any frame is read
        check_tile_work((W, H), int(tile_px), max(1, int(round(int(bands) + np.log2(scale)))), method, int(bands))
    warning = None
    if scale < 1.0:
        warning = (f"the mosaic would be {int(round(W / scale))}x{int(round(H / scale))} px; "
                   f"downscaled by {scale:.3g} to {W}x{H} (mosaic.max_pixels = {int(max_pixels)})")
        warning += f"; {note}" if note else ""
    S = canvas_matrix(scale, origin)
    pre = store_factor(scale, (w, h))
    want_labels = seams_path is not None
    corrected = illumination != "none" or frame_gain
    illum = None
    if method in ("last_on_top", "feather") and not corrected:
        if kept is not None:  # drawing order: state order, the kept frames among the others
            images = heapq.merge(images, ((k, kept.get(k)) for k in sorted(kept.names)), key=lambda kv: kv[0])
        canvas, labels, drawn = _composite_classic(_shrunk(images, pre), params, (w, h), pre, S, origin, scale,
                                                   (W, H), method == "feather", want_labels)
    else:
        valid = np.all(np.isfinite(params), axis=1)
        store = FrameStore.from_images(images, n, (w, h), pre, valid, budget_bytes=int(memory_mb) << 20, kept=kept)
        try:
            if corrected:
                illum = estimate_illumination(store, params, illumination, bool(frame_gain))
                store.correct(illum)
            idx = [k for k in range(n) if store.present[k]]
            if method in ("last_on_top", "feather"):
                frames = ((k, store.get(k)) for k in idx)
                canvas, labels, drawn = _composite_classic(frames, params, (w, h), pre, S, origin, scale, (W, H),
                                                           method == "feather", want_labels)
            else:
                # a downscaled canvas blends over as many MOSAIC px as a full one: fewer bands
                eff_bands = max(1, int(round(int(bands) + np.log2(scale))))
                canvas, labels, drawn = _composite_tiles(store, None, params, idx, (w, h), pre, S, (W, H),
                                                         method, eff_bands, int(tile_px), want_labels)
        finally:
            store.close()
    return _with_coverage(coverage_path, params, (w, h),
                          _finish(Path(path), canvas, labels, illum, params, scale, origin, drawn, warning, method,
                                  illumination, frame_gain, seams_path, flat_path))


def _with_coverage(coverage_path, params, image_size, info: dict) -> dict:
    """``info`` of `render_mosaic` with ``coverage.png`` written on the PNG's canvas (`_mosaic._coverage`)."""
    if coverage_path is not None:
        rep = info["report"]
        info["report"]["coverage"] = write_coverage(coverage_path, params, image_size, rep["scale"],
                                                    np.asarray(rep["origin"]), tuple(rep["size"]))
    return info


def _finish(path: Path, canvas, labels, illum, params, scale, origin, drawn, warning, method, illumination,
            frame_gain, seams_path, flat_path, tiled: dict | None = None) -> dict:
    """Write the PNG, its world file and the pictures; the returned info of `render_mosaic`."""
    H, W = canvas.shape[:2]
    _write_png(path, canvas)
    del canvas
    world = world_file(scale, origin)
    write_world_file(path.with_suffix(".pgw"), world)
    pictures = {"world_file": path.with_suffix(".pgw").name}
    if labels is not None:
        seams = label_colours(labels)
        annotate_labels(seams, labels)
        _write_png(Path(seams_path), seams)
        pictures["seams"] = Path(seams_path).name
    if flat_path is not None and illum is not None and illum.flat is not None:
        flat = illum.flat.mean(axis=2)
        _write_png(Path(flat_path), np.clip(255.0 * flat / max(float(flat.max()), 1e-6), 0, 255).astype(np.uint8))
        pictures["flat_field"] = Path(flat_path).name
    if tiled is not None:
        pictures.update(tiled["files"])
    report = {"size": [int(W), int(H)], "scale": float(scale), "warning": warning, "method": method,
              "illumination": illumination, "frame_gain": bool(frame_gain),
              "origin": [float(origin[0]), float(origin[1])], "world_file": world, "files": pictures}
    if tiled is not None:
        report["tiled"] = tiled
    if illum is not None and illum.gain is not None:
        n = len(params)
        g = illum.gain[np.asarray([k for k in range(n) if np.all(np.isfinite(params[k]))], int)]
        report["frame_gain_range"] = [float(g.min()), float(g.max())] if g.size else None
    return {"size": (W, H), "scale": scale, "frames": drawn, "warning": warning, "report": report}


def _render_tiled(path: Path, params, image_size, images, max_pixels, method, illumination, frame_gain, bands,
                  tile_px, memory_mb, seams_path, flat_path, fmt, compression, tiled_max_pixels, kept=None) -> dict:
    """The tiled full-resolution output (`_mosaic._tiled`) and ``mosaic.png`` as its overview, one pass over the
    tiles: the overview is every tile box-reduced by the smallest power of two that fits ``max_pixels``."""
    n = len(params)
    w, h = image_size
    scale, origin, (W, H) = mosaic_layout(params, (w, h), tiled_max_pixels)
    warning = None
    if scale < 1.0:
        warning = (f"the tiled mosaic would be {int(round(W / scale))}x{int(round(H / scale))} px; downscaled by "
                   f"{scale:.3g} to {W}x{H} (mosaic.tiled_max_pixels = {int(tiled_max_pixels)})")
    factor = 1
    while -(-W // factor) * -(-H // factor) > max_pixels:
        factor *= 2
    # a tile row is the one strip in memory: at most ~256 MB however wide the canvas; tiles start at multiples of
    # the overview factor
    tile = min(int(tile_px), max(64, (256 << 20) // (3 * W)))
    tile = max(-(-tile // factor) * factor, factor)
    check_tile_work((W, H), tile, max(1, int(round(bands + np.log2(scale)))), method, bands)
    S = canvas_matrix(scale, origin)
    pre = store_factor(scale, (w, h))
    valid = np.all(np.isfinite(params), axis=1)
    overview = Overview((W, H), factor, seams_path is not None)
    store = FrameStore.from_images(images, n, (w, h), pre, valid, budget_bytes=memory_mb << 20, kept=kept)
    illum = None
    try:
        if illumination != "none" or frame_gain:
            illum = estimate_illumination(store, params, illumination, frame_gain)
            store.correct(illum)
        idx = [k for k in range(n) if store.present[k]]
        eff_bands = max(1, int(round(bands + np.log2(scale))))
        strips, drawn = _tiled_strips(store, params, idx, (w, h), pre, S, (W, H), method, eff_bands, tile, overview)
        world = world_file(scale, origin)
        tiled = write_tiled(path, strips, (W, H), fmt, world, compression)
    finally:
        store.close()
    tiled.update(scale=float(scale), origin=[float(origin[0]), float(origin[1])], world_file=world,
                 overview_factor=factor, render_tile_px=tile)
    oscale, oorigin = overview.geometry(scale, origin)
    return _finish(path, overview.image, overview.labels, illum, params, oscale, oorigin, drawn, warning, method,
                   illumination, frame_gain, seams_path, flat_path, tiled)


def _tile_geometry(params, idx, image_size, pre, S, size):
    """``(affines {k: (3, 3) store px -> canvas px}, boxes (N, 4) int)`` of the frames `render_tiles` draws."""
    w, h = image_size
    W, H = size
    P = store_to_frame(pre)
    affines, boxes = {}, np.zeros((len(params), 4), int)
    for k in idx:
        A = S @ similarity_matrix(params[k]) @ P
        cq = (S[:2, :2] @ footprints(params[k][None], w, h)[0].T).T + S[:2, 2]
        x0, y0 = np.maximum(np.floor(cq.min(0)).astype(int) - 1, 0)
        x1, y1 = np.minimum(np.ceil(cq.max(0)).astype(int) + 2, [W, H])
        if x1 > x0 and y1 > y0:
            affines[k] = A
            boxes[k] = (x0, y0, x1, y1)
    return affines, boxes


def _composite_tiles(store, illum, params, idx, image_size, pre, S, size, method, bands, tile_px, want_labels):
    """Canvas from `render_tiles`: the seam methods, one tile in flight."""
    W, H = size
    affines, boxes = _tile_geometry(params, idx, image_size, pre, S, size)
    canvas = np.zeros((H, W, 3), np.uint8)
    labels = np.full((H, W), -1, np.int32) if want_labels else None
    penalty = blur_penalty(store.sharpness, store.present)
    for x0, y0, img, lab in render_tiles(store, illum, affines, boxes, (W, H), method, bands, tile_px, penalty):
        canvas[y0:y0 + img.shape[0], x0:x0 + img.shape[1]] = img
        if want_labels:
            labels[y0:y0 + lab.shape[0], x0:x0 + lab.shape[1]] = lab
    drawn = len(affines)
    return canvas, labels, drawn


def _tiled_strips(store, params, idx, image_size, pre, S, size, method, bands, tile_px, overview):
    """The full canvas as row strips ``(tile, W, 3)`` uint8 for `write_tiled`, each tile also reduced into
    ``overview`` (an `Overview`); one strip buffer, reused (the PNG stream has consumed a strip before asking for
    the next). Returns ``(strip iterator, drawn)``."""
    W, H = size
    affines, boxes = _tile_geometry(params, idx, image_size, pre, S, size)
    penalty = blur_penalty(store.sharpness, store.present)

    def strips():
        row = None
        for x0, y0, img, lab in render_tiles(store, None, affines, boxes, (W, H), method, bands, tile_px, penalty):
            if row is None:
                row = np.zeros((img.shape[0], W, 3), np.uint8)
            row[:img.shape[0], x0:x0 + img.shape[1]] = img
            overview.add(x0, y0, img, lab)
            if x0 + img.shape[1] >= W:
                yield row[:img.shape[0]]

    return strips(), len(affines)


def _tiled_format(tiled: str, compression: str, method: str, full_pixels: int,
                  max_pixels: int) -> tuple[str | None, str | None]:
    """``(format or None, note)``: what ``mosaic.tiled`` asks for (module docstring), and why "auto" said no
    (the settings are checked: an explicit format has a seam method)."""
    if tiled == "off" or (tiled == "auto" and full_pixels <= max_pixels):
        return None, None
    if method not in ("multiband", "nearest"):
        return None, f"no tiled full-resolution mosaic: mosaic.method = {method!r} draws one canvas"
    if tiled == "auto":
        try:
            require_pyvips()
        except ConfigError as e:
            return None, f"no tiled full-resolution mosaic: {e}"
        return "tiff", None
    require_pyvips()  # asked for explicitly: fail before reading any frame
    return tiled, None


def centre_covariances(params: np.ndarray, marginals: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """``(N, 2, 2)`` covariance of every frame centre's mosaic position, first order from ``marginals (N, 4, 4)``."""
    w, h = image_size
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    s, t = params[:, 0], params[:, 1]
    c, si = np.cos(t), np.sin(t)
    J = np.zeros((len(params), 2, 4))
    J[:, 0, 0], J[:, 0, 1], J[:, 0, 2] = c * cx - si * cy, s * (-si * cx - c * cy), 1.0
    J[:, 1, 0], J[:, 1, 1], J[:, 1, 3] = si * cx + c * cy, s * (c * cx - si * cy), 1.0
    return J @ marginals @ np.swapaxes(J, 1, 2)


def render_trajectory(path: str | Path, params: np.ndarray, image_size: tuple[int, int], pairs,
                      marginals: np.ndarray | None = None, components: np.ndarray | None = None,
                      title: str | None = None) -> None:
    """Write the trajectory picture (PNG). ``pairs``: rows with ``i, j, kind, status`` (attributes or keys)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import EllipseCollection, LineCollection
    from matplotlib.patches import Patch

    params = np.asarray(params, np.float64).reshape(-1, 4)
    n = len(params)
    w, h = image_size
    cen = np.stack([params[:, 0] * (np.cos(params[:, 1]) * (w - 1) / 2 - np.sin(params[:, 1]) * (h - 1) / 2)
                    + params[:, 2],
                    params[:, 0] * (np.sin(params[:, 1]) * (w - 1) / 2 + np.cos(params[:, 1]) * (h - 1) / 2)
                    + params[:, 3]], -1)

    def get(r, key):
        return r[key] if isinstance(r, dict) else getattr(r, key)

    groups = {"consecutive": [], "loop": [], "gap": []}
    for r in pairs:
        i, j, kind, status = int(get(r, "i")), int(get(r, "j")), get(r, "kind"), get(r, "status")
        if not (0 <= i < n and 0 <= j < n):
            continue
        if kind == "consecutive" and status == "failed":
            groups["gap"].append((cen[i], cen[j]))
        elif status == "matched":
            groups["consecutive" if kind == "consecutive" else "loop"].append((cen[i], cen[j]))
    span = np.ptp(cen, axis=0) if n else np.ones(2)
    aspect = float(np.clip((span[1] + h) / max(span[0] + w, 1.0), 0.3, 3.0))
    fig, ax = plt.subplots(figsize=(9, max(3.0, 9 * aspect) if aspect < 1.6 else 9 * 1.6))
    style = {"consecutive": dict(colors="0.55", linewidths=0.8, linestyles="solid"),
             "loop": dict(colors="tab:blue", linewidths=0.6, linestyles="dotted"),
             "gap": dict(colors="tab:red", linewidths=1.2, linestyles="dashed")}
    labels = {"consecutive": "consecutive links", "loop": "non-consecutive links", "gap": "gaps (failed consecutive)"}
    for key in ("loop", "consecutive", "gap"):
        if groups[key]:
            ax.add_collection(LineCollection(groups[key], label=f"{labels[key]} ({len(groups[key])})", **style[key]))
    handles = []
    if marginals is not None and n:
        cov = centre_covariances(params, np.asarray(marginals, np.float64).reshape(n, 4, 4), (w, h))
        vals, vecs = np.linalg.eigh(cov)
        vals = np.clip(vals, 0.0, None)
        ok = np.all(np.isfinite(vals), axis=1) & (vals[:, 1] > 0)
        if ok.any():
            # 95 % region: semi-axes sqrt(chi2 * lambda); EllipseCollection wants full widths
            widths = 2 * np.sqrt(_CHI2_95_2DOF * vals[ok, 1])
            heights = 2 * np.sqrt(_CHI2_95_2DOF * vals[ok, 0])
            angles = np.degrees(np.arctan2(vecs[ok, 1, 1], vecs[ok, 0, 1]))
            ax.add_collection(EllipseCollection(widths, heights, angles, units="xy", offsets=cen[ok],
                                                offset_transform=ax.transData, facecolors="none",
                                                edgecolors="tab:green", linewidths=0.5, alpha=0.7))
            handles.append(Patch(facecolor="none", edgecolor="tab:green", label="95 % centre uncertainty"))
    comp = np.zeros(n, int) if components is None else np.asarray(components, int)
    ncomp = int(comp.max()) + 1 if n else 1
    sc = ax.scatter(cen[:, 0], cen[:, 1], c=comp, s=8, cmap="tab10" if ncomp <= 10 else "viridis",
                    vmin=0, vmax=max(ncomp - 1, 1) if ncomp > 1 else 9, zorder=3, label="frame centres")
    if ncomp > 1:
        sc.set_label(f"frame centres ({ncomp} components)")
    if n:
        ax.annotate("0", cen[0], fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax.annotate(str(n - 1), cen[-1], fontsize=7, xytext=(3, 3), textcoords="offset points")
        pad = 0.05 * max(span.max(), w)
        ax.set_xlim(cen[:, 0].min() - pad - w / 2, cen[:, 0].max() + pad + w / 2)
        ax.set_ylim(cen[:, 1].max() + pad + h / 2, cen[:, 1].min() - pad - h / 2)  # y down
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x (px, mosaic frame)")
    ax.set_ylabel("y (px, mosaic frame)")
    ax.set_title(title or f"trajectory: {n} frames")
    lines, _ = ax.get_legend_handles_labels()
    ax.legend(handles=lines + handles, loc="best", fontsize=7, framealpha=0.8)
    ax.grid(True, alpha=0.2)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp, dpi=130)
    plt.close(fig)
    tmp.replace(path)
