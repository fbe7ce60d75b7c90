"""Survey trajectories: presets and lawnmower paths with heading noise, 180-degree turns, altitude changes
and jumps.

A camera pose is ``[s, theta, cx, cy]`` in TEXTURE pixels: the frame centre lies at ``(cx, cy)``, ``s`` is
texture pixels per frame pixel (altitude), ``theta`` the rotation of the frame axes. `pose_matrices`
turns poses into ``G_i`` (frame i pixels -> texture pixels); the ground truth is ``H_i = inv(G_0) G_i``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..geometry import host
from ._overlap import components, footprints, intersection_area, overlapping_pairs, polygon_area


@dataclasses.dataclass(frozen=True)
class Preset:
    """A named survey scenario. Lengths are fractions of the frame (``step`` of its height,
    ``spacing`` of its width); counts are exact targets except where the geometry says otherwise."""

    frames: int
    jumps: int               # consecutive pairs made >= jump_diagonals frame diagonals apart (frames removed)
    blurred: int             # frames ruined by strong motion blur
    low_texture: int         # frames with almost no texture (turbid water, bare sand)
    step: float              # along-track advance per frame / frame height
    spacing: float           # distance between lawnmower tracks / frame width
    track_frames: int        # frames per straight track
    turn_frames: int = 3     # frames in each 180-degree turn
    transects: int = 1       # >1: unconnected groups of tracks that never overlap
    tracks_per_transect: int = 0   # 0: as many as the frame count needs
    heading_noise_deg: float = 3.0
    altitude_std: float = 0.08     # log-scale spread of the altitude between tracks
    description: str = ""
    cut_tracks: tuple[int, ...] = ()  # the track of each cut (one per jump); () = spread over the tracks used
    min_loop_overlap: float = 0.0  # redraw until the footprint pairs overlapping >= this fraction connect all
    image_size: tuple[int, int] | None = None  # (w, h) original px when the caller gives none (None: 512x384)


PRESETS: dict[str, Preset] = {
    # Track 0 complete; one jump in track 1 (track 0 covers both sides: closable at once) and one in track 2
    # (inside the part track 1 covers); rows overlap 50 %, so every gap closes by loops of >= 40 % overlap.
    "tiny": Preset(36, 2, 1, 1, 0.3, 0.5, 16, cut_tracks=(1, 2), min_loop_overlap=0.4,
                   description="fast test/demo survey: 3 tracks, 2 jumps, each closable by a loop at once"),
    # Tracks at ~30 % side overlap, as real lawnmower surveys have: the segments after the jumps can only be
    # re-attached through side pairs overlapping 20-35 % (shown by `gapmap demo`).
    "demo": Preset(100, 3, 2, 1, 0.3, 0.7, 24, altitude_std=0.04, min_loop_overlap=0.2,
                   description="~100 frames, ~30 % side overlap, 3 gaps only side pairs can bridge"),
    "dense": Preset(245, 6, 3, 2, 0.18, 0.4, 40, 4, description="paper Dataset 1: dense, 6 large jumps"),
    "large": Preset(1011, 4, 8, 4, 0.3, 0.6, 70, 4, description="paper Dataset 2: 1011 frames, 4 jumps"),
    # Sparse along track (consecutive frames overlap ~50 %) but tracks half a frame width apart, so every jump
    # and every lost consecutive link can be bridged by a side pair overlapping >= 40 % (at 0.8 the sides
    # overlapped ~20 %: too little to match, and AGA left 25 parts).
    "sparse": Preset(493, 15, 4, 2, 0.5, 0.5, 40, min_loop_overlap=0.4,
                     description="paper Dataset 3: sparse, ~15 non-overlapping pairs"),
    # Lawnmower tracks at ~30 % side overlap (spacing 0.7 of the frame width) with 6 jumps inside tracks: the
    # segment after a jump can only be re-attached through side pairs overlapping 20-35 %, the case real
    # surveys have and the generous presets above hide. Redrawn until the pairs overlapping
    # >= 20 % connect every frame.
    "sidelap": Preset(200, 6, 3, 1, 0.3, 0.7, 30, altitude_std=0.04, min_loop_overlap=0.2,
                      description="~30 % side overlap, 6 jumps bridged only by 20-35 % side pairs"),
    # The same at a size that fits a 1920x1080 seabed photograph (--source) at 256x192 frames without
    # upsampling it (an upsampled photograph has no texture left at frame scale): 5 tracks, 3 jumps.
    "sidelap_scene": Preset(100, 3, 2, 1, 0.3, 0.7, 20, altitude_std=0.04, min_loop_overlap=0.2,
                            description="sidelap sized for a 1920x1080 --source texture at 256x192: 3 jumps"),
    "transects": Preset(92, 0, 1, 0, 0.3, 0.55, 22, transects=2, tracks_per_transect=2,
                        description="paper Dataset 4: two unconnected transects"),
    # The benchmark survey of a whole dive: 10,000 frames of 256x192 on a ~30 % side-overlap lawnmower, 58
    # tracks of 170 frames (a roughly square area, ~10,000 x 11,000 texture px: made lazily in tiles), gaps at the
    # rate of `sidelap` (a jump every ~500 frames, 1 % blurred, 0.5 % textureless).
    "dive": Preset(10_000, 20, 100, 50, 0.3, 0.7, 170, altitude_std=0.04, min_loop_overlap=0.2, image_size=(256, 192),
                   description="a whole dive: 10,000 frames of 256x192, ~30 % side overlap, 20 jumps"),
}


def pose_matrices(poses: np.ndarray, width: int, height: int) -> np.ndarray:
    """``(N, 4)`` poses ``[s, theta, cx, cy]`` -> ``(N, 3, 3)`` ``G_i`` mapping frame pixels to texture pixels."""
    s, t, cx, cy = np.asarray(poses, np.float64).T
    c0 = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
    G = np.zeros((len(s), 3, 3))
    G[:, 0, 0], G[:, 0, 1] = s * np.cos(t), -s * np.sin(t)
    G[:, 1, 0], G[:, 1, 1] = s * np.sin(t), s * np.cos(t)
    G[:, :2, 2] = np.stack([cx, cy], 1) - np.einsum("nij,j->ni", G[:, :2, :2], c0)
    G[:, 2, 2] = 1.0
    return G


def _lawnmower(rng: np.random.Generator, n: int, p: Preset, width: int, height: int,
               n_tracks: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(n, 4)`` continuous lawnmower poses (tracks along +x / -x, turns of 180 degrees between them)
    and ``(n,)`` the track of each pose (-1 in turns)."""
    step, spacing = p.step * height, p.spacing * width
    length = (p.track_frames - 1) * step
    poses, labels = [], []
    track = 0
    heading_noise = 0.0
    lateral = 0.0
    alt_prev = 1.0
    while len(poses) < n and (n_tracks is None or track < n_tracks):
        direction = 1.0 if track % 2 == 0 else -1.0
        y0 = track * spacing
        x_start = 0.0 if direction > 0 else length
        # Altitude: a new level per track, reached smoothly over its first frames.
        alt = float(np.exp(rng.normal(0.0, p.altitude_std)))
        x = x_start
        for k in range(p.track_frames):
            if len(poses) >= n:
                break
            heading_noise = 0.8 * heading_noise + rng.normal(0.0, np.radians(p.heading_noise_deg))
            lateral = 0.9 * lateral + rng.normal(0.0, 0.01 * width)
            w = min(1.0, k / 6.0)
            s = alt_prev * (1 - w) + alt * w
            if k:
                x += direction * step * (1.0 + rng.normal(0.0, 0.05))
            phi = 0.0 if direction > 0 else np.pi  # travel direction in texture axes (y down)
            # The camera looks down with the image "up" (-y of the frame) along the travel direction.
            poses.append((s, phi + np.pi / 2 + heading_noise, x, y0 + lateral))
            labels.append(track)
        alt_prev = alt
        if n_tracks is not None and track == n_tracks - 1:
            break
        # 180-degree turn: a half circle of diameter `spacing` beyond the end of the track.
        x_end = length if direction > 0 else 0.0
        for k in range(1, p.turn_frames + 1):
            if len(poses) >= n:
                break
            a = np.pi * k / (p.turn_frames + 1)
            x = x_end + direction * 0.5 * spacing * np.sin(a)
            y = y0 + 0.5 * spacing * (1 - np.cos(a))
            phi = (0.0 if direction > 0 else np.pi) + a
            poses.append((alt, phi + np.pi / 2 + heading_noise, x, y + lateral))
            labels.append(-1)
        track += 1
    return np.asarray(poses, np.float64), np.asarray(labels, np.int64)


def _far_apart(a: np.ndarray, b: np.ndarray, width: int, height: int, diagonals: float) -> bool:
    """Poses ``a`` and ``b`` are >= ``diagonals`` frame diagonals apart and their footprints are disjoint."""
    diag = np.hypot(width, height) * max(a[0], b[0])
    if np.hypot(a[2] - b[2], a[3] - b[3]) < diagonals * diag:
        return False
    quads = footprints(host.from_matrix(pose_matrices(np.stack([a, b]), width, height)), width, height)
    return intersection_area(quads[0], quads[1]) == 0.0


def generate_poses(rng: np.random.Generator, p: Preset, n_frames: int, width: int, height: int,
                   jump_diagonals: float = 1.5) -> tuple[np.ndarray, list[int]]:
    """``(n_frames, 4)`` survey poses in texture pixels (origin arbitrary) and the jump indices.

    Jumps are made as the paper made them: frames are removed from a continuous survey until the
    frames either side of the cut are ``jump_diagonals`` frame diagonals apart and do not overlap.
    """
    if p.transects > 1:
        sizes = [n_frames // p.transects + (1 if m < n_frames % p.transects else 0) for m in range(p.transects)]
        groups, jumps, offset = [], [], 0.0
        for m, size in enumerate(sizes):
            g, _ = generate_poses(rng, dataclasses.replace(p, transects=1), size, width, height, jump_diagonals)
            g = g.copy()
            g[:, 3] += offset - g[:, 3].min()
            # The next transect starts beyond this one's lateral extent plus the jump distance.
            offset = g[:, 3].max() + (jump_diagonals + 1.0) * np.hypot(width, height) * g[:, 0].max()
            if m:
                jumps.append(sum(sizes[:m]))
            groups.append(g)
        return np.concatenate(groups), jumps

    # A cut can disconnect the survey (cuts in neighbouring tracks side by side): draw again, seeded.
    for _ in range(12):  # rarely needs more than two; a survey too short to reconnect keeps the last draw
        poses, jumps = _cut_lawnmower(rng, p, n_frames, width, height, jump_diagonals)
        quads = footprints(host.from_matrix(pose_matrices(poses, width, height)), width, height)
        if overlap_components(quads, p.min_loop_overlap).max() == 0:
            break
    return poses, jumps


def overlap_components(quads: np.ndarray, min_overlap: float = 0.0) -> np.ndarray:
    """``(N,)`` component labels of the footprints ``quads (N, 4, 2)`` linked by pairs ``i < j`` whose
    intersection covers more than 0 and at least ``min_overlap`` of frame j's area (true_pairs.csv's
    ``overlap``)."""
    pairs, areas = overlapping_pairs(quads)
    if len(pairs) and min_overlap > 0:
        frame_area = np.array([polygon_area(q) for q in quads])
        pairs = pairs[areas >= min_overlap * frame_area[pairs[:, 1]]]
    return components(len(quads), pairs)


def _cut_lawnmower(rng: np.random.Generator, p: Preset, n_frames: int, width: int, height: int,
                   jump_diagonals: float) -> tuple[np.ndarray, list[int]]:
    """One draw of a connected-by-design lawnmower with ``p.jumps`` cuts (see `generate_poses`)."""
    diag = np.hypot(width, height)
    need = int(np.ceil(jump_diagonals * diag * 1.2 / (p.step * height))) + 1  # frames a jump skips
    per_track = p.track_frames + p.turn_frames
    n_path = n_frames + need * p.jumps + 2 * per_track
    n_tracks = p.tracks_per_transect or None
    if n_tracks and n_tracks * per_track < n_path:
        n_tracks = None  # more frames than the preset's tracks hold (--frames): keep mowing
    path, track = _lawnmower(rng, n_path, p, width, height, n_tracks=n_tracks)
    # Plan the cuts in path space, spread over the tracks the survey will use, each inside a straight
    # track with room to skip `need` frames (a cut through a turn would drop a whole track).
    # Tracks whose first half the survey surely reaches (the cuts shorten it by about `need` each).
    used = max(1, int((n_frames + 0.8 * need * p.jumps - p.track_frames) // per_track) + 1)
    starts = {}
    for k, t in enumerate(track):
        if t >= 0 and t not in starts:
            starts[int(t)] = k
    plan: set[int] = set()
    for m in range(p.jumps):
        t = p.cut_tracks[m] if p.cut_tracks else min(int((m + 0.5) * used / max(p.jumps, 1)), used - 1)
        if t not in starts:
            continue
        hi = max(3, p.track_frames - need - 3)
        k = starts[t] + int(rng.integers(3, hi + 1))
        while any(abs(k - q) < need + 3 for q in plan):  # two cuts in one track: keep them apart
            k += need + 3
        plan.add(k)
    out, jumps, k = [path[0]], [], 1
    while len(out) < n_frames:
        if k >= len(path):
            raise ValueError("trajectory generation ran out of path")  # a bug, not a user error
        if k in plan and track[k] >= 0:
            m = k
            while m < len(path) and track[m] == track[k] and not _far_apart(out[-1], path[m], width, height,
                                                                              jump_diagonals):
                m += 1
            if m + 2 < len(path) and track[m + 2] == track[k]:
                jumps.append(len(out))
                k = m
        out.append(path[k])
        k += 1
    return np.asarray(out), jumps


def pick_frames(rng: np.random.Generator, n: int, count: int, exclude: set[int]) -> list[int]:
    """``count`` distinct frame indices in ``1..n-1``, none in ``exclude`` and none adjacent to another."""
    chosen: list[int] = []
    candidates = [k for k in range(1, n) if k not in exclude]
    rng.shuffle(candidates)
    for k in candidates:
        if len(chosen) == count:
            break
        if all(abs(k - c) > 1 for c in chosen):
            chosen.append(k)
    return sorted(chosen)
