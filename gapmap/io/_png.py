"""`write_png`: one PNG written safely, whatever the path's bytes (a leaf module: the mosaic, its coverage, a live
input's kept frames and the simulator all write through it)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def write_png(path: Path, img: np.ndarray, params: tuple[int, ...] = (), atomic: bool = True) -> None:
    """``img`` as PNG at ``path`` (``params``: cv2 encoder flags), by a temporary file and a rename when ``atomic``.
    Encoded in memory and written by Python: ``cv2.imwrite`` crashes (SIGSEGV) on a path that is not valid UTF-8.
    Raises `OSError` when it cannot."""
    path = Path(path)
    ok, data = cv2.imencode(".png", img, list(params))
    if not ok:
        raise OSError(f"cannot write {path}")
    tmp = path.with_name(f".{path.stem}.tmp.png") if atomic else path
    with open(tmp, "wb") as f:
        f.write(data.tobytes())
    if atomic:
        tmp.replace(path)
