"""Calibration boards: the ``--board`` spec, finding a board in a frame, and calibrating a camera from the views.

- ``chessboard:COLSxROWS:SQUARE``: COLS x ROWS INNER corners (OpenCV's ``patternSize`` and ROS
  ``camera_calibration``'s ``--size``: a board of 10 x 7 squares is ``9x6``), found with
  ``cv2.findChessboardCornersSB`` (then ``findChessboardCorners`` + ``cornerSubPix`` where that fails).
- ``charuco:COLSxROWS:SQUARE:MARKER:DICT``: COLS x ROWS SQUARES (OpenCV's ``CharucoBoard`` and board
  generators), marker side MARKER, an ArUco dictionary such as ``DICT_5X5_100`` (``5X5_100`` too), found with
  ``cv2.aruco.CharucoDetector``; a view counts with at least `MIN_CHARUCO_CORNERS` corners (partly hidden boards
  serve).
- SQUARE and MARKER are in any unit (metres, mm): they scale the board poses, never K or the distortion.

`calibrate_views` runs ``cv2.calibrateCamera`` (``plumb_bob``: k1 k2 p1 p2 k3; ``rational_polynomial``: 8
coefficients) or ``cv2.fisheye.calibrate`` (k1..k4) and returns a `Calibration` (INTERFACE.md's file format)
with the RMS reprojection error. Bad specs are `ConfigError`, too few views an `InputError`: one line each.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, NamedTuple

import cv2
import numpy as np

from .._errors import ConfigError, InputError
from ._calibration import Calibration

MIN_VIEWS = 5             # fewer views leave K and k1..k3 poorly determined (10-20 varied views are advised)
MIN_CHARUCO_CORNERS = 6   # a ChArUco view needs enough corners for its own pose and to add information

_SPEC = ("chessboard:COLSxROWS:SQUARE (inner corners, e.g. chessboard:9x6:0.025) or "
         "charuco:COLSxROWS:SQUARE:MARKER:DICT (squares, e.g. charuco:11x8:0.015:0.011:DICT_5X5_100)")


@dataclass(frozen=True)
class Board:
    """A calibration target (module docstring): ``kind`` ``chessboard`` / ``charuco``, ``cols x rows`` (inner
    corners of a chessboard, squares of a ChArUco board), ``square`` and ``marker`` side, ``dictionary`` name."""

    kind: str
    cols: int
    rows: int
    square: float
    marker: float | None = None
    dictionary: str | None = None

    def __str__(self) -> str:
        tail = f":{self.marker:g}:{self.dictionary}" if self.kind == "charuco" else ""
        return f"{self.kind}:{self.cols}x{self.rows}:{self.square:g}{tail}"

    def object_points(self) -> np.ndarray:
        """Chessboard: ``(cols * rows, 3)`` float32 inner corners on z = 0, row by row (OpenCV's order)."""
        grid = np.mgrid[0:self.cols, 0:self.rows].T.reshape(-1, 2)
        return np.hstack([grid * self.square, np.zeros((len(grid), 1))]).astype(np.float32)


def parse_board(text: str) -> Board:
    """``--board`` text -> `Board`; `ConfigError` (one line) for anything else."""
    parts = str(text).strip().split(":")
    kind = parts[0].lower()
    want = {"chessboard": 3, "charuco": 5}.get(kind)
    if want is None or len(parts) != want:
        raise ConfigError(f"--board must be {_SPEC}, got {text!r}")
    try:
        cols, rows = (int(v) for v in parts[1].lower().split("x"))
        square = float(parts[2])
        marker = float(parts[3]) if kind == "charuco" else None
    except ValueError:
        raise ConfigError(f"--board must be {_SPEC}, got {text!r}") from None
    least = 2 if kind == "chessboard" else 3
    if min(cols, rows) < least:
        raise ConfigError(f"--board {text!r}: a {kind} needs at least {least}x{least} "
                          f"{'inner corners' if kind == 'chessboard' else 'squares'}")
    if not square > 0 or (marker is not None and not 0 < marker < square):
        raise ConfigError(f"--board {text!r}: the square side must be > 0 and the marker smaller than the square")
    dictionary = None
    if kind == "charuco":
        dictionary = parts[4].upper()
        dictionary = dictionary if dictionary.startswith("DICT_") else f"DICT_{dictionary}"
        if not isinstance(getattr(cv2.aruco, dictionary, None), int):
            names = [n for n in dir(cv2.aruco) if n.startswith("DICT_") and n == n.upper()]
            raise ConfigError(f"--board: unknown ArUco dictionary {parts[4]!r} (e.g. {', '.join(names[:6])}, ...)")
    return Board(kind, cols, rows, square, marker, dictionary)


class Views(NamedTuple):
    """The board in the frames: per view ``object`` ``(n, 3)`` float32 board points and ``image`` ``(n, 2)``
    float32 pixels; ``names`` of the views, ``tried`` the number of frames looked at, ``image_size`` ``(w, h)``."""

    object: list[np.ndarray]
    image: list[np.ndarray]
    names: list[str]
    tried: int
    image_size: tuple[int, int] | None


def _grey(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image


class _Finder:
    """Finds one board in grey frames: ``(object points, image points)`` or None."""

    def __init__(self, board: Board):
        self.board = board
        if board.kind == "charuco":
            dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board.dictionary))
            self._charuco = cv2.aruco.CharucoBoard((board.cols, board.rows), board.square, board.marker,
                                                   dictionary)
            self._detector = cv2.aruco.CharucoDetector(self._charuco)
        else:
            self._points = board.object_points()

    def __call__(self, grey: np.ndarray):
        if self.board.kind == "charuco":
            corners, ids, _, _ = self._detector.detectBoard(grey)
            if ids is None or len(ids) < MIN_CHARUCO_CORNERS:
                return None
            obj, img = self._charuco.matchImagePoints(corners, ids)
            return obj.reshape(-1, 3).astype(np.float32), img.reshape(-1, 2).astype(np.float32)
        size = (self.board.cols, self.board.rows)
        ok, corners = cv2.findChessboardCornersSB(grey, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not ok:
            ok, corners = cv2.findChessboardCorners(
                grey, size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
            if not ok:
                return None
            criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
            corners = cv2.cornerSubPix(grey, corners, (5, 5), (-1, -1), criteria)
        return self._points, corners.reshape(-1, 2).astype(np.float32)


def find_views(frames: Iterable, board: Board) -> Views:
    """Look for ``board`` in every frame of ``frames`` (`gapmap.io.Frame`s, or ``(name, image)`` pairs)."""
    find = _Finder(board)
    obj, img, names, tried, size = [], [], [], 0, None
    for fr in frames:
        name, image = (fr.name, fr.image) if hasattr(fr, "image") else fr
        tried += 1
        size = (int(image.shape[1]), int(image.shape[0]))
        found = find(_grey(image))
        if found is not None:
            obj.append(found[0])
            img.append(found[1])
            names.append(name)
    return Views(obj, img, names, tried, size)


class CalibrationResult(NamedTuple):
    """``calibration``; ``rms_px``: RMS reprojection error over every corner; ``view_rms_px`` ``(V,)`` per view."""

    calibration: Calibration
    rms_px: float
    view_rms_px: np.ndarray


def calibrate_views(views: Views, board: Board, model: str = "plumb_bob") -> CalibrationResult:
    """Calibrate from the views (`find_views`): ``model`` ``plumb_bob``, ``rational_polynomial`` or ``fisheye``.

    Fewer than `MIN_VIEWS` views with the board, or a solver that fails, is an `InputError` (one line)."""
    n = len(views.names)
    if n < MIN_VIEWS:
        what = "no" if n == 0 else f"only {n} of the"
        hint = " (chessboard COLSxROWS counts INNER corners)" if board.kind == "chessboard" else ""
        raise InputError(f"the board {board} was found in {what} {views.tried} view(s); at least {MIN_VIEWS} are "
                         f"needed: check --board{hint}, the focus and the lighting")
    size = views.image_size
    try:
        if model == "fisheye":
            obj = [o.reshape(1, -1, 3).astype(np.float64) for o in views.object]
            img = [i.reshape(1, -1, 2).astype(np.float64) for i in views.image]
            flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
            criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-9)
            _, K, D, rvecs, tvecs = cv2.fisheye.calibrate(obj, img, size, None, None, flags=flags,
                                                          criteria=criteria)
        else:
            flags = cv2.CALIB_RATIONAL_MODEL if model == "rational_polynomial" else 0
            _, K, D, rvecs, tvecs = cv2.calibrateCamera(views.object, views.image, size, None, None, flags=flags)
    except cv2.error as e:
        reason = str(e).strip().splitlines()[-1][-160:]
        raise InputError(f"the calibration did not converge on {n} views ({reason}): use more varied views "
                         "(tilted boards, all over the frame)") from None
    errors, sq, count = [], 0.0, 0
    for o, i, r, t in zip(views.object, views.image, rvecs, tvecs):
        if model == "fisheye":
            p, _ = cv2.fisheye.projectPoints(o.reshape(1, -1, 3).astype(np.float64), r, t, K, D)
        else:
            p, _ = cv2.projectPoints(o, r, t, K, D)
        e2 = np.sum((p.reshape(-1, 2) - i) ** 2, axis=1)
        errors.append(float(np.sqrt(e2.mean())))
        sq, count = sq + float(e2.sum()), count + len(e2)
    cal = Calibration(K, np.asarray(D).reshape(-1), model, size)
    return CalibrationResult(cal, float(np.sqrt(sq / count)), np.asarray(errors))
