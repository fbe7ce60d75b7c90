"""Data files that hold data only: a nested structure in one ``.npz`` read with ``allow_pickle=False``.

Why: output folders and caches are handed from person to person, and a pickle is a program (its ``__reduce__``
runs on load). What a checkpoint or an event log holds is data, so it is written as data: reading a file never
imports a name from it and never runs its code.

What a file may hold: dicts, lists, tuples, ``str``, ``int``, ``float``, ``bool``, ``None``, numpy scalars and
numpy arrays of bool / integer / float dtypes, and the record types of a `Registry` (NamedTuples, dataclasses or
anything with explicit ``to_fields`` / ``from_fields``), rebuilt from their fields by the registry's own
constructor: the file names a record type, it never names code.

Layout (an uncompressed ``.npz``, a zip of ``.npy`` members):

- ``meta``: ``uint8 (B,)``, UTF-8 JSON ``{"format": NAME, "version": V, "root": TREE, "members": [[MEMBER, DTYPE]...]}``;
- ``table``: ``int64 (A, 5 + MAX_NDIM)``, one row per array: ``member, offset, fortran, ndim, size, shape...``
  (the array is ``members[member][offset: offset + size]`` reshaped, in Fortran order when ``fortran``);
- ``pK``: ``(L,)`` the small arrays of one dtype, raveled and concatenated (thousands of per-frame arrays are a
  handful of members); ``aK``: an array of its own (``>= 64 KiB``). An array's dtype is its member's, which must
  be the DTYPE the member list says.

TREE: ``null``, ``true``/``false``, numbers and strings as themselves (non-finite floats as ``{"$": "float", "v":
"nan" | "inf" | "-inf"}``), a list as an array, a dict whose keys are strings (none of them ``"$"``) as an object;
everything else an object tagged by ``"$"``: ``{"$": "tuple", "v": [...]}``, ``{"$": "dict", "k": [...], "v":
[...]}``, ``{"$": "np", "d": DTYPE, "v": value}`` (a numpy scalar), ``{"$": "nd", "i": row}`` (an array),
``{"$": "rec", "t": NAME, "v": [field values in the registry's order]}``.

Reading checks the format name and version, every member's dtype and length against the table, and every record's
fields against its `RecordType` (names, and the dtype kind and shape of array fields); any failure is one
`InputError` line (``cannot read PATH: reason``). Writing is atomic: a temporary file beside, fsync, rename.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import math
import os
import zipfile
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ._errors import InputError
from ._interrupt import pause_point

_PACK_BELOW = 64 << 10  # bytes: arrays smaller than this share their dtype's member
MAX_NDIM = 8
_DTYPE_KINDS = "biuf"   # bool, signed, unsigned, float: nothing that needs pickle or code to rebuild


class DataFileError(InputError):
    """A data file that is not what it claims (one line)."""


# --------------------------------------------------------------------------------------------- record types
@dataclasses.dataclass(frozen=True)
class RecordType:
    """How a record type is written and rebuilt: ``fields`` by name; ``checks``: per field, a `check_field` spec
    (``("array", kinds, shape)`` with None for any length, a Python type or a tuple of types, or None: any).
    ``to_fields(obj) -> dict`` / ``from_fields(dict) -> obj`` default to the attributes and ``cls(**fields)``."""

    name: str
    cls: type
    fields: tuple[str, ...]
    checks: dict = dataclasses.field(default_factory=dict)
    to_fields: Callable[[Any], dict] | None = None
    from_fields: Callable[[dict], Any] | None = None

    def encode(self, obj) -> list:
        if self.to_fields:
            d = self.to_fields(obj)
            return [d[f] for f in self.fields]
        return [getattr(obj, f) for f in self.fields]

    def decode(self, values: list):
        d = dict(zip(self.fields, values))
        return self.from_fields(d) if self.from_fields else self.cls(**d)

    @functools.cached_property
    def predicates(self) -> list:
        """Per field, a fast test of its `check_field` spec (None: anything)."""
        return [_predicate(self.checks.get(f)) for f in self.fields]


def record(cls, checks: dict | None = None, name: str | None = None, **kw) -> RecordType:
    """A `RecordType` of a NamedTuple or dataclass ``cls`` (its fields in order)."""
    fields = tuple(cls._fields) if hasattr(cls, "_fields") else tuple(f.name for f in dataclasses.fields(cls))
    return RecordType(name or cls.__name__, cls, fields, dict(checks or {}), **kw)


class Registry:
    """The record types a format may hold, by name (reading) and by exact class (writing)."""

    def __init__(self, types: list[RecordType]):
        self.by_name = {t.name: t for t in types}
        self.by_cls = {t.cls: t for t in types}


EMPTY = Registry([])


def check_field(value, spec, where: str) -> None:
    """Raise `DataFileError` unless ``value`` fits ``spec`` (see `RecordType`)."""
    if spec is None:
        return
    if isinstance(spec, tuple) and spec and spec[0] == "array":
        _, kinds, shape = spec
        if not isinstance(value, np.ndarray):
            raise DataFileError(f"{where}: expected an array, found {type(value).__name__}")
        if value.dtype.kind not in kinds:
            raise DataFileError(f"{where}: dtype {value.dtype} where {'/'.join(_KIND_WORDS[k] for k in kinds)} "
                                "is expected")
        if shape is not None and (value.ndim != len(shape) or any(s is not None and s != v
                                                                   for s, v in zip(shape, value.shape))):
            want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
            raise DataFileError(f"{where}: shape {value.shape} where {want} is expected")
        return
    types = spec if isinstance(spec, tuple) else (spec,)
    if not any(_fits(value, t) for t in types):
        names = "/".join("None" if t is type(None) else t.__name__ for t in types)
        raise DataFileError(f"{where}: expected {names}, found {type(value).__name__}")


_ACCEPTS = {int: (int, np.integer), float: (float, np.floating), bool: (bool, np.bool_)}


def _fits(value, t) -> bool:
    if t is int:
        return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    if t is float:
        return isinstance(value, (float, np.floating))
    if t is bool:
        return isinstance(value, (bool, np.bool_))
    return isinstance(value, t)


_KIND_WORDS = {"b": "bool", "i": "int", "u": "uint", "f": "float"}
_PLAIN = {int, str, bool, type(None)}  # written to JSON as they are (a float: when finite)
_JSON_SCALARS = _PLAIN | {float}


def _predicate(spec):
    if spec is None:
        return None
    if isinstance(spec, tuple) and spec and spec[0] == "array":
        _, kinds, shape = spec
        if shape is None:
            return lambda v: type(v) is np.ndarray and v.dtype.kind in kinds
        fixed = [(k, s) for k, s in enumerate(shape) if s is not None]
        nd = len(shape)
        return lambda v: (type(v) is np.ndarray and v.dtype.kind in kinds and v.ndim == nd
                          and all(v.shape[k] == s for k, s in fixed))
    types = spec if isinstance(spec, tuple) else (spec,)
    accepted = tuple(a for t in types for a in _ACCEPTS.get(t, (t,)))
    if int in types and bool not in types:  # a bool is an int to isinstance, not to a record
        return lambda v: isinstance(v, accepted) and not isinstance(v, (bool, np.bool_))
    return lambda v: isinstance(v, accepted)


# --------------------------------------------------------------------------------------------- encoding
class _Writer:
    def __init__(self, registry: Registry):
        self.registry = registry
        self.rows: list[list[int]] = []
        self.members: list[list[str]] = []  # [name, dtype]
        self.own: dict[str, np.ndarray] = {}
        self.packs: dict[str, tuple[int, list[np.ndarray]]] = {}  # dtype.str -> (member index, raveled arrays)
        self.pack_len: dict[str, int] = {}

    def array(self, a: np.ndarray) -> dict:
        dt = a.dtype
        if dt.kind not in _DTYPE_KINDS or dt.fields is not None or a.ndim > MAX_NDIM:
            raise TypeError(f"cannot write an array of dtype {dt} and {a.ndim} dimensions as data")
        fortran = a.ndim > 1 and not a.flags.c_contiguous and a.flags.f_contiguous
        flat = a.ravel(order="F" if fortran else "C")
        if a.nbytes >= _PACK_BELOW:
            member, offset = len(self.members), 0
            self.members.append([f"a{len(self.own)}", dt.str])
            self.own[self.members[-1][0]] = flat
        else:
            d = dt.str
            if d not in self.packs:
                self.packs[d] = (len(self.members), [])
                self.members.append([f"p{len(self.packs) - 1}", d])
            member, arrays = self.packs[d]
            offset = self.pack_len.get(d, 0)
            arrays.append(flat)
            self.pack_len[d] = offset + flat.size
        self.rows.append([member, offset, int(fortran), a.ndim, flat.size, *a.shape])
        return {"$": "nd", "i": len(self.rows) - 1}

    def tree(self, x):
        if x is None or isinstance(x, (bool, str)) and not isinstance(x, np.generic):
            return x
        if isinstance(x, np.generic):
            if x.dtype.kind not in _DTYPE_KINDS:
                raise TypeError(f"cannot write a numpy scalar of dtype {x.dtype} as data")
            return {"$": "np", "d": x.dtype.str, "v": self.tree(x.item())}
        if isinstance(x, int):
            return int(x)
        if isinstance(x, float):
            return float(x) if math.isfinite(x) else {"$": "float", "v": repr(float(x))}
        if isinstance(x, np.ndarray):
            return self.array(x)
        if isinstance(x, list):
            return self.seq(x)
        if type(x) is tuple:
            return {"$": "tuple", "v": [self.tree(v) for v in x]}
        if type(x) is dict:
            if all(type(k) is str for k in x) and "$" not in x:
                return {k: self.tree(v) for k, v in x.items()}
            return {"$": "dict", "k": [self.tree(k) for k in x], "v": [self.tree(v) for v in x.values()]}
        rt = self.registry.by_cls.get(type(x))
        if rt is None:
            raise TypeError(f"cannot write a {type(x).__module__}.{type(x).__qualname__} as data (not registered)")
        return {"$": "rec", "t": rt.name, "v": [self.tree(v) for v in rt.encode(x)]}

    def seq(self, x: list):
        """A list: scalars as a JSON list; arrays of one dtype and row shape concatenated (``cat``); records of one
        type by columns (``recs``, each column a list again); else item by item."""
        if all(type(v) in _PLAIN or type(v) is float and math.isfinite(v) for v in x):
            return list(x)
        t0 = type(x[0])
        if len(x) >= 2 and all(type(v) is t0 for v in x):
            if t0 is np.ndarray:
                a0 = x[0]
                if a0.ndim >= 1 and a0.dtype.kind in _DTYPE_KINDS and all(
                        v.dtype == a0.dtype and v.shape[1:] == a0.shape[1:] and (v.ndim == 1 or v.flags.c_contiguous)
                        for v in x):
                    return {"$": "cat", "i": self.array(np.concatenate(x))["i"], "n": [len(v) for v in x]}
            rt = self.registry.by_cls.get(t0)
            if rt is not None:
                columns = [list(c) for c in zip(*(rt.encode(v) for v in x))]
                return {"$": "recs", "t": rt.name, "n": len(x), "c": [self.seq(c) for c in columns]}
        return [self.tree(v) for v in x]

    def npz_members(self, root) -> dict[str, np.ndarray]:
        meta = json.dumps({"format": self.fmt, "version": self.version, "root": root, "members": self.members},
                          separators=(",", ":"), allow_nan=False).encode("ascii")
        width = 5 + MAX_NDIM
        table = np.array([row + [0] * (width - len(row)) for row in self.rows], np.int64).reshape(-1, width)
        out = {"meta": np.frombuffer(meta, np.uint8), "table": table}
        for _, (member, arrays) in self.packs.items():
            out[self.members[member][0]] = np.concatenate(arrays) if len(arrays) > 1 else arrays[0]
        out.update(self.own)
        return out


def encode(obj, fmt: str, version: int, registry: Registry = EMPTY) -> dict[str, np.ndarray]:
    """The ``.npz`` members of ``obj`` (see the module docstring); `TypeError` for what is not data."""
    w = _Writer(registry)
    w.fmt, w.version = fmt, int(version)
    return w.npz_members(w.tree(obj))


def write(path: str | os.PathLike, obj, fmt: str, version: int, registry: Registry = EMPTY) -> int:
    """Write ``obj`` to ``path`` atomically (a temporary file beside it, fsync, rename); returns its size."""
    path = Path(path)
    members = encode(obj, fmt, version, registry)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **members)
            f.flush()
            os.fsync(f.fileno())
            size = f.tell()
        pause_point(f"replace:{path.name}")  # a test hook (`gapmap._interrupt`): a kill between write and rename
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return size


def dumps(obj, fmt: str, version: int, registry: Registry = EMPTY) -> bytes:
    """`write` into bytes (a database record)."""
    buf = io.BytesIO()
    np.savez(buf, **encode(obj, fmt, version, registry))
    return buf.getvalue()


# --------------------------------------------------------------------------------------------- decoding
class _Reader:
    def __init__(self, npz, names, table: np.ndarray, registry: Registry):
        self.registry = registry
        if not (isinstance(names, list)
                and all(isinstance(e, list) and len(e) == 2 and all(isinstance(v, str) for v in e) for e in names)):
            raise DataFileError("a malformed member list")
        missing = [n for n, _ in names if n not in npz.files or n in ("meta", "table")]
        if missing:
            raise DataFileError(f"the array member {missing[0]!r} is missing")
        self.members = [npz[n] for n, _ in names]
        for (n, d), m in zip(names, self.members):
            if m.ndim != 1 or m.dtype.str != d or m.dtype.kind not in _DTYPE_KINDS:
                want = np.dtype(d) if _is_dtype(d) else repr(d)
                raise DataFileError(f"the array member {n!r} holds {m.dtype} {m.shape} where flat {want} is expected")
        if table.dtype != np.int64 or table.ndim != 2 or table.shape[1] != 5 + MAX_NDIM:
            raise DataFileError(f"the array table has dtype {table.dtype} and shape {table.shape}")
        member, offset, fortran, ndim, size = table[:, :5].T
        shape = table[:, 5:]
        col = np.arange(MAX_NDIM)
        ok = ((member >= 0) & (member < len(self.members)) & (offset >= 0) & (size >= 0) & (ndim >= 0)
              & (ndim <= MAX_NDIM) & ((fortran == 0) | (fortran == 1)) & np.all(shape >= 0, axis=1)
              & np.all((col[None, :] < ndim[:, None]) | (shape == 0), axis=1))
        if not ok.all():
            raise DataFileError(f"array table row {int(np.flatnonzero(~ok)[0])} is malformed")
        lengths = np.array([m.size for m in self.members] or [0], np.int64)
        prod = np.prod(np.where(col[None, :] < ndim[:, None], shape, 1), axis=1)
        bad = (prod != size) | (offset + size > lengths[np.clip(member, 0, None)])
        if bad.any():
            raise DataFileError(f"array {int(np.flatnonzero(bad)[0])} does not fit its member (a truncated "
                                "or altered file)")
        self.rows = table.tolist()

    def array(self, i) -> np.ndarray:
        if type(i) is not int or not 0 <= i < len(self.rows):
            raise DataFileError(f"an array reference ({i!r}) outside the table")
        member, offset, fortran, ndim, size, *shape = self.rows[i]
        return self.members[member][offset: offset + size].reshape(shape[:ndim], order="F" if fortran else "C")

    def tree(self, x, depth: int = 0):
        if depth > 200:
            raise DataFileError("nested too deep")
        if x is None or isinstance(x, (bool, int, float, str)):
            return x
        if isinstance(x, list):
            if all(type(v) in _JSON_SCALARS for v in x):
                return x
            return [self.tree(v, depth + 1) for v in x]
        if not isinstance(x, dict):
            raise DataFileError(f"unexpected JSON value {type(x).__name__}")
        if "$" not in x:
            return {k: self.tree(v, depth + 1) for k, v in x.items()}
        tag = x["$"]
        if tag == "nd":
            return self.array(x.get("i"))
        if tag == "tuple":
            return tuple(self.tree(v, depth + 1) for v in _list(x, "v"))
        if tag == "dict":
            keys, values = _list(x, "k"), _list(x, "v")
            if len(keys) != len(values):
                raise DataFileError("a dict with as many keys as values is expected")
            out = {}
            for k, v in zip(keys, values):
                k = self.tree(k, depth + 1)
                try:
                    out[k] = self.tree(v, depth + 1)
                except TypeError:
                    raise DataFileError(f"a dict key of type {type(k).__name__}") from None
            return out
        if tag == "float":
            v = x.get("v")
            if v not in ("nan", "inf", "-inf"):
                raise DataFileError(f"a non-finite float {v!r}")
            return float(v)
        if tag == "np":
            try:
                dtype = np.dtype(x.get("d"))
            except TypeError:
                dtype = None
            v = x.get("v")
            v = float(v["v"]) if isinstance(v, dict) and v.get("$") == "float" and v.get("v") in ("nan", "inf", "-inf") else v
            if dtype is None or dtype.kind not in _DTYPE_KINDS or not isinstance(v, (bool, int, float)):
                raise DataFileError(f"a numpy scalar of dtype {x.get('d')!r}")
            try:
                return dtype.type(v)
            except (OverflowError, ValueError):
                raise DataFileError(f"a numpy scalar {v!r} out of range for {dtype}") from None
        if tag == "rec":
            return self.record(x, depth)
        if tag == "cat":
            whole, lengths = self.array(x.get("i")), _list(x, "n")
            if whole.ndim < 1 or not all(type(n) is int and n >= 0 for n in lengths) or sum(lengths) != len(whole):
                raise DataFileError("a concatenated array list whose lengths do not add up")
            ends = np.cumsum([0] + lengths).tolist()
            return [whole[a:b] for a, b in zip(ends[:-1], ends[1:])]
        if tag == "recs":
            return self.records(x, depth)
        raise DataFileError(f"unknown tag {tag!r}")

    def records(self, x: dict, depth: int) -> list:
        name, n, columns = x.get("t"), x.get("n"), _list(x, "c")
        rt = self._type(name)
        if type(n) is not int or len(columns) != len(rt.fields):
            raise DataFileError(f"records {name}: {len(columns)} columns where {len(rt.fields)} are expected")
        columns = [self.tree(c, depth + 1) for c in columns]
        if not all(isinstance(c, list) and len(c) == n for c in columns):
            raise DataFileError(f"records {name}: columns of another length than {n}")
        return [self._build(rt, list(values)) for values in zip(*columns)] if columns else []

    def _type(self, name) -> RecordType:
        rt = self.registry.by_name.get(name) if isinstance(name, str) else None
        if rt is None:
            raise DataFileError(f"unknown record type {name!r}")
        return rt

    def _build(self, rt: RecordType, values: list):
        for k, v, ok in zip(rt.fields, values, rt.predicates):
            if ok is not None and not ok(v):
                check_field(v, rt.checks.get(k), f"record {rt.name} field {k}")
                raise DataFileError(f"record {rt.name} field {k}: unexpected value")
        try:
            return rt.decode(values)
        except (TypeError, ValueError, KeyError, IndexError) as e:
            raise DataFileError(f"record {rt.name}: {e}") from None

    def record(self, x: dict, depth: int):
        name, fields = x.get("t"), x.get("v")
        rt = self._type(name)
        if not isinstance(fields, list) or len(fields) != len(rt.fields):
            n = len(fields) if isinstance(fields, list) else 0
            raise DataFileError(f"record {name}: {n} fields where {len(rt.fields)} are expected")
        return self._build(rt, [self.tree(v, depth + 1) for v in fields])


def _is_dtype(d: str) -> bool:
    try:
        np.dtype(d)
    except TypeError:
        return False
    return True


def _list(x: dict, key: str) -> list:
    v = x.get(key)
    if not isinstance(v, list):
        raise DataFileError(f"a {x.get('$')} without its {key!r} list")
    return v


def _no_constant(name: str):
    raise ValueError(f"non-JSON constant {name}")


def _decode(source, fmt: str, versions, registry: Registry):
    try:
        with np.load(source, allow_pickle=False) as npz:
            if "meta" not in npz.files:
                raise DataFileError("no meta member: not a gapmap data file")
            meta = npz["meta"]
            if meta.dtype != np.uint8 or meta.ndim != 1:
                raise DataFileError("the meta member is not uint8 text")
            head = json.loads(meta.tobytes().decode("utf-8"), parse_constant=_no_constant)
            if not isinstance(head, dict) or head.get("format") != fmt:
                found = head.get("format") if isinstance(head, dict) else None
                raise DataFileError(f"a {found!r} file where a {fmt!r} file is expected")
            if head.get("version") not in versions:
                raise DataFileError(f"{fmt} version {head.get('version')!r}, this gapmap reads version "
                                    + " or ".join(map(str, versions)))
            if "root" not in head or "table" not in npz.files:
                raise DataFileError("no root or array table")
            return _Reader(npz, head.get("members"), npz["table"], registry).tree(head["root"]), int(head["version"])
    except DataFileError:
        raise
    except ValueError as e:  # an object array (allow_pickle=False), bad JSON, a bad .npy header
        raise DataFileError(str(e).splitlines()[0] if str(e) else "malformed data") from None
    except (zipfile.BadZipFile, EOFError, KeyError, UnicodeDecodeError, RecursionError, MemoryError) as e:
        raise DataFileError(f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else 'damaged file'}"
                            if not isinstance(e, zipfile.BadZipFile) else "not a complete .npz file") from None


def read(path: str | os.PathLike, fmt: str, versions=(1,), registry: Registry = EMPTY):
    """``(obj, version)`` from a file `write` wrote; `InputError` ``cannot read PATH: reason`` for anything else
    (an `OSError` goes up: it is the disk's, not the file's)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            return _decode(f, fmt, tuple(versions), registry)
    except DataFileError as e:
        raise DataFileError(f"cannot read {path}: {e}") from None


def loads(blob: bytes, fmt: str, versions=(1,), registry: Registry = EMPTY):
    """`read` from bytes (`dumps` output); the error names no path."""
    return _decode(io.BytesIO(blob), fmt, tuple(versions), registry)


# --------------------------------------------------------------------------------------------- gapmap's records
def _graph_fields(g) -> dict:
    return {"parent": np.asarray(g._parent, np.int64), "size": np.asarray(g._size, np.int64),
            "real": np.asarray(g._real, np.int64).reshape(-1, 2), "virtual": np.asarray(g._virtual, np.int64).reshape(-1, 2)}


def _graph_from(d: dict):
    """A `LinkGraph` from its union-find and its links in order (the adjacency rebuilt in that order)."""
    from .estimator import LinkGraph

    n = len(d["parent"])
    if len(d["size"]) != n or (n and (d["parent"].min() < 0 or d["parent"].max() >= n)) \
            or any(len(e) and (e.min() < 0 or e.max() >= n) for e in (d["real"], d["virtual"])):
        raise ValueError("link graph indices out of range")
    g = LinkGraph()
    g._parent, g._size = d["parent"].tolist(), d["size"].tolist()
    g._virtual = [tuple(e) for e in d["virtual"].tolist()]
    for i, j in d["real"].tolist():
        g._real.append((i, j))
        g._real_set.add((min(i, j), max(i, j)))
        g._adjacency.setdefault(i, []).append(j)
        g._adjacency.setdefault(j, []).append(i)
    return g


def _arr(kinds: str, *shape):
    return ("array", kinds, shape if shape else None)


INT, FLOAT, OPT_ARR = int, (float, int), ("array", _DTYPE_KINDS, None)


@functools.cache
def state_types() -> Registry:
    """The record types of a mapper checkpoint and an event log (`gapmap._mapper_state`, `gapmap._events`)."""
    from ._bridges import PendingBridge, Waiting
    from ._cache import FrameFeatures
    from ._events import Augment, Correction, Init, Recentre, Update
    from ._mapper_steps import Link
    from ._records import PairRow
    from .estimator import LinkGraph, Observations
    from .features import Features, PairResult

    f8 = "f"
    return Registry([
        record(PairRow, {"i": INT, "j": INT, "kind": str, "status": str, "inliers": INT}),
        record(Link, {"i": INT, "j": INT, "z": _arr(f8, 4), "R": _arr(f8, 4, 4)}),
        record(PendingBridge, {"i": INT, "k": INT, "due": INT, "switch": bool, "corrections": INT}),
        record(Waiting, {"frame": INT, "sims": OPT_ARR, "consecutive": (PairResult, type(None))}),
        record(Features, {"keypoints": _arr(f8, None, 2), "descriptors": _arr("uif", None, None), "binary": bool,
                          "image_size": tuple, "scale": FLOAT}),
        record(PairResult, {"success": bool, "params": _arr(f8, 4), "cov": _arr(f8, 4, 4), "inliers": INT,
                            "reason": str, "points_i": _arr(f8, None, 2), "points_j": _arr(f8, None, 2),
                            "matches": INT, "overlap": FLOAT}),
        record(FrameFeatures, {"name": str, "features": Features, "digest": str,
                               "grey": (np.ndarray, type(None)), "proc_scale": (tuple, type(None))}),
        record(Observations, {"i": _arr("iu", None), "j": _arr("iu", None), "z": _arr(f8, None, 4),
                              "R": _arr(f8, None, 4, 4), "mask": _arr("b", None)}),
        record(Init, {"frame": INT, "capacity": INT, "backend": str, "active_frames": INT}),
        record(Augment, {"frame": INT, "mean": _arr(f8, 4), "std": _arr(f8, 4)}),
        record(Recentre, {"frame": INT, "mean": _arr(f8, 4), "source": INT, "piece": (tuple, type(None))}),
        record(Update, {"frame": INT, "obs": Observations, "kind": list, "points_i": list, "points_j": list,
                        "pixel_std": (float, int, type(None)), "obs_scale": (np.ndarray, type(None))}),
        record(Correction, {"frame": INT, "pairs": _arr("iu", None, 2), "z": _arr(f8, None, 4),
                            "pair_cov": _arr(f8, None, 4, 4), "fixed": list, "final": bool, "removed_virtual": list,
                            "cost": FLOAT, "initial_cost": FLOAT, "steps": INT, "converged": bool}),
        RecordType("LinkGraph", LinkGraph, ("parent", "size", "real", "virtual"),
                   {"parent": _arr("i", None), "size": _arr("i", None), "real": _arr("i", None, 2),
                    "virtual": _arr("i", None, 2)}, _graph_fields, _graph_from),
    ])
