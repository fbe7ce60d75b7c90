"""Seam-based mosaic rendering, tile by tile: memory bounded by one tile's pyramid, not by the survey.

For every tile of ``tile_px x tile_px`` canvas pixels: the frames whose footprint reaches the tile (plus an
apron), their seam labels (`_seams.label_box`), then

- ``"multiband"``: Burt & Adelson Laplacian pyramids (``bands`` levels, float32, `_multiband`): each frame
  contributes through the Gaussian pyramid of its own label region, so low frequencies
  (residual exposure, vignetting) are blended over a wide band across each seam and fine detail over a narrow
  one: no step, no ghosting. Each frame is warped with replicated borders into its label box plus the pyramid's
  reach, so nothing dark bleeds in from outside its footprint.
- ``"nearest"``: each pixel from its label frame, no blending (the seams as they are).

The apron (``3 * 2**bands`` px, about the reach of the coarsest level's 5-tap kernels) makes a tile's interior
independent of where the tile boundaries fall: tiled and untiled renderings agree to 1-2 grey levels. Each frame
enters the pyramids over its label box grown by ``2 * 2**bands`` px (`_REACH`), where its mask's coarse levels
still weigh.
"""

from __future__ import annotations

import collections
import os
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import cv2
import numba
import numpy as np
from scipy import ndimage

from ..._interrupt import pause_point, poll
from ._seams import centre_distance_map, label_box


_REACH = 2  # frame ROI margin in units of 2**bands (3 changes the demo mosaic by < 0.1 grey level, costs 1.5x)


# pixels the tiles' pyramids cover per mosaic pixel beyond which a rendering is refused before it starts
# (mosaic.tile_px = 16 with mosaic.bands = 10 on 8 frames: every 16 px tile padded by 3072 px, 279 s)
TILE_WORK_MAX = 64.0


def _apron(method: str, bands: int) -> int:
    return 3 << int(bands) if method == "multiband" else 0


def tile_work(size: tuple[int, int], tile_px: int, bands: int, method: str) -> float:
    """Pixels `render_tiles` covers per canvas pixel of ``size = (W, H)``: every tile is rendered with its apron
    (clipped to the canvas), so small tiles and many bands multiply the work."""
    W, H = (max(int(v), 1) for v in size)
    t, a = max(int(tile_px), 16), _apron(method, bands)
    return -(-W // t) * -(-H // t) * min(t + 2 * a, W) * min(t + 2 * a, H) / (W * H)


def check_tile_work(size: tuple[int, int], tile_px: int, bands: int, method: str, asked_bands: int) -> None:
    """Refuse, before any frame is read, settings whose tiles would render more than ``TILE_WORK_MAX`` times the
    canvas (one line saying which ``mosaic.tile_px`` would do). ``bands``: the levels used at this canvas scale,
    ``asked_bands``: ``mosaic.bands``."""
    work = tile_work(size, tile_px, bands, method)
    if work <= TILE_WORK_MAX:
        return
    from ..._errors import ConfigError

    t = max(int(tile_px), 16)
    while t < max(size) and tile_work(size, t, bands, method) > TILE_WORK_MAX:
        t *= 2
    fix = (f"use mosaic.tile_px >= {t}" if tile_work(size, t, bands, method) <= TILE_WORK_MAX
           else "use fewer mosaic.bands")
    raise ConfigError(f"mosaic.tile_px = {int(tile_px)} with mosaic.bands = {int(asked_bands)} would render each "
                      f"tile with a {_apron(method, bands)} px apron, {work:.0f} times the {size[0]}x{size[1]} px "
                      f"mosaic: {fix}")


def render_tiles(store, illum, affines: dict[int, np.ndarray], boxes: np.ndarray, canvas_size: tuple[int, int],
                 method: str = "multiband", bands: int = 4, tile_px: int = 1024, penalty: np.ndarray | None = None,
                 workers: int | None = None) -> Iterator[tuple[int, int, np.ndarray, np.ndarray]]:
    """Yield ``(x0, y0, image (h, w, 3) uint8, labels (h, w) int32)`` for every tile of the canvas, row-major.

    ``store``: a `FrameStore`; ``illum``: an `Illumination` (or None); ``affines[k] (3, 3)``: store px -> canvas
    px of every drawable frame; ``boxes (N, 4)`` int: their canvas bounding boxes ``x0, y0, x1, y1`` (exclusive
    ends); ``penalty (N,)``: seam cost per frame (`_seams.blur_penalty`); uncovered pixels are black, label -1.
    ``workers``: tiles rendered at once by threads (None: up to 2 cores). A tile is a pure function of the store
    and the geometry (OpenCV and numpy release the GIL for most of it), so the tiles and their order are the same
    whatever the number."""
    W, H = canvas_size
    tile_px = max(int(tile_px), 16)
    sw, sh = store.size
    geometry = (store, illum, affines, boxes, (W, H), method, bands, tile_px, penalty,
                centre_distance_map(sw, sh), np.array(sorted(affines), int))
    origins = [(tx0, ty0) for ty0 in range(0, H, tile_px) for tx0 in range(0, W, tile_px)]
    workers = min(2, os.cpu_count() or 1) if workers is None else max(int(workers), 1)
    workers = 1 if illum is not None else workers  # its numba kernels are parallel: one caller at a time
    if workers == 1:
        for origin in origins:
            pause_point("tile")
            poll()  # a signal stops the rendering here (`gapmap._interrupt.stoppable`)
            yield _tile(geometry, *origin)
        return
    with ThreadPoolExecutor(workers, thread_name_prefix="gapmap-tile") as pool:
        ahead: collections.deque = collections.deque()  # the next tiles, in order, at most `workers` of them
        try:
            for origin in origins:
                pause_point("tile")
                poll()
                ahead.append(pool.submit(_tile, geometry, *origin))
                if len(ahead) > workers:
                    yield ahead.popleft().result()
            while ahead:
                yield ahead.popleft().result()
        finally:
            for f in ahead:  # stopped early (a signal, an error downstream): nothing more is started
                f.cancel()


def _tile(geometry, tx0: int, ty0: int) -> tuple[int, int, np.ndarray, np.ndarray]:
    """The tile of `render_tiles` at canvas ``(tx0, ty0)``."""
    store, illum, affines, boxes, (W, H), method, bands, tile_px, penalty, dmap, order = geometry
    apron = _apron(method, bands)
    tx1, ty1 = min(tx0 + tile_px, W), min(ty0 + tile_px, H)
    px0, py0 = max(tx0 - apron, 0), max(ty0 - apron, 0)
    px1, py1 = min(tx1 + apron, W), min(ty1 + apron, H)
    b = boxes[order] if len(order) else np.zeros((0, 4), int)
    near = order[(b[:, 0] < px1) & (b[:, 2] > px0) & (b[:, 1] < py1) & (b[:, 3] > py0)]
    labels = label_box(list(near), affines, boxes, dmap, (px0, py0, px1, py1), penalty)
    inner = (slice(ty0 - py0, ty1 - py0), slice(tx0 - px0, tx1 - px0))
    objects = ndimage.find_objects(labels + 1)  # bounding slices of every label, one pass
    present = {k - 1: sl for k, sl in enumerate(objects, start=1) if sl is not None}
    if not present:
        return tx0, ty0, np.zeros((ty1 - ty0, tx1 - tx0, 3), np.uint8), labels[inner].copy()
    if method == "multiband":
        img = _multiband(store, illum, affines, labels, present, (px0, py0), bands, _REACH << bands)
    else:
        img = _nearest(store, illum, affines, labels, present, (px0, py0))
    out = img[inner]
    out[labels[inner] < 0] = 0
    return tx0, ty0, np.ascontiguousarray(out), labels[inner].copy()


def _corrected(store, illum, k: int) -> np.ndarray:
    img = store.get(k)
    return illum.apply(img, k) if illum is not None else img


def _label_bbox(labels: np.ndarray, sl: tuple[slice, slice], grow: int) -> tuple[int, int, int, int]:
    """``x0, y0, x1, y1`` of a label's bounding slices ``sl`` grown by ``grow`` px, inside ``labels``."""
    h, w = labels.shape
    return (max(sl[1].start - grow, 0), max(sl[0].start - grow, 0), min(sl[1].stop + grow, w),
            min(sl[0].stop + grow, h))


def _warp(img: np.ndarray, affine: np.ndarray, x0: int, y0: int, x1: int, y1: int, border: int) -> np.ndarray:
    """Bicubic: bilinear resampling at fractional offsets keeps only ~70 % of the frames' Laplacian energy
    (sparus video: 0.72 of the frames' detail bilinear, 0.99 bicubic, for +15 % render time)."""
    T = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]]) @ affine
    return cv2.warpAffine(img, T[:2], (x1 - x0, y1 - y0), flags=cv2.INTER_CUBIC, borderMode=border)


def _nearest(store, illum, affines, labels, present, origin) -> np.ndarray:
    px0, py0 = origin
    out = np.zeros(labels.shape + (3,), np.uint8)
    for k, sl in present.items():
        x0, y0, x1, y1 = _label_bbox(labels, sl, 0)
        warped = _warp(_corrected(store, illum, k), affines[k], px0 + x0, py0 + y0, px0 + x1, py0 + y1,
                       cv2.BORDER_REPLICATE)
        m = labels[y0:y1, x0:x1] == k
        out[y0:y1, x0:x1][m] = warped[m]
    return out


def _multiband(store, illum, affines, labels, present, origin, bands: int, reach: int) -> np.ndarray:
    """Laplacian-pyramid blend of the frames in one padded tile (float32 throughout: OpenCV's
    ``detail.MultiBandBlender`` works in int16 and measurably loses fine detail, ~20 % of the Laplacian energy of
    a single frame fed alone)."""
    px0, py0 = origin
    h, w = labels.shape
    step = 1 << bands
    hp, wp = -(-h // step) * step, -(-w // step) * step
    num = [np.zeros((hp >> lv, wp >> lv, 3), np.float32) for lv in range(bands + 1)]
    den = [np.zeros((hp >> lv, wp >> lv), np.float32) for lv in range(bands + 1)]
    for k, sl in present.items():
        x0, y0, x1, y1 = _label_bbox(labels, sl, reach)
        # ROI on the coarsest grid, so every level of every frame lands on the same samples
        x0, y0 = x0 // step * step, y0 // step * step
        x1, y1 = min(-(-x1 // step) * step, wp), min(-(-y1 // step) * step, hp)
        warped = _warp(_corrected(store, illum, k), affines[k], px0 + x0, py0 + y0, px0 + x1, py0 + y1,
                       cv2.BORDER_REPLICATE).astype(np.float32)
        mask = np.zeros((y1 - y0, x1 - x0), np.float32)
        sub = labels[y0:min(y1, h), x0:min(x1, w)] == k
        mask[:sub.shape[0], :sub.shape[1]] = sub
        g, m = warped, mask
        for lv in range(bands + 1):
            top = lv == bands  # the coarsest level: the Gaussian itself, no Laplacian
            if not top:
                g_next = cv2.pyrDown(g, dstsize=(g.shape[1] // 2, g.shape[0] // 2))
            up = g if top else cv2.pyrUp(g_next, dstsize=(g.shape[1], g.shape[0]))
            _accumulate(g, up, np.bool_(top), m, num[lv], den[lv], np.int64(y0 >> lv), np.int64(x0 >> lv))
            if not top:
                g, m = g_next, cv2.pyrDown(m, dstsize=(m.shape[1] // 2, m.shape[0] // 2))
    out = None
    for lv in range(bands, -1, -1):
        band = num[lv] / np.maximum(den[lv], 1e-8)[..., None]
        out = band if out is None else cv2.pyrUp(out, dstsize=(band.shape[1], band.shape[0])) + band
    pixels = np.empty((h, w, 3), np.uint8)
    _to_pixels(out, pixels)
    return pixels


# ``num[ys, xs] += (g - up) * m[..., None]; den[ys, xs] += m`` (``top``: ``g`` alone) in one pass, where numpy made
# two float32 temporaries of the frame's box and read ``num`` apart: the same float32 operations in the same order
# (tests/test_mosaic.py). No GIL: tiles render on threads.
@numba.njit(cache=True, nogil=True)
def _accumulate(g, up, top, m, num, den, oy, ox):  # pragma: no cover - compiled
    for y in range(g.shape[0]):
        for x in range(g.shape[1]):
            w = m[y, x]
            for c in range(g.shape[2]):
                lap = g[y, x, c] if top else g[y, x, c] - up[y, x, c]
                num[oy + y, ox + x, c] += lap * w
            den[oy + y, ox + x] += w


# ``np.clip(img + 0.5, 0, 255).astype(np.uint8)`` of the blend's top-left ``out``-sized part in one pass (numpy's
# made two float32 copies of the padded tile): the same float32 sum, the same truncation (tests/test_mosaic.py).
@numba.njit(cache=True, nogil=True)
def _to_pixels(img, out):  # pragma: no cover - compiled
    for y in range(out.shape[0]):
        for x in range(out.shape[1]):
            for c in range(out.shape[2]):
                f = img[y, x, c] + np.float32(0.5)
                out[y, x, c] = 0 if f <= 0 else (255 if f >= 255 else np.uint8(f))
