"""Video keyframes: only a frame that adds coverage enters the map; the others are tracked against the last keyframe.

Why: video frames at 25-30 fps overlap 95-99 %; mapping each one makes a state, a loop search and a similarity-bank
entry of frames that add nothing, and an hour of video (108,000 frames) would not fit in memory. Here every frame
is tracked against the last keyframe only: the optical flow of the keyframe's corners (`features.track_similarity`,
~3 ms at 256x144; ``keyframes.tracker = "flow"``), and where the flow does not hold, the front-end's descriptor
match (`CachedFrontEnd.match`, ~20 ms). The mapper
(`OnlineMapper.add_frame`) sees only the keyframes, as if they were the survey: its consecutive pair is then
(last keyframe, new keyframe), and everything the paper does with a failed consecutive match (a virtual link, the
loop search, the correction that later drops the link) works unchanged.

The decision (`decide`, pure) over the frames since the last keyframe (``pending``, in input order):

- a tracked frame whose overlap with the last keyframe (`coverage_overlap`: the area fraction of the frame inside
  the keyframe, from the match) is below ``keyframes.max_overlap`` opens the WINDOW; it closes after ``keyframes.window`` tracked frames,
  or at a frame overlapping less than ``keyframes.min_overlap``, or at the end of the input; the SHARPEST tracked
  frame of the window (`sharpness`: variance of the Laplacian at the processing resolution) becomes the keyframe
  (reason ``coverage``), so a blurred frame gives way to a sharper neighbour;
- ``keyframes.lost_frames`` consecutive frames that fail to track: the fallback. When some frame since the last
  keyframe tracked, the window's sharpest (else the last tracked frame) becomes a keyframe (``fallback``) and the
  failed frames are tracked again against it; when none did (a gap in the video), the sharpest of the failed frames
  enters the map (``lost``): its consecutive match fails in the mapper, which adds the virtual link and searches
  for loops as the paper does, and later loop closures can join it; unless that frame is blurred (sharpness
  below ``keyframes.lost_sharpness`` of the last keyframe's): a run of blurred frames is not a gap, the frames
  after it usually track again, and a blurred frame in the map would be a piece nothing can join, so `decide`
  waits, up to ``5 x lost_frames`` failed frames. A single failed frame between frames that track (motion blur)
  is left out (``untracked``).

After a new keyframe the frames after it are tracked again against it (`KeyframeSelector`), so the state at any
moment is a function of the last keyframe and the frames after it: a resumed run, which replays the frames after
the last settled one, reproduces an uninterrupted run. Memory: a pending frame keeps its image and features only
while it can still become a keyframe (the window, the last tracked frame, the failed frames of the current run):
at most a few frames, whatever the length of the input; a settled frame keeps nothing, and the match cache stores
only the keyframes' features and pairs (a tracked frame's would grow it by ~15 KB a frame).

``keyframes.mode``: ``auto`` (on for video and bags, off for folders of stills), ``on``, ``off``. Off, `PassThrough`
maps every frame as before. ``keyframes.track_rate`` (off by default): a video file is read at about that many
frames a second (`stride_video`: 15 reads every 2nd of 30 fps; the frames between are decoded, never converted or
tracked).
"""

from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple

import cv2
import numpy as np

from ._errors import InputError
from ._mapper_steps import checked_frame
from .features import anchor_points, downscale, preprocess, track_similarity

TRACKED, FAILED, REJECTED = "tracked", "failed", "rejected"
REASONS = ("first", "coverage", "fallback", "lost")
_UNTRACKED_LISTED = 100  # the report lists the first untracked frames' input indices, not all of them
_LOST_WAIT = 5  # x lost_frames: the longest run of blurred failed frames waited through before one enters


class KeyframeParams(NamedTuple):
    mode: str = "auto"
    max_overlap: float = 0.8
    min_overlap: float = 0.6
    window: int = 5
    lost_frames: int = 3
    tracker: str = "flow"
    lost_sharpness: float = 0.5
    track_rate: float = 0.0

    @classmethod
    def from_config(cls, cfg) -> "KeyframeParams":
        k = cfg["keyframes"]
        return cls(str(k["mode"]), float(k["max_overlap"]), float(k["min_overlap"]), int(k["window"]),
                   int(k["lost_frames"]), str(k["tracker"]), float(k["lost_sharpness"]), float(k["track_rate"]))

    def track_every(self, fps: float | None, every: int = 1) -> int:
        """Every how many frames of a video read at ``every`` (``--every``) of its ``fps`` are tracked: about
        ``track_rate`` a second (1: all; a rate of 0 or an unknown frame rate: all)."""
        if not (self.track_rate and fps and fps > 0):
            return 1
        return max(1, round(fps / every / self.track_rate))

    def enabled_for(self, kind: str) -> bool:
        """Whether keyframes run for an input of ``kind`` (`FrameSource.kind`: ``images`` and a ``follow`` folder are stills)."""
        return self.mode == "on" or (self.mode == "auto" and kind not in ("images", "follow"))


def sharpness(image: np.ndarray, scale: float) -> float:
    """Variance of the Laplacian of ``image`` (grey or BGR, any size) resized by ``scale`` (processing px per
    original px, `Features.scale`): at the resolution the features see, so noise the front-end never sees does
    not count as detail. Larger is sharper; only compared between neighbouring frames of one input."""
    img = np.asarray(image)
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 and img.shape[2] == 3 else img.reshape(img.shape[:2])
    h, w = grey.shape
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    small = cv2.resize(grey, size, interpolation=cv2.INTER_AREA) if size != (w, h) else grey
    return float(cv2.Laplacian(small.astype(np.float32), cv2.CV_32F).var())


def coverage_overlap(params: np.ndarray, width: int, height: int) -> float:
    """Area fraction of frame j inside frame i for ``params = iHj`` (`PairResult.params`), both ``width x height``:
    the exact polygon intersection of the frames' outlines (pixel edges, ``-0.5 .. w - 0.5``). The matcher's
    `PairResult.overlap` counts a 10 x 10 grid (steps of 0.1, and low: 0.72 for a true 0.88), too coarse to space
    keyframes by."""
    from .geometry import host

    rect = np.array([[-0.5, -0.5], [width - 0.5, -0.5], [width - 0.5, height - 0.5], [-0.5, height - 0.5]])
    quad = host.transform_points(np.asarray(params, np.float64), rect)
    area, _ = cv2.intersectConvexConvex(rect.astype(np.float32), quad.astype(np.float32))
    whole = abs(cv2.contourArea(quad.astype(np.float32)))
    return float(np.clip(area / whole, 0.0, 1.0)) if whole > 0 else 0.0


def _sharpest(positions: list[int], sharp) -> int:
    return max(positions, key=lambda i: (sharp[i], i))  # a tie goes to the later frame (more coverage)


def decide(states, overlaps, sharp, p: KeyframeParams, final: bool = False,
           key_sharp: float | None = None) -> tuple[int, str] | None:
    """Which pending frame becomes the next keyframe now, and why (module docstring), or None (wait).

    ``states [n]``: ``tracked`` / ``failed`` / ``rejected`` (ignored: unusable frames) of the frames since the last
    keyframe, in input order; ``overlaps [n]``: each tracked frame's overlap with the last keyframe; ``sharp [n]``:
    `sharpness`; ``final``: the input has ended (an open window closes); ``key_sharp``: the last keyframe's
    `sharpness` (None: unknown). Returns ``(position in pending, reason)``.
    """
    live, tracked, tail, start = _candidates(states, overlaps, sharp, p, key_sharp)
    window = [] if start is None else [i for i in tracked if i >= start]
    if len(tail) >= p.lost_frames:
        if tracked:
            return (_sharpest(window, sharp) if window else tracked[-1]), "fallback"
        best = _sharpest(tail, sharp)
        # a run of blurred frames is not a gap: wait for a sharp frame (it may track again), up to a limit
        if not _blurred(sharp[best], p, key_sharp) or len(tail) >= _LOST_WAIT * p.lost_frames or final:
            return best, "lost"
        return None
    if window and (final or len(window) >= p.window or (not tail and overlaps[live[-1]] < p.min_overlap)):
        return _sharpest(window, sharp), "coverage"
    return None


def _blurred(sharp: float, p: KeyframeParams, key_sharp: float | None) -> bool:
    return key_sharp is not None and sharp < p.lost_sharpness * key_sharp


def _candidates(states, overlaps, sharp, p: KeyframeParams, key_sharp):
    """``(live, tracked, tail, start)`` of `decide`: the usable frames; those tracked and not blurred (the only
    keyframe candidates besides a lost frame); the frames since the last of them (failed, or tracked but
    blurred: they count as failures); where the window opens (None: not open)."""
    live = [i for i, s in enumerate(states) if s != REJECTED]
    tracked = [i for i in live if states[i] == TRACKED and not _blurred(sharp[i], p, key_sharp)]
    after = tracked[-1] if tracked else -1
    tail = [i for i in live if i > after][::-1]
    start = next((i for i in tracked if overlaps[i] < p.max_overlap), None)
    return live, tracked, tail, start


@dataclasses.dataclass
class Pending:
    """A frame since the last keyframe: its input place, its image and features while it may still be promoted,
    its tracking outcome against the last keyframe."""

    index: int
    name: str
    time_s: float | None
    frame: object | None       # the `gapmap.io.Frame` (or `DeferredFrame`: undistorted only if it is mapped)
    ff: object | None          # `FrameFeatures`, when it was matched by descriptors
    sharp: float = 0.0
    state: str = FAILED
    overlap: float = 0.0
    reason: str = ""           # why it was rejected
    small: tuple | None = None  # `features.downscale` of the image (grey, (fx, fy), (W, H))
    exact: bool = True         # ``small`` is the mapper's own (not the reader's `tracking_image`): its features may be offered
    grey: np.ndarray | None = None  # its processing frame (`features.preprocess`), for the optical flow
    params: np.ndarray | None = None  # ``iHj`` from the last keyframe, when tracked
    by: str = ""               # how it was last tracked: flow | descriptors

    @property
    def image(self) -> np.ndarray | None:
        return None if self.frame is None else self.frame.image


class Settled(NamedTuple):
    """A frame whose fate is decided: ``fate`` ``keyframe`` (``report``: the mapper's `FrameReport`, ``reason``: one
    of `REASONS`), ``tracked``, ``untracked`` (failed to track and left out) or ``rejected`` (``reason``: why)."""

    index: int
    name: str
    time_s: float | None
    fate: str
    reason: str = ""
    report: object | None = None


def _counts() -> dict:
    return dict(frames=0, keyframes=0, tracked=0, untracked=0, rejected=0, sharper_than_latest=0,
                **{f"reason_{r}": 0 for r in REASONS}, tracking_s=0.0, untracked_frames=[], by_flow=0,
                by_descriptors=0)


class PassThrough:
    """Keyframes off: every frame is mapped (the mapper's `InputError` makes it ``rejected``)."""

    enabled = False

    def __init__(self, mapper):
        self.mapper = mapper
        self.counts = _counts()

    @property
    def unmapped(self) -> int:
        return 0

    def push(self, fr) -> list[Settled]:
        try:
            r = self.mapper.add_frame(fr.image, fr.name)
        except InputError as e:
            return [Settled(int(fr.index), fr.name, fr.time_s, "rejected", str(e))]
        return [Settled(int(fr.index), fr.name, fr.time_s, "keyframe", "", r)]

    def flush(self) -> list[Settled]:
        return []

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, d) -> None:
        pass

    def summary(self) -> dict:
        return {"enabled": False}


class KeyframeSelector(PassThrough):
    """The stateful side of `decide`: tracks each frame against the mapper's last frame (its last keyframe), maps
    the frames `decide` promotes (`OnlineMapper.add_frame`), and returns the frames it settles, in input order
    (`Settled`; a frame is settled once nothing later can change its fate). ``params``: default the mapper's
    ``[keyframes]`` settings.

    From Python, frames of a live camera: ``sel = KeyframeSelector(mapper)``; ``for fr in frames: sel.push(fr)``
    (``fr``: a `gapmap.io.Frame`, or anything with ``index, name, image, time_s``); ``sel.flush()`` at the end,
    then ``mapper.finish()``. It tracks every frame it is given: `gapmap run` gives it every `track_every`-th
    frame of a video file (`stride_video`); ``open_frames(video, every=k)`` does the same.
    """

    enabled = True

    def __init__(self, mapper, params: KeyframeParams | None = None):
        super().__init__(mapper)
        self.params = KeyframeParams.from_config(mapper.cfg) if params is None else params
        self.pending: list[Pending] = []
        self._anchor: tuple[object, np.ndarray] | None = None  # (last keyframe's FrameFeatures, its corners)
        self._settled_params: np.ndarray | None = None  # ``iHj`` of the latest settled tracked frame since the keyframe
        self._key_sharp: float | None = None  # the last keyframe's `sharpness`
        self.track_every = 1  # frames of the input per tracked frame (`KeyframeParams.track_every`; set by the run)

    @property
    def unmapped(self) -> int:
        """Settled frames that are not states: tracked or left out."""
        return self.counts["tracked"] + self.counts["untracked"]

    def push(self, fr) -> list[Settled]:
        if self.mapper.n == 0 and not self.pending:
            p = Pending(int(fr.index), fr.name, fr.time_s, fr, None)
            return self._map(p, "first")
        return self._feed(self._track(Pending(int(fr.index), fr.name, fr.time_s, fr, None)))

    def flush(self) -> list[Settled]:
        """The input has ended: an open window gives its keyframe, the rest is settled."""
        out: list[Settled] = []
        while True:
            act = self._decide(final=True)
            if act is None:
                break
            out += self._promote(*act)
        out += self._settle(len(self.pending))
        return out

    # -------------------------------------------------------------------------------------------- inside
    def _decide(self, final: bool = False):
        ps = self.pending
        return decide([p.state for p in ps], [p.overlap for p in ps], [p.sharp for p in ps], self.params, final,
                      self._key_sharp)

    def _track(self, p: Pending) -> Pending:
        """``p`` matched with the last keyframe (its features extracted first, once)."""
        t = time.perf_counter()
        try:
            with self.mapper.bridges.cores():  # one numba thread fewer while the mapper's bridge worker holds a core
                self._match_last(p)
        except InputError as e:
            p.state, p.reason, p.frame, p.ff = REJECTED, str(e), None, None
        self.counts["tracking_s"] += time.perf_counter() - t
        return p

    def _match_last(self, p: Pending) -> None:
        """Optical flow from the last keyframe's corners (``tracker = "flow"``, when its processing frame is kept),
        else, or when the flow does not hold, the front-end's descriptor match (`CachedFrontEnd.match`)."""
        m = self.mapper
        if p.small is None:
            ready = getattr(p.frame, "small", None)  # made by the reader thread (`tracking_image`)
            if ready is not None:
                checked_frame(m, p.frame.raw, p.name)
                p.small, p.exact, p.sharp, p.grey = ready.small, False, ready.sharp, ready.grey
            else:
                _, img, _ = checked_frame(m, p.image, p.name)
                p.small = downscale(img, m.cfg)  # the 1080p frame converted and resized once, for all of it
                p.sharp = sharpness(p.small[0], 1.0)
        last = m.frames[-1]
        w, h = m.image_size
        if self.params.tracker == "flow" and last.grey is not None:
            if p.grey is None:
                p.grey = preprocess(None, m.cfg, small=p.small)[0]
            got = track_similarity(last.grey, self._corners(last), last.proc_scale, p.grey, p.small[1],
                                   guess=self._guess())
            p.by = "flow"
            if got is not None:
                p.state, p.params, p.overlap = TRACKED, got[0], coverage_overlap(got[0], int(w), int(h))
                return
            if _blurred(p.sharp, self.params, self._key_sharp):  # never a candidate: descriptors would not change that
                p.state, p.params, p.overlap = FAILED, None, 0.0
                return
        if p.ff is None:
            # a keyframe's are stored when mapped; a deferred frame is not undistorted for them (``small`` is used)
            p.ff = m.frontend.features(p.name, p.image if p.exact else None, store=False, small=p.small)
        r = m.frontend.match(last, p.ff, store=False)
        p.by = "descriptors"
        p.state, p.params = (TRACKED, np.asarray(r.params, np.float64)) if r.success else (FAILED, None)
        p.overlap = coverage_overlap(r.params, int(w), int(h)) if r.success else 0.0

    def _corners(self, last) -> np.ndarray:
        """The last keyframe's corners, found once per keyframe (from its kept processing frame: a resumed run
        finds the same)."""
        if self._anchor is None or self._anchor[0] is not last:
            self._anchor = (last, anchor_points(last.grey))
        return self._anchor[1]

    def _guess(self) -> np.ndarray | None:
        """``iHj`` of the latest tracked frame since the last keyframe, pending or settled: where the flow of the
        next frame starts (kept in the checkpoint, so a resumed run starts each flow where the uninterrupted one
        did)."""
        return next((q.params for q in reversed(self.pending) if q.state == TRACKED and q.params is not None),
                    self._settled_params)

    def _feed(self, p: Pending) -> list[Settled]:
        self.pending.append(p)
        act = self._decide()
        if act is None:
            return self._prune()
        return self._promote(*act)

    def _promote(self, pos: int, reason: str) -> list[Settled]:
        """Pending frame ``pos`` becomes a keyframe; the frames before it are settled, those after it tracked
        again against it."""
        ps = self.pending
        if reason == "coverage" and pos != max(i for i, q in enumerate(ps) if q.state == TRACKED):
            self.counts["sharper_than_latest"] += 1
        out = self._settle(pos)
        chosen, rest = self.pending[0], self.pending[1:]
        self.pending = []
        out += self._map(chosen, reason)
        for q in rest:
            if q.state != REJECTED:
                q = self._track(q)
            out += self._feed(q)
        return out

    def _map(self, p: Pending, reason: str) -> list[Settled]:
        if p.ff is not None and p.exact:  # its features, extracted when it was tracked, are the mapper's
            self.mapper.frontend.offer(p.image, p.ff)
        try:
            r = self.mapper.add_frame(p.image, p.name)
        except InputError as e:
            self.counts["frames"] += 1
            self.counts["rejected"] += 1
            return [Settled(p.index, p.name, p.time_s, "rejected", str(e))]
        self._settled_params = None  # the next frames are tracked from this keyframe
        self._key_sharp = p.sharp if p.small is not None else self._sharpness_of(p)
        self.counts["frames"] += 1
        self.counts["keyframes"] += 1
        if p.by:
            self.counts[f"by_{p.by}"] += 1
        self.counts[f"reason_{reason}"] += 1
        return [Settled(p.index, p.name, p.time_s, "keyframe", reason, r)]

    def _prune(self) -> list[Settled]:
        """Settle the frames that can no longer become a keyframe: those before the open window, else before the
        last tracked (sharp) frame, the fallback's. With none (a gap, or a run of blurred frames `decide` waits
        through) the failed frames stay: at most ``5 x lost_frames``."""
        ps = self.pending
        _, tracked, _, start = _candidates([q.state for q in ps], [q.overlap for q in ps], [q.sharp for q in ps],
                                           self.params, self._key_sharp)
        return self._settle(start if start is not None else (tracked[-1] if tracked else 0))

    def _sharpness_of(self, p: Pending) -> float:
        """`sharpness` of a frame that was mapped untracked (the first one)."""
        ready = getattr(p.frame, "small", None)
        return ready.sharp if ready is not None else sharpness(downscale(p.image, self.mapper.cfg)[0], 1.0)

    def _settle(self, upto: int) -> list[Settled]:
        """The first ``upto`` pending frames leave: tracked, untracked or rejected (their image and features go)."""
        out = []
        c = self.counts
        for q in self.pending[:upto]:
            fate = {TRACKED: "tracked", FAILED: "untracked", REJECTED: "rejected"}[q.state]
            c["frames"] += 1
            c[fate] += 1
            if q.by:
                c[f"by_{q.by}"] += 1
            if q.state == TRACKED and q.params is not None:
                self._settled_params = q.params
            if fate == "untracked" and len(c["untracked_frames"]) < _UNTRACKED_LISTED:
                c["untracked_frames"].append(q.index)
            out.append(Settled(q.index, q.name, q.time_s, fate, q.reason))
        del self.pending[:upto]
        return out

    # ---------------------------------------------------------------------------------------- checkpoint
    def state_dict(self) -> dict:
        """The counts of the settled frames and where the next flow starts (the pending frames are replayed on
        resume: module docstring)."""
        d = {k: (list(v) if isinstance(v, list) else v) for k, v in self.counts.items()}
        d["guess"] = None if self._settled_params is None else [float(v) for v in self._settled_params]
        d["key_sharp"] = self._key_sharp
        return d

    def load_state_dict(self, d) -> None:
        d = dict(d or {})
        guess, key_sharp = d.pop("guess", None), d.pop("key_sharp", None)
        self._key_sharp = None if key_sharp is None else float(key_sharp)
        if d:
            self.counts = _counts() | {k: (list(v) if isinstance(v, list) else v) for k, v in d.items()}
        self._settled_params = None if guess is None else np.asarray(guess, np.float64)
        self.pending = []

    def summary(self) -> dict:
        """What ``report.json`` says under ``keyframes``."""
        c = self.counts
        return {"enabled": True, "frames_read": c["frames"], "keyframes": c["keyframes"], "tracked": c["tracked"],
                "untracked": c["untracked"], "rejected": c["rejected"],
                "reasons": {r: c[f"reason_{r}"] for r in REASONS},
                "sharper_than_latest": c["sharper_than_latest"], "untracked_frames": list(c["untracked_frames"]),
                "matched_by": {"flow": c["by_flow"], "descriptors": c["by_descriptors"]},
                "tracking_s": round(float(c["tracking_s"]), 3), "track_every": int(self.track_every),
                "settings": self.params._asdict()}


class Prepared(NamedTuple):
    """A calibrated video frame as tracking sees it (`tracking_image`): ``small`` the `features.downscale` tuple
    ``(grey, (fx, fy), (W, H))`` undistorted at that size, ``sharp`` its `sharpness`, ``grey`` its processing
    frame (`features.preprocess`; None unless ``keyframes.tracker = "flow"``)."""

    small: tuple
    sharp: float
    grey: np.ndarray | None


def tracking_image(cfg):
    """``small(raw, undistorter) -> Prepared`` for `FrameSource.prepare_with`: a calibrated video frame as tracking
    sees it, made in the reader thread from the frame as decoded: downscaled (`features.downscale` by halving),
    then undistorted at that size (`Undistorter.downscaled`), ~0.6 ms instead of ~14 ms at 1080p; its sharpness and
    processing frame too (pure functions of it, ~1.5 ms: off the mapping thread, which tracks it against the last
    keyframe). Only the overlap that spaces the keyframes comes from it; a keyframe's features come from its
    undistorted full frame, as every frame's did."""
    flow = KeyframeParams.from_config(cfg).tracker == "flow"

    def small(raw: np.ndarray, undistort) -> Prepared:
        grey, f, size = downscale(raw, cfg, halving=True)
        made = (undistort.downscaled(grey, size), f, size)
        return Prepared(made, sharpness(made[0], 1.0), preprocess(None, cfg, small=made)[0] if flow else None)

    return small


def stride_video(source, cfg, every: int) -> None:
    """A video file with keyframes on and ``keyframes.track_rate`` set is read at every `KeyframeParams.track_every`
    x ``every`` frames: the frames between are decoded (the codec needs them) but not converted, tracked or counted
    (``report.json``: ``keyframes.track_every``). At 15 a second a 30 fps survey's flow follows 2 frames of motion
    (~4 px at 256x144), well inside what it holds; a keyframe window of 5 tracked frames then spans 10 frames."""
    p = KeyframeParams.from_config(cfg)
    if source.kind == "video" and p.enabled_for(source.kind):  # a file: live inputs have kinds of their own
        source.every = int(every) * p.track_every(getattr(source, "fps", None), int(every))


def frame_feed(cfg, kind: str, mapper) -> PassThrough:
    """The frame feed of a run: `KeyframeSelector` when keyframes are on for an input of ``kind``, else `PassThrough`."""
    p = KeyframeParams.from_config(cfg)
    return KeyframeSelector(mapper, p) if p.enabled_for(kind) else PassThrough(mapper)
