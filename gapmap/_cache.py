"""The match cache: every front-end result on disk, so reruns, sweeps and baselines never redo feature work.

Two kinds of record, each keyed by the front-end settings (`gapmap._config.frontend_key` plus the overlap grid):

- the `Features` of a frame, keyed by its name AND a digest of its pixels (a shared ``--cache-dir`` used by
  two surveys that both have a ``frame_00000`` never mixes them up);
- the `PairResult` of a frame pair ``(i, j)``, keyed by digests of the two frames' features and the MSAC seed
  (a pair result is a function of exactly these), so it is valid whatever the frames are called.

Storage: one SQLite database ``<dir>/matches.sqlite`` (WAL journal): each write is an atomic transaction,
several processes (sweep workers) may share it, and a killed run leaves no half-written record. Records are data
only, in typed columns (`_FEATURE_COLUMNS`, `_PAIR_COLUMNS`): numbers as SQLite numbers, each array as its raw
bytes beside its dtype (shapes from the counts), checked on read; a record that does not check out (a truncated
or foreign blob) is a miss, recomputed and replaced. The tables are named by the schema version
(``features_v3``, ``pairs_v3``): a cache written by an older gapmap (pickled records) is never read.

`CachedFrontEnd` is what the mapper and the baselines use: ``features(name, image)`` and ``match(a, b)``
through the cache (or straight through when there is none).
"""

from __future__ import annotations

import dataclasses
import hashlib
import sqlite3
import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np

from ._config import Config, frontend_key
from ._errors import InputError
from .features import (Features, PairResult, loop_config, make_extractor, match_pair, match_pair_prior,
                       preprocess, refine_loop_link)
from .features._types import failed_pair

_SCHEMA = 3
_DB_NAME = "matches.sqlite"


def image_digest(image: np.ndarray) -> str:
    """A short digest of an image's pixels (a strided subsample: cheap on 1080p frames, still unique)."""
    img = np.asarray(image)
    h = hashlib.blake2b(digest_size=12)
    h.update(repr((img.shape, str(img.dtype))).encode())
    h.update(np.ascontiguousarray(img[::3, ::3]).data)
    return h.hexdigest()


def features_digest(f: Features) -> str:
    """A digest of a frame's features (keys the pair results computed from them)."""
    h = hashlib.blake2b(digest_size=16)
    h.update(np.ascontiguousarray(f.keypoints, np.float64).data)
    h.update(np.ascontiguousarray(f.descriptors).data)
    h.update(repr((bool(f.binary), tuple(int(v) for v in f.image_size), float(f.scale))).encode())
    return h.hexdigest()


def settings_key(cfg: Config) -> str:
    """Everything in ``cfg`` that changes a front-end result."""
    grid = int(cfg["search"]["overlap_grid"])
    return f"v{_SCHEMA}|{frontend_key(cfg)}|grid={grid}"


_KEYPOINT_DTYPES = ("<f8", "<f4")
_DESCRIPTOR_DTYPES = ("|u1", "<f4")
_FEATURES = f"features_v{_SCHEMA}"
_PAIRS = f"pairs_v{_SCHEMA}"
_FEATURE_COLUMNS = ("n INTEGER", "kp_dtype TEXT", "keypoints BLOB", "desc_dtype TEXT", "desc_cols INTEGER",
                    "descriptors BLOB", "binary INTEGER", "width INTEGER", "height INTEGER", "scale REAL")
_PAIR_COLUMNS = ("success INTEGER", "params BLOB", "cov BLOB", "inliers INTEGER", "reason TEXT", "n_points INTEGER",
                 "points_i BLOB", "points_j BLOB", "matches INTEGER", "overlap REAL")


class _Damaged(ValueError):
    """A cache record that does not check out: treated as a miss."""


def _array(blob, dtype: str, shape: tuple[int, ...], allowed: tuple[str, ...]) -> np.ndarray:
    """The array of raw ``blob`` bytes, checked against ``dtype`` (one of ``allowed``) and ``shape``."""
    if dtype not in allowed or not isinstance(blob, bytes) or any(not isinstance(s, int) or s < 0 for s in shape):
        raise _Damaged
    dt = np.dtype(dtype)
    if len(blob) != int(np.prod(shape)) * dt.itemsize:
        raise _Damaged
    return np.frombuffer(blob, dt).reshape(shape).copy()  # writeable, owns its memory


def _features_row(f: Features) -> tuple:
    kp, desc = np.ascontiguousarray(f.keypoints), np.ascontiguousarray(f.descriptors)
    return (int(kp.shape[0]), kp.dtype.str, kp.tobytes(), desc.dtype.str, int(desc.shape[1]) if desc.ndim == 2 else 0,
            desc.tobytes(), int(bool(f.binary)), int(f.image_size[0]), int(f.image_size[1]), float(f.scale))


def _features_of(row: tuple) -> Features:
    n, kp_dtype, kp, desc_dtype, cols, desc, binary, w, h, scale = row
    if not all(isinstance(v, int) for v in (n, cols, binary, w, h)) or not isinstance(scale, float):
        raise _Damaged
    return Features(_array(kp, kp_dtype, (n, 2), _KEYPOINT_DTYPES), _array(desc, desc_dtype, (n, cols), _DESCRIPTOR_DTYPES),
                    bool(binary), (w, h), scale)


def _pair_row(r: PairResult) -> tuple:
    f8 = lambda a: np.ascontiguousarray(a, np.float64).tobytes()  # noqa: E731
    pi = np.asarray(r.points_i, np.float64).reshape(-1, 2)
    return (int(bool(r.success)), f8(r.params), f8(r.cov), int(r.inliers), str(r.reason), int(pi.shape[0]), f8(pi),
            f8(np.asarray(r.points_j, np.float64).reshape(-1, 2)), int(r.matches), float(r.overlap))


def _pair_of(row: tuple) -> PairResult:
    success, params, cov, inliers, reason, n, pi, pj, matches, overlap = row
    if not all(isinstance(v, int) for v in (success, inliers, n, matches)) or not isinstance(reason, str) \
            or not isinstance(overlap, float):
        raise _Damaged
    f8 = ("<f8",)
    r = PairResult(bool(success), _array(params, "<f8", (4,), f8), _array(cov, "<f8", (4, 4), f8), inliers, reason,
                   _array(pi, "<f8", (n, 2), f8), _array(pj, "<f8", (n, 2), f8), matches, overlap)
    if r.success and not np.all(np.isfinite(r.params)):
        raise _Damaged
    return r


class MatchCache:
    """Front-end results on disk under ``directory`` (created if needed).

    ``get_features(key, name, digest)`` / ``put_features(...)``; ``get_pair(key, da, db, seed)`` /
    ``put_pair(...)``; ``key`` is `settings_key(cfg)`. ``hits`` / ``misses`` count lookups.
    """

    def __init__(self, directory: str | Path):
        self.directory = Path(directory)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(str(self.directory / _DB_NAME), timeout=60.0, check_same_thread=False)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            for table, columns in ((_FEATURES, _FEATURE_COLUMNS), (_PAIRS, _PAIR_COLUMNS)):
                self._db.execute(f"CREATE TABLE IF NOT EXISTS {table} (key TEXT PRIMARY KEY, {', '.join(columns)})")
            self._db.commit()
        except (OSError, sqlite3.Error) as e:
            hint = f" (delete {self.directory / _DB_NAME} or give another --cache-dir)" \
                if isinstance(e, sqlite3.DatabaseError) else ""
            raise InputError(f"cannot open the match cache in {self.directory}: {e}{hint}") from None
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0
        self.damaged = 0  # records that did not check out (misses, replaced when recomputed)

    @staticmethod
    def _hash(*parts: object) -> str:
        text = "\x1f".join(map(str, parts)).encode("utf-8", "surrogateescape")  # names need not be valid UTF-8
        return hashlib.blake2b(text, digest_size=20).hexdigest()

    def _get(self, table: str, key: str, columns: tuple[str, ...], decode):
        names = ", ".join(c.split()[0] for c in columns)
        with self._lock:
            row = self._db.execute(f"SELECT {names} FROM {table} WHERE key = ?", (key,)).fetchone()
        if row is not None:
            try:
                value = decode(row)
            except (_Damaged, ValueError, TypeError):
                self.damaged += 1
            else:
                self.hits += 1
                return value
        self.misses += 1
        return None

    def _put(self, table: str, key: str, values: tuple) -> None:
        with self._lock:
            try:
                marks = ", ".join("?" * (len(values) + 1))
                self._db.execute(f"INSERT OR REPLACE INTO {table} VALUES ({marks})", (key, *values))
                self._db.commit()
            except sqlite3.Error:  # a full disk or a locked db must not stop a mapping run: the cache is optional
                self._db.rollback()

    def get_features(self, settings: str, name: str, digest: str) -> Features | None:
        return self._get(_FEATURES, self._hash(settings, name, digest), _FEATURE_COLUMNS, _features_of)

    def put_features(self, settings: str, name: str, digest: str, features: Features) -> None:
        self._put(_FEATURES, self._hash(settings, name, digest), _features_row(features))

    def get_pair(self, settings: str, da: str, db: str, seed: int) -> PairResult | None:
        return self._get(_PAIRS, self._hash(settings, da, db, seed), _PAIR_COLUMNS, _pair_of)

    def put_pair(self, settings: str, da: str, db: str, seed: int, result: PairResult) -> None:
        self._put(_PAIRS, self._hash(settings, da, db, seed), _pair_row(result))

    def __len__(self) -> int:
        with self._lock:
            return sum(self._db.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0] for t in (_FEATURES, _PAIRS))

    def close(self) -> None:
        with self._lock:
            self._db.close()

    # A cache travels to dask workers as its directory only (sqlite connections do not pickle).
    def __reduce__(self):
        return (MatchCache, (str(self.directory),))


@dataclasses.dataclass(frozen=True, eq=False)
class FrameFeatures:
    """A frame's features with the digest that keys its pair results.

    ``grey``: ``(h, w) uint8`` the frame's processing image (`features.preprocess` output) when the loop path
    is on (``loop.second_chance``), so its stronger features can be computed when a pair first needs them;
    ``proc_scale``: the ``(fx, fy)`` of that image (processing px per original px).
    """

    name: str
    features: Features
    digest: str
    grey: np.ndarray | None = None
    proc_scale: tuple[float, float] | None = None


class CachedFrontEnd:
    """Feature extraction and pair matching for ``cfg`` through an optional `MatchCache`.

    ``seed``: the MSAC seed of every pair (each pair gets its own generator seeded from it, so a result does
    not depend on the order in which pairs are matched; reruns and resumes reproduce exactly).
    """

    def __init__(self, cfg: Config, cache: MatchCache | None = None, seed: int = 0):
        self.cfg = cfg
        self.cache = cache
        self.seed = int(seed)
        self.settings = settings_key(cfg)
        self.extractor = make_extractor(cfg)
        self._offered: tuple[np.ndarray, FrameFeatures] | None = None  # `offer`
        lp = cfg["loop"]
        self.loop_cfg = loop_config(cfg) if lp["second_chance"] else None
        if self.loop_cfg is not None:
            self.loop_settings = settings_key(self.loop_cfg)
            self.loop_extractor = make_extractor(self.loop_cfg)
            self._strong: OrderedDict[str, Features] = OrderedDict()  # LRU: digest -> stronger features
            self._strong_cap = int(lp["cache_frames"])
            self._strong_lock = threading.Lock()  # the mapper's bridge worker (gapmap._bridges) computes them too

    def features(self, name: str, image: np.ndarray, store: bool = True, small=None) -> FrameFeatures:
        """`FrameFeatures` of ``image``: with ``store``, looked up by ``name`` and pixel digest, else extracted and
        stored; without (a video frame that is only tracked, `gapmap._keyframes`), extracted, the cache not
        touched (no digest of the 1080p frame either). ``small``: ``image``'s `features.downscale` output, when
        already computed. An `offer` of this very ``image`` is taken instead of extracting again."""
        offered, self._offered = self._offered, None
        if offered is not None and offered[0] is image and offered[1].name == name:
            ff = offered[1]
            if self.cache is not None and store:
                self.cache.put_features(self.settings, name, image_digest(image), ff.features)
            return ff
        f = None
        if self.cache is not None and store:
            digest = image_digest(image)
            f = self.cache.get_features(self.settings, name, digest)
        pre = preprocess(image, self.cfg, small) if (f is None or self.loop_cfg is not None) else None
        if f is None:
            f = self.extractor.describe(*pre)
            if self.cache is not None and store:
                self.cache.put_features(self.settings, name, digest, f)
        if self.loop_cfg is None:
            return FrameFeatures(name, f, features_digest(f))
        # raw, not PNG: encoding costs 1.5-4 ms a frame, the raw image 49 KB at 256x192
        return FrameFeatures(name, f, features_digest(f), np.ascontiguousarray(pre[0]), tuple(float(v) for v in pre[1]))

    def offer(self, image: np.ndarray, ff: FrameFeatures) -> None:
        """``ff``: what `features` gives for ``image`` (the same array) with ``store=False``, computed already (a
        tracked video frame about to become a keyframe): the next `features` call for it takes ``ff`` (and stores
        it) instead of extracting again. Any other next call drops the offer."""
        self._offered = (image, ff)

    def match(self, a: FrameFeatures, b: FrameFeatures, store: bool = True) -> PairResult:
        """`PairResult` of the pair ``(a, b)``: ``params`` is ``aHb`` (maps frame b into frame a); ``store``: put a
        new result in the cache."""
        return self._match(a.features, b.features, a.digest, b.digest, self.settings, self.cfg, store)

    def match_strong(self, a: FrameFeatures, b: FrameFeatures) -> PairResult:
        """The loop path's `PairResult` of ``(a, b)``: the ``[loop]`` front-end's features and thresholds
        (`features.loop_config`). Needs ``loop.second_chance``; a frame without its processing image fails."""
        if self.loop_cfg is None:
            raise ValueError("the loop path is off (loop.second_chance = false)")
        fa, fb = self.strong_features(a), self.strong_features(b)
        if fa is None or fb is None:
            return failed_pair("no processing image for the loop path")
        r = self._match(fa, fb, a.digest, b.digest, self.loop_settings, self.loop_cfg)
        return refine_loop_link(r, a.grey, b.grey, a.proc_scale, tuple(a.features.image_size), self.loop_cfg)

    def match_prior(self, a: FrameFeatures, b: FrameFeatures, z_pred: np.ndarray, P_pred: np.ndarray) -> PairResult:
        """`features.match_pair_prior` of ``(a, b)`` (fast-path features) under the filter's prediction
        ``aHb ~ N(z_pred, P_pred)``. Not cached: the result depends on the prediction (deterministic all the same:
        same MSAC seed per pair, and the filter is deterministic)."""
        return match_pair_prior(a.features, b.features, self.cfg, z_pred, P_pred,
                                rng=self._pair_rng(a.digest, b.digest, "|prior"))

    def strong_features(self, ff: FrameFeatures) -> Features | None:
        """The ``[loop]`` front-end's features of a frame, from its stored processing image (memory LRU, then the
        match cache, then computed). Deterministic: a recomputed entry equals the evicted one."""
        with self._strong_lock:
            hit = self._strong.get(ff.digest)
            if hit is not None:
                self._strong.move_to_end(ff.digest)
                return hit
        f = None
        if self.cache is not None:
            f = self.cache.get_features(self.loop_settings, ff.name, ff.digest)
        if f is None:
            if ff.grey is None or ff.proc_scale is None:
                return None
            f = self.loop_extractor.describe(ff.grey, ff.proc_scale, tuple(ff.features.image_size))
            if self.cache is not None:
                self.cache.put_features(self.loop_settings, ff.name, ff.digest, f)
        with self._strong_lock:
            self._strong[ff.digest] = f
            if len(self._strong) > self._strong_cap:
                self._strong.popitem(last=False)
        return f

    def _pair_rng(self, da: str, db: str, tag: str = "") -> np.random.Generator:
        """The MSAC generator of the pair (its own seed: a result never depends on the order pairs are matched)."""
        seed = int.from_bytes(hashlib.blake2b(f"{self.seed}|{da}|{db}{tag}".encode(), digest_size=8).digest(), "little")
        return np.random.default_rng(seed)

    def _match(self, fa: Features, fb: Features, da: str, db: str, settings: str, cfg: Config,
               store: bool = True) -> PairResult:
        if self.cache is not None:
            hit = self.cache.get_pair(settings, da, db, self.seed)
            if hit is not None:
                return hit
        result = match_pair(fa, fb, cfg, rng=self._pair_rng(da, db))
        if self.cache is not None and store:
            self.cache.put_pair(settings, da, db, self.seed, result)
        return result
