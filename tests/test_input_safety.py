"""Input handling that states what it did: bit depth per survey and per frame, animated files, duplicate and
non-UTF-8 names, an input digest that changes with the pixels, environments and permissions that used to end in a
traceback. Runs go through the CLI entry point (`conftest.gapmap_here`) as a user types them; the environment and
permission cases run ``python -m gapmap`` in a subprocess (what they test happens before or at start-up).
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import REPO, gapmap_here
from gapmap import load_config
from gapmap._run import run_mapping
from gapmap.io import open_frames
from gapmap.simulate import simulate_survey


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    """8 frames (256x192) of the tiny preset, as 8-bit PNGs, and the same as decoded arrays."""
    root = tmp_path_factory.mktemp("survey")
    simulate_survey(root / "sv", "tiny", seed=1, n_frames=8, image_size=(256, 192))
    files = sorted((root / "sv" / "images").iterdir())
    return {"root": root, "files": files, "images": [cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in files]}


def _args(jit, *extra):
    return ("--quiet", "--set", f"run.jit_cache_dir={jit}", *extra)


def _report(out: Path) -> dict:
    return json.loads((out / "report.json").read_text(encoding="utf-8"))


def _names(out: Path) -> list[str]:
    with open(out / "trajectory.csv", newline="", encoding="utf-8") as f:
        return [row["filename"] for row in csv.DictReader(f)]


# ---------------------------------------------------------------------------------------------- bit depth
def _16_bit(survey, folder: Path, factors: list[int]) -> Path:
    """The survey as 16-bit PNGs, frame k's values times ``factors[k]`` (16: 12-bit data, 257: 16-bit)."""
    folder.mkdir()
    for f, img, factor in zip(survey["files"], survey["images"], factors):
        cv2.imwrite(str(folder / f.name), img.astype(np.uint16) * factor)
    return folder


def test_a_16_bit_survey_whose_first_frame_uses_12_bits_is_not_saturated(survey, tmp_path, jit_cache_dir, capsys):
    """The first frame's values are < 4096, the others use 16 bits: they used to be scaled by 255/4095 (all white,
    0 pairs, exit 0). The survey's depth comes from 5 frames spread over it: every frame is 16-bit data."""
    d = _16_bit(survey, tmp_path / "deep", [16] + [257] * 7)
    source = open_frames(d)
    frames = [fr.image for fr in source]
    for k in range(1, 8):
        assert np.abs(frames[k].astype(int) - survey["images"][k]).max() <= 1
    assert source.decoding["survey_bits"] == 16 and source.decoding["first_frame_bits"] == 12
    out = tmp_path / "o"
    rc, _, err = gapmap_here(capsys, "run", d, "--out", out, "--no-pictures", *_args(jit_cache_dir))
    assert rc == 0, err
    assert "gapmap: warning: the first frame uses 12 bits, other frames 16" in err
    rep = _report(out)
    assert rep["decoding"]["survey_bits"] == 16 and rep["successfully_matched_pairs"] >= 5


def test_a_frame_deeper_than_the_survey_is_scaled_by_its_own_depth_and_listed(survey, tmp_path, capsys):
    """A 12-bit survey with one 16-bit frame that the depth probe does not sample (frame 3 of 0, 2, 4, 5, 7)."""
    source = open_frames(_16_bit(survey, tmp_path / "mixed", [16, 16, 16, 257, 16, 16, 16, 16]))
    frames = [fr.image for fr in source]
    assert np.abs(frames[3].astype(int) - survey["images"][3]).max() <= 1  # not saturated
    assert np.abs(frames[0].astype(int) - survey["images"][0]).max() <= 1  # 12-bit data stays bright
    bits = (int(survey["images"][3].max()) * 257).bit_length()  # 15 or 16
    err = capsys.readouterr().err
    assert f"frame frame_00003.png uses {bits} bits, the survey 12" in err and err.count("gapmap: warning:") == 1
    assert source.decoding["frames_deeper_than_survey"] == 1
    assert source.decoding["deeper_frames"] == [{"name": "frame_00003.png", "bits": bits}]
    list(source)  # a second pass (the mosaic's) warns no more
    assert "warning" not in capsys.readouterr().err


def test_8_bit_input_says_nothing_about_decoding(survey):
    source = open_frames(survey["files"][0].parent)
    list(source)
    assert source.decoding is None


# ---------------------------------------------------------------------------------------------- animated files
@pytest.mark.parametrize("name", ["survey.gif", "survey.png", "survey.webp", "survey.tiff"])
def test_every_page_of_an_animated_or_multi_page_file_is_a_frame_in_order(survey, tmp_path, name):
    path = tmp_path / name
    colour = [cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img for img in survey["images"]]
    if name.endswith(".tiff"):
        assert cv2.imwritemulti(str(path), colour)
    else:
        anim = cv2.Animation()
        anim.frames, anim.durations = colour, [100] * len(colour)
        assert cv2.imwriteanimation(str(path), anim)
    frames = list(open_frames(path))
    assert [f.name for f in frames] == [f"{name}#{k}" for k in range(8)]
    assert [f.index for f in frames] == list(range(8))
    for fr, img in zip(frames, survey["images"]):  # in order: each page is closest to its own frame
        grey = cv2.cvtColor(fr.image, cv2.COLOR_BGR2GRAY) if fr.image.ndim == 3 else fr.image
        base = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
        assert np.abs(grey.astype(int) - base).mean() < 12
    assert [f.index for f in open_frames(path, start=2, every=3)] == [2, 5]


def test_an_animated_gif_is_mapped_frame_by_frame(survey, tmp_path, jit_cache_dir, capsys):
    """It used to map its first frame only, without a word."""
    anim = cv2.Animation()
    anim.frames = [cv2.cvtColor(i, cv2.COLOR_GRAY2BGR) if i.ndim == 2 else i for i in survey["images"]]
    anim.durations = [100] * 8
    gif = tmp_path / "dive.gif"
    assert cv2.imwriteanimation(str(gif), anim)
    out = tmp_path / "o"
    rc, _, err = gapmap_here(capsys, "run", gif, "--out", out, "--no-pictures", *_args(jit_cache_dir))
    assert rc == 0, err
    assert _report(out)["frames"] == 8 and _names(out) == [f"dive.gif#{k}" for k in range(8)]
    assert _report(out)["decoding"] | {"pages": ""} == {"multi_page_files": 1, "page_frames": 8, "pages": ""}


# ---------------------------------------------------------------------------------------------- names
def test_a_glob_over_two_folders_with_the_same_names_maps_and_draws_every_frame(survey, tmp_path, jit_cache_dir,
                                                                                 capsys):
    """``a/f0.png`` and ``b/f0.png``: the names were duplicates in trajectory.csv and the mosaic drew half."""
    for k, f in enumerate(survey["files"]):
        d = tmp_path / "dives" / ("a" if k < 4 else "b")
        d.mkdir(parents=True, exist_ok=True)
        shutil.copy(f, d / f"f{k % 4}.png")
    out = tmp_path / "o"
    rc, _, err = gapmap_here(capsys, "run", str(tmp_path / "dives" / "*" / "*.png"), "--out", out,
                             *_args(jit_cache_dir))
    assert rc == 0, err
    names = _names(out)
    assert names == [f"{d}/f{k}.png" for d in "ab" for k in range(4)]
    rep = _report(out)
    assert rep["complete"] is True and "missing_frames" not in rep["mosaic"]


def test_names_that_are_not_utf8_are_written_escaped_and_resume_matches_them(survey, tmp_path, jit_cache_dir,
                                                                             capsys):
    """``caf\\xe9_0.png`` as raw bytes: mapping completed, then trajectory.csv failed and nothing was saved. The
    input and output folders' names are not UTF-8 either (OpenCV's imwrite crashed on the mosaic's path)."""
    d = os.fsencode(tmp_path) + b"/raw\xe9"
    os.mkdir(d)
    for k, f in enumerate(survey["files"]):
        shutil.copy(os.fsencode(f), d + b"/caf\xe9_" + str(k).encode() + b".png")
    images, out = os.fsdecode(d), Path(os.fsdecode(os.fsencode(tmp_path) + b"/out\xe9"))
    run_mapping(images, out, load_config(sets=[f"run.jit_cache_dir={jit_cache_dir}"]), stop_after=3)
    rc, _, err = gapmap_here(capsys, "run", images, "--out", out, "--resume", *_args(jit_cache_dir))
    assert rc == 0, err
    assert _names(out) == [f"caf\\xe9_{k}.png" for k in range(8)]
    rep = _report(out)
    assert rep["complete"] is True and rep["frames"] == 8 and "missing_frames" not in rep["mosaic"]
    assert (out / "checkpoint" / "mapper.npz").is_file() and (out / "mosaic.png").is_file()
    json.loads((out / "gapmap-run.json").read_text(encoding="utf-8"))  # the manifest is valid UTF-8 JSON


def test_names_with_control_characters_are_escaped_and_the_tables_read_back(survey, tmp_path, jit_cache_dir, capsys):
    """A carriage return or a tab in a file name broke trajectory.csv's rows (found by the fuzz harness)."""
    images = tmp_path / "ctl"
    images.mkdir()
    for k, f in enumerate(survey["files"][:4]):
        shutil.copy(f, images / f"a\r{k}\tb.png")
    out = tmp_path / "out_ctl"
    rc, _, err = gapmap_here(capsys, "run", images, "--out", out, "--no-pictures", *_args(jit_cache_dir))
    assert rc == 0, err
    assert _names(out) == [f"a\\x0d{k}\\x09b.png" for k in range(4)]
    assert _report(out)["frames"] == 4


# ---------------------------------------------------------------------------------------------- input digest
def _uncompressed(images, folder: Path) -> None:
    """PNGs without compression: a file's size depends on the frame size only, never on the pixels."""
    folder.mkdir()
    for k, img in enumerate(images):
        cv2.imwrite(str(folder / f"frame_{k:05d}.png"), img, [cv2.IMWRITE_PNG_COMPRESSION, 0])


def test_resume_refuses_a_survey_replaced_by_one_with_the_same_names_and_sizes(survey, tmp_path, jit_cache_dir,
                                                                                capsys):
    images, out = tmp_path / "imgs", tmp_path / "o"
    _uncompressed(survey["images"], images)
    run_mapping(images, out, load_config(sets=[f"run.jit_cache_dir={jit_cache_dir}"]), stop_after=3)
    sizes = [p.stat().st_size for p in sorted(images.iterdir())]
    other = [np.ascontiguousarray(img[::-1]) for img in survey["images"]]  # another survey: every frame flipped
    shutil.rmtree(images)
    _uncompressed(other, images)
    assert [p.stat().st_size for p in sorted(images.iterdir())] == sizes

    def mapped():  # the manifest aside: the refused run claimed its tables in it
        return {p: p.read_bytes() for p in out.rglob("*") if p.is_file() and p.name != "gapmap-run.json"}

    before = mapped()
    rc, _, err = gapmap_here(capsys, "run", images, "--out", out, "--resume", "--quiet")
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1, err
    assert lines[0].startswith("gapmap: --resume: frame frame_00000.png changed since it was mapped")
    assert mapped() == before  # the checkpoint and tables of what was mapped are kept


def test_frames_gone_before_the_mosaic_make_the_run_incomplete_with_their_names(survey, tmp_path, jit_cache_dir,
                                                                                capsys, monkeypatch):
    import gapmap._run as run_module

    images, out = tmp_path / "imgs", tmp_path / "o"
    shutil.copytree(survey["files"][0].parent, images)
    gone, changed = images / "frame_00005.png", images / "frame_00002.png"
    original = run_module.pause_point

    def meanwhile(stage):  # the user deletes one frame and rewrites another while the map is finished
        if stage == "mosaic":
            gone.unlink()
            cv2.imwrite(str(changed), 255 - cv2.imread(str(changed), cv2.IMREAD_UNCHANGED))
        original(stage)

    monkeypatch.setattr(run_module, "pause_point", meanwhile)
    rc, _, err = gapmap_here(capsys, "run", images, "--out", out, *_args(jit_cache_dir))
    assert rc == 0, err
    assert "gapmap: warning: the mosaic lacks 2 mapped frame(s) (first: frame_00002.png: changed since" in err
    rep = _report(out)
    assert rep["complete"] is False and rep["frames"] == 8
    assert [m["name"] for m in rep["mosaic"]["missing_frames"]] == ["frame_00002.png", "frame_00005.png"]


# ---------------------------------------------------------------------------------------------- environment
def _gapmap(args, env=None, prefix=()):
    e = {**os.environ, "PYTHONPATH": str(REPO), "GAPMAP_WARMUP": "0", **(env or {})}
    p = subprocess.run([*prefix, sys.executable, "-m", "gapmap", *map(str, args)], cwd=REPO, env=e,
                       capture_output=True, text=True, timeout=300)
    return p.returncode, p.stderr


@pytest.mark.parametrize("env, says", [({"NUMBA_NUM_THREADS": "0"}, "NUMBA_NUM_THREADS=0 in the environment"),
                                       ({"NUMBA_NUM_THREADS": "two"}, "NUMBA_NUM_THREADS=two in the environment"),
                                       ({"JAX_PLATFORMS": "cuda"}, "JAX_PLATFORMS=cuda in the environment")])
def test_an_environment_numba_or_jax_cannot_run_in_is_one_line(survey, tmp_path, env, says):
    if env.get("JAX_PLATFORMS") == "cuda":
        probe = subprocess.run([sys.executable, "-c", "import jax; jax.devices('cuda')"], capture_output=True,
                               env={**os.environ, **env}, timeout=120)
        if probe.returncode == 0:
            pytest.skip("this machine has a CUDA device")
    rc, err = _gapmap(["run", survey["files"][0].parent, "--out", tmp_path / "o", "--quiet"], env)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith(f"gapmap: {says}"), err
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------------------------------------- permissions
def _unprivileged() -> tuple[str, ...]:
    """A prefix that runs a command without the permission overrides root has (root reads any file): setpriv
    drops CAP_DAC_OVERRIDE and CAP_DAC_READ_SEARCH. Empty for a user who is not root."""
    if os.geteuid() != 0:
        return ()
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        pytest.skip("running as root without setpriv: root reads files whatever their permissions")
    return (setpriv, "--bounding-set=-dac_override,-dac_read_search")


@pytest.mark.parametrize("case", ["unreadable config", "unreadable folder", "folder without execute permission"])
def test_files_gapmap_may_not_read_are_one_line(survey, tmp_path, case):
    prefix = _unprivileged()
    images = tmp_path / "imgs"
    shutil.copytree(survey["files"][0].parent, images)
    args = ["run", images, "--out", tmp_path / "o", "--quiet"]
    if case == "unreadable config":
        cfg = tmp_path / "c.toml"
        cfg.write_text("[search]\nsubset_size = 3\n")
        cfg.chmod(0)
        args += ["--config", cfg]
    else:
        images.chmod(0 if case == "unreadable folder" else 0o644)
    try:
        rc, err = _gapmap(args, prefix=prefix)
    finally:
        images.chmod(0o755)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and "Permission denied" in lines[0], err
    assert lines[0].startswith("gapmap: cannot read ")
    assert not (tmp_path / "o").exists()


def test_a_calibration_file_whose_path_is_not_utf8_is_read_and_written(tmp_path):
    """cv2.FileStorage crashed (SIGSEGV) on such a path: the file is parsed and written from memory."""
    from gapmap.io import Calibration, load_calibration, save_calibration

    cal = Calibration(np.array([[200.0, 0, 128], [0, 200, 96], [0, 0, 1]]), np.zeros(5), image_size=(256, 192))
    for suffix in (b".yaml", b".json"):
        path = os.fsdecode(os.fsencode(tmp_path) + b"/cam\xe9" + suffix)
        save_calibration(cal, path)
        back = load_calibration(path)
        assert np.allclose(back.camera_matrix, cal.camera_matrix) and back.image_size == (256, 192)
