"""Lens calibration (gapmap.io._calibration, gapmap.io._board, `gapmap calibrate`, `gapmap run --calibration`).

The files round-trip in every format INTERFACE.md names; a calibration scales to frames of its aspect ratio and
refuses another; the undistortion maps agree with OpenCV's point functions; `gapmap calibrate` recovers a known
camera from board views this module renders through that camera; `gapmap run --calibration` on frames distorted
with a known lens maps as accurately as on the clean frames, and without it does not. Bad input: one line, exit 2.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import REPO, gapmap_here

from gapmap._errors import ConfigError, InputError
from gapmap.io import Calibration, Undistorter, load_calibration, open_frames, save_calibration
from gapmap.io._board import parse_board

K_VGA = np.array([[500.0, 0.0, 319.5], [0.0, 505.0, 241.0], [0.0, 0.0, 1.0]])
BARREL = np.array([-0.25, 0.08, 0.001, -0.0005, 0.0])
FISHEYE = np.array([0.05, -0.02, 0.01, -0.003])
CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)




def gapmap_process(*args):
    return subprocess.run([sys.executable, "-m", "gapmap", *map(str, args)], cwd=REPO, capture_output=True,
                          text=True, timeout=300)


def assert_one_line(p):
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gapmap: "), p.stderr
    assert "Traceback" not in p.stderr


def same(a: Calibration, b: Calibration) -> bool:
    return (a.model == b.model and a.image_size == b.image_size and np.allclose(a.camera_matrix, b.camera_matrix,
            rtol=1e-12) and np.allclose(a.distortion, b.distortion, rtol=1e-12, atol=0))


# -- files -----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("suffix", [".yaml", ".yml", ".json"])
@pytest.mark.parametrize("model,coeffs", [("plumb_bob", BARREL), ("plumb_bob", BARREL[:4]),
                                          ("rational_polynomial", np.r_[BARREL, 0.01, -0.002, 0.0003]),
                                          ("rational_polynomial", np.linspace(-0.1, 0.1, 12)),
                                          ("rational_polynomial", np.linspace(-0.1, 0.1, 14)),
                                          ("fisheye", FISHEYE)])
def test_opencv_files_round_trip(tmp_path, suffix, model, coeffs):
    cal = Calibration(K_VGA, coeffs, model, (640, 480))
    path = save_calibration(cal, tmp_path / f"cal{suffix}", extra={"rms_reprojection_error_px": 0.12, "views": 14})
    back = load_calibration(path)
    assert same(back, cal) and back.source == str(path)
    assert back.model == model and back.distortion.size == len(coeffs)


def test_file_without_size_or_model(tmp_path):
    """Optional keys: no size (never scaled), no model (pinhole, named by the coefficient count)."""
    (tmp_path / "c.json").write_text(json.dumps({"camera_matrix": K_VGA.tolist(),
                                                 "distortion_coefficients": np.r_[BARREL, 0, 0, 0].tolist()}))
    cal = load_calibration(tmp_path / "c.json")
    assert cal.image_size is None and cal.model == "rational_polynomial"
    assert cal.scaled_to(1000, 100) is cal


def test_opencv4_yaml_header(tmp_path):
    """OpenCV 4 writes ``%YAML:1.0`` and ``!!opencv-matrix`` (PyYAML reads neither): cv2.FileStorage does."""
    (tmp_path / "c.yml").write_text(
        "%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\ncamera_matrix: !!opencv-matrix\n   rows: 3\n"
        "   cols: 3\n   dt: d\n   data: [ 500., 0., 319.5, 0., 505., 241., 0., 0., 1. ]\n"
        "distortion_coefficients: !!opencv-matrix\n   rows: 5\n   cols: 1\n   dt: d\n"
        "   data: [ -0.25, 0.08, 1.0e-03, -5.0e-04, 0. ]\n")
    assert same(load_calibration(tmp_path / "c.yml"), Calibration(K_VGA, BARREL, "plumb_bob", (640, 480)))


ROS_CAMERA_INFO = """\
image_width: 640
image_height: 480
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [500, 0, 319.5, 0, 505, 241, 0, 0, 1]
distortion_model: {model}
distortion_coefficients:
  rows: 1
  cols: {n}
  data: [{coeffs}]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [500, 0, 319.5, 0, 0, 505, 241, 0, 0, 0, 1, 0]
"""


@pytest.mark.parametrize("model,coeffs,expect", [("plumb_bob", BARREL, "plumb_bob"),
                                                 ("equidistant", FISHEYE, "fisheye")])
def test_ros_camera_info_yaml(tmp_path, model, coeffs, expect):
    text = ROS_CAMERA_INFO.format(model=model, n=len(coeffs), coeffs=", ".join(repr(float(c)) for c in coeffs))
    (tmp_path / "ost.yaml").write_text(text)
    cal = load_calibration(tmp_path / "ost.yaml")
    assert same(cal, Calibration(K_VGA, coeffs, expect, (640, 480)))
    # written back as OpenCV FileStorage, read again: the same calibration
    assert same(load_calibration(save_calibration(cal, tmp_path / "back.yaml")), cal)


def test_camera_info_message_dump(tmp_path):
    """``rostopic echo -n1 /camera_info``: the message's own fields (``K``, ``D``, ``width``, ``height``)."""
    (tmp_path / "info.yaml").write_text(
        "header: {seq: 0, frame_id: camera}\nheight: 480\nwidth: 640\ndistortion_model: plumb_bob\n"
        f"D: {BARREL.tolist()}\nK: {K_VGA.reshape(-1).tolist()}\nR: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n")
    assert same(load_calibration(tmp_path / "info.yaml"), Calibration(K_VGA, BARREL, "plumb_bob", (640, 480)))


@pytest.mark.parametrize("text,match", [
    ("camera_matrix: [1, 2\n  - x: [", "not valid YAML"),
    ("%YAML:1.0\ncamera_matrix: [1, 2\n  :: x", "not a readable OpenCV calibration file"),
    ('{"camera_matrix": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]', "not valid JSON"),
    ("just a line of text\n", "not a calibration file"),
    ("camera_matrix: [500, 0, 320, 0, 500, 240, 0, 0, 1]\n", "no distortion_coefficients"),
    ("camera_matrix: [500, 0, 320, 0, 500, 240]\ndistortion_coefficients: [0, 0, 0, 0]\n", "9 values"),
    ("camera_matrix: [500, 0, 320, 0, 500, 240, 0, 0, 1]\ndistortion_coefficients: [0, 0, 0]\n", "takes 4 / 5"),
    ("camera_matrix: [-5, 0, 320, 0, 500, 240, 0, 0, 1]\ndistortion_coefficients: [0, 0, 0, 0]\n", "fx, fy > 0"),
    ("camera_matrix: [500, 0, 320, 0, 500, 240, 0, 0, 1]\ndistortion_coefficients: [0, 0, 0, 0, 0]\n"
     "distortion_model: fisheye\n", "fisheye model takes 4"),
    ("camera_matrix: [500, 0, 320, 0, 500, 240, 0, 0, 1]\ndistortion_coefficients: [0, 0, 0, 0]\n"
     "distortion_model: mystery\n", "must be one of"),
    ("camera_matrix: [500, 0, 320, 0, 500, 240, 0, 0, 1]\ndistortion_coefficients: [a, b, c, d]\n",
     "not a list of numbers"),
])
def test_malformed_files_are_one_input_error(tmp_path, text, match):
    path = tmp_path / ("c.json" if text.startswith("{") else "c.yaml")
    path.write_text(text)
    with pytest.raises(InputError, match=match) as e:
        load_calibration(path)
    assert "\n" not in str(e.value) and str(path) in str(e.value)


def test_missing_file_and_bad_suffix(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_calibration(tmp_path / "nope.yaml")
    with pytest.raises(ConfigError, match=".yaml, .yml or .json"):
        save_calibration(Calibration(K_VGA, BARREL), tmp_path / "c.txt")


# -- scaling ---------------------------------------------------------------------------------------------------------
def test_scaled_to_keeps_the_pixel_centre_convention():
    """A calibration of 1920x1080 used on 960x540 frames projects every point where the full-size calibration
    projects it, mapped to the smaller image: ``x' = (x + 0.5) s - 0.5``."""
    K = np.array([[1400.0, 0.8, 961.0], [0.0, 1395.0, 538.5], [0.0, 0.0, 1.0]])
    cal = Calibration(K, BARREL, "plumb_bob", (1920, 1080))
    pts = np.random.default_rng(0).uniform([-0.6, -0.35, 1.0], [0.6, 0.35, 1.0], (50, 3))
    full, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, BARREL)
    for w, h in ((960, 540), (1280, 720), (3840, 2160)):
        small = cal.scaled_to(w, h)
        assert small.image_size == (w, h) and np.array_equal(small.distortion, cal.distortion)
        p, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), small.camera_matrix, BARREL)
        expect = (full.reshape(-1, 2) + 0.5) * np.array([w / 1920, h / 1080]) - 0.5
        np.testing.assert_allclose(p.reshape(-1, 2), expect, atol=1e-9)
    assert cal.scaled_to(1920, 1080) is cal
    assert cal.scaled_to(1919, 1080).image_size == (1919, 1080)  # one pixel of rounding is the same aspect


@pytest.mark.parametrize("size", [(640, 480), (1920, 1200), (1080, 1920), (1900, 1080)])
def test_another_aspect_ratio_is_refused(size):
    cal = Calibration(K_VGA * [[3, 1, 3], [1, 2.25, 2.25], [1, 1, 1]], BARREL, "plumb_bob", (1920, 1080),
                      source="cam.yaml")
    with pytest.raises(InputError, match="another aspect ratio") as e:
        cal.scaled_to(*size)
    assert "cam.yaml" in str(e.value) and "1920x1080" in str(e.value) and "\n" not in str(e.value)


# -- undistortion ----------------------------------------------------------------------------------------------------
def _distorted_pixels(cal: Calibration, undistorted: np.ndarray) -> np.ndarray:
    """Where the lens images the points seen at ``undistorted`` pixels (``(n, 2)``): cv2.projectPoints."""
    K = cal.camera_matrix
    rays = np.column_stack([(undistorted - K[:2, 2]) @ np.linalg.inv(K[:2, :2]).T, np.ones(len(undistorted))])
    if cal.fisheye:
        p, _ = cv2.fisheye.projectPoints(rays.reshape(1, -1, 3), np.zeros(3), np.zeros(3), K, cal.distortion)
    else:
        p, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, cal.distortion)
    return p.reshape(-1, 2)


@pytest.mark.parametrize("model,coeffs", [("plumb_bob", BARREL), ("plumb_bob", [0.15, 0, 0, 0, 0]),
                                          ("fisheye", FISHEYE)])
def test_undistorted_frames_agree_with_opencv_points(model, coeffs):
    """The frame ``I(d) = d`` (two float channels holding each pixel's own coordinates), undistorted, holds at each
    pixel u the distorted position it was taken from: the point cv2.projectPoints images u's ray at, and the one
    cv2.undistortPoints brings back to u, within 0.1 px (the fixed-point maps step 1/32 px)."""
    cal = Calibration(K_VGA, coeffs, model, (640, 480))
    w, h = cal.image_size
    coords = np.dstack(np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32)))
    out = Undistorter(cal)(coords)
    assert out.shape == coords.shape and out.dtype == coords.dtype
    u = np.random.default_rng(1).uniform([40, 30], [w - 41, h - 31], (300, 2)).round()
    d = _distorted_pixels(cal, u)
    inside = np.all((d > 1) & (d < [w - 2, h - 2]), axis=1)  # outside the recorded frame: edge pixels repeat
    assert inside.sum() > 250
    got = out[u[:, 1].astype(int), u[:, 0].astype(int)]
    assert np.abs(got - d)[inside].max() < 0.1
    if cal.fisheye:
        back = cv2.fisheye.undistortPoints(d.reshape(1, -1, 2), cal.camera_matrix, cal.distortion,
                                           P=cal.camera_matrix, criteria=CRITERIA)
    else:
        back = cv2.undistortPoints(d.reshape(-1, 1, 2), cal.camera_matrix, cal.distortion, None, None,
                                   cal.camera_matrix, CRITERIA)
    assert np.abs(back.reshape(-1, 2) - u).max() < 0.1
    # the float maps themselves: the same positions, to round-off
    mx, my = Undistorter(cal).maps(w, h)
    np.testing.assert_allclose(np.column_stack([mx[u[:, 1].astype(int), u[:, 0].astype(int)],
                                                my[u[:, 1].astype(int), u[:, 0].astype(int)]]), d, atol=2e-3)


def test_undistorter_scales_per_frame_size_and_keeps_identity():
    cal = Calibration(K_VGA, BARREL, "plumb_bob", (640, 480))
    und = Undistorter(cal)
    small = np.random.default_rng(0).integers(0, 255, (240, 320, 3), np.uint8)
    assert und(small).shape == small.shape
    assert np.array_equal(und.maps(320, 240)[0], Undistorter(cal.scaled_to(320, 240)).maps(320, 240)[0])
    with pytest.raises(InputError, match="aspect ratio"):
        und(np.zeros((100, 300), np.uint8))
    flat = Undistorter(Calibration(K_VGA, np.zeros(5), "plumb_bob", (640, 480)))
    assert flat(small) is small


def test_frame_source_undistorts_and_refuses_other_aspect(tmp_path):
    cal = Calibration(K_VGA, BARREL, "plumb_bob", (640, 480))
    img = np.random.default_rng(2).integers(0, 255, (240, 320), np.uint8)
    (tmp_path / "images").mkdir()
    for k in range(2):
        cv2.imwrite(str(tmp_path / "images" / f"f{k}.png"), img)
    plain = [f.image for f in open_frames(tmp_path / "images")]
    src = open_frames(tmp_path / "images", calibration=save_calibration(cal, tmp_path / "cal.yaml"))
    assert src.camera["model"] == "plumb_bob" and src.camera["scaled_to"] == [320, 240]
    undist = [f.image for f in src]
    assert np.array_equal(plain[0], img) and np.array_equal(undist[0], Undistorter(cal)(img))
    assert not np.array_equal(undist[0], img)
    with pytest.raises(InputError, match="aspect ratio"):
        open_frames(tmp_path / "images", calibration=Calibration(K_VGA, BARREL, "plumb_bob", (640, 360)))


# -- gapmap calibrate ------------------------------------------------------------------------------------------------
def _rays(cal: Calibration) -> np.ndarray:
    """The ideal normalised ray ``(x, y)`` of every pixel of the distorted frame, ``(h * w, 2)``."""
    w, h = cal.image_size
    grid = np.dstack(np.meshgrid(np.arange(w), np.arange(h))).reshape(-1, 1, 2).astype(np.float64)
    if cal.fisheye:
        r = cv2.fisheye.undistortPoints(grid.reshape(1, -1, 2), cal.camera_matrix, cal.distortion, criteria=CRITERIA)
    else:
        r = cv2.undistortPoints(grid, cal.camera_matrix, cal.distortion, None, None, None, CRITERIA)
    return r.reshape(-1, 2)


def _render(texture, unit_px, origin, rays, size, rvec, tvec):
    """The planar board seen by the camera: board point (X, Y) (board units) is texture pixel
    ``(X, Y) * unit_px + origin``; rays of the distorted pixels (`_rays`) meet the plane z = 0 of the pose."""
    w, h = size
    R, _ = cv2.Rodrigues(np.asarray(rvec, np.float64))
    b = np.linalg.solve(np.column_stack([R[:, 0], R[:, 1], tvec]), np.column_stack([rays, np.ones(len(rays))]).T)
    mx = (b[0] / b[2] * unit_px + origin[0]).astype(np.float32).reshape(h, w)
    my = (b[1] / b[2] * unit_px + origin[1]).astype(np.float32).reshape(h, w)
    return cv2.remap(texture, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=255)


def _chessboard(cols, rows, px):
    """(cols + 1) x (rows + 1) squares of ``px`` pixels in a white square of margin; the first inner corner (board
    point (0, 0)) is at texture pixel (2 px - 0.5, 2 px - 0.5)."""
    tex = np.full(((rows + 3) * px, (cols + 3) * px), 255, np.uint8)
    for j in range(rows + 1):
        for i in range(cols + 1):
            if (i + j) % 2 == 0:
                tex[(j + 1) * px:(j + 2) * px, (i + 1) * px:(i + 2) * px] = 0
    return tex, (2 * px - 0.5, 2 * px - 0.5)


def _views(cal, out: Path, texture, unit_px, origin, extent, n, seed, full=True):
    """``n`` views of a board spanning ``extent`` (board units, (x0, y0, x1, y1)) at random tilts and places,
    kept where every corner of the extent is inside the frame (``full``), written as PNGs to ``out``."""
    out.mkdir()
    rng, rays, size = np.random.default_rng(seed), _rays(cal), cal.image_size
    (x0, y0, x1, y1), k = extent, 0
    corners = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], np.float64)
    mid = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    while k < n:
        rvec = rng.uniform(-0.55, 0.55, 3) * [1, 1, 0.5]
        R, _ = cv2.Rodrigues(rvec)
        z = rng.uniform(1.1, 1.6) * (x1 - x0)
        tvec = np.array([rng.uniform(-0.35, 0.35) * z, rng.uniform(-0.25, 0.25) * z, z]) - R @ mid
        if cal.fisheye:
            p, _ = cv2.fisheye.projectPoints(corners.reshape(1, -1, 3), rvec, tvec, cal.camera_matrix, cal.distortion)
        else:
            p, _ = cv2.projectPoints(corners, rvec, tvec, cal.camera_matrix, cal.distortion)
        p = p.reshape(-1, 2)
        if full and (p.min() < 8 or np.any(p > np.array(size) - 8)):
            continue
        cv2.imwrite(str(out / f"view_{k:02d}.png"), _render(texture, unit_px, origin, rays, size, rvec, tvec))
        k += 1
    return out


def _field_error(a: Calibration, b: Calibration) -> float:
    """Largest distance between where the two lenses image the same undistorted pixel, over the frame."""
    w, h = a.image_size
    u = np.dstack(np.meshgrid(np.linspace(0, w - 1, 17), np.linspace(0, h - 1, 13))).reshape(-1, 2)
    return float(np.abs(_distorted_pixels(a, u) - _distorted_pixels(b, u)).max())


@pytest.mark.parametrize("model,coeffs,flag", [("plumb_bob", BARREL, []), ("fisheye", FISHEYE, ["--fisheye"])])
def test_calibrate_recovers_a_known_camera_from_chessboard_views(tmp_path, capsys, model, coeffs, flag):
    truth = Calibration(K_VGA, coeffs, model, (640, 480))
    texture, origin = _chessboard(9, 6, 32)
    images = _views(truth, tmp_path / "views", texture, 32, origin, (-2, -2, 10, 7), 12, seed=3)
    rc, out, err = gapmap_here(capsys, "calibrate", images, "--board", "chessboard:9x6:1", "--out",
                               tmp_path / "cal.yaml", *flag)
    assert rc == 0, err
    assert f"calibrated {model} (640x480) from 12 of 12 views" in out and "RMS reprojection error" in out
    cal = load_calibration(tmp_path / "cal.yaml")
    assert cal.model == model and cal.image_size == (640, 480)
    K = cal.camera_matrix
    assert abs(K[0, 0] / 500 - 1) < 0.02 and abs(K[1, 1] / 505 - 1) < 0.02
    assert abs(K[0, 2] - 319.5) < 5 and abs(K[1, 2] - 241) < 5
    assert _field_error(cal, truth) < 1.5  # the lens, not only K: every pixel, corners (extrapolated) included
    rms = float(out.split("RMS reprojection error ")[1].split(" px")[0])
    assert rms < 0.5


def test_calibrate_from_charuco_views(tmp_path, capsys):
    """A 7x5 ChArUco board (DICT_4X4_50) through the barrel lens: K within 2 %."""
    truth = Calibration(K_VGA, BARREL, "plumb_bob", (640, 480))
    px = 48
    board = cv2.aruco.CharucoBoard((7, 5), 1.0, 0.7, cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    texture = cv2.copyMakeBorder(board.generateImage((7 * px, 5 * px), marginSize=0), px, px, px, px,
                                 cv2.BORDER_CONSTANT, value=255)
    images = _views(truth, tmp_path / "views", texture, px, (px - 0.5, px - 0.5), (-0.5, -0.5, 7.5, 5.5), 10,
                    seed=5)
    rc, out, err = gapmap_here(capsys, "calibrate", images, "--board", "charuco:7x5:1:0.7:4X4_50", "--out",
                               tmp_path / "cal.json")
    assert rc == 0, err
    cal = load_calibration(tmp_path / "cal.json")
    assert abs(cal.camera_matrix[0, 0] / 500 - 1) < 0.02 and abs(cal.camera_matrix[1, 1] / 505 - 1) < 0.02
    assert _field_error(cal, truth) < 2.5  # interior corners only: the frame corners extrapolated further


@pytest.mark.parametrize("spec", ["chessboard:9x6", "chessboard:9by6:1", "chessboard:1x6:1", "chessboard:9x6:0",
                                  "charuco:7x5:1:1.2:DICT_4X4_50", "charuco:7x5:1:0.7:DICT_9X9_1",
                                  "checkers:9x6:1"])
def test_bad_board_specs(spec):
    with pytest.raises(ConfigError) as e:
        parse_board(spec)
    assert "\n" not in str(e.value)


# -- gapmap run --calibration ----------------------------------------------------------------------------------------
LENS = Calibration(np.array([[400.0, 0.0, 255.5], [0.0, 400.0, 191.5], [0.0, 0.0, 1.0]]), [0.15, 0, 0, 0, 0],
                   "plumb_bob", (512, 384))  # pincushion: the corners move 31 px (10 % of the half diagonal)


@pytest.fixture(scope="module")
def distorted_survey(tmp_path_factory):
    """16 frames (2 tracks, 512x384) of the simulator, each re-imaged through `LENS`; truth in undistorted px."""
    from gapmap.simulate import simulate_survey

    root = tmp_path_factory.mktemp("distorted")
    simulate_survey(root / "sim", {"frames": 16, "jumps": 0, "blurred": 0, "low_texture": 0, "step": 0.3,
                                   "spacing": 0.5, "track_frames": 8}, seed=2)
    w, h = LENS.image_size
    grid = np.dstack(np.meshgrid(np.arange(w), np.arange(h))).reshape(-1, 1, 2).astype(np.float64)
    K = LENS.camera_matrix
    ideal = cv2.undistortPoints(grid, K, LENS.distortion, None, None, K, CRITERIA).reshape(h, w, 2).astype(np.float32)
    (root / "images").mkdir()
    for p in sorted((root / "sim" / "images").glob("*.png")):
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(root / "images" / p.name), cv2.remap(img, ideal[..., 0], ideal[..., 1], cv2.INTER_LINEAR,
                                                             borderMode=cv2.BORDER_REPLICATE))
    save_calibration(LENS, root / "lens.yaml")
    save_calibration(Calibration(K, [0.05, 0, 0, 0, 0], "plumb_bob", (512, 384)), root / "other.yaml")
    return root


def _run_and_eval(capsys, survey, out, jit, *extra):
    rc, _, err = gapmap_here(capsys, "run", survey / "images", "--out", out, "--quiet", "--no-pictures", "--set",
                             f"run.jit_cache_dir={jit}", *extra)
    assert rc == 0, err
    rc, _, err = gapmap_here(capsys, "eval", out, "--truth", survey / "sim" / "groundtruth.csv")
    assert rc == 0, err
    return json.loads((out / "metrics.json").read_text()), json.loads((out / "report.json").read_text())


def test_run_with_calibration_undoes_the_lens(tmp_path, capsys, distorted_survey, jit_cache_dir):
    plain, rep0 = _run_and_eval(capsys, distorted_survey, tmp_path / "plain", jit_cache_dir)
    cal, rep = _run_and_eval(capsys, distorted_survey, tmp_path / "cal", jit_cache_dir,
                             "--calibration", distorted_survey / "lens.yaml")
    te0, te = plain["transfer_error"]["mean"], cal["transfer_error"]["mean"]
    with capsys.disabled():  # the figure the docs quote, seen with -s
        print(f"\ntransfer error {te0:.2f} px without the calibration, {te:.2f} px with it; centre error "
              f"{plain['centre_error']['mean']:.2f} / {cal['centre_error']['mean']:.2f} px")
    assert te0 > 2.0  # the similarity cannot absorb the lens
    assert te < 0.6 and te < 0.15 * te0
    assert cal["centre_error"]["mean"] < 0.25 * plain["centre_error"]["mean"]
    assert rep0["camera"] is None
    assert rep["camera"]["model"] == "plumb_bob" and rep["camera"]["file"] == str(distorted_survey / "lens.yaml")
    manifest = json.loads((tmp_path / "cal" / "gapmap-run.json").read_text())
    assert manifest["settings"]["calibration"] == LENS.to_dict()
    assert "calibration" not in json.loads((tmp_path / "plain" / "gapmap-run.json").read_text())["settings"]
    # a resume with another calibration, or none, is another run's
    for extra in (["--calibration", distorted_survey / "other.yaml"], []):
        rc, _, err = gapmap_here(capsys, "run", distorted_survey / "images", "--out", tmp_path / "cal", "--resume",
                                 "--quiet", *extra)
        assert rc == 2 and "other settings" in err, err
    rc, _, err = gapmap_here(capsys, "run", distorted_survey / "images", "--out", tmp_path / "cal", "--resume",
                             "--calibration", distorted_survey / "lens.yaml")
    assert rc == 0 and "already complete" in err, err


# -- bad input, as a user meets it -----------------------------------------------------------------------------------
def test_bad_calibration_input_is_one_line(tmp_path, distorted_survey):
    wide = save_calibration(Calibration(K_VGA, BARREL, "plumb_bob", (1920, 1080)), tmp_path / "wide.yaml")
    p = gapmap_process("run", distorted_survey / "images", "--out", tmp_path / "o1", "--calibration", wide)
    assert_one_line(p)
    assert "another aspect ratio" in p.stderr and not (tmp_path / "o1").exists()
    (tmp_path / "broken.yaml").write_text("camera_matrix: [500, 0, 320\n  distortion: {\n")
    p = gapmap_process("run", distorted_survey / "images", "--out", tmp_path / "o2", "--calibration",
                       tmp_path / "broken.yaml")
    assert_one_line(p)
    assert "broken.yaml" in p.stderr and not (tmp_path / "o2").exists()
    p = gapmap_process("calibrate", distorted_survey / "images", "--board", "chessboard:9x6:0.025", "--out",
                       tmp_path / "cal.yaml")
    assert_one_line(p)
    assert "found in no" in p.stderr and not (tmp_path / "cal.yaml").exists()
