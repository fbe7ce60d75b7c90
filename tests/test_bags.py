"""ROS bags as input (gapmap.io._bags): the tests write their own bags with `rosbags` from a small simulated survey.

ROS 1 ``.bag`` and ROS 2 bags (sqlite3 folder, MCAP file), ``sensor_msgs/Image`` in several encodings and
``CompressedImage`` (PNG, JPEG), with and without ``camera_info``. Frames read from a bag must equal the images
written (lossless exactly, JPEG within a tolerance); a bag must map to the trajectory of the same frames from a
folder (three mapping runs in all: the folder, a ROS 1 and a ROS 2 bag); bad bags get one line and exit 2.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from test_cli_run import gapmap, gapmap_here

from gapmap._cli import main as cli_main
from gapmap.io import Calibration, Undistorter, open_frames, read_trajectory
from gapmap.simulate import simulate_survey
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2
from rosbags.typesys import Stores, get_typestore

N_FRAMES = 10
SIZE = (320, 240)
TOPIC, INFO = "/camera/image_raw", "/camera/camera_info"
T0 = 1_700_000_000 * 10**9  # bag time of the first message (ns); frames 0.2 s apart
DT = 200_000_000
K = np.array([[300.0, 0.0, 159.5], [0.0, 300.0, 119.5], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    d = tmp_path_factory.mktemp("bag_survey")
    simulate_survey(d, "tiny", seed=1, n_frames=N_FRAMES, image_size=SIZE)
    return d


@pytest.fixture(scope="module")
def images(survey):
    files = sorted((survey / "images").iterdir())
    return [cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in files]


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    return tmp_path_factory.mktemp("bags")


# -- writing bags ------------------------------------------------------------------------------------------------
def _store(ros: int):
    return get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.LATEST)


def _header(ts, k: int, t: int):
    H, T = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    kw = {"stamp": T(sec=t // 10**9, nanosec=t % 10**9), "frame_id": "camera"}
    if "seq" in H.__dataclass_fields__:  # ROS 1
        kw["seq"] = k
    return H(**kw)


def image_message(ts, img: np.ndarray, encoding: str, k: int = 0, t: int = T0, pad: int = 0):
    """A ``sensor_msgs/Image`` of ``img`` as stored in ``encoding`` (rows padded by ``pad`` bytes)."""
    h, w = img.shape[:2]
    rows = img.reshape(h, -1).view(np.uint8)
    if pad:
        rows = np.concatenate([rows, np.zeros((h, pad), np.uint8)], axis=1)
    return ts.types["sensor_msgs/msg/Image"](
        header=_header(ts, k, t), height=h, width=w, encoding=encoding, is_bigendian=0, step=rows.shape[1],
        data=np.ascontiguousarray(rows).reshape(-1))


def compressed_message(ts, img: np.ndarray, fmt: str, k: int = 0, t: int = T0):
    ok, data = cv2.imencode(".png" if fmt == "png" else ".jpg", img,
                            [cv2.IMWRITE_JPEG_QUALITY, 95] if fmt == "jpeg" else [])
    assert ok
    return ts.types["sensor_msgs/msg/CompressedImage"](header=_header(ts, k, t), format=fmt,
                                                       data=data.reshape(-1))


def camera_info_message(ts, D=(0.0, 0.0, 0.0, 0.0, 0.0), model="plumb_bob", K_=K, size=SIZE):
    fields = ts.types["sensor_msgs/msg/CameraInfo"].__dataclass_fields__
    upper = "K" in fields  # ROS 1 spells K, D, R, P
    roi = ts.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    P = np.hstack([K_, np.zeros((3, 1))]).reshape(-1)
    kw = {("K" if upper else "k"): np.asarray(K_, np.float64).reshape(-1),
          ("D" if upper else "d"): np.asarray(D, np.float64),
          ("R" if upper else "r"): np.eye(3).reshape(-1), ("P" if upper else "p"): P}
    return ts.types["sensor_msgs/msg/CameraInfo"](header=_header(ts, 0, T0), height=size[1], width=size[0],
                                                  distortion_model=model, binning_x=0, binning_y=0, roi=roi, **kw)


def write_bag(path: Path, messages, ros: int = 1, storage: str = "sqlite3") -> Path:
    """``messages``: ``(topic, msgtype, message or raw bytes, t_ns)`` in time order -> a ROS 1 ``.bag`` or a ROS 2
    bag folder (``storage`` sqlite3 or mcap)."""
    ts = _store(ros)
    if ros == 1:
        writer = Writer1(path)
        serialize = ts.serialize_ros1
    else:
        writer = Writer2(path, version=9,
                         storage_plugin=StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3)
        serialize = ts.serialize_cdr
    conns = {}
    with writer:
        for topic, msgtype, msg, t in messages:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
            writer.write(conns[topic], t, msg if isinstance(msg, bytes) else serialize(msg, msgtype))
    return path


def frames_bag(path: Path, images, kind: str = "bgr8", ros: int = 1, storage: str = "sqlite3", info=None,
               topic: str = TOPIC, times=None) -> Path:
    """The survey's frames as one image topic (``kind``: an Image encoding, or ``png`` / ``jpeg``), plus a
    ``camera_info`` message (``info``: a CameraInfo message, or None) beside it."""
    ts = _store(ros)
    times = [T0 + k * DT for k in range(len(images))] if times is None else times
    msgs = [] if info is None else [(INFO, "sensor_msgs/msg/CameraInfo", info, T0)]
    for k, (img, t) in enumerate(zip(images, times)):
        if kind in ("png", "jpeg"):
            msgs.append((topic, "sensor_msgs/msg/CompressedImage", compressed_message(ts, img, kind, k, t), t))
        else:
            msgs.append((topic, "sensor_msgs/msg/Image", image_message(ts, _encode(img, kind), kind, k, t), t))
    return write_bag(path, msgs, ros, storage)


def _encode(bgr: np.ndarray, encoding: str) -> np.ndarray:
    """A BGR uint8 frame in the pixel layout of ``encoding``."""
    return {"bgr8": lambda: bgr, "rgb8": lambda: bgr[..., ::-1],
            "mono8": lambda: cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY),
            "mono16": lambda: cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.uint16) * 257,
            "bgra8": lambda: cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA),
            "rgba8": lambda: cv2.cvtColor(bgr, cv2.COLOR_BGR2RGBA)}[encoding]()


def _expected(bgr: np.ndarray, kind: str) -> np.ndarray:
    """What gapmap reads back: grey stays grey (mono16 scaled back to 8 bits), colour comes as BGR."""
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY) if kind.startswith("mono") else bgr


# -- reading -------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("ros, storage, kind", [
    (1, None, "bgr8"), (1, None, "mono8"), (2, "sqlite3", "mono8"), (2, "sqlite3", "bgr8"), (2, "mcap", "rgb8"),
    (1, None, "mono16"), (2, "mcap", "bgra8"), (1, None, "rgba8"), (1, None, "png"), (2, "mcap", "png"),
])
def test_frames_from_a_bag_equal_the_images(images, bags, ros, storage, kind):
    path = frames_bag(bags / f"lossless_{ros}_{storage}_{kind}{'.bag' if ros == 1 else ''}", images[:4], kind,
                      ros, storage or "sqlite3")
    if storage == "mcap":  # the storage file itself is an input too
        path = next(path.glob("*.mcap"))
    source = open_frames(path)
    assert source.kind == "bag" and source.topic == TOPIC and len(source) == 4
    frames = list(source)
    assert [f.name for f in frames] == [f"frame_{k:06d}" for k in range(4)]
    assert [f.index for f in frames] == [0, 1, 2, 3]
    np.testing.assert_allclose([f.time_s for f in frames], [0.0, 0.2, 0.4, 0.6], rtol=0, atol=1e-12)
    for f, img in zip(frames, images):
        np.testing.assert_array_equal(f.image, _expected(img, kind))
    assert source.skipped == [] and source.camera is None


def test_jpeg_frames_within_tolerance_and_padded_rows(images, bags):
    frames = list(open_frames(frames_bag(bags / "jpeg.bag", images[:3], "jpeg")))
    for f, img in zip(frames, images):
        assert f.image.shape == img.shape
        assert np.abs(f.image.astype(int) - img).mean() < 3.0
    ts = _store(2)  # rows padded beyond width * channels (step > row): the padding is not pixels
    msgs = [(TOPIC, "sensor_msgs/msg/Image", image_message(ts, images[0], "bgr8", pad=16), T0)]
    (frame,) = open_frames(write_bag(bags / "padded", msgs, ros=2))
    np.testing.assert_array_equal(frame.image, images[0])


def test_bayer_and_yuv_encodings_come_as_bgr(bags):
    ts = _store(2)
    h, w = 8, 12
    bayer = np.zeros((h, w), np.uint8)  # RGGB mosaic of a uniform colour B 50, G 100, R 200
    bayer[0::2, 0::2], bayer[0::2, 1::2], bayer[1::2, 0::2], bayer[1::2, 1::2] = 200, 100, 100, 50
    uyvy = np.full((h, w, 2), 128, np.uint8)  # U Y V Y with no chroma: grey, video range (Y 90 -> 86)
    uyvy[..., 1] = 90
    msgs = [("/bayer", "sensor_msgs/msg/Image", image_message(ts, bayer, "bayer_rggb8"), T0),
            ("/uyvy", "sensor_msgs/msg/Image", image_message(ts, uyvy, "uyvy"), T0)]
    path = write_bag(bags / "encodings", msgs, ros=2)
    (frame,) = open_frames(path, topic="/bayer")
    np.testing.assert_array_equal(frame.image[2:-2, 2:-2], np.broadcast_to([50, 100, 200], (h - 4, w - 4, 3)))
    (frame,) = open_frames(path, topic="/uyvy")
    assert frame.image.shape == (h, w, 3) and np.abs(frame.image.astype(int) - (90 - 16) * 255 / 219).max() < 1


def test_every_start_and_end_in_frames_and_seconds(images, bags):
    path = frames_bag(bags / "range.bag", images, "mono8")
    names = lambda **kw: [f.name[-2:] for f in open_frames(path, **kw)]  # noqa: E731
    assert names(every=3) == ["00", "03", "06", "09"]
    assert names(start=2, end=7, every=2) == ["02", "04", "06"]
    assert names(start="0.5s", end="1.3s") == ["03", "04", "05", "06"]  # bag time 0.6 .. 1.2 s
    assert names(start=0.4, every=2) == ["02", "04", "06", "08"]
    src = open_frames(path, start=8)
    assert len(src) == 2 and [f.time_s for f in src] == pytest.approx([1.6, 1.8])
    with pytest.raises(TypeError):  # a range in seconds: how many messages it holds is not known up front
        len(open_frames(path, end=1.0))


def test_a_corrupt_message_mid_bag_is_skipped_and_reported(images, bags):
    ts = _store(1)
    times = [T0 + k * DT for k in range(4)]
    good = [(TOPIC, "sensor_msgs/msg/Image", image_message(ts, images[k], "bgr8", k, t), t)
            for k, t in enumerate(times)]
    msgs = list(good)
    msgs[1] = (TOPIC, "sensor_msgs/msg/Image", b"\x01\x02\x03", times[1])  # not a serialised Image
    source = open_frames(write_bag(bags / "corrupt.bag", msgs))
    frames = list(source)
    assert [f.name for f in frames] == ["frame_000000", "frame_000002", "frame_000003"]
    assert [n for n, _ in source.skipped] == ["frame_000001"] and "corrupt message" in source.skipped[0][1]
    np.testing.assert_array_equal(frames[1].image, images[2])
    jpegs = [compressed_message(ts, images[k], "jpeg", k, t) for k, t in enumerate(times)]
    jpegs[2].data = jpegs[2].data[:200]  # a truncated JPEG
    source = open_frames(write_bag(bags / "corrupt_jpeg.bag", [
        ("/cam/compressed", "sensor_msgs/msg/CompressedImage", m, t) for m, t in zip(jpegs, times)]))
    assert [f.name for f in source] == ["frame_000000", "frame_000001", "frame_000003"]
    assert [n for n, _ in source.skipped] == ["frame_000002"]
    assert "not a decodable jpeg image" in source.skipped[0][1]
    # a record header damaged mid-bag: the frames end there, reported (the ones before are kept)
    data = bytearray(write_bag(bags / "damaged.bag", good).read_bytes())
    records = [i for i in range(len(data)) if data[i:i + 4] == b"op=\x02"]  # ROS 1 message data records
    assert len(records) == 4
    data[records[2]:records[2] + 4] = b"XXXX"
    (bags / "damaged.bag").write_bytes(bytes(data))
    source = open_frames(bags / "damaged.bag")
    assert [f.name for f in source] == ["frame_000000", "frame_000001"]
    assert [n for n, _ in source.skipped] == ["frame_000002"] and "damaged from here on" in source.skipped[0][1]


# -- camera_info ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("ros", [1, 2])
def test_camera_info_beside_the_topic_is_the_calibration(images, bags, ros):
    ts = _store(ros)
    D = (-0.2, 0.05, 0.001, -0.002, 0.0)
    info = camera_info_message(ts, D)
    name = f"info{ros}{'.bag' if ros == 1 else ''}"
    path = frames_bag(bags / name, images[:2], "bgr8", ros, info=info)
    source = open_frames(path)
    assert source.camera_info_topic == INFO
    cal = source.calibration
    assert cal is not None and cal.model == "plumb_bob" and cal.image_size == SIZE
    np.testing.assert_array_equal(cal.camera_matrix, K)
    np.testing.assert_array_equal(cal.distortion, D)
    assert source.camera == {"model": "plumb_bob", "file": f"{path}:{INFO}", "coefficients": 5,
                             "image_size": list(SIZE)}
    undistort = Undistorter(Calibration(K, D, "plumb_bob", SIZE))
    for f, img in zip(source, images):
        np.testing.assert_array_equal(f.image, undistort(img))
    # an explicit calibration wins; camera_info=False reads the frames as recorded
    explicit = Calibration(K, np.zeros(5), "plumb_bob", SIZE, "file.yaml")
    assert open_frames(path, calibration=explicit).calibration is explicit
    plain = open_frames(path, camera_info=False)
    assert plain.calibration is None
    np.testing.assert_array_equal(next(iter(plain)).image, images[0])


def test_camera_info_found_up_the_namespaces_or_named(images, bags, capsys):
    ts = _store(2)
    fisheye = camera_info_message(ts, (0.1, 0.01, 0.0, 0.0), "equidistant")
    msgs = [("/cam/info_left", "sensor_msgs/msg/CameraInfo", fisheye, T0),
            (INFO, "sensor_msgs/msg/CameraInfo", camera_info_message(ts, K_=np.zeros((3, 3))), T0),
            ("/camera/image_raw/compressed", "sensor_msgs/msg/CompressedImage",
             compressed_message(ts, images[0], "png"), T0)]
    path = write_bag(bags / "namespaces", msgs, ros=2)
    source = open_frames(path)  # /camera/image_raw/compressed -> /camera/camera_info: K all zero, uncalibrated
    assert source.camera_info_topic == INFO and source.calibration is None
    assert "only image topic" in capsys.readouterr().err
    named = open_frames(path, camera_info="/cam/info_left")
    assert named.calibration.model == "fisheye" and named.camera["file"].endswith(":/cam/info_left")


# -- mapping: a bag maps to the trajectory of the same frames from a folder ----------------------------------------
@pytest.fixture(scope="module")
def folder_run(survey, bags, jit_cache_dir):
    """The reference: the same frames mapped from the survey's folder (in this process)."""
    out = bags / "folder_run"
    assert cli_main(["run", str(survey / "images"), "--out", str(out), "--quiet",
                     "--set", f"run.jit_cache_dir={jit_cache_dir}"]) == 0
    return out


def _same_trajectory(a: Path, b: Path) -> None:
    na, pa, ea = read_trajectory(a / "trajectory.csv")
    nb, pb, eb = read_trajectory(b / "trajectory.csv")
    assert len(na) == len(nb) == N_FRAMES
    assert [n.split(".")[0][-5:] for n in na] == [n[-5:] for n in nb]  # frame_00003.png <-> frame_000003
    np.testing.assert_array_equal(pa, pb)  # the same pixels, the same deterministic run
    np.testing.assert_array_equal(ea["component"], eb["component"])


def test_ros1_bag_with_camera_info_maps_like_the_folder(images, bags, folder_run, jit_cache_dir):
    # camera_info without distortion: used as the calibration (reported), the pixels stay as recorded
    path = frames_bag(bags / "dive.bag", images, "bgr8", 1, info=camera_info_message(_store(1)))
    out = bags / "ros1_run"
    p = gapmap("run", path, "--topic", TOPIC, "--out", out, "--set", "keyframes.mode=off", jit_dir=jit_cache_dir)
    _same_trajectory(folder_run, out)
    rep = json.loads((out / "report.json").read_text())
    assert rep["camera"] == {"model": "plumb_bob", "file": f"{path}:{INFO}", "coefficients": 5,
                             "image_size": list(SIZE)}
    assert f"with {path}:{INFO}" in p.stderr and rep["skipped_frames"] == []


def test_ros2_compressed_bag_maps_like_the_folder(images, bags, folder_run, jit_cache_dir, capsys):
    path = frames_bag(bags / "dive_ros2", images, "png", 2, "mcap")
    out = bags / "ros2_run"
    gapmap_here(capsys, "run", path, "--out", out, "--quiet", "--set", "keyframes.mode=off", jit_dir=jit_cache_dir)
    _same_trajectory(folder_run, out)
    assert json.loads((out / "gapmap-run.json").read_text())["settings"]["topic"] == TOPIC  # resume checks it
    assert json.loads((out / "report.json").read_text()).get("camera") is None


# -- bad input -------------------------------------------------------------------------------------------------------
def test_bad_bags_get_one_clear_line(images, bags, capsys, jit_cache_dir):
    ts = _store(1)
    good = frames_bag(bags / "good.bag", images[:3], "bgr8", info=camera_info_message(ts))
    junk = bags / "junk.bag"
    junk.write_bytes(np.random.default_rng(0).integers(0, 256, 4000, dtype=np.uint8).tobytes())
    truncated = bags / "truncated.bag"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    two = write_bag(bags / "two.bag", [(t, "sensor_msgs/msg/Image", image_message(ts, images[0], "bgr8"), T0)
                                        for t in ("/left/image_raw", "/right/image_raw")])
    small = cv2.resize(images[1], (SIZE[0] // 2, SIZE[1] // 2))
    resized = write_bag(bags / "resized.bag", [(TOPIC, "sensor_msgs/msg/Image", image_message(ts, img, "bgr8", k,
                                                T0 + k * DT), T0 + k * DT) for k, img in enumerate([images[0], small])])
    kept = bags / "kept"
    kept.mkdir()
    (kept / "notes.txt").write_text("mine")
    cases = [  # (args, what the line must say)
        (("run", good, "--topic", "/nope", "--out", kept), f"no topic /nope; its image topics: {TOPIC}"),
        (("run", junk, "--out", kept), "cannot read the ROS bag"),
        (("run", truncated, "--out", kept), "cannot read the ROS bag"),
        (("baseline", "iti", good, "--topic", INFO, "--out", kept), "holds sensor_msgs/CameraInfo, not"),
        (("run", two, "--out", kept), "2 image topics, choose one with --topic: /left/image_raw, /right/image_raw"),
        (("run", good, "--camera-info", "/nope", "--out", kept), "no topic /nope; its camera_info topics: " + INFO),
        (("run", kept, "--topic", TOPIC, "--out", bags / "o"), "applies to a ROS bag input"),
        (("tune", two, "--topic", "/nope", "--out", bags / "t"), "no topic /nope; its image topics: /left/image_raw"),
        (("tune", two, "--out", bags / "t"), "2 image topics, choose one with --topic"),
        (("calibrate", two, "--topic", "/nope", "--board", "chessboard:9x6:0.025", "--out", bags / "c.yaml"),
         "no topic /nope; its image topics: /left/image_raw"),
        (("run", resized, "--out", bags / "resized_out", "--quiet"),
         "change size at frame_000001 (320x240 -> 160x120)"),
    ]
    for k, (args, says) in enumerate(cases):
        if k < 2:  # real processes: exactly one line, no start-up warning or traceback
            p = gapmap(*args, check=False, timeout=120, jit_dir=jit_cache_dir)
            rc, err = p.returncode, p.stderr
        else:
            rc, _, err = gapmap_here(capsys, *args, check=False, jit_dir=jit_cache_dir)
        lines = [ln for ln in err.strip().splitlines() if ln.strip() and "only image topic" not in ln]
        assert rc == 2, (args, rc, err)
        assert len(lines) == 1 and lines[0].startswith("gapmap: ") and says in lines[0], (args, err)
    assert sorted(p.name for p in kept.iterdir()) == ["notes.txt"] and (kept / "notes.txt").read_text() == "mine"
    assert not (bags / "o").exists() and not (bags / "t").exists() and not (bags / "c.yaml").exists()
    assert not (bags / "resized_out").exists() or not any((bags / "resized_out").iterdir())
