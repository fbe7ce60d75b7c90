"""Lens calibration: the camera model, its files, and the undistortion of frames (INTERFACE.md, Geometry and Files).

- `Calibration`: ``camera_matrix`` K ``(3, 3)`` float64 (``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``, pixels with
  (0, 0) at the centre of the top-left pixel, as OpenCV's), ``distortion`` ``(n,)`` float64 in OpenCV's order
  (pinhole: ``k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tx ty]]]]``, n = 4, 5, 8, 12 or 14; fisheye: ``k1 k2 k3
  k4``), ``model`` (``plumb_bob`` / ``rational_polynomial``: OpenCV's pinhole model, or ``fisheye``: `cv2.fisheye`,
  ROS's ``equidistant``), ``image_size`` ``(w, h)`` it was made for (None: unknown) and ``source`` (the file).
- `load_calibration` reads OpenCV ``FileStorage`` YAML / JSON (``camera_matrix``, ``distortion_coefficients``,
  optional ``image_width``, ``image_height``, ``distortion_model``), a ROS ``camera_info`` YAML
  (``camera_matrix.data``, ``distortion_coefficients.data``, ``distortion_model``) or a YAML dump of a
  ``sensor_msgs/CameraInfo`` message (``K``, ``D``, ``width``, ``height``); `save_calibration` writes OpenCV
  ``FileStorage`` YAML or JSON (by the file's suffix) that `load_calibration` reads back.
- `Undistorter`: undistorts a frame into the calibration's own K at the frame's own size
  (``initUndistortRectifyMap`` with ``newCameraMatrix = K``, ``cv2.fisheye`` with ``P = K``), maps computed once
  per frame size. Output pixels that look outside the recorded frame (the corners, for pincushion distortion)
  repeat the nearest edge pixel, so no black wedge enters the features or the mosaic.

Every bad file is one `InputError` line; a calibration for another aspect ratio than the frames' is refused.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .._errors import ConfigError, InputError

PINHOLE_MODELS = ("plumb_bob", "rational_polynomial")
MODELS = (*PINHOLE_MODELS, "fisheye")
PINHOLE_COUNTS = (4, 5, 8, 12, 14)
_MODEL_ALIASES = {"equidistant": "fisheye", "radtan": "plumb_bob", "pinhole": "plumb_bob"}
_KEYS = {  # the field -> the names files use for it (OpenCV / ROS camera_info YAML, then a CameraInfo message)
    "camera_matrix": ("camera_matrix", "K", "k"),
    "distortion": ("distortion_coefficients", "D", "d", "dist_coeffs"),
    "width": ("image_width", "width"),
    "height": ("image_height", "height"),
    "model": ("distortion_model",),
}


@dataclass(frozen=True, eq=False)
class Calibration:
    """A camera's intrinsics and lens distortion (module docstring); validated on construction (`ConfigError`)."""

    camera_matrix: np.ndarray
    distortion: np.ndarray
    model: str = "plumb_bob"
    image_size: tuple[int, int] | None = None
    source: str | None = None

    def __post_init__(self):
        K = np.asarray(self.camera_matrix, np.float64)
        D = np.asarray(self.distortion, np.float64).reshape(-1)
        where = f" in {self.source}" if self.source else ""
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ConfigError(f"camera_matrix{where} must be 3x3 finite numbers, got shape {K.shape}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[1, 0] != 0 or np.any(K[2] != (0, 0, 1)):
            raise ConfigError(f"camera_matrix{where} is not a camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] "
                              f"with fx, fy > 0")
        model = _MODEL_ALIASES.get(str(self.model).lower(), str(self.model).lower())
        if model not in MODELS:
            raise ConfigError(f"distortion_model{where} must be one of {', '.join(MODELS)}, got {self.model!r}")
        if not np.all(np.isfinite(D)):
            raise ConfigError(f"distortion_coefficients{where} must be finite numbers")
        counts = (4,) if model == "fisheye" else PINHOLE_COUNTS
        if D.size not in counts:
            raise ConfigError(f"distortion_coefficients{where}: the {model} model takes "
                              f"{' / '.join(map(str, counts))} values, got {D.size}")
        size = self.image_size
        if size is not None:
            w, h = (int(v) for v in size)
            if w <= 0 or h <= 0 or (w, h) != tuple(size):
                raise ConfigError(f"image_width / image_height{where} must be positive whole numbers, got {size}")
            size = (w, h)
        object.__setattr__(self, "camera_matrix", K)
        object.__setattr__(self, "distortion", D)
        object.__setattr__(self, "model", model)
        object.__setattr__(self, "image_size", size)

    @property
    def fisheye(self) -> bool:
        return self.model == "fisheye"

    @property
    def is_identity(self) -> bool:
        """No distortion at all: undistortion with ``newCameraMatrix = K`` leaves every pixel where it is."""
        return not np.any(self.distortion)

    def to_dict(self) -> dict:
        """JSON-ready content (what a run's manifest records): model, K rows, coefficients, image size."""
        return {"model": self.model, "camera_matrix": self.camera_matrix.tolist(),
                "distortion_coefficients": self.distortion.tolist(),
                "image_size": None if self.image_size is None else list(self.image_size)}

    def describe(self, size: tuple[int, int] | None = None) -> dict:
        """What ``report.json`` says under ``camera``: ``model``, ``file``, ``coefficients``, ``image_size`` (the
        calibration's) and, when the frames have another size ``size``, ``scaled_to``."""
        d = {"model": self.model, "file": self.source, "coefficients": int(self.distortion.size),
             "image_size": None if self.image_size is None else list(self.image_size)}
        if size is not None and self.image_size is not None and tuple(size) != self.image_size:
            d["scaled_to"] = [int(size[0]), int(size[1])]
        return d

    def scaled_to(self, width: int, height: int) -> "Calibration":
        """This calibration for frames of ``width x height`` px.

        The same size (or an unknown one) returns ``self``. Another size with the same aspect ratio (up to one
        pixel of rounding) scales K about the pixel-centre convention: ``fx' = fx sx``, ``cx' = (cx + 0.5) sx -
        0.5`` (likewise y; the skew with x); the coefficients act on normalised coordinates and stay. Another
        aspect ratio (a crop, or another camera) is an `InputError`.
        """
        width, height = int(width), int(height)
        if self.image_size is None or self.image_size == (width, height):
            return self
        w0, h0 = self.image_size
        sx, sy = width / w0, height / h0
        if abs(h0 * sx - height) > 1.0 or abs(w0 * sy - width) > 1.0:
            what = f"the calibration {self.source}" if self.source else "the calibration"
            raise InputError(f"{what} is for {w0}x{h0} images and the frames are {width}x{height}, another aspect "
                             "ratio (a crop or another camera): calibrate at this size")
        K = self.camera_matrix.copy()
        K[0, 0] *= sx
        K[0, 1] *= sx
        K[1, 1] *= sy
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return Calibration(K, self.distortion, self.model, (width, height), self.source)


class Undistorter:
    """Undistorts frames with a `Calibration` (module docstring): ``undistorter(image) -> image`` of the same shape
    and dtype. The maps of each frame size are computed on first use and kept; a size the calibration cannot be
    scaled to raises `InputError` (check it up front with ``undistorter.check(w, h)``)."""

    def __init__(self, calibration: Calibration):
        self.calibration = calibration
        self._maps: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}  # (w, h) or (w, h, W, H) of `downscaled`

    def check(self, width: int, height: int) -> Calibration:
        """The calibration scaled to ``width x height`` (`Calibration.scaled_to`: refuses another aspect ratio)."""
        return self.calibration.scaled_to(width, height)

    def maps(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """``(map_x, map_y)`` float32 ``(height, width)``: the distorted-frame position each undistorted pixel
        samples (`cv2.remap`'s convention)."""
        cal = self.check(width, height)
        K, D, size = cal.camera_matrix, cal.distortion, (int(width), int(height))
        if cal.fisheye:
            return cv2.fisheye.initUndistortRectifyMap(K, D.reshape(4, 1), np.eye(3), K, size, cv2.CV_32FC1)
        return cv2.initUndistortRectifyMap(K, D, None, K, size, cv2.CV_32FC1)

    def downscaled(self, small: np.ndarray, full_size: tuple[int, int]) -> np.ndarray:
        """``small``: a frame of ``full_size`` ``(W, H)`` downscaled (any size, grey or BGR) -> the same small image
        undistorted, as if the full frame had been undistorted then downscaled, up to the resampling: with the
        full size's maps resampled to the small size (pixel centres: ``x_small = (x + 0.5) * f - 0.5``). ~0.1 ms
        at 256x144 where the 1080p frame costs ~10 ms: for images that only steer (video tracking), never for
        those that are measured."""
        if self.calibration.is_identity:
            return small
        h, w = small.shape[:2]
        key = (w, h, *full_size)
        maps = self._maps.get(key)
        if maps is None:
            mx, my = self.maps(*full_size)
            fx, fy = w / full_size[0], h / full_size[1]
            sx = (cv2.resize(mx, (w, h), interpolation=cv2.INTER_LINEAR) + 0.5) * fx - 0.5
            sy = (cv2.resize(my, (w, h), interpolation=cv2.INTER_LINEAR) + 0.5) * fy - 0.5
            maps = self._maps[key] = cv2.convertMaps(sx.astype(np.float32), sy.astype(np.float32), cv2.CV_16SC2)
        return cv2.remap(small, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        if self.calibration.is_identity:
            return image
        h, w = image.shape[:2]
        maps = self._maps.get((w, h))
        if maps is None:  # fixed-point maps: remap twice as fast, 1/32 px steps
            maps = self._maps[(w, h)] = cv2.convertMaps(*self.maps(w, h), cv2.CV_16SC2)
        return cv2.remap(image, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


# -- files -----------------------------------------------------------------------------------------------------------
def _pick(d: dict, name: str):
    for key in _KEYS[name]:
        if key in d and d[key] is not None:
            return d[key]
    return None


def _array(value, what: str, path) -> np.ndarray:
    """A matrix as files write it: ``{rows, cols, data}`` (ROS, OpenCV JSON), nested or flat lists, an array."""
    try:
        if isinstance(value, dict):
            data = np.asarray(value.get("data"), np.float64).reshape(-1)
            rows, cols = value.get("rows"), value.get("cols")
            return data.reshape(int(rows), int(cols)) if rows and cols else data
        return np.asarray(value, np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{path}: {what} is not a list of numbers") from None


def _from_mapping(d, path) -> Calibration:
    if not isinstance(d, dict):
        raise InputError(f"{path} is not a calibration file (expected a mapping with camera_matrix and "
                         "distortion_coefficients)")
    K, D = _pick(d, "camera_matrix"), _pick(d, "distortion")
    missing = [n for n, v in (("camera_matrix", K), ("distortion_coefficients", D)) if v is None]
    if missing:
        raise InputError(f"{path} has no {' or '.join(missing)} (not a calibration file?)")
    K = _array(K, "camera_matrix", path)
    if K.size != 9:
        raise InputError(f"{path}: camera_matrix must have 9 values (3x3), got {K.size}")
    D = _array(D, "distortion_coefficients", path).reshape(-1)
    w, h, model = _pick(d, "width"), _pick(d, "height"), _pick(d, "model")
    try:
        size = None if not w or not h else (float(w), float(h))
    except (TypeError, ValueError):
        raise InputError(f"{path}: image_width / image_height must be numbers, got {w!r} x {h!r}") from None
    if size is not None:
        if size[0] != int(size[0]) or size[1] != int(size[1]):
            raise InputError(f"{path}: image_width / image_height must be whole numbers, got {w} x {h}")
        size = (int(size[0]), int(size[1]))
    if not model:
        model = "plumb_bob" if D.size <= 5 else "rational_polynomial"
    try:
        return Calibration(K.reshape(3, 3), D, str(model), size, str(path))
    except ConfigError as e:  # the file's content: an input error, said the same way
        raise InputError(str(e)) from None


def _fs_value(node):
    """A `cv2.FileNode` as plain Python: a matrix as an array, a map as a dict, a sequence as a list."""
    if node.empty() or node.isNone():
        return None
    if node.isMap():
        mat = node.mat()
        if mat is not None:
            return mat
        return {k: _fs_value(node.getNode(k)) for k in node.keys()}
    if node.isSeq():
        return [_fs_value(node.at(i)) for i in range(node.size())]
    if node.isString():
        return node.string()
    return node.real()


def _read_filestorage(path: Path) -> dict:
    from ._loaders import _quiet_stderr

    try:  # parsed from memory: OpenCV crashes (SIGSEGV) on a path that is not valid UTF-8
        text = Path(path).read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise InputError(f"cannot read {path}: {e.strerror or e}") from None
    try:
        with _quiet_stderr():
            fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    except Exception as e:  # noqa: BLE001 - cv2 raises cv2.error or SystemError for a parse error
        cause = str(e.__cause__ or e).strip().splitlines()[-1]
        raise InputError(f"{path} is not a readable OpenCV calibration file ({cause[-160:]})") from None
    try:
        if not fs.isOpened():
            raise InputError(f"{path} is not a readable OpenCV calibration file")
        root = fs.root()
        return {k: _fs_value(root.getNode(k)) for k in root.keys()}
    finally:
        fs.release()


def load_calibration(path) -> Calibration:
    """Read a calibration file (module docstring); `InputError` (one line) for a missing or malformed one."""
    path = Path(os.fspath(path))
    if not path.is_file():
        raise InputError(f"calibration file not found: {path}")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read the calibration file {path} ({getattr(e, 'strerror', None) or e})") from None
    head = text.lstrip()
    if head.startswith("{") or path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise InputError(f"{path} is not valid JSON: {e}") from None
    elif head.startswith("%YAML") or "!!opencv-matrix" in text:
        data = _read_filestorage(path)
    else:
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as e:
            where = getattr(e, "problem_mark", None)
            line = f" at line {where.line + 1}" if where is not None else ""
            raise InputError(f"{path} is not valid YAML{line}: {getattr(e, 'problem', None) or e}") from None
    return _from_mapping(data, path)


def save_calibration(cal: Calibration, path, extra: dict | None = None) -> Path:
    """Write ``cal`` as OpenCV ``FileStorage`` YAML (``.yaml`` / ``.yml``) or JSON (``.json``), atomically.

    ``extra``: further scalar or string entries (e.g. ``rms_reprojection_error_px``, ``views``), written after
    the calibration's own; `load_calibration` ignores them.
    """
    path = Path(os.fspath(path))
    fmt = {".yaml": cv2.FILE_STORAGE_FORMAT_YAML, ".yml": cv2.FILE_STORAGE_FORMAT_YAML,
           ".json": cv2.FILE_STORAGE_FORMAT_JSON}.get(path.suffix.lower())
    if fmt is None:
        raise ConfigError(f"a calibration file is .yaml, .yml or .json, got {path.name}")
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    try:
        fs = cv2.FileStorage("", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY | fmt)  # written by Python below
        if not fs.isOpened():
            raise InputError(f"cannot write {path}")
        if cal.image_size is not None:
            fs.write("image_width", int(cal.image_size[0]))
            fs.write("image_height", int(cal.image_size[1]))
        fs.write("camera_matrix", cal.camera_matrix)
        fs.write("distortion_model", cal.model)
        fs.write("distortion_coefficients", cal.distortion.reshape(1, -1))
        for key, value in (extra or {}).items():
            fs.write(key, value if isinstance(value, (str, int)) else float(value))
        tmp.write_text(fs.releaseAndGetString(), encoding="utf-8")
        os.replace(tmp, path)
    except OSError as e:
        raise InputError(f"cannot write {path}: {e.strerror or e}") from None
    finally:
        tmp.unlink(missing_ok=True)
    return path
