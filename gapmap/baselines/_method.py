"""What a comparison method is: a name, a one-line description and a function from a survey to an `Outcome`."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from .._cache import CachedFrontEnd
from .._config import Config
from .._records import MapResult
from ._pairs import PairSet


@dataclass
class Outcome:
    """What a method returns: ``result`` (written like ``gapmap run``'s own), and for the whole-survey methods
    ``pairs`` (every attempt, with the inlier correspondences: ``correspondences.npz``) and ``similarity``
    (``(N, N)``, the similarity-matrix method: ``similarity.npy`` / ``.png``)."""

    result: MapResult
    pairs: PairSet | None = None
    similarity: np.ndarray | None = None


@dataclass(frozen=True)
class Baseline:
    """A comparison method of the paper, ``gapmap baseline NAME``.

    ``run(frames, cfg, frontend, workers) -> Outcome``: ``frames`` yields `gapmap.io.Frame` (index, name, image)
    in acquisition order and lists the frames it could not read in ``frames.skipped``; ``frontend`` is a
    `CachedFrontEnd` (``features(name, image)``, ``match(a, b)`` -> ``aHb``); ``workers``: processes matching
    pairs (None: ``offline.workers``; ignored by a method that matches as it reads). ``check(cfg, workers)``
    refuses bad settings before the output folder is touched. ``files``: outputs beyond ``gapmap run``'s.
    """

    name: str
    summary: str
    run: Callable[[Iterable, Config, CachedFrontEnd, int | None], Outcome]
    check: Callable[[Config, int | None], object] = lambda cfg, workers: None
    files: tuple[str, ...] = field(default=())
