"""Input frames (folders, globs, videos) and the CSV/JSON tables of INTERFACE.md."""

from ._calibration import Calibration, Undistorter, load_calibration, save_calibration
from ._loaders import DeferredFrame, Frame, FrameSource, natural_key, open_frames, read_image, to_uint8
from ._tables import (
    read_json,
    read_pairs,
    read_table,
    read_trajectory,
    write_json,
    write_pairs,
    write_table,
    write_trajectory,
)

__all__ = [
    "Calibration", "Undistorter", "load_calibration", "save_calibration",
    "DeferredFrame", "Frame", "FrameSource", "natural_key", "open_frames", "read_image", "to_uint8",
    "read_json", "read_pairs", "read_table", "read_trajectory", "write_json", "write_pairs", "write_table",
    "write_trajectory",
]

from ._render import render_mosaic, render_trajectory  # noqa: E402  (pictures of a run: gapmap/_run.py)

__all__ += ["render_mosaic", "render_trajectory"]

from ._sources import FrameReader, LiveSource, open_source  # noqa: E402  (live input: gapmap/io/_sources.py)

__all__ += ["FrameReader", "LiveSource", "open_source"]
