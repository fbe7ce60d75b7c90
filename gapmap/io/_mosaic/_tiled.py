"""The mosaic of a whole dive: a tiled, multi-resolution output written strip by strip, in bounded memory.

A dive's full-resolution canvas (a 10,000-frame lawnmower of 256x192 frames at 30 % side overlap: 141 MP) does not
fit one PNG or one array. `write_tiled` takes the canvas as an iterator of row strips (``(h, W, 3)`` uint8 BGR, top
to bottom, the tile rows of `render_tiles`) and streams it to libvips (pyvips) as a PNG byte stream (`_PngStream`:
stored, uncompressed deflate blocks, so encoding costs a copy): libvips reads it sequentially and writes

- ``"tiff"``: ``mosaic.tif``, a tiled (256 px) pyramidal BigTIFF, JPEG (Q 90) or deflate tiles, every level 2x2
  mean-reduced from the one above while the strips arrive; GDAL/QGIS read its levels as overviews. Beside it
  ``mosaic.tfw``, the world file of the full-resolution level (INTERFACE.md ``mosaic.pgw`` convention);
- ``"dzi"``: ``mosaic.dzi`` + ``mosaic_files/<level>/<col>_<row>.jpg`` (Deep Zoom, 256 px tiles, no overlap) and
  ``mosaic.html``, a self-contained pan/zoom viewer (no script fetched from anywhere: it works from file://);
- ``"both"``: the TIFF, then the Deep Zoom tiles read back from it (one rendering pass).

``"auto"`` picks the TIFF: one file, georeferenced for QGIS. Measured on that dive (experiments/results/mosaic/
dive.md): TIFF 76.5 MiB in 3029 tiles, Deep Zoom 34.5 MiB in 3037 files, the same time and memory.

Memory: one strip (``tile_px x W x 3`` bytes) on our side plus libvips' per-level tile-row buffers (a few
``256 x W_level x 3``); neither depends on the canvas height, the number of frames or the pyramid depth.
pyvips (``pip install pyvips pyvips-binary``) is imported only here, and only when a tiled output is asked for.
"""

from __future__ import annotations

import shutil
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..._errors import ConfigError
from ..._schema import check, choices
from ._layout import write_world_file

FORMATS = choices("mosaic.tiled")
COMPRESSIONS = choices("mosaic.tiled_compression")
TILE = 256  # output tile side (TIFF tiles, Deep Zoom tiles): what GDAL and browsers expect
JPEG_Q = 90  # libvips keeps full chroma at Q >= 90: seabed colour detail survives
_ROWS = 32  # PNG rows per IDAT chunk: pieces of 32 x W x 3 bytes, whatever the strip height


def require_pyvips():
    """The pyvips module, or a one-line `ConfigError` saying how to get it."""
    try:
        import pyvips
    except (ImportError, OSError) as e:  # OSError: the module is there, libvips is not
        raise ConfigError(f"mosaic.tiled needs pyvips and libvips ({type(e).__name__}: {e}); install them with "
                          "`pip install pyvips pyvips-binary`, or set mosaic.tiled = \"off\"") from None
    return pyvips


def _chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(data, zlib.crc32(tag)))


class _PngStream:
    """``on_read(size) -> bytes`` of an RGB PNG of ``size (W, H)`` whose rows come from ``strips`` (BGR, top to
    bottom, any heights summing to H). An exception raised by ``strips`` ends the stream early and is kept in
    ``error`` (libvips then fails on a truncated file; the caller raises ``error`` instead)."""

    def __init__(self, strips: Iterator[np.ndarray], size: tuple[int, int]):
        self._pieces = self._generate(strips, size)
        self._cur, self._off = memoryview(b""), 0
        self.error: BaseException | None = None
        self.rows = 0

    def _generate(self, strips, size):
        W, H = size
        yield b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", struct.pack(">IIBBBBB", W, H, 8, 2, 0, 0, 0))
        z = zlib.compressobj(0)  # stored blocks: the stream is read once, locally; compression is libvips' job
        buf = np.zeros((_ROWS, 1 + 3 * W), np.uint8)  # filter byte 0 ("none") + RGB of every row
        for strip in strips:
            if strip.shape[1:] != (W, 3):
                raise ValueError(f"strip of shape {strip.shape}, expected (h, {W}, 3)")
            for r in range(0, strip.shape[0], _ROWS):
                part = strip[r:r + _ROWS]
                n = part.shape[0]
                buf[:n, 1:].reshape(n, W, 3)[...] = part[..., ::-1]
                self.rows += n
                data = z.compress(buf[:n].tobytes())
                if data:
                    yield _chunk(b"IDAT", data)
        if self.rows != H:
            raise ValueError(f"the strips hold {self.rows} rows, the canvas {H}")
        yield _chunk(b"IDAT", z.flush()) + _chunk(b"IEND", b"")

    def on_read(self, size: int) -> bytes:
        while self._off >= len(self._cur):
            if self.error is not None:
                return b""
            try:
                self._cur, self._off = memoryview(next(self._pieces)), 0
            except StopIteration:
                return b""
            except BaseException as e:  # noqa: BLE001 - handed back to the caller, never swallowed
                self.error = e
                return b""
        out = bytes(self._cur[self._off:self._off + size])
        self._off += len(out)
        return out


def _save_tiff(image, path: Path, compression: str) -> None:
    kw = (dict(compression="jpeg", Q=JPEG_Q) if compression == "jpeg"
          else dict(compression="deflate", predictor="horizontal"))
    image.tiffsave(str(path), tile=True, tile_width=TILE, tile_height=TILE, pyramid=True, bigtiff=True,
                   region_shrink="mean", **kw)


def _save_dzi(image, folder: Path, stem: str, compression: str) -> None:
    """Deep Zoom under the temporary name ``.stem.tmp`` (`_publish_dzi` renames it)."""
    tmp = f".{stem}.tmp"
    shutil.rmtree(folder / f"{tmp}_files", ignore_errors=True)
    suffix = f".jpg[Q={JPEG_Q}]" if compression == "jpeg" else ".png"
    image.dzsave(str(folder / tmp), tile_size=TILE, overlap=0, suffix=suffix, depth="onepixel")


def _publish_dzi(folder: Path, stem: str) -> None:
    """The finished Deep Zoom renamed over any earlier ``stem.dzi`` / ``stem_files`` (a re-run never leaves tiles
    of another mosaic mixed in)."""
    tmp = f".{stem}.tmp"
    if (folder / f"{stem}_files").is_dir():
        shutil.rmtree(folder / f"{stem}_files")
    (folder / f"{tmp}_files").rename(folder / f"{stem}_files")
    (folder / f"{tmp}.dzi").replace(folder / f"{stem}.dzi")


def _discard(folder: Path, stem: str) -> None:
    (folder / f".{stem}.tmp.tif").unlink(missing_ok=True)
    shutil.rmtree(folder / f".{stem}.tmp_files", ignore_errors=True)
    (folder / f".{stem}.tmp.dzi").unlink(missing_ok=True)


def write_tiled(path: str | Path, strips: Iterator[np.ndarray], size: tuple[int, int], fmt: str,
                world: list[float], compression: str = "jpeg") -> dict:
    """Write the tiled outputs of ``fmt`` (``"tiff"`` | ``"dzi"`` | ``"both"``) named after ``path`` (a
    ``.png`` path: ``mosaic.png`` -> ``mosaic.tif``, ``mosaic.tfw``, ``mosaic.dzi``, ``mosaic_files/``,
    ``mosaic.html``) from ``strips`` (module docstring) of a ``size (W, H)`` canvas whose world file is ``world``.

    Returns ``{"format", "size", "tile", "levels", "compression", "files": {role: name}, "bytes"}``."""
    pyvips = require_pyvips()
    if fmt not in ("tiff", "dzi", "both"):  # "auto" and "off" are decided by the caller
        raise ValueError(f"write_tiled writes tiff, dzi or both, got {fmt!r}")
    check("mosaic.tiled_compression", compression)
    path = Path(path)
    folder, stem = path.parent, path.stem
    folder.mkdir(parents=True, exist_ok=True)
    W, H = (int(v) for v in size)
    stream = _PngStream(strips, (W, H))
    source = pyvips.SourceCustom()
    source.on_read(stream.on_read)
    files: dict[str, str] = {}
    tif, tmp = folder / f"{stem}.tif", folder / f".{stem}.tmp.tif"
    try:
        try:
            # fail_on: a stream cut short is an error, not a mosaic padded with black
            image = pyvips.Image.new_from_source(source, "", access="sequential", fail_on="truncated")
            if fmt in ("tiff", "both"):
                _save_tiff(image, tmp, compression)
            else:
                _save_dzi(image, folder, stem, compression)
            if stream.error is not None:
                raise stream.error
            if fmt == "both":  # the Deep Zoom tiles read back from the finished TIFF: one rendering pass
                _save_dzi(pyvips.Image.new_from_file(str(tmp), access="sequential"), folder, stem,
                          compression)
        except pyvips.Error as e:
            if stream.error is not None:
                raise stream.error from None
            raise OSError(f"cannot write the tiled mosaic beside {path}: {str(e).strip().splitlines()[0]}") from None
    except BaseException:  # an interrupted or failed write leaves no partial file behind
        _discard(folder, stem)
        raise
    if fmt in ("tiff", "both"):
        tmp.replace(tif)
    if fmt in ("dzi", "both"):
        _publish_dzi(folder, stem)
    if fmt in ("tiff", "both"):
        write_world_file(folder / f"{stem}.tfw", world)
        files["tiff"], files["tiff_world_file"] = tif.name, f"{stem}.tfw"
    if fmt in ("dzi", "both"):
        from ._viewer import write_viewer

        write_viewer(folder / f"{stem}.html", f"{stem}_files", (W, H), TILE,
                     "jpg" if compression == "jpeg" else "png", world)
        files["dzi"], files["dzi_tiles"], files["viewer"] = f"{stem}.dzi", f"{stem}_files", f"{stem}.html"
    levels = pyramid_levels((W, H))
    nbytes = 0
    for role, name in files.items():
        p = folder / name
        nbytes += sum(q.stat().st_size for q in p.rglob("*") if q.is_file()) if p.is_dir() else p.stat().st_size
    return {"format": fmt, "size": [W, H], "tile": TILE, "levels": levels, "compression": compression,
            "files": files, "bytes": int(nbytes)}


def pyramid_levels(size: tuple[int, int]) -> int:
    """Levels of the TIFF pyramid libvips writes: halved (floor) until the image fits one tile."""
    W, H = size
    n = 1
    while W > TILE or H > TILE:
        W, H, n = max(W // 2, 1), max(H // 2, 1), n + 1
    return n


class Overview:
    """The downscaled ``mosaic.png`` (and seam labels) of a tiled rendering, accumulated tile by tile.

    ``factor`` (a power of two): overview pixel ``(c, r)`` is the mean of canvas pixels
    ``[c f, (c + 1) f) x [r f, (r + 1) f)`` (edge blocks: of the pixels inside the canvas), so its centre is canvas
    point ``((c + 0.5) f - 0.5, (r + 0.5) f - 0.5)``; labels are sampled at the block's top-left pixel. Tiles must
    start at multiples of ``factor``. ``image (ceil(H/f), ceil(W/f), 3)`` uint8, ``labels`` int32 or None."""

    def __init__(self, size: tuple[int, int], factor: int, want_labels: bool):
        W, H = size
        self.factor = int(factor)
        self.size = (-(-W // self.factor), -(-H // self.factor))
        w, h = self.size
        self.image = np.zeros((h, w, 3), np.uint8)
        self.labels = np.full((h, w), -1, np.int32) if want_labels else None

    def add(self, x0: int, y0: int, img: np.ndarray, lab: np.ndarray | None) -> None:
        f = self.factor
        ox, oy = x0 // f, y0 // f
        h, w = img.shape[:2]
        oh, ow = -(-h // f), -(-w // f)
        if f == 1:
            self.image[oy:oy + h, ox:ox + w] = img
        else:
            acc = np.zeros((oh * f, ow * f, 3), np.float32)
            cnt = np.zeros((oh * f, ow * f, 1), np.float32)
            acc[:h, :w], cnt[:h, :w] = img, 1.0
            acc = acc.reshape(oh, f, ow, f, 3).sum(axis=(1, 3))
            cnt = cnt.reshape(oh, f, ow, f, 1).sum(axis=(1, 3))
            self.image[oy:oy + oh, ox:ox + ow] = np.clip(acc / cnt + 0.5, 0, 255).astype(np.uint8)
        if self.labels is not None and lab is not None:
            self.labels[oy:oy + oh, ox:ox + ow] = lab[::f, ::f]

    def geometry(self, scale: float, origin: np.ndarray) -> tuple[float, np.ndarray]:
        """``(scale, origin)`` of the overview (`_layout` convention: overview px = ``k (mosaic - origin)``) for a
        canvas drawn at ``scale`` from ``origin``."""
        f = self.factor
        return scale / f, np.asarray(origin, np.float64) + (0.5 * f - 0.5) / scale
