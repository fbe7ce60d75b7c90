"""The match cache: every front-end result on disk, so reruns, sweeps and baselines never redo feature work.

Two kinds of record, each keyed by the front-end settings (`gapmap._config.frontend_key` plus the overlap grid):

- the `Features` of a frame, keyed by its name AND a digest of its pixels (a shared ``--cache-dir`` used by
  two surveys that both have a ``frame_00000`` never mixes them up);
- the `PairResult` of a frame pair ``(i, j)``, keyed by digests of the two frames' features and the MSAC seed
  (a pair result is a function of exactly these), so it is valid whatever the frames are called.

Storage: one SQLite database ``<dir>/matches.sqlite`` (WAL journal): each write is an atomic transaction,
several processes (sweep workers) may share it, and a killed run leaves no half-written record. Records are
pickled dicts of their dataclass fields (plain numpy / Python values), rebuilt with the dataclass
constructor, so adding a field with a default to `Features` / `PairResult` keeps old caches readable.

`CachedFrontEnd` is what the mapper and the baselines use: ``features(name, image)`` and ``match(a, b)``
through the cache (or straight through when there is none).
"""

from __future__ import annotations

import dataclasses
import hashlib
import pickle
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

_SCHEMA = 2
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


def _to_record(obj) -> bytes:
    d = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    return pickle.dumps(d, protocol=pickle.HIGHEST_PROTOCOL)


def _from_record(cls, blob: bytes):
    d = pickle.loads(blob)
    names = {f.name for f in dataclasses.fields(cls)}
    obj = cls(**{k: v for k, v in d.items() if k in names})
    if cls is Features:  # tuples come back as tuples already; keep the type exact for equality checks
        object.__setattr__(obj, "image_size", tuple(int(v) for v in obj.image_size))
    return obj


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
            self._db.execute("CREATE TABLE IF NOT EXISTS features (key TEXT PRIMARY KEY, record BLOB)")
            self._db.execute("CREATE TABLE IF NOT EXISTS pairs (key TEXT PRIMARY KEY, record BLOB)")
            self._db.commit()
        except (OSError, sqlite3.Error) as e:
            raise InputError(f"cannot open the match cache in {self.directory}: {e}") from None
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    @staticmethod
    def _hash(*parts: object) -> str:
        return hashlib.blake2b("\x1f".join(map(str, parts)).encode(), digest_size=20).hexdigest()

    def _get(self, table: str, key: str) -> bytes | None:
        with self._lock:
            row = self._db.execute(f"SELECT record FROM {table} WHERE key = ?", (key,)).fetchone()
        if row is None:
            self.misses += 1
            return None
        self.hits += 1
        return row[0]

    def _put(self, table: str, key: str, blob: bytes) -> None:
        with self._lock:
            try:
                self._db.execute(f"INSERT OR REPLACE INTO {table} (key, record) VALUES (?, ?)", (key, blob))
                self._db.commit()
            except sqlite3.Error:  # a full disk or a locked db must not stop a mapping run: the cache is optional
                self._db.rollback()

    def get_features(self, settings: str, name: str, digest: str) -> Features | None:
        blob = self._get("features", self._hash(settings, name, digest))
        return None if blob is None else _from_record(Features, blob)

    def put_features(self, settings: str, name: str, digest: str, features: Features) -> None:
        self._put("features", self._hash(settings, name, digest), _to_record(features))

    def get_pair(self, settings: str, da: str, db: str, seed: int) -> PairResult | None:
        blob = self._get("pairs", self._hash(settings, da, db, seed))
        return None if blob is None else _from_record(PairResult, blob)

    def put_pair(self, settings: str, da: str, db: str, seed: int, result: PairResult) -> None:
        self._put("pairs", self._hash(settings, da, db, seed), _to_record(result))

    def __len__(self) -> int:
        with self._lock:
            return sum(self._db.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0] for t in ("features", "pairs"))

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
        lp = cfg["loop"]
        self.loop_cfg = loop_config(cfg) if lp["second_chance"] else None
        if self.loop_cfg is not None:
            self.loop_settings = settings_key(self.loop_cfg)
            self.loop_extractor = make_extractor(self.loop_cfg)
            self._strong: OrderedDict[str, Features] = OrderedDict()  # LRU: digest -> stronger features
            self._strong_cap = int(lp["cache_frames"])
            self._strong_lock = threading.Lock()  # the mapper's bridge worker (gapmap._bridges) computes them too

    def features(self, name: str, image: np.ndarray) -> FrameFeatures:
        """`FrameFeatures` of ``image`` (looked up by ``name`` and pixel digest, else extracted and stored)."""
        f = None
        if self.cache is not None:
            digest = image_digest(image)
            f = self.cache.get_features(self.settings, name, digest)
        pre = preprocess(image, self.cfg) if (f is None or self.loop_cfg is not None) else None
        if f is None:
            f = self.extractor.describe(*pre)
            if self.cache is not None:
                self.cache.put_features(self.settings, name, digest, f)
        if self.loop_cfg is None:
            return FrameFeatures(name, f, features_digest(f))
        # raw, not PNG: encoding costs 1.5-4 ms a frame, the raw image 49 KB at 256x192
        return FrameFeatures(name, f, features_digest(f), np.ascontiguousarray(pre[0]), tuple(float(v) for v in pre[1]))

    def match(self, a: FrameFeatures, b: FrameFeatures) -> PairResult:
        """`PairResult` of the pair ``(a, b)``: ``params`` is ``aHb`` (maps frame b into frame a)."""
        return self._match(a.features, b.features, a.digest, b.digest, self.settings, self.cfg)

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

    def _match(self, fa: Features, fb: Features, da: str, db: str, settings: str, cfg: Config) -> PairResult:
        if self.cache is not None:
            hit = self.cache.get_pair(settings, da, db, self.seed)
            if hit is not None:
                return hit
        result = match_pair(fa, fb, cfg, rng=self._pair_rng(da, db))
        if self.cache is not None:
            self.cache.put_pair(settings, da, db, self.seed, result)
        return result
