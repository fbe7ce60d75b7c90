"""The mosaic renderer's parts, one topic per file: canvas layout and world file, the frame store, illumination
correction (flat field, per-frame gain), seams, coverage, tile-by-tile compositing, and the tiled multi-resolution
output of a whole dive (pyramidal TIFF / Deep Zoom + viewer). Public entry: `gapmap.io.render_mosaic`.
"""

from ._coverage import coverage_counts, coverage_holes, coverage_picture, coverage_summary, write_coverage
from ._illumination import Illumination, estimate_illumination, fit_light, flat_field, frame_gains
from ._layout import (
    canvas_matrix,
    footprints,
    mosaic_layout,
    similarity_matrix,
    tile_world_file,
    world_file,
    write_world_file,
)
from ._seams import annotate_labels, blur_penalty, centre_distance_map, label_box, label_colours
from ._store import FrameStore, store_factor, store_to_frame, to_bgr
from ._tiled import Overview, pyramid_levels, require_pyvips, write_tiled
from ._tiles import render_tiles

__all__ = [
    "FrameStore", "Illumination", "coverage_counts", "coverage_holes", "coverage_picture", "coverage_summary",
    "write_coverage", "annotate_labels", "blur_penalty", "canvas_matrix", "centre_distance_map",
    "estimate_illumination", "fit_light", "flat_field", "footprints", "frame_gains", "label_box", "label_colours",
    "mosaic_layout", "Overview", "pyramid_levels", "render_tiles", "require_pyvips", "tile_world_file", "write_tiled",
    "similarity_matrix", "store_factor", "store_to_frame", "to_bgr", "world_file", "write_world_file",
]
