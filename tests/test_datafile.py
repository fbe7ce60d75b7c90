"""Data files hold data only (`gapmap._datafile`, `gapmap._checkpoint`, the match cache's typed records): every
supported type round-trips exactly; a tampered file is one line; a crafted pickle placed where gapmap keeps its
state (checkpoint, event log, cache records) never runs, whatever command meets it."""

from __future__ import annotations

import dataclasses
import io
import json
import pickle
import shutil
import sqlite3
import zipfile
from pathlib import Path

import numpy as np
import pytest

from conftest import gapmap_here
from gapmap import load_config
from gapmap._checkpoint import CHECKPOINT, read_checkpoint, read_events, write_checkpoint
from gapmap._datafile import DataFileError, dumps, loads, read, state_types, write
from gapmap._errors import InputError
from gapmap._events import Augment, Correction, Init, Recentre, Update
from gapmap._run import run_mapping
from gapmap.estimator import LinkGraph, Observations
from gapmap.features import Features, PairResult
from gapmap.io import read_trajectory
from gapmap.simulate import simulate_survey


# ------------------------------------------------------------------------------------------------ helpers
def same(a, b, path="root"):
    """Equal, and of the same types all the way down (arrays: dtype, shape, layout and bytes)."""
    assert type(a) is type(b), (path, type(a), type(b))
    if isinstance(a, np.ndarray):
        fortran = [x.flags.f_contiguous and not x.flags.c_contiguous for x in (a, b)]  # a strided view: contiguous
        assert (a.dtype, a.shape, fortran[0]) == (b.dtype, b.shape, fortran[1]), path
        assert a.tobytes(order="A") == b.tobytes(order="A"), path
    elif isinstance(a, dict):
        assert list(a) == list(b), path
        for k in a:
            same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, LinkGraph):
        for k in vars(a):
            same(vars(a)[k], vars(b)[k], f"{path}.{k}")
    elif isinstance(a, set):
        assert a == b, path
    elif dataclasses.is_dataclass(a) or hasattr(a, "_fields"):
        names = a._fields if hasattr(a, "_fields") else [f.name for f in dataclasses.fields(a)]
        for k in names:
            same(getattr(a, k), getattr(b, k), f"{path}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for k, (x, y) in enumerate(zip(a, b)):
            same(x, y, f"{path}[{k}]")
    elif isinstance(a, float) and a != a:
        assert b != b, path
    else:
        assert a == b and repr(a) == repr(b), (path, a, b)


def _roundtrip(obj, tmp_path):
    write(tmp_path / "x.npz", obj, "test", 3, state_types())
    back, version = read(tmp_path / "x.npz", "test", (3,), state_types())
    assert version == 3
    return back


class Payload:
    """A pickle that creates ``marker`` when it is unpickled (a harmless stand-in for any program)."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _pair(rng, n=5, success=True):
    return PairResult(success, rng.normal(size=4), rng.normal(size=(4, 4)), n, "ok", rng.normal(size=(n, 2)),
                      rng.normal(size=(n, 2)), 2 * n, 0.5)


def _members(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _rewrite(path: Path, members: dict, raw: dict | None = None) -> None:
    """Write ``members`` as a .npz (``raw``: member name -> .npy bytes written as they are)."""
    with zipfile.ZipFile(path, "w") as zf:
        for k, v in members.items():
            buf = io.BytesIO()
            np.save(buf, v, allow_pickle=True)
            zf.writestr(k + ".npy", buf.getvalue())
        for k, b in (raw or {}).items():
            zf.writestr(k + ".npy", b)


# ------------------------------------------------------------------------------------------------ round trips
def test_every_supported_type_round_trips_exactly(tmp_path):
    rng = np.random.default_rng(0)
    graph = LinkGraph()
    for i, j in [(0, 1), (1, 2), (0, 2), (3, 4)]:
        graph.add_link(i, j)
    graph.add_link(2, 3, virtual=True)
    graph.connected(0, 2)  # path halving moves the union-find: kept as it is
    feats = Features(rng.normal(size=(7, 2)), rng.integers(0, 255, (7, 32), dtype=np.uint8), True, (256, 192), 0.5)
    obs = Observations.of([0, 1], [1, 2], rng.normal(size=(2, 4)), np.tile(np.eye(4), (2, 1, 1)))
    obj = {
        "none": None, "bools": [True, False], "ints": [0, -3, 2**70], "floats": [0.1, -0.0, 1e300, float("nan"),
                                                                                 float("inf"), float("-inf")],
        "strs": ["", "é", "caf\udce9.png", "$"], "tuple": (1, "a", (2.5, None)), "empty": ([], (), {}),
        "tuple_keys": {(0, 1): [1], (2, 3): []}, "dollar": {"$": "not a tag", "v": 1}, "int_keys": {3: "x"},
        "np_scalars": [np.int64(5), np.float32(0.25), np.bool_(True), np.uint8(7), np.float64("nan")],
        "arrays": [np.arange(6, dtype=np.int32).reshape(2, 3), np.zeros(0), np.array(3.5), np.ones((2, 2), bool),
                   np.asfortranarray(rng.normal(size=(3, 4))), rng.normal(size=(100, 100)),  # >= 64 KiB: a member
                   np.arange(10, dtype=np.uint16)[::2], rng.normal(size=(2, 3, 4, 5)).astype(np.float16)],
        "same_shape": [rng.normal(size=(4,)) for _ in range(3)], "ragged": [rng.normal(size=(n, 2)) for n in (0, 3, 1)],
        "records": [feats, _pair(rng), _pair(rng, 0, False), obs, graph, Init(0, 4),
                    Augment(1, np.ones(4), np.full(4, 2.0)), Recentre(2, rng.normal(size=4), 0, (1, 2)),
                    Recentre(3, rng.normal(size=4), 1),
                    Update(1, obs, ["consecutive", "virtual"], [rng.normal(size=(3, 2)), np.zeros((0, 2))],
                           [rng.normal(size=(3, 2)), np.zeros((0, 2))], 0.8, np.ones(4)),
                    Correction(4, np.array([[0, 1]]), rng.normal(size=(1, 4)), np.eye(4)[None], [0], True,
                               [[1, 2]], 1.5, 2.5, 3, True)],
        "many_records": [_pair(rng, n) for n in range(4)] + [None],
        "homogeneous": [Augment(k, np.ones(4), np.zeros(4)) for k in range(5)],
    }
    same(obj, _roundtrip(obj, tmp_path))
    same(obj, loads(dumps(obj, "test", 1, state_types()), "test", (1,), state_types())[0])


def test_what_is_not_data_is_refused_when_written(tmp_path):
    for bad in (np.array([object()]), {1, 2}, object(), np.array(["a"]), b"bytes", lambda: 0):
        with pytest.raises(TypeError):
            write(tmp_path / "x.npz", {"a": [bad]}, "test", 1)
    assert not (tmp_path / "x.npz").exists() and not list(tmp_path.iterdir())  # nothing left beside either


# ------------------------------------------------------------------------------------------------ tampered files
@pytest.fixture
def good(tmp_path):
    rng = np.random.default_rng(1)
    path = tmp_path / "good.npz"
    write(path, {"pairs": [_pair(rng, 3), _pair(rng, 4)], "big": rng.normal(size=(100, 100)), "n": 2},
          "test", 1, state_types())
    return path


def _one_line(path, fmt="test"):
    with pytest.raises(InputError) as e:
        read(path, fmt, (1,), state_types())
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"cannot read {path}: ")
    return msg


def test_a_tampered_file_is_one_line(good, tmp_path):
    m = _members(good)
    meta = json.loads(m["meta"].tobytes())
    cases = {}

    def case(name, members, raw=None):
        p = tmp_path / f"{name}.npz"
        _rewrite(p, members, raw)
        cases[name] = p

    def meta_with(**kw):
        return np.frombuffer(json.dumps({**meta, **kw}).encode(), np.uint8)

    case("bad_version", {**m, "meta": meta_with(version=2)})
    case("other_format", {**m, "meta": meta_with(format="gapmap-events")})
    case("no_meta", {k: v for k, v in m.items() if k != "meta"})
    case("missing_member", {k: v for k, v in m.items() if k != "a0"})
    case("wrong_dtype", {**m, "a0": m["a0"].astype(np.float32)})
    case("short_member", {**m, "p0": m["p0"][:-3]})
    case("meta_not_text", {**m, "meta": m["meta"].astype(np.int64)})
    case("bad_json", {**m, "meta": np.frombuffer(b"{not json", np.uint8)})
    case("nan_token", {**m, "meta": np.frombuffer(m["meta"].tobytes().replace(b'"n":2', b'"n":NaN'), np.uint8)})
    case("table_out_of_range", {**m, "table": np.where(m["table"] == m["table"][:, 1:2], 10**9, m["table"])})
    root = meta["root"]
    rec = root["pairs"]
    case("unknown_record", {**m, "meta": meta_with(root={**root, "pairs": {**rec, "t": "os.system"}})})
    case("missing_field", {**m, "meta": meta_with(root={**root, "pairs": {**rec, "c": rec["c"][:-1]}})})
    wrong = json.loads(json.dumps(root))
    wrong["pairs"]["c"][1] = [{"$": "nd", "i": 0}, {"$": "nd", "i": 0}]  # params: a wrong-shaped array
    case("wrong_field_shape", {**m, "meta": meta_with(root=wrong)})
    buf = io.BytesIO()
    np.save(buf, np.array([Payload(tmp_path / "MARKER")], dtype=object), allow_pickle=True)
    case("object_array", {k: v for k, v in m.items() if k != "a0"}, {"a0": buf.getvalue()})
    trunc = tmp_path / "truncated.npz"
    trunc.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    cases["truncated"] = trunc
    cases["empty"] = tmp_path / "empty.npz"
    cases["empty"].write_bytes(b"")
    cases["a_pickle"] = tmp_path / "a_pickle.npz"
    cases["a_pickle"].write_bytes(pickle.dumps({"x": Payload(tmp_path / "MARKER")}))
    msgs = {name: _one_line(p) for name, p in cases.items()}
    assert "version 2" in msgs["bad_version"] and "os.system" in msgs["unknown_record"]
    assert "float32" in msgs["wrong_dtype"] and "shape" in msgs["wrong_field_shape"]
    assert not (tmp_path / "MARKER").exists()
    same(read(good, "test", (1,), state_types())[0], read(good, "test", (1,), state_types())[0])  # intact: reads


# ------------------------------------------------------------------------------------------------ commands
@pytest.fixture(scope="module")
def world(tmp_path_factory, jit_cache_dir):
    """A survey, a run stopped after 3 frames (checkpoint), and the complete run for reference."""
    root = tmp_path_factory.mktemp("datafile")
    simulate_survey(root / "sv", "tiny", seed=2, n_frames=8, image_size=(256, 192))
    cfg = load_config(None, [f"run.jit_cache_dir={jit_cache_dir}"])
    run_mapping(root / "sv" / "images", root / "partial", cfg, stop_after=3, render=False)
    run_mapping(root / "sv" / "images", root / "ref", cfg, render=False)
    return dict(root=root, images=root / "sv" / "images", jit=jit_cache_dir, cfg=cfg)




def _plant_cache_payloads(cache: Path, marker: Path) -> None:
    """A pickle payload in every record of the cache: the old pickled tables and every BLOB of the current ones."""
    blob = pickle.dumps(Payload(marker))
    db = sqlite3.connect(cache / "matches.sqlite")
    for table in ("features", "pairs"):  # what a cache from before typed records held
        db.execute(f"CREATE TABLE IF NOT EXISTS {table} (key TEXT PRIMARY KEY, record BLOB)")
        db.execute(f"INSERT OR REPLACE INTO {table} VALUES (?, ?)", ("k", blob))
    db.execute("UPDATE features_v3 SET keypoints = ?, descriptors = ?", (blob, blob))
    db.execute("UPDATE pairs_v3 SET params = ?, points_i = ?", (blob, blob))
    db.commit()
    db.close()


def test_the_checkpoint_round_trips_and_resume_matches_the_uninterrupted_run(world, tmp_path):
    ckpt = read_checkpoint(world["root"] / "partial" / CHECKPOINT)
    write_checkpoint(tmp_path / "again.npz", ckpt)
    same(ckpt, read_checkpoint(tmp_path / "again.npz"))
    out = tmp_path / "resumed"
    shutil.copytree(world["root"] / "partial", out)
    run_mapping(world["images"], out, world["cfg"], resume=True, render=False)
    assert (out / "trajectory.csv").read_bytes() == (world["root"] / "ref" / "trajectory.csv").read_bytes()
    assert (out / "pairs.csv").read_bytes() == (world["root"] / "ref" / "pairs.csv").read_bytes()
    same(read_events(out / "events.npz"), read_events(world["root"] / "ref" / "events.npz"))


def test_a_checkpoint_appends_only_what_is_new_and_cuts_off_a_killed_write(world, tmp_path):
    rec = read_checkpoint(world["root"] / "partial" / CHECKPOINT)
    m = rec["mapper"]
    early = {**rec, "seen": rec["seen"][:2], "frames": rec["frames"][:2],
             "mapper": {**m, "frames": m["frames"][:2], "latencies": m["latencies"][:2], "events": m["events"][:3]}}
    path, chunks = tmp_path / "c.npz", tmp_path / "c.chunks"
    log = write_checkpoint(path, early)
    first = chunks.read_bytes()
    with open(chunks, "ab") as f:
        f.write(b"the half-written chunk of a killed run")  # past the end the head names
    log2 = write_checkpoint(path, rec, log)
    assert [e[0] for e in log2.index] == [0, len(first)] and chunks.stat().st_size == log2.end
    assert chunks.read_bytes()[:len(first)] == first  # what the earlier head named is never rewritten
    same(rec, read_checkpoint(path))
    assert write_checkpoint(path, rec, log2).index == log2.index  # nothing new: the head alone
    assert len(write_checkpoint(path, early, log2).index) == 1  # lists that did not grow: a log written anew


def test_a_crafted_pickle_never_runs_and_old_folders_are_refused(world, tmp_path, capsys):
    marker = tmp_path / "MARKER"
    given = tmp_path / "given"
    shutil.copytree(world["root"] / "partial", given)
    (given / CHECKPOINT).unlink()
    (given / "checkpoint" / "mapper.pkl").write_bytes(pickle.dumps({"version": 1, "x": Payload(marker)}))
    (given / "events.pkl").write_bytes(pickle.dumps([Payload(marker)]))
    manifest = json.loads((given / "gapmap-run.json").read_text())  # an older gapmap listed its pickles
    manifest["files"] += ["checkpoint/mapper.pkl", "events.pkl"]
    (given / "gapmap-run.json").write_text(json.dumps(manifest))
    _plant_cache_payloads(given / "cache", marker)
    jit = ("--set", f"run.jit_cache_dir={world['jit']}", "--no-pictures", "--quiet")
    rc, _, err = gapmap_here(capsys, "run", world["images"], "--out", given, "--resume", *jit)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "older gapmap" in err and "mapper.pkl" in err
    assert not marker.exists()
    # --cache-dir GIVEN: every planted record is a miss, recomputed: the run is the reference run
    rc, _, err = gapmap_here(capsys, "run", world["images"], "--out", tmp_path / "cached", "--cache-dir",
                          given / "cache", *jit)
    assert rc == 0, err
    assert (tmp_path / "cached" / "trajectory.csv").read_bytes() == \
        (world["root"] / "ref" / "trajectory.csv").read_bytes()
    _plant_cache_payloads(given / "cache", marker)
    rc, _, err = gapmap_here(capsys, "baseline", "iti", world["images"], "--out", tmp_path / "iti", "--cache-dir",
                          given / "cache", "--quiet", "--no-pictures")
    assert rc == 0, err
    # --force keeps cache/ (planted again) and deletes the old pickles as gapmap's own files
    _plant_cache_payloads(given / "cache", marker)
    rc, _, err = gapmap_here(capsys, "run", world["images"], "--out", given, "--force", *jit)
    assert rc == 0, err
    assert not (given / "events.pkl").exists() and not (given / "checkpoint" / "mapper.pkl").exists()
    assert (given / "trajectory.csv").read_bytes() == (world["root"] / "ref" / "trajectory.csv").read_bytes()
    assert not marker.exists()


@pytest.mark.parametrize("tamper", ["object_array", "wrong_dtype", "missing_key", "bad_version", "truncated",
                                    "shape", "log_truncated", "log_altered", "log_missing", "log_foreign"])
def test_a_tampered_checkpoint_is_one_line_on_resume(world, tmp_path, capsys, tamper):
    out = tmp_path / "t"
    shutil.copytree(world["root"] / "partial", out)
    path = out / CHECKPOINT
    m = _members(path)
    meta = json.loads(m["meta"].tobytes())
    if tamper == "object_array":
        buf = io.BytesIO()
        np.save(buf, np.array([Payload(tmp_path / "MARKER")], dtype=object), allow_pickle=True)
        big = next(k for k in m if k[0] in "ap")
        _rewrite(path, {k: v for k, v in m.items() if k != big}, {big: buf.getvalue()})
    elif tamper == "wrong_dtype":
        big = next(k for k in m if k[0] in "ap")
        _rewrite(path, {**m, big: m[big].astype(np.float32)})
    elif tamper in ("missing_key", "bad_version", "shape"):
        if tamper == "missing_key":
            del meta["root"]["mapper"]["estimator"]
        elif tamper == "bad_version":
            meta["version"] = 99
        else:
            meta["root"]["mapper"]["n"] = 2  # frames for 3, a state for 2
        _rewrite(path, {**m, "meta": np.frombuffer(json.dumps(meta).encode(), np.uint8)})
    elif tamper == "truncated":
        path.write_bytes(path.read_bytes()[:-1000])
    else:  # the chunk log beside the head: cut short, one byte changed, gone, or another data file
        log = path.with_suffix(".chunks")
        data = log.read_bytes()
        if tamper == "log_truncated":
            log.write_bytes(data[:len(data) // 2])
        elif tamper == "log_altered":
            log.write_bytes(data[:len(data) // 2] + bytes([data[len(data) // 2] ^ 1]) + data[len(data) // 2 + 1:])
        elif tamper == "log_missing":
            log.unlink()
        else:
            log.write_bytes(path.read_bytes())
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    rc, _, err = gapmap_here(capsys, "run", world["images"], "--out", out, "--resume", "--quiet", "--no-pictures",
                          "--set", f"run.jit_cache_dir={world['jit']}")
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert f"cannot read {path}" in err and "--force" in err
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file() and p.name != ".gapmap.lock"} == before
    assert not (tmp_path / "MARKER").exists()


def test_tune_never_runs_a_planted_pickle(world, tmp_path, capsys):
    marker = tmp_path / "MARKER"
    out = tmp_path / "tune"
    args = ("tune", world["images"], "--out", out, "--objective", "nll", "--steps", "1", "--quiet", "--set",
            f"run.jit_cache_dir={world['jit']}")
    rc, _, err = gapmap_here(capsys, *args)
    assert rc == 0, err
    run = next(p.parent for p in out.rglob("events.npz"))
    (run / "events.pkl").write_bytes(pickle.dumps([Payload(marker)]))
    for cache in out.rglob("matches.sqlite"):
        _plant_cache_payloads(cache.parent, marker)
    rc, _, err = gapmap_here(capsys, *args)
    assert rc == 0, err
    assert not marker.exists()
    names, _, _ = read_trajectory(run / "trajectory.csv")
    assert len(names) == 8
