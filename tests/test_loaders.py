"""Input loaders: real AUV video and seabed stills, folders, globs, bit depths, bad input."""

import cv2
import numpy as np
import pytest

import gapmap
from gapmap.io import Frame, natural_key, open_frames, read_image, to_uint8

from conftest import SEABED_PAIR, SPARUS_VIDEO


def _png(path, img):
    assert cv2.imwrite(str(path), img)
    return path


@pytest.fixture
def folder(tmp_path, rng):
    d = tmp_path / "frames"
    d.mkdir()
    for k in (1, 2, 10, 3):
        _png(d / f"frame{k}.png", rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    return d


@pytest.mark.real_data(SPARUS_VIDEO)
def test_real_video_every_and_ranges():
    src = open_frames(SPARUS_VIDEO)
    assert src.kind == "video" and src.image_size == (384, 288) and len(src) == 22
    frames = list(src)
    assert len(frames) == 22 and src.skipped == []
    assert [f.index for f in frames] == list(range(22))
    assert frames[0].name == "frame_000000" and frames[21].name == "frame_000021"
    assert frames[0].image.shape == (288, 384, 3) and frames[0].image.dtype == np.uint8
    assert frames[0].image.std() > 5  # real content, not a blank decode
    every = open_frames(SPARUS_VIDEO, every=3)
    assert [f.name for f in every] == [f"frame_{k:06d}" for k in range(0, 22, 3)] and len(every) == 8
    assert [f.name for f in open_frames(SPARUS_VIDEO, start=5, end=10)] == [f"frame_{k:06d}" for k in range(5, 10)]
    # Time range in seconds (the video runs at 5 fps): [1 s, 2 s) -> frames 5..9.
    timed = open_frames(SPARUS_VIDEO, start=1.0, end="2s")
    assert [f.name for f in timed] == [f"frame_{k:06d}" for k in range(5, 10)] and len(timed) == 5
    assert list(src)[3].name == "frame_000003"  # re-iterable


@pytest.mark.real_data(*SEABED_PAIR)
def test_real_seabed_pair_by_glob_and_file():
    pattern = str(SEABED_PAIR[0].parent / "scene*.png")
    src = open_frames(pattern)
    frames = list(src)
    assert [f.name for f in frames] == ["scene1.png", "scene2.png"] and src.image_size == (1920, 1080)
    assert frames[1].image.shape == (1080, 1920, 3)
    one = open_frames(SEABED_PAIR[1])
    assert len(one) == 1 and next(iter(one)).name == "scene2.png"


def test_natural_sort_and_frame_tuple(folder):
    src = open_frames(folder)
    frames = list(src)
    assert [f.name for f in frames] == ["frame1.png", "frame2.png", "frame3.png", "frame10.png"]
    assert isinstance(frames[0], Frame) and src.image_size == (64, 48) and len(src) == 4
    assert sorted(["b10", "b9", "a2", "a10"], key=natural_key) == ["a2", "a10", "b9", "b10"]
    assert [f.name for f in open_frames(folder, every=2)] == ["frame1.png", "frame3.png"]
    assert [f.name for f in open_frames(folder, start=1, end=3)] == ["frame2.png", "frame3.png"]


def test_grey_and_16_bit(tmp_path):
    grey = np.tile(np.arange(64, dtype=np.uint8) * 4, (48, 1))
    _png(tmp_path / "g.png", grey)
    img = read_image(tmp_path / "g.png")
    assert img.ndim == 2 and np.array_equal(img, grey)
    # 12-bit data in 16-bit files: one survey-wide factor 255/4095 from the first frame's bit depth.
    d = tmp_path / "deep"
    d.mkdir()
    a = (np.tile(np.arange(64), (48, 1)) * 64).astype(np.uint16)  # max 4032 -> 12 bits
    _png(d / "a.png", a)
    _png(d / "b.png", a // 2)
    fa, fb = [f.image for f in open_frames(d)]
    assert fa.dtype == np.uint8 and fa.max() == round(4032 * 255 / 4095)
    assert abs(int(fb.max()) - round(2016 * 255 / 4095)) <= 1  # same factor, not re-stretched
    full = np.full((8, 8), 65535, np.uint16)
    assert to_uint8(full).max() == 255
    rgba = np.zeros((4, 4, 4), np.uint8)
    assert to_uint8(rgba).shape == (4, 4, 3)
    assert to_uint8(np.full((4, 4), 0.5, np.float32)).max() == 128


def test_corrupt_and_mixed_frames_are_skipped(folder, rng, capfd):
    good = (folder / "frame2.png").read_bytes()
    (folder / "frame4.png").write_bytes(good[: len(good) // 2])  # truncated
    (folder / "frame5.png").write_text("not an image")
    (folder / "frame6.png").write_bytes(b"")
    _png(folder / "frame7.png", rng.integers(0, 255, (50, 64, 3), dtype=np.uint8))  # other size
    src = open_frames(folder)
    frames = list(src)
    assert [f.name for f in frames] == ["frame1.png", "frame2.png", "frame3.png", "frame10.png"]
    assert [f.index for f in frames] == [0, 1, 2, 7]  # places in the sorted listing, the skipped ones counted
    reasons = dict(src.skipped)
    assert set(reasons) == {"frame4.png", "frame5.png", "frame6.png", "frame7.png"}
    assert "corrupt or truncated" in reasons["frame4.png"] and "empty" in reasons["frame6.png"]
    assert "64x50 differs" in reasons["frame7.png"]
    assert capfd.readouterr().err == ""  # the decoders' own complaints are silenced


def test_first_frame_corrupt_uses_next(tmp_path, rng):
    (tmp_path / "a0.png").write_bytes(b"\x89PNG broken")
    _png(tmp_path / "a1.png", rng.integers(0, 255, (10, 12), dtype=np.uint8))
    src = open_frames(tmp_path)
    assert src.image_size == (12, 10)
    assert [f.name for f in src] == ["a1.png"] and src.skipped[0][0] == "a0.png"


def _write(path, text):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


@pytest.mark.parametrize("make, match", [
    (lambda p: p / "missing", "input not found"),
    (lambda p: (p / "empty").mkdir() or p / "empty", "folder is empty"),
    (lambda p: _write(p / "txt" / "a.txt", "x").parent, "no image files"),
    (lambda p: _write(p / "notes.dat", "hello"), "neither an image nor a video"),
    (lambda p: _write(p / "bad.png", "hello"), "not a readable image"),
    (lambda p: _write(p / "bad.mp4", "hello"), "video cannot be opened"),
    (lambda p: p / "*.png", "matches nothing"),
    (lambda p: _write(p / "allbad" / "x.png", "x").parent, "no readable image"),
    (lambda p: 42, "must be a path"),
])
def test_bad_input_is_one_clear_error(tmp_path, make, match, capfd):
    target = make(tmp_path)
    with pytest.raises(gapmap.InputError, match=match) as e:
        open_frames(target)
    assert "\n" not in str(e.value)
    assert capfd.readouterr().err == ""  # no decoder / FFmpeg chatter besides our one line


def test_bad_options(folder):
    for kwargs, match in [({"every": 0}, "every"), ({"start": 3, "end": 2}, "after start"),
                          ({"start": 1.5}, "needs a video"), ({"start": "abc"}, "frame number"),
                          ({"start": 10}, "selects no frame"), ({"start": -1}, "negative")]:
        with pytest.raises(gapmap.InputError, match=match):
            open_frames(folder, **kwargs)
    with pytest.raises(gapmap.InputError, match="not found"):
        read_image(folder / "nope.png")


@pytest.mark.real_data(SPARUS_VIDEO)
def test_start_beyond_the_end_of_a_video():
    with pytest.raises(gapmap.InputError, match="beyond the end"):
        open_frames(SPARUS_VIDEO, start=100)


@pytest.mark.real_data(SPARUS_VIDEO)
def test_only_reads_the_named_frames_as_the_whole_source_gives_them():
    """The mosaic's re-read of a video's keyframes: the named frames, nothing else, each exactly as reading every
    frame gives it (image, index, time); the reading stops after the last one."""
    src = open_frames(SPARUS_VIDEO, every=2)
    whole = {f.name: f for f in src}
    names = ["frame_000002", "frame_000008", "frame_000014"]
    sub = src.only(reversed(names))
    got = list(sub)
    assert [f.name for f in got] == names and sub.skipped == []
    for f in got:
        w = whole[f.name]
        assert f.index == w.index and f.time_s == pytest.approx(w.time_s) and np.array_equal(f.image, w.image)
    assert [f.name for f in src.only(["frame_000003"])] == []  # not among every 2nd frame: not selected
    assert len(list(src)) == len(whole)  # the source itself still reads every selected frame


def test_only_reads_the_named_files_of_a_folder(folder):
    src = open_frames(folder)
    sub = src.only(["frame10.png", "frame2.png"])
    assert [f.name for f in sub] == ["frame2.png", "frame10.png"]
    assert [f.name for f in src] == ["frame1.png", "frame2.png", "frame3.png", "frame10.png"]
