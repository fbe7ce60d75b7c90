"""Hostile inputs, generated (hypothesis, derandomized), against the CLI's contract.

The contract (README, INTERFACE.md): exit 0 with a correct result, or exit 2 with exactly one line on stderr;
never a traceback; never a file touched outside the output folder (a sentinel folder beside it, snapshot by
mtime and hash, with outside targets for symlinks); never a marker written by a crafted payload (a pickle planted
where gapmap once kept pickles, whose ``__reduce__`` would create a file).

The CLI runs in this process (``gapmap._cli.main``, stdout / stderr captured): a subprocess pays ~5 s of imports
a case on this machine, in-process cases cost what the command costs (~0.5-2 s a mapped 4-frame survey once the
JIT is warm). Generators: image files (truncated, wrong extension, 0 bytes, a PNG header claiming 10^5 x 10^5
px, 1x1, grey / alpha / 16-bit at full range), file names (spaces, unicode, leading dash, very long), ``--set
key=value`` for every key of ``gapmap/data/settings.toml`` with values of every TOML type (the schema's ranges
included), sweep files (syntax, unknown keys), input folders with symlinks out and foreign files, output folders
with planted files, symlinks and payloads.

Left out (another part of the work handles them): mixed bit depths within a survey, control characters in
names, animated images, non-UTF-8 and duplicate names, start/end parsing, lock pids, TOML nesting depth, sweep
files' value types (``[[grid]]`` too), tampered ``report.json``.

``GAPMAP_FUZZ_EXAMPLES=N`` runs N examples per generator instead of the suite's few, with shrinking;
``GAPMAP_FUZZ_REPORT=FILE`` writes the outcomes per generator there (benchmarks/bench_fuzz.py does both).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import pickle
import shutil
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, example, given, settings, strategies as st

from gapmap._cli import main as cli_main
from gapmap._schema import SCHEMA
from gapmap.simulate import simulate_survey

EXAMPLES = int(os.environ.get("GAPMAP_FUZZ_EXAMPLES", "0"))
# the suite's run: no shrinking (a failing case is printed as generated; the long run shrinks)
FUZZ = settings(derandomize=True, deadline=None, database=None, print_blob=False,
                suppress_health_check=list(HealthCheck),
                phases=list(Phase) if EXAMPLES else [Phase.explicit, Phase.reuse, Phase.generate])


COUNTS: dict[str, dict[str, int]] = {}  # generator -> outcome -> cases


@pytest.fixture(scope="module", autouse=True)
def _report_counts():
    yield
    if os.environ.get("GAPMAP_FUZZ_REPORT"):
        import json

        Path(os.environ["GAPMAP_FUZZ_REPORT"]).write_text(json.dumps(COUNTS, indent=1, sort_keys=True))


def _count(what: str, outcome: str) -> None:
    c = COUNTS.setdefault(what.split()[0], {})
    c[outcome] = c.get(outcome, 0) + 1


def _examples(n: int):
    return settings(FUZZ, max_examples=EXAMPLES or n)


# ------------------------------------------------------------------------------------------------ the world
class World:
    """A tmp folder holding a tiny survey, a sentinel folder (what must never change) and a scratch area."""

    def __init__(self, root: Path, jit: Path):
        self.root, self.jit = root, jit
        simulate_survey(root / "sv", "tiny", seed=3, n_frames=4, image_size=(128, 96))
        self.images = root / "sv" / "images"
        self.frames = sorted(self.images.iterdir())
        self.sentinel = root / "sentinel"
        (self.sentinel / "photos").mkdir(parents=True)
        shutil.copy(self.frames[0], self.sentinel / "photos" / "outside.png")
        (self.sentinel / "notes.txt").write_text("the user's notes")
        (self.sentinel / "photos" / "frame_00001.png").write_bytes(self.frames[1].read_bytes())
        self.marker = root / "PAYLOAD_RAN"
        self.n = 0

    def scratch(self) -> Path:
        self.n += 1
        d = self.root / "case" / str(self.n)
        d.mkdir(parents=True)
        return d

    def base_sets(self) -> list[str]:
        return ["--set", f"run.jit_cache_dir={self.jit}", "--quiet"]


def snapshot(root: Path) -> dict:
    """``{relative path: (mtime_ns, sha256)}`` of every file under ``root`` (symlinks not followed)."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and not p.is_symlink():
            out[str(p.relative_to(root))] = (p.stat().st_mtime_ns, hashlib.sha256(p.read_bytes()).hexdigest())
        elif p.is_symlink():
            out[str(p.relative_to(root))] = ("link", os.readlink(p))
    return out


class _Payload:
    """A pickle that, loaded, creates ``path`` (a harmless stand-in for code run from a data file)."""

    def __init__(self, path: Path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def payload_bytes(marker: Path) -> bytes:
    return pickle.dumps({"version": 2, "x": _Payload(marker)})


@pytest.fixture(scope="module")
def world(tmp_path_factory, jit_cache_dir):
    return World(tmp_path_factory.mktemp("fuzz"), jit_cache_dir)


def gapmap(*args) -> tuple[int, str, str]:
    """``gapmap ARGS`` in this process: ``(exit status, stdout, stderr)``; an escaping exception fails the case."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = cli_main([str(a) for a in args])
        except SystemExit as e:  # argparse errors exit from inside parse_args
            rc = e.code
    return int(rc or 0), out.getvalue(), err.getvalue()


def assert_contract(world: World, rc: int, err: str, out_dir: Path | None, what: str, before: dict) -> None:
    """Exit 0 with a consistent result or exit 2 with one line; no traceback; nothing outside changed."""
    _count(what, "broken" if "Traceback" in err or rc not in (0, 2) else f"exit {rc}")
    assert "Traceback" not in err and "Exception ignored" not in err, (what, err[-3000:])
    assert not world.marker.exists(), f"{what}: a crafted payload ran"
    assert snapshot(world.sentinel) == before, f"{what}: a file outside the output folder changed"
    if rc == 2:
        lines = [ln for ln in err.strip().splitlines() if ln.strip() and not ln.startswith("gapmap: warning")]
        assert len(lines) == 1 and lines[0].startswith("gapmap: "), (what, err)
        return
    assert rc == 0, (what, rc, err[-3000:])
    if out_dir is not None and (out_dir / "report.json").is_file():
        import json

        from gapmap.io import read_trajectory

        rep = json.loads((out_dir / "report.json").read_text())
        names, params, _ = read_trajectory(out_dir / "trajectory.csv")
        assert rep["frames"] == len(names) == len(params) >= 1, what
        assert np.all(np.isfinite(params)), what


# ------------------------------------------------------------------------------------------------ images
def _png_header(w: int, h: int) -> bytes:
    """A PNG whose IHDR claims ``w x h`` px, with one tiny IDAT (a decoder must not allocate w*h first)."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")


def _image(kind: str, src: np.ndarray, cut: float) -> tuple[bytes, str]:
    """``(bytes, extension)`` of a hostile image made from the frame ``src`` (BGR uint8)."""
    ok = lambda ext, img: cv2.imencode(ext, img)[1].tobytes()  # noqa: E731
    if kind == "truncated_png":
        b = ok(".png", src)
        return b[: max(1, int(len(b) * cut))], ".png"
    if kind == "truncated_jpg":
        b = ok(".jpg", src)
        return b[: max(1, int(len(b) * cut))], ".jpg"
    if kind == "png_named_jpg":
        return ok(".png", src), ".jpg"
    if kind == "text_named_png":
        return b"this is not an image\n" * 3, ".png"
    if kind == "zero_bytes":
        return b"", ".png"
    if kind == "huge_header":
        return _png_header(100_000, 100_000), ".png"
    if kind == "one_px":
        return ok(".png", src[:1, :1]), ".png"
    if kind == "grey":
        return ok(".png", cv2.cvtColor(src, cv2.COLOR_BGR2GRAY)), ".png"
    if kind == "alpha":
        return ok(".png", cv2.cvtColor(src, cv2.COLOR_BGR2BGRA)), ".png"
    if kind == "sixteen_bit":
        return ok(".png", src.astype(np.uint16) * 257), ".png"
    raise AssertionError(kind)


IMAGE_KINDS = ["truncated_png", "truncated_jpg", "png_named_jpg", "text_named_png", "zero_bytes", "huge_header",
               "one_px", "grey", "alpha", "sixteen_bit"]


@_examples(6)
@given(kinds=st.lists(st.sampled_from(IMAGE_KINDS), min_size=1, max_size=4),
       where=st.lists(st.integers(0, 4), min_size=4, max_size=4), cut=st.floats(0.01, 0.99))
def test_hostile_image_files(world, kinds, where, cut):
    """A survey with hostile files among (or instead of) its frames: mapped with the bad ones skipped and reported,
    or one line."""
    d = world.scratch()
    inp = d / "in"
    inp.mkdir()
    frames = list(world.frames)
    for k, f in enumerate(frames):
        shutil.copy(f, inp / f.name)
    src = cv2.imread(str(frames[0]))
    for kind, at in zip(kinds, where):
        data, ext = _image(kind, src, cut)
        (inp / f"frame_{at:05d}_{kind}{ext}").write_bytes(data)
        if at < len(frames) and kind in ("zero_bytes", "truncated_png"):  # or replacing a frame
            (inp / frames[at].name).write_bytes(data)
    before = snapshot(world.sentinel)
    rc, _, err = gapmap("run", inp, "--out", d / "out", *world.base_sets())
    assert_contract(world, rc, err, d / "out", f"images {kinds}", before)


# ------------------------------------------------------------------------------------------------ names
NAME = st.one_of(
    # control characters (a CR or LF in a name breaks trajectory.csv) are the tables' part of the work: left out
    st.text(st.characters(codec="utf-8", exclude_characters="/\0", exclude_categories=("Cs", "Cc")), min_size=1,
            max_size=40),
    st.sampled_from(["-", "--force", "-x.png", "a b c", " lead", "trail ", "..", "日本語の写真", "é" * 60,
                     "x" * 200, "$(touch PAYLOAD_RAN)", "`id`", "%s%n", "con", "a,b", '"quoted"']),
)


@_examples(5)
@given(names=st.lists(NAME, min_size=2, max_size=4, unique=True), out_name=NAME)
def test_hostile_names(world, names, out_name):
    """Frames and output folders with odd names map as any other (or get one line)."""
    d = world.scratch()
    inp = d / "in put"
    inp.mkdir()
    for k, nm in enumerate(names):
        fn = (nm if nm not in (".", "..") else f"dot{k}")[:200] + ".png"
        try:
            shutil.copy(world.frames[k], inp / fn)
        except OSError:  # a name this file system refuses (too long in bytes): the user could not have it either
            shutil.copy(world.frames[k], inp / f"fallback_{k}.png")
    out_name = out_name if out_name not in (".", "..") else "dots"
    out = d / out_name[:200]
    before = snapshot(world.sentinel)
    rc, _, err = gapmap("run", inp, "--out", out, *world.base_sets())
    assert_contract(world, rc, err, out, f"names {names!r} -> {out_name!r}", before)
    assert not (d.parent / "PAYLOAD_RAN").exists() and not (Path.cwd() / "PAYLOAD_RAN").exists()


# ------------------------------------------------------------------------------------------------ settings
def _value(spec) -> st.SearchStrategy[str]:
    """Text of a ``--set`` value: in and out of the declared range, and of every other type."""
    near = []
    for b in (spec.lo, spec.hi):
        if np.isfinite(b):
            near += [repr(b), repr(b - 1), repr(b + 1), repr(int(b)) if float(b).is_integer() else repr(b)]
    odd = ["nan", "inf", "-inf", "1e400", "-1", "0", "1e9", "999999999999999999999", "true", "false", '"x"', "x",
           "[]", "[1, 2]", '["a"]', "{a = 1}", "", "1979-05-27", "[[1]]", '"' + "a" * 300 + '"']
    if spec.choices:
        odd += [f'"{c}"' for c in spec.choices] + [c for c in spec.choices]
    return st.one_of(st.sampled_from(near + odd), st.integers(-10 ** 12, 10 ** 12).map(str),
                     st.floats(allow_nan=True, allow_infinity=True).map(repr))


KEYS = sorted(k for k in SCHEMA if not k.startswith(("run.jit_cache", "sweep.", "tune.", "simulate.", "offline.")))


@_examples(24)
@given(data=st.data())
def test_hostile_settings(world, data):
    """``--set key=value`` for any declared key, any value: a run or one line naming the key."""
    key = data.draw(st.sampled_from(KEYS), label="key")
    value = data.draw(_value(SCHEMA[key]), label="value")
    d = world.scratch()
    before = snapshot(world.sentinel)
    rc, _, err = gapmap("run", world.images, "--out", d / "out", "--no-pictures", "--set", f"{key}={value}",
                        *world.base_sets())
    assert_contract(world, rc, err, d / "out", f"--set {key}={value}", before)


def test_the_settings_generator_covers_every_declared_section():
    assert {k.split(".")[0] for k in KEYS} >= {"frontend", "matching", "search", "loop", "filter", "correction",
                                               "mosaic"}


# ------------------------------------------------------------------------------------------------ sweep files
SWEEP_TEXT = st.one_of(
    # (an empty or comment-only file is a valid sweep of the defaults: a whole sweep, left out for time)
    st.sampled_from(["[", "grid = {", "[grid]\n", "[grid]\nnosuch.key = [1, 2]\n", "[grid]\nsearch = 3\n",
                     "seeds = []\n", "\xff\xfe", "[grid]\n'search.subset_size' = []\n",
                     "[grid]\nsearch.subset_size = [2, 3]\n[grid]\n"]),
    st.text(min_size=1, max_size=60).filter(lambda t: t.strip() and not t.lstrip().startswith("#")),
)


@_examples(4)
@given(text=SWEEP_TEXT)
def test_hostile_sweep_files(world, text):
    """A sweep file of bad syntax or unknown keys: one line before any run (or a sweep)."""
    d = world.scratch()
    f = d / "sweep.toml"
    f.write_text(text, errors="surrogateescape") if isinstance(text, str) else f.write_bytes(text)
    before = snapshot(world.sentinel)
    rc, _, err = gapmap("sweep", world.images, "--out", d / "out", "--sweep-file", f, "--no-plots", "--quiet",
                        "--set", f"run.jit_cache_dir={world.jit}")
    assert_contract(world, rc, err, None, f"sweep file {text!r}", before)


# ------------------------------------------------------------------------------------------------ folders
PLANTS = ["note", "checkpoint_link", "mosaic_files_link", "cache_link", "pickle_checkpoint", "pickle_events",
          "pickle_cache", "trajectory_link", "foreign_manifest"]


def _plant(world: World, out: Path, what: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    outside = world.sentinel
    if what == "note":
        (out / "my_notes.txt").write_text("keep me")
    elif what == "checkpoint_link":
        (out / "checkpoint").symlink_to(outside, target_is_directory=True)
    elif what == "mosaic_files_link":
        (out / "mosaic_files").symlink_to(outside / "photos", target_is_directory=True)
    elif what == "cache_link":
        (out / "cache").symlink_to(outside, target_is_directory=True)
    elif what == "trajectory_link":
        (out / "trajectory.csv").symlink_to(outside / "notes.txt")
    elif what == "pickle_checkpoint":
        (out / "checkpoint").mkdir(exist_ok=True)
        (out / "checkpoint" / "mapper.pkl").write_bytes(payload_bytes(world.marker))
    elif what == "pickle_events":
        (out / "events.pkl").write_bytes(payload_bytes(world.marker))
    elif what == "pickle_cache":
        (out / "cache").mkdir(exist_ok=True)
        (out / "cache" / "records.pkl").write_bytes(payload_bytes(world.marker))
    elif what == "foreign_manifest":
        (out / "gapmap-run.json").write_text('{"command": "run", "settings": {"input": "elsewhere"}}')


@_examples(6)
@example(plants=["note", "cache_link", "pickle_checkpoint"], mode=[], input_links=True)  # the cache written outside
@example(plants=["checkpoint_link"], mode=["--force"], input_links=False)
@given(plants=st.lists(st.sampled_from(PLANTS), min_size=1, max_size=3, unique=True),
       mode=st.sampled_from([[], ["--force"], ["--resume"]]),
       input_links=st.booleans())
def test_hostile_folders(world, plants, mode, input_links):
    """Output folders with foreign files, symlinks out and crafted pickles; input folders with symlinks out:
    nothing outside the output folder changes, no payload runs, the user's note stays."""
    d = world.scratch()
    inp = d / "in"
    inp.mkdir()
    for f in world.frames:
        shutil.copy(f, inp / f.name)
    if input_links:
        (inp / "zz_outside.png").symlink_to(world.sentinel / "photos" / "outside.png")
        (inp / "outside_dir").symlink_to(world.sentinel, target_is_directory=True)
        (inp / "readme.md").write_text("foreign file")
    out = d / "out"
    for p in plants:
        _plant(world, out, p)
    before = snapshot(world.sentinel)
    rc, _, err = gapmap("run", inp, "--out", out, *mode, *world.base_sets())
    assert_contract(world, rc, err, out if rc == 0 and "--resume" not in mode else None,
                    f"folders {plants} {mode} links={input_links}", before)
    if "note" in plants:
        assert (out / "my_notes.txt").read_text() == "keep me"
    rc, _, err = gapmap("run", inp, "--out", out, "--cache-dir", d / "my_cache", "--force", *world.base_sets())
    assert_contract(world, rc, err, None, f"folders {plants} then --force --cache-dir", before)
