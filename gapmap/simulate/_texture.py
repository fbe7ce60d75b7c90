"""A procedural seabed texture: sand with ripples, rocks, patches of weed/coral, pebbles and grain.

Everything is built from seeded multi-scale noise and OpenCV drawing, so a 10-megapixel texture takes a
second or two. The aim is a texture on which ORB/AKAZE/SIFT behave as on real seafloor (blob and corner
structure at every scale, low contrast), not white noise. Colour order is BGR (OpenCV), uint8.
"""

from __future__ import annotations

import cv2
import numpy as np


def _smooth_noise(rng: np.random.Generator, width: int, height: int, cell: float) -> np.ndarray:
    """``(height, width)`` float32 noise, roughly unit variance, correlated over ``cell`` pixels."""
    gw, gh = max(2, int(np.ceil(width / cell)) + 1), max(2, int(np.ceil(height / cell)) + 1)
    grid = rng.standard_normal((gh + 4, gw + 4)).astype(np.float32)
    # Blurring the lattice first removes the axis-aligned artefacts of plain cubic upsampling.
    grid = cv2.GaussianBlur(grid, (0, 0), 0.8)[2:-2, 2:-2]
    grid /= grid.std() + 1e-6
    big = cv2.resize(grid, (int(gw * cell), int(gh * cell)), interpolation=cv2.INTER_CUBIC)
    return big[:height, :width]


def _fractal(rng: np.random.Generator, width: int, height: int, cells=(256, 96, 32, 12, 4),
             gain: float = 0.6) -> np.ndarray:
    """Sum of octaves (coarse first, each ``gain`` times weaker), normalised to unit std."""
    out = np.zeros((height, width), np.float32)
    amp = 1.0
    for cell in cells:
        out += amp * _smooth_noise(rng, width, height, cell)
        amp *= gain
    out -= out.mean()
    out /= out.std() + 1e-6
    return out


def _speckles(rng: np.random.Generator, width: int, height: int, density: float, sigma: float) -> np.ndarray:
    """Sparse impulses blurred into small blobs (pebbles, shells, dark specks), peak about 1."""
    n = int(density * width * height)
    img = np.zeros((height, width), np.float32)
    ys, xs = rng.integers(0, height, n), rng.integers(0, width, n)
    img[ys, xs] = rng.uniform(0.4, 1.0, n).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), sigma)
    return img * (2.0 * np.pi * sigma * sigma)


def _rocks(rng: np.random.Generator, width: int, height: int, count: int) -> np.ndarray:
    """Height field ``(H, W)`` in [0, ~1] of irregular rocks (noisy ellipses, rounded tops)."""
    mask = np.zeros((height, width), np.uint8)
    for _ in range(count):
        c = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        a = float(rng.lognormal(np.log(22.0), 0.6))
        axes = (max(3, int(a)), max(3, int(a * rng.uniform(0.4, 1.0))))
        cv2.ellipse(mask, c, axes, float(rng.uniform(0, 180)), 0, 360, 255, -1)
    edge = _smooth_noise(rng, width, height, 10.0) * 0.35 + _smooth_noise(rng, width, height, 3.0) * 0.15
    soft = cv2.GaussianBlur(mask.astype(np.float32) / 255.0, (0, 0), 4.0)
    rock = (soft * (1.0 + edge) > 0.5).astype(np.uint8)
    dist = cv2.distanceTransform(rock, cv2.DIST_L2, 3)
    dome = dist / (dist + 10.0)  # rounded tops, no plateau
    bumps = 1.0 + 0.5 * _smooth_noise(rng, width, height, 6.0)
    return cv2.GaussianBlur((dome * bumps * rock).astype(np.float32), (0, 0), 1.0)


def procedural_seabed(width: int, height: int, seed: int = 0) -> np.ndarray:
    """A seeded synthetic seabed image ``(height, width, 3)`` uint8, BGR.

    Same seed and size give the same bytes. About 1 texture pixel per original frame pixel is intended.
    """
    width, height = int(width), int(height)
    if width < 8 or height < 8:
        raise ValueError(f"texture size must be at least 8x8, got {width}x{height}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EABED]))
    area = width * height

    # Sand: low-contrast multi-scale luminance, slowly varying hue.
    lum = 0.55 + 0.05 * _fractal(rng, width, height, (400, 150, 50), 0.6)
    lum += 0.035 * _fractal(rng, width, height, (16, 6, 2.5), 0.8)
    hue = _smooth_noise(rng, width, height, 500.0)

    # Ripples: a warped sinusoid with a sharp crest, present only in parts of the seabed.
    ang = rng.uniform(0, np.pi)
    wavelength = rng.uniform(35.0, 60.0)
    k = 2 * np.pi / wavelength
    phase = (np.arange(width, dtype=np.float32)[None, :] * np.float32(k * np.cos(ang))
             + np.arange(height, dtype=np.float32)[:, None] * np.float32(k * np.sin(ang)))
    phase += 2.5 * _smooth_noise(rng, width, height, 180.0) + 0.6 * _smooth_noise(rng, width, height, 40.0)
    ripple = np.sin(phase) + 0.35 * np.sin(2 * phase + 1.0)
    presence = np.clip(_smooth_noise(rng, width, height, 600.0) * 0.8 + 0.2, 0.0, 1.0)
    lum += 0.07 * ripple * presence
    del phase, ripple

    # Pebbles and shells (bright), detritus (dark), at two sizes.
    lum += 0.35 * _speckles(rng, width, height, 0.0015, 0.9)
    lum -= 0.25 * _speckles(rng, width, height, 0.0012, 0.8)
    lum += 0.20 * _speckles(rng, width, height, 0.00012, 2.0)

    # Rocks: shaded height field (light from the top left) with a darker, grainier surface.
    h = _rocks(rng, width, height, max(1, area // 20000))
    gx = cv2.Sobel(h, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(h, cv2.CV_32F, 0, 1, ksize=3)
    shade = (gx + gy) * 0.5  # light from the top left: slopes facing it are bright
    shadow = cv2.GaussianBlur(np.roll(np.roll((h > 0).astype(np.float32), 5, 0), 5, 1), (0, 0), 3.0)
    rock_in = (h > 0).astype(np.float32)
    rock_grain = 0.10 * _fractal(rng, width, height, (24, 8, 3), 0.7)
    del gx, gy
    shadow *= 1.0 - rock_in
    shadow *= -0.35
    shadow += 1.0
    lum *= shadow  # cast shadows on the sand
    del shadow
    shade += rock_grain
    del rock_grain
    shade += 0.15 * h
    shade -= 0.12
    shade *= rock_in
    lum += shade
    del shade, rock_in, h

    # Weed / coral patches: clumps of reddish-brown or green filaments inside low-frequency blobs.
    patch = np.clip((_smooth_noise(rng, width, height, 300.0) - 0.9) * 2.5, 0.0, 1.0)
    strokes = np.zeros((height, width), np.float32)
    inside = np.flatnonzero(patch.ravel() > 0.1)
    n_strokes = int(0.03 * inside.size)
    if n_strokes:
        at = rng.choice(inside, n_strokes)
        ys, xs = at // width, at % width
        lens = rng.uniform(3, 14, n_strokes)
        angs = rng.uniform(0, 2 * np.pi, n_strokes)
        vals = rng.uniform(0.3, 1.0, n_strokes)
        for x, y, ln, a, v in zip(xs, ys, lens, angs, vals):
            p2 = (int(x + ln * np.cos(a)), int(y + ln * np.sin(a)))
            cv2.line(strokes, (int(x), int(y)), p2, float(v), 1, cv2.LINE_AA)
    tuft = np.clip(0.55 + 0.35 * _fractal(rng, width, height, (14, 5, 2), 0.8), 0.0, 1.0)
    weed = np.clip(patch * (0.3 * tuft + cv2.GaussianBlur(strokes, (0, 0), 0.6) * 0.9), 0.0, 1.0)
    weed_kind = _smooth_noise(rng, width, height, 900.0) > 0  # red algae / coral vs green weed
    del strokes

    del patch
    np.clip(lum, 0.0, 1.2, out=lum)
    # Colour, one channel at a time and in place (a 45-megapixel texture must not need gigabytes).
    # Sand (BGR) is grey-beige shifting a little with `hue`; weed is red-brown or green.
    shade_w = lum * tuft
    shade_w *= 0.8
    shade_w += 0.5
    shade_w *= weed
    del tuft
    keep = 1.0 - weed
    del weed
    kind = weed_kind.astype(np.float32)
    del weed_kind
    out = np.empty((height, width, 3), np.uint8)
    #            sand base, hue gain, weed colour if red, if green
    for c, (base, gain, red, green) in enumerate([(0.80, 0.05, 0.22, 0.20), (0.92, 0.03, 0.20, 0.45),
                                                  (0.95, -0.05, 0.55, 0.30)]):
        ch = hue * np.float32(gain)
        ch += np.float32(base)
        ch *= lum
        ch *= keep
        w = kind * np.float32(red - green)
        w += np.float32(green)
        w *= shade_w
        ch += w
        del w
        ch *= 255.0
        np.clip(ch, 0, 255, out=ch)
        out[..., c] = ch
        del ch
    return out


class TiledSeabed:
    """A procedural seabed too large to hold at once (a 10,000-frame dive is ~100 megapixels, and
    `procedural_seabed` peaks at ~50 bytes a pixel): seeded tiles made on demand and kept in a small LRU.

    Tile ``(r, c)`` covers texture pixels ``[c*tile - overlap/2, (c+1)*tile + overlap/2)`` (likewise rows), drawn
    by `procedural_seabed` with a seed of its own; neighbouring tiles cross-fade linearly over ``overlap`` pixels
    (weights sum to 1), so every texture pixel is one fixed function of its coordinates and the seed: frames
    that see the same place see the same texture, whatever order they are rendered in. ``shape`` is
    ``(height, width, 3)``; `region` returns uint8 BGR like an array slice (clipped to the texture).
    """

    def __init__(self, width: int, height: int, seed: int, tile: int = 2048, overlap: int = 64, cache: int = 16):
        self.shape = (int(height), int(width), 3)
        self.seed, self.tile, self.overlap, self._cache_size = int(seed), int(tile), int(overlap), int(cache)
        self._cache: dict[tuple[int, int], np.ndarray] = {}
        ramp = (np.arange(self.overlap, dtype=np.float32) + 0.5) / self.overlap
        self._ramp = ramp                                      # rising edge; the falling edge is 1 - ramp

    def _tile(self, r: int, c: int) -> np.ndarray:
        """``(tile + overlap, tile + overlap, 3)`` float32, already multiplied by its cross-fade weights."""
        key = (r, c)
        if key in self._cache:
            self._cache[key] = self._cache.pop(key)            # most recently used last
            return self._cache[key]
        n = self.tile + self.overlap
        tile_seed = int(np.random.SeedSequence([self.seed, 0x711E, r, c]).generate_state(1)[0] >> 1)
        img = procedural_seabed(n, n, tile_seed).astype(np.float32)
        w = np.ones(n, np.float32)
        w[: self.overlap] = self._ramp
        w[-self.overlap:] = 1.0 - self._ramp
        # The outermost tiles need no fade at the texture's own border (nothing else covers it).
        wr, wc = w.copy(), w.copy()
        if r == 0:
            wr[: self.overlap] = 1.0
        if c == 0:
            wc[: self.overlap] = 1.0
        if (r + 1) * self.tile >= self.shape[0]:
            wr[-self.overlap:] = 1.0
        if (c + 1) * self.tile >= self.shape[1]:
            wc[-self.overlap:] = 1.0
        img *= (wr[:, None] * wc[None, :])[..., None]
        self._cache[key] = img
        while len(self._cache) > self._cache_size:
            self._cache.pop(next(iter(self._cache)))
        return img

    def region(self, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
        """Texture pixels ``[y0:y1, x0:x1]`` (clipped to the texture), ``(h, w, 3)`` uint8 BGR."""
        H, W = self.shape[:2]
        x0, y0, x1, y1 = max(int(x0), 0), max(int(y0), 0), min(int(x1), W), min(int(y1), H)
        out = np.zeros((max(y1 - y0, 0), max(x1 - x0, 0), 3), np.float32)
        half, t = self.overlap // 2, self.tile
        for r in range(max((y0 - half) // t, 0), min((y1 - 1 + half) // t, (H - 1) // t) + 1):
            for c in range(max((x0 - half) // t, 0), min((x1 - 1 + half) // t, (W - 1) // t) + 1):
                ty, tx = r * t - half, c * t - half                # tile origin in texture pixels
                ay, by = max(y0, ty), min(y1, ty + t + self.overlap)
                ax, bx = max(x0, tx), min(x1, tx + t + self.overlap)
                if ay < by and ax < bx:
                    out[ay - y0:by - y0, ax - x0:bx - x0] += self._tile(r, c)[ay - ty:by - ty, ax - tx:bx - tx]
        return np.clip(out + 0.5, 0, 255).astype(np.uint8)
