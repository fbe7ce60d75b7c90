"""``mosaic.html``: a self-contained browser viewer of the Deep Zoom tiles (pan: drag; zoom: wheel, double click).

Nothing is fetched but the tiles themselves (``<img>`` elements, which browsers load from file:// where a
``fetch`` of ``mosaic.dzi`` would be refused), so it works offline from the output folder. Deep Zoom levels
(libvips ``dzsave``, ``depth="onepixel"``, no overlap): level ``max = ceil(log2(max(W, H)))`` is full
resolution, level ``l`` is ``ceil(W / 2**(max - l)) x ceil(H / 2**(max - l))`` px in ``tile`` px tiles
``<tiles>/<l>/<col>_<row>.<ext>``. The status line shows the mosaic-frame and world (y up, the world file)
coordinates under the pointer.
"""

from __future__ import annotations

import json
from pathlib import Path

_PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>gapmap mosaic</title>
<style>
html, body { margin: 0; height: 100%; background: #181818; overflow: hidden; }
#view { position: absolute; inset: 0; cursor: grab; }
#view img { position: absolute; user-select: none; -webkit-user-drag: none; pointer-events: none; }
#info { position: absolute; left: 8px; bottom: 8px; color: #ddd; font: 12px sans-serif;
        background: #000a; padding: 3px 7px; border-radius: 3px; }
</style></head>
<body><div id="view"></div><div id="info"></div>
<script>
"use strict";
const M = __META__;  // width, height, tile, ext, tiles (folder), world [A, D, B, E, C, F]
const view = document.getElementById("view"), info = document.getElementById("info");
const maxLevel = Math.ceil(Math.log2(Math.max(M.width, M.height)));
let s = 1, ox = 0, oy = 0;  // screen px per full-resolution px; screen position of canvas px (0, 0)
const shown = new Map();  // "level/col_row" -> img

function fit() {
  s = Math.min(view.clientWidth / M.width, view.clientHeight / M.height) * 0.95;
  ox = (view.clientWidth - M.width * s) / 2; oy = (view.clientHeight - M.height * s) / 2;
}

function tilesOf(level, want) {
  const f = 2 ** (maxLevel - level), wl = Math.ceil(M.width / f), hl = Math.ceil(M.height / f);
  const px = f * s, T = M.tile;  // screen px per level px
  const c0 = Math.max(0, Math.floor(-ox / (px * T))), r0 = Math.max(0, Math.floor(-oy / (px * T)));
  const c1 = Math.min(Math.ceil(wl / T) - 1, Math.floor((view.clientWidth - ox) / (px * T)));
  const r1 = Math.min(Math.ceil(hl / T) - 1, Math.floor((view.clientHeight - oy) / (px * T)));
  for (let r = r0; r <= r1; r++) for (let c = c0; c <= c1; c++) {
    const key = level + "/" + c + "_" + r;
    let img = shown.get(key);
    if (!img) {
      img = new Image();
      img.src = M.tiles + "/" + key + "." + M.ext;
      img.style.zIndex = level;
      view.appendChild(img); shown.set(key, img);
    }
    const tw = Math.min(T, wl - c * T), th = Math.min(T, hl - r * T);
    img.style.left = (ox + c * T * px) + "px"; img.style.top = (oy + r * T * px) + "px";
    img.style.width = (tw * px + 0.5) + "px"; img.style.height = (th * px + 0.5) + "px";
    want.add(key);
  }
}

function draw() {
  const level = Math.max(0, Math.min(maxLevel, maxLevel + Math.ceil(Math.log2(s))));
  const want = new Set();
  // a coarse backdrop (the whole mosaic in a few tiles) under the sharp level, so panning never shows holes
  const coarse = Math.max(0, Math.min(level, Math.ceil(Math.log2(M.tile))));
  tilesOf(coarse, want);
  if (level !== coarse) tilesOf(level, want);
  for (const [key, img] of shown) if (!want.has(key)) { img.remove(); shown.delete(key); }
}

function zoom(factor, x, y) {
  const fitted = Math.min(view.clientWidth / M.width, view.clientHeight / M.height);
  const ns = Math.max(0.5 * fitted, Math.min(16, s * factor));
  ox = x - (x - ox) * ns / s; oy = y - (y - oy) * ns / s; s = ns; draw();
}

let drag = null;
view.addEventListener("mousedown", e => { drag = [e.clientX - ox, e.clientY - oy]; view.style.cursor = "grabbing"; });
window.addEventListener("mouseup", () => { drag = null; view.style.cursor = "grab"; });
window.addEventListener("mousemove", e => {
  if (drag) { ox = e.clientX - drag[0]; oy = e.clientY - drag[1]; draw(); }
  const col = (e.clientX - ox) / s - 0.5, row = (e.clientY - oy) / s - 0.5, w = M.world;
  const X = w[0] * col + w[2] * row + w[4], Y = w[1] * col + w[3] * row + w[5];
  info.textContent = `canvas px (${col.toFixed(0)}, ${row.toFixed(0)})  mosaic frame (${X.toFixed(1)}, ` +
    `${(-Y).toFixed(1)})  world (${X.toFixed(1)}, ${Y.toFixed(1)})  zoom ${s.toFixed(3)}  ` +
    `${M.width} x ${M.height} px`;
});
view.addEventListener("wheel", e => { e.preventDefault(); zoom(Math.exp(-e.deltaY * 0.0015), e.clientX, e.clientY); },
                      { passive: false });
view.addEventListener("dblclick", e => zoom(2, e.clientX, e.clientY));
window.addEventListener("resize", draw);
fit(); draw();
</script></body></html>
"""


def write_viewer(path: str | Path, tiles: str, size: tuple[int, int], tile: int, ext: str,
                 world: list[float]) -> None:
    """Write the viewer page ``path`` for the Deep Zoom tiles in folder ``tiles`` (relative to the page) of a
    ``size (W, H)`` mosaic with ``tile`` px tiles of type ``ext`` and world file ``world``."""
    meta = {"width": int(size[0]), "height": int(size[1]), "tile": int(tile), "ext": ext, "tiles": tiles,
            "world": [float(v) for v in world]}
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(_PAGE.replace("__META__", json.dumps(meta)), encoding="utf-8")
    tmp.replace(path)
