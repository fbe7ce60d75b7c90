"""Every setting, declared once: ``Setting(key, default, spec, doc, note)``, in `SETTINGS`.

``key`` is ``"section.name"``; ``default`` its value; ``spec`` its type and valid range (`I`, `F`, `B`, `S`,
`L`, `Names`, `Ints`); ``doc`` one line for the user; ``note`` (optional) why the default is what it is, with the
measurements behind it. `RULES` holds the checks that involve two keys. ``gapmap/data/default.toml`` is
generated from this table (`gapmap._schema.render_toml`; ``make settings`` rewrites it) and
``tests/test_schema.py`` fails when the shipped file differs. Pixel quantities are in ORIGINAL-resolution
pixels unless the key says ``_proc_px`` (pixels of the downscaled processing frame).
"""

from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple

INF = math.inf


class Spec(NamedTuple):
    """``kind``: ``int | float | bool | str | list``; ``lo``/``hi``: inclusive bounds (``lo_open``: ``> lo``);
    ``choices``: allowed texts (modules that dispatch on them read them from here); ``item``: element kind of a list,
    ``length``: its exact length (None: 1 to ``max_length``). List bounds apply to every element. ``sep``: a text
    of ``sep``-separated items, each one of ``choices`` (or, with ``item = int``, a whole number)."""

    kind: type
    lo: float = -INF
    hi: float = INF
    lo_open: bool = False
    choices: tuple[str, ...] | None = None
    item: type | None = None
    length: int | None = None
    max_length: int = 64
    sep: str | None = None


def I(lo: float = -INF, hi: float = INF) -> Spec:  # noqa: E743 - short names keep the table readable
    """A whole number in ``[lo, hi]``."""
    return Spec(int, lo, hi)


def F(lo: float = -INF, hi: float = INF, lo_open: bool = False) -> Spec:
    """A finite number in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``)."""
    return Spec(float, lo, hi, lo_open)


def B() -> Spec:
    """true or false."""
    return Spec(bool)


def S(*choices: str) -> Spec:
    """Text; one of ``choices`` when given."""
    return Spec(str, choices=choices or None)


def L(item: type, lo: float = -INF, hi: float = INF, length: int | None = None, lo_open: bool = False,
      max_length: int = 64) -> Spec:
    """A list of ``item`` numbers, each in the range."""
    return Spec(list, lo, hi, lo_open, None, item, length, max_length)


def Names(*choices: str) -> Spec:
    """Comma-separated names, at least one, each one of ``choices``."""
    return Spec(str, choices=choices, sep=",")


def Ints(lo: float = -INF, hi: float = INF) -> Spec:
    """Comma-separated whole numbers in ``[lo, hi]``, at least one."""
    return Spec(str, lo, hi, item=int, sep=",")


class Setting(NamedTuple):
    key: str
    default: Any
    spec: Spec
    doc: str
    note: str = ""


class Rule(NamedTuple):
    """A check of several keys: ``problem(*values)`` is None when they agree, else the one-line message
    (naming ``keys[0]`` first)."""

    keys: tuple[str, ...]
    problem: Callable[..., str | None]


K = Setting


# The feature backends (gapmap.features._extract dispatches on these names).
FEATURES = ("surf_ldb", "akaze", "orb", "sift", "kornia_sift")
# What `gapmap tune` can tune (gapmap.tuning.NoiseParams fields, by these names).
TUNABLE = ("pixel_noise", "obs_scale", "virtual_std", "generic_std", "generic_mean", "robust_scale")

HEADER = """\
gapmap: every tunable, with the paper's values (Elibol et al. 2016) where the paper gives one.
Override any key from the command line:  gapmap run IN --out OUT --set search.subset_size=3
Units: pixel quantities are in ORIGINAL-resolution pixels unless the key says `_proc_px`
(pixels of the downscaled processing frame)."""

SECTION_NOTES = {
    "loop": "The loop path (features/_loop.py): a second chance, with stronger features, for a loop candidate the "
            "fast path failed on, when the pair would join two pieces of the map (different components of the real "
            "links). Measured (benchmarks/bench_recall.py): on sidelap surveys of real seabed texture the fast path "
            "recovers 8-65 % of the pairs overlapping 20-30 %, this path 85-90 %.",
    "offline": "The batch comparison methods (gapmap baseline aga|offline): all-against-all, and the "
               "similarity-matrix method.",
}

SETTINGS: tuple[Setting, ...] = (
    # [frontend]
    K("frontend.backend", "surf_ldb", S(*FEATURES),
      "features: surf_ldb (the paper's pairing) | akaze | orb | sift | kornia_sift (GPU)",
      "chosen by benchmarks/bench_frontend.py on the real data: 5-8 ms/frame, 0.04 ms/pair, synthetic corner "
      "error 0.12 px (orb 0.29), 12/12 sparus pairs 10 frames apart (orb 10/12)"),
    K("frontend.process_width", 256, I(16, 8192),
      "frames are downscaled to fit inside process_width x process_height (paper: ~256x192)"),
    K("frontend.process_height", 192, I(16, 8192),
      "see process_width"),
    K("frontend.max_features", 250, I(8, 100_000),
      "keypoints kept per frame (paper: <= 250 descriptors per frame)"),
    K("frontend.illumination_sigma_proc_px", 8.0, F(0, 1000),
      "divide each frame by its Gaussian blur of this sigma before CLAHE (0 = off)",
      "removes vignetting / uneven light. Side-overlap pairs at 20-30 %: correct SIFT nearest neighbours "
      "4/39 -> 28/43 (features/_extract.py)"),
    K("frontend.clahe", True, B(),
      "contrast-limited equalisation before detection (real seabed is low contrast)"),
    K("frontend.clahe_clip", 2.0, F(0, 100, lo_open=True),
      "CLAHE clip limit"),
    K("frontend.clahe_tiles", 4, I(1, 64),
      "CLAHE tiles per side"),
    K("frontend.orb_fast_threshold", 5, I(1, 255),
      "FAST threshold (OpenCV default 20 finds 20-55 keypoints on real seabed)"),
    K("frontend.orb_edge_threshold", 15, I(1, 256),
      "border margin = patch size (px); 31 wastes a quarter of a 256x192 frame"),
    K("frontend.orb_scale_factor", 1.2, F(1, 4, lo_open=True),
      "ORB pyramid scale between levels"),
    K("frontend.orb_levels", 4, I(1, 16),
      "ORB pyramid levels"),
    K("frontend.akaze_threshold", 1.0e-4, F(0, 1, lo_open=True),
      "detector response threshold (OpenCV default 1e-3 finds 2-5 keypoints)"),
    K("frontend.sift_contrast_threshold", 0.01, F(0, 1, lo_open=True),
      "SIFT contrast threshold (OpenCV default 0.04)"),
    K("frontend.surf_hessian_threshold", 15.0, F(0, 1e6),
      "det(H) on the 0..255 scale (OpenCV hessianThreshold units)",
      "measured after CLAHE: 200-230 kps on sparus 256x192, 180-200 on the seabed pair 256x144 (OpenCV default "
      "100: 13-38)"),
    K("frontend.surf_octaves", 3, I(1, 6),
      "filter sides 9..99 px (sigma 1.2..13.2); a 4th octave (up to 195) does not fit 192 rows"),
    K("frontend.surf_refine", True, B(),
      "quadratic sub-pixel / sub-scale refinement of each det(H) maximum"),
    K("frontend.surf_upright", False, B(),
      "true: skip the SURF orientation (U-SURF; more inliers when the camera never yaws)"),
    K("frontend.ldb_levels", [2, 3, 4, 5], L(int, 2, 16, max_length=8),
      "LDB grid levels (n x n cells each, n <= ldb_patch_samples / 2): 18 + 108 + 360 + 900 = 1386 bits"),
    K("frontend.ldb_bits", 256, I(0, 100_000),
      "fixed seeded subset of the bits (multiple of 8; 0 = all)"),
    K("frontend.ldb_seed", 0, I(0, 2**32 - 1),
      "seed of that subset (no learning)"),
    K("frontend.ldb_patch_sigmas", 20.0, F(1, 200),
      "patch side in keypoint sigmas (SURF's descriptor window)"),
    K("frontend.ldb_patch_samples", 24, I(4, 256),
      "patch samples per side"),
    K("frontend.kornia_device", "auto", S("auto", "cpu", "cuda"),
      "kornia_sift: auto (CUDA when torch sees one, else CPU) | cpu | cuda"),
    K("frontend.kornia_threads", 1, I(0, 1024),
      "kornia_sift on CPU: torch threads (process-wide; 0 = torch default)",
      "sparus 256x192: 1 thread 90-103 ms/frame; 2 threads 110 ms, 2.3 s when another job holds a core"),
    # [matching]
    K("matching.ratio", 0.8, F(0, 1, lo_open=True),
      "2-NN distance-ratio test (Lowe)"),
    K("matching.mutual", False, B(),
      "also require mutual nearest neighbours"),
    K("matching.guided_radius_proc_px", 0.0, F(0, 100),
      "guided matching around the MSAC hypothesis in this radius, then a refit (0 = off)",
      "features/_guided.py; a least-squares refit on the guided matches"),
    K("matching.guided_min_seed_inliers", 12, I(3, 100_000),
      "MSAC consensus needed to start guided matching (at most min_inliers)",
      "the guided result must still reach min_inliers"),
    K("matching.guided_distance_factor", 1.0, F(1, 100),
      "guided matches may be this many times further (descriptor distance) than the furthest inlier"),
    K("matching.prior_max_radius_proc_px", 24.0, F(0, 1000),
      "prior-guided matching when the 99 % gate of the filter's prediction is at most this wide",
      "features/_prior.py"),
    K("matching.prior_min_inliers", 8, I(3, 100_000),
      "the consensus prior-guided matching accepts (its estimate passes the 4-dof 99 % chi-square test)"),
    K("matching.msac_threshold_proc_px", 2.0, F(0, 1000, lo_open=True),
      "MSAC truncation of the transfer residual"),
    K("matching.msac_iterations", 500, I(1, 1_000_000),
      "2-point minimal samples"),
    K("matching.min_inliers", 12, I(2, 100_000),
      "fewer inliers: the match fails"),
    K("matching.min_inlier_ratio", 0.15, F(0, 1),
      "a smaller fraction of inliers among the matches: the match fails"),
    K("matching.min_spread_frac", 0.1, F(0, 1),
      "inliers must spread over at least this fraction of the frame diagonal"),
    K("matching.max_scale_change", 2.0, F(1, 1000),
      "implausible relative scale (s or 1/s above this) fails the match"),
    K("matching.pixel_noise_std_proc_px", 1.0, F(0, 1000, lo_open=True),
      "correspondence noise for first-order covariance propagation"),
    K("matching.max_corner_std_proc_px", 2.0, F(0, 1000),
      "a match whose covariance puts a corner of frame j further than this (1 std) fails (0 = off)",
      "sidelap survey of real seabed: every link within 2.2 px of the truth (off: 4 links 3.8-5.5 px, each with "
      "12-14 inliers and a predicted corner std of 2-5 px), same pieces"),
    # [search]
    K("search.overlap_threshold", 0.9, F(0, 1),
      "below it, look for non-consecutive overlapping frames (paper: 0.9)"),
    K("search.subset_size", 5, I(0, 100),
      "top-n candidates by observation mutual information that are attempted (paper: 5)"),
    K("search.similarity_ratio", 0.7, F(0, 1, lo_open=True),
      "2-NN ratio of the visual-similarity counts (stricter than matching.ratio)",
      "at 0.8 non-overlapping frames score 15-35 matches on simulated seabed, at 0.7 1-12"),
    K("search.similarity_min_matches", 4, I(1, 100_000),
      "ratio-test matches needed to call a frame visually similar",
      "8 missed half the pairs overlapping 20-30 % on sidelap surveys: median 6; non-overlapping p90 1-3"),
    K("search.similarity_max_descriptors", 0, I(0, 100_000),
      "> 0: the visual similarity uses only each frame's strongest this many descriptors (0 = all)",
      "its cost goes with the square of the count"),
    K("search.similarity_max_candidates", 10, I(1, 10_000),
      "the most similar frames kept before the spatial gate and the ranking"),
    K("search.similarity_index", "auto", S("exhaustive", "ivf", "auto"),
      "exhaustive | ivf (inverted-file shortlist) | auto (exhaustive below index_exhaustive_below)",
      "exhaustive counts against every frame: linear in the survey, 7-38 ms a frame at 1000; ivf counts exactly "
      "on its shortlist (benchmarks/bench_index.py)"),
    K("search.index_exhaustive_below", 200, I(0, 10**9),
      "auto: below this many frames the exhaustive search (exact) is as cheap as the index",
      "~9 ms a frame at 200 frames"),
    K("search.index_words", 1024, I(2, 1 << 20),
      "ivf vocabulary (k-majority centres); 2048 gave the same recall on 1000 frames"),
    K("search.index_train_frames", 100, I(1, 10**6),
      "the vocabulary is learned (seeded) from the survey's first this many frames"),
    K("search.index_probes", 4, I(1, 1 << 20),
      "lists a query descriptor probes; the scan follows them",
      "dive, first 3000 frames, truly overlapping candidates kept: 8: 95.3 %, 4: 95.1 %, 3: 94.9 %, 2: 94.4 %"),
    K("search.index_max_distance_frac", 0.25, F(0, 1),
      "a vote needs a descriptor within this fraction of the bits (64 of 256)",
      "the ratio test passes close pairs; at 80 of 256 look-alike votes cut recall 0.85 -> 0.50"),
    K("search.index_shortlist", 60, I(1, 10**6),
      "frames with the most votes reranked exactly",
      "dive, first 3000 frames, neighbours by votes: of the truly overlapping exhaustive candidates 60: 94.1 %, "
      "100: 95.3 %, 150: 96.4 %"),
    K("search.index_max_descriptors", 0, I(0, 100_000),
      "> 0: the lists hold, and a query votes with, each frame's strongest this many (0 = all)",
      "the exact rerank still counts all: dive, first 3000 frames, 150 of ~230: recall of the truly overlapping "
      "candidates 95.3 -> 93.7 %, scan 0.44x; 120: 91.2 %"),
    K("search.index_min_votes", 3, I(1, 100_000),
      "a frame needs this many votes to be reranked on its own",
      "dive, first 3000 frames: 1, 2 and 3 keep the same 95.1 % of the truly overlapping candidates, 3 reranks "
      "130 frames a query instead of 141; 5: 94.1 %, 87 frames"),
    K("search.index_expand_top", 10, I(0, 10**6),
      "the acquisition neighbours of the best this many join the shortlist ..."),
    K("search.index_expand_radius", 2, I(0, 1000),
      "... this many frames either side (a frame beside a good candidate overlaps too) ..."),
    K("search.index_expand_by", "counts", S("votes", "counts"),
      "... best by the shortlist's exact counts (counts: neighbours counted in a second pass) or by votes",
      "dive, first 3000 frames, truly overlapping exhaustive candidates kept / frames counted a query: votes, "
      "shortlist 100, top 20: 95.1 % / 130; counts, the same: 97.7 % / 130; counts, shortlist 60, top 10: "
      "96.2 % / 80"),
    K("search.index_recent", 10, I(0, 10**6),
      "the frames just before the query are always reranked"),
    K("search.spatial_chi2", 9.21, F(0, 1e6, lo_open=True),
      "Mahalanobis gate on frame-centre distance (2 dof, 99 %)"),
    K("search.spatial_radius_frac", 1.0, F(0, 1000, lo_open=True),
      "centres within this many frame diagonals (plus uncertainty) may overlap"),
    K("search.overlap_grid", 10, I(2, 200),
      "grid points per side for the overlap fraction"),
    K("search.omi_R_std", [0.01, 0.01, 2.0, 2.0], L(float, 0, 1e9, length=4, lo_open=True),
      "shared R for observation mutual information: s, theta (rad), tx, ty (px)"),
    # [loop]
    K("loop.second_chance", True, B(),
      "a failed loop candidate that would join two pieces gets the loop path (section note)"),
    K("loop.prior_guided", True, B(),
      "within a piece, a failed loop candidate is matched again inside the prediction's gates",
      "the gates of the filter's prediction: matching.prior_*"),
    K("loop.max_second_chances", 1, I(0, 100),
      "second chances per frame, to the best-ranked candidates",
      "each costs 5-15 ms, plus the stronger features of a frame, once per frame: 20-40 ms. On the sidelap "
      "surveys 1 joins what 3 join, at p95 144 instead of 158 ms (the segment keeps searching, frame after frame, "
      "until it is attached)"),
    K("loop.defer_frames", 4, I(0, 1000),
      "a second chance runs in a worker and its link is integrated at frame k + defer_frames (0: inline)",
      "gapmap/_bridges.py: the map does not depend on the worker's speed; the frames of its piece search for loops "
      "then, as inline. Inline, a second chance is on the frame's critical path (~50 ms). Dive cut, 1000 frames: "
      "p95 65 ms inline, 50 ms at 3 (the worker, ~90 ms beside the mapper, not done yet), 44 ms at 4; centre "
      "error within the inline run's seed-to-seed spread"),
    K("loop.backend", "sift", S(*FEATURES),
      "any frontend.backend; SIFT at 256x192 after illumination flattening"),
    K("loop.max_features", 1000, I(8, 100_000),
      "keypoints kept per frame by the loop path"),
    K("loop.sift_contrast_threshold", 0.01, F(0, 1, lo_open=True),
      "SIFT contrast threshold of the loop path",
      "0.02: 350 keypoints a frame on the seabed scenes, 0.01: 470 (+5 % of 10-20 % pairs; features 26 -> 34 ms "
      "a frame, once per frame that gets a second chance)"),
    K("loop.ratio", 0.9, F(0, 1, lo_open=True),
      "2-NN ratio, looser than the fast path's 0.8",
      "at 10-20 % overlap the overlap's few correct SIFT matches lose the 0.8 test to look-alikes elsewhere "
      "(MSAC, the inlier count and the corner-std bound below do the rejecting). bench_recall, 40 pairs a bin, "
      "with min_inliers 12 and the bound at 3.0: scene1 / scene2 at 20-30 % 92 / 80 -> 98 / 92 %"),
    K("loop.mutual", False, B(),
      "mutual NN at ratio 0.9: +2-4 % at 20-30 %, twice the matching time"),
    K("loop.msac_iterations", 1000, I(1, 1_000_000),
      "2-point minimal samples of the loop path"),
    K("loop.min_inliers", 12, I(2, 100_000),
      "as the fast path (after guided matching)",
      "15 refused true pairs with 12-14 correct inliers: scene1 30-40 % 88 -> 90 % (the 4 pairs of 40 still "
      "missed hold a frame the simulator ruined on purpose). 10 let 2 false links in on scene1 10-20 %"),
    K("loop.min_inlier_ratio", 0.2, F(0, 1),
      "a smaller fraction of inliers among the matches: the match fails",
      "the guided distance factor below lets a consensus of 12-14 grow from near-misses too: 0.15 let a 5.4 px "
      "link of 14 inliers in 81 matches through on a 29 % pair of scene2 (tests/test_joining.py); 0.2 costs 1 "
      "pair of 40 at scene2 10-20 %"),
    K("loop.guided_radius_proc_px", 2.0, F(0, 100),
      "guided matching around the MSAC hypothesis (matching.guided_radius_proc_px)",
      "2 with the distance factor below (3 or 2.5: the same recall, a wider gate)"),
    K("loop.guided_min_seed_inliers", 8, I(3, 100_000),
      "a consensus of 8 may start it; the guided result needs min_inliers"),
    K("loop.guided_distance_factor", 1.4, F(1, 100),
      "guided matches may be this many times further than the consensus' furthest descriptor distance",
      "at 10-20 % overlap only half the repeatable SIFT keypoints have their partner as nearest descriptor, yet a "
      "fit on all of them puts 33 of 37 pairs within 3 px (1.0: scene1 / scene2 10-20 % 25 / 30 %, 1.4: "
      "25 / 35 %; 1.6 let false links in at the 3.0 bound)"),
    K("loop.max_corner_std_proc_px", 8.0, F(0, 1000),
      "corner-std bound of a photometrically refined link (matching.max_corner_std_proc_px)",
      "looser than matching's 2.0: a bridge between pieces is worth more than its precision at the far corners, "
      "and its covariance says how imprecise it is. At 10-20 % overlap (a corner patch of ~50 x 50 px) this bound "
      "trades recall against false links (> 3 px at a corner). bench_recall, 40 pairs a bin, scene1 / scene2 at "
      "10-20 %, without the refinement: 2.5: 25 / 35 %, 0 / 0 false; 3.0 (the distance factor 1.3): 30 / 40 %, "
      "1 / 1 false; 4.0 (factor 1.0): 30 / 40 %, 2 / 3 false"),
    K("loop.photometric_refine", True, B(),
      "refine every loop-path link by Gauss-Newton on the overlap's pixels",
      "features/_photometric.py: similarity + gain/bias, locally normalised frames. bench_recall 40 pairs at "
      "10-20 %, corner-std bound 8: links within 3 px scene1 / scene2 / sim 19 / 22 / 29 -> 24 / 28 / 31 of 40, "
      "false (> 3 px) 5 / 6 / 2 -> 0 / 0 / 0"),
    K("loop.photometric_local_sigma_proc_px", 4.0, F(0, 1000),
      "local normalisation sigma (0: one gain and bias)",
      "CLAHE maps one seabed to different greys in two frames; 0: one refined link 3.9 px off on scene2"),
    K("loop.photometric_min_ncc", 0.5, F(-1, 1),
      "the refined overlap must correlate (true links measured 0.70-0.97)"),
    K("loop.photometric_max_move_sigma", 3.0, F(0, 1000),
      "the refinement may move frame j's corners by this many link corner stds plus the floor below",
      "true links measured <= 1.5; further: refused"),
    K("loop.photometric_move_floor_proc_px", 1.0, F(0, 1000),
      "the floor of that move",
      "a blurred frame's confident 12 px-off link: the pixels 6.6 px away"),
    K("loop.max_corner_std_unrefined_proc_px", 2.5, F(0, 1000),
      "a link the refinement does not confirm stands only within this bound"),
    K("loop.cache_frames", 256, I(1, 1_000_000),
      "stronger features kept in memory (least recently used)",
      "recomputed from the stored processing frame when needed again: same result"),
    # [filter]
    K("filter.backend", "auto", S("auto", "dense_ekf", "active_set"),
      "dense_ekf (the paper's square-root EKF) | active_set (recent frames: long surveys) | auto",
      "dense_ekf is what `gapmap tune` replays; active_set is the same EKF on a bounded set of recent frames; auto: "
      "dense_ekf unless the survey is longer than sparse_above_frames (the dense factor is 4C x 4C: 34 GB at "
      "10,000 frames; its update reads all of it, 34 ms at 1000 frames)"),
    K("filter.sparse_above_frames", 400, I(2, 10_000_000),
      "auto: longer surveys use active_set",
      "same pairs tried and matched, same final map on the 500- and 1000-frame benchmark surveys; update 5 ms "
      "instead of 16-34 ms"),
    K("filter.active_frames", 384, I(2, 8192),
      "active_set: frames whose joint covariance is held (LRU); cost per update ~ active_frames^2",
      "exact while every link stays within it: >= 2 lawnmower tracks (the dive: 2 x 173); (4 n)^2 float64 held: "
      "2 GiB at 8192"),
    K("filter.initial_capacity", 256, I(2, 65_536),
      "frames; doubles when full (256, 512, 1024: 3 compilations per kernel for a 1000-frame survey)"),
    K("filter.generic_mean", [1.0, 0.0, 0.0, 0.0], L(float, -1e9, 1e9, length=4),
      "augmentation with generic values: s, theta, tx, ty"),
    K("filter.generic_std", [1.0, 3.14159, 1.0e4, 1.0e4], L(float, 0, 1e9, length=4, lo_open=True),
      "their standard deviations"),
    K("filter.virtual_std", [0.3, 0.5, 300.0, 300.0], L(float, 0, 1e9, length=4, lo_open=True),
      "identity observation for a failed consecutive match"),
    K("filter.max_observations_per_frame", 6, I(1, 1000),
      "static size of one stacked update (1 consecutive + subset_size loops; masked rows cost full flops)"),
    K("filter.iterations", 1, I(1, 100),
      "iterated-EKF relinearisations per update (1 = plain EKF)",
      "the mapper recentres each new frame at x_a (+) z_ak first, so a 2nd pass changes nothing measurable"),
    K("filter.sqrt_jitter", 1.0e-12, F(0, 1),
      "relative diagonal jitter when re-factoring a corrected (semi-definite) covariance"),
    # [correction]
    K("correction.max_steps", 100, I(1, 100_000),
      "Levenberg-Marquardt steps at most"),
    K("correction.rtol", 1.0e-8, F(0, 1),
      "converged when a step changes the cost by at most atol + rtol * cost (and each variable likewise)"),
    K("correction.atol", 1.0e-8, F(0, 1e6),
      "see rtol"),
    K("correction.solver", "sparse", S("sparse", "optimistix"),
      "sparse: LM on the assembled block-sparse normal matrix | optimistix: optx.LevenbergMarquardt"),
    K("correction.corner_noise_px", 1.0, F(0, 1e6, lo_open=True),
      "corner-correspondence noise for covariance propagation after correction"),
    K("correction.cost", "paper", S("paper", "weighted"),
      "paper: the unweighted 4-corner symmetric transfer error (Eq. 4) | weighted: each pair by its covariance",
      "the paper's optimum depends on no noise value; weighted whitens each pair's corner residuals by the "
      "covariance its own correspondences give (pixel noise, observation scale), under robust_loss: a poorly "
      "constrained or wrong link counts less, and `gapmap tune` can move the final map"),
    K("correction.robust_loss", "cauchy", S("none", "huber", "cauchy"),
      "weighted cost only: none | huber | cauchy (redescending: a wrong link fades out)"),
    K("correction.robust_scale", 3.0, F(0, 1e6, lo_open=True),
      "weighted cost only: the loss's scale in multiples of a pair's own noise (chi, 4 dof)"),
    K("correction.skip_isolated", True, B(),
      "a virtual link that touches a frame nothing matched is closed without a correction",
      "only a virtual link between two frames that real links reach calls for a correction. One that touches a "
      "frame nothing matched (blurred, textureless) only places that frame: it moves no linked frame (its std "
      "weighs ~1e-6 of a real link's), so it is closed (Flag back to 0) without one. false: the paper's trigger "
      "(any open virtual link once the real links connect everything), which on the 1000-frame dive corrects at "
      "every ruined frame"),
    K("correction.refresh_frames", 100, I(0, 10**9),
      "... unless this many frames have passed since the last correction: then it corrects anyway",
      "relinearises every link: the priors of the loop search stay sharp"),
    # [mosaic]
    K("mosaic.max_pixels", 40_000_000, I(10_000, 10**12),
      "larger mosaics are downscaled with a warning, never out of memory"),
    K("mosaic.method", "multiband", S("multiband", "nearest", "feather", "last_on_top"),
      "multiband: seams + pyramid blending | nearest: seams | feather: average (ghosts) | last_on_top",
      "last_on_top: the paper's mosaics (exactly, with illumination = \"none\" and frame_gain = false)"),
    K("mosaic.illumination", "overlaps", S("overlaps", "affine", "multiplicative", "none"),
      "light fall-off (flat field) estimated from the survey: overlaps | multiplicative | affine | none",
      "overlaps: registered overlaps, any scene; multiplicative / affine: per-pixel frame statistics"),
    K("mosaic.frame_gain", True, B(),
      "one exposure gain per frame and channel, from the overlaps"),
    K("mosaic.bands", 4, I(1, 10),
      "pyramid levels of multiband (transition ~ 2^bands px wide at low frequencies)",
      "demo low-pass error 0.95 at 4, 1.01 at 5, 1.10 at 6, render time 1 : 1.5 : 2"),
    K("mosaic.tile_px", 1024, I(16, 65536),
      "seam methods render tile by tile: memory ~ one tile's pyramid"),
    K("mosaic.memory_mb", 512, I(1, 10**7),
      "frames beyond this are kept in a memory-mapped temporary file while rendering"),
    K("mosaic.pictures", True, B(),
      "seams.png (which frame each pixel came from) and flatfield.png beside mosaic.png"),
    K("mosaic.tiled", "auto", S("auto", "off", "tiff", "dzi", "both"),
      "the full-resolution tiled mosaic: tiff | dzi | both | auto | off (needs pyvips)",
      "written tile row by tile row (memory independent of the canvas): tiff = mosaic.tif + .tfw (pyramidal "
      "BigTIFF, QGIS) | dzi = mosaic.dzi + mosaic_files/ + mosaic.html (browser) | auto = tiff when the full canvas "
      "exceeds max_pixels (mosaic.png is then its downscaled overview; small surveys keep the one PNG)"),
    K("mosaic.tiled_compression", "jpeg", S("jpeg", "deflate"),
      "tiles of the tiled output: jpeg (Q 90, ~10x smaller) | deflate (lossless)"),
    K("mosaic.tiled_max_pixels", 4_000_000_000, I(10_000, 10**13),
      "cap of the tiled canvas (downscaled beyond, with a warning)",
      "a diverged trajectory must not fill the disk (4 GP ~ 1-2 GB of JPEG tiles)"),
    K("mosaic.blend", False, B(),
      "legacy: true = method \"feather\""),
    # [run]
    K("run.cache", True, B(),
      "cache every matching result per frame pair and front-end settings"),
    K("run.checkpoint_every", 25, I(1, 10**9),
      "frames between progress checkpoints (crash safety)"),
    K("run.jit_cache", True, B(),
      "keep compiled XLA programs on disk: a later run starts in ~1 s instead of ~10 s"),
    K("run.jit_cache_dir", "", S(),
      "\"\" = $XDG_CACHE_HOME/gapmap/jax (~/.cache/gapmap/jax)"),
    # [simulate]
    K("simulate.texture_scale", 1.0, F(0.05, 20),
      "texture px per original frame px at the nominal altitude (procedural seabed)"),
    K("simulate.jump_diagonals", 1.5, F(0, 100),
      "a jump puts consecutive frames at least this many frame diagonals apart"),
    K("simulate.margin_px", 64, I(0, 100_000),
      "texture border around the survey footprints"),
    K("simulate.motion_blur_px", 41, I(1, 1001),
      "length of the linear motion-blur kernel of a \"blurred\" frame (original px)"),
    K("simulate.low_texture_sigma_px", 14.0, F(0, 1000),
      "Gaussian blur that wipes the texture of a \"low-texture\" frame"),
    K("simulate.low_texture_contrast", 0.08, F(0, 1),
      "detail left in a low-texture frame"),
    K("simulate.vignetting", 0.45, F(0, 1),
      "relative light fall-off at the frame corners"),
    K("simulate.colour_gain_bgr", [1.0, 0.9, 0.62], L(float, 0, 10, length=3),
      "water attenuation per channel (red goes first)"),
    K("simulate.haze_bgr", [0.42, 0.36, 0.12], L(float, 0, 1, length=3),
      "backscatter colour (blue-green), 0..1"),
    K("simulate.haze", 0.15, F(0, 1),
      "backscatter weight"),
    K("simulate.noise_std", 3.0, F(0, 255),
      "sensor noise, grey levels"),
    K("simulate.blur_sigma_px", 0.6, F(0, 100),
      "mild optical blur of every frame"),
    K("simulate.png_compression", 1, I(0, 9),
      "0-9: speed vs file size"),
    K("simulate.overview_max_px", 2000, I(16, 100_000),
      "longer side of overview.png"),
    K("simulate.tile_texture_above_mpx", 48.0, F(0, 1e6),
      "a larger procedural texture is made lazily in seeded tiles",
      "it peaks at ~50 bytes a pixel (16 MP took 1 GB), a 10,000-frame dive's ~100 MP would need 5 GB; the "
      "`large` preset (~34 MP at 512x384) stays one array, its frames unchanged"),
    K("simulate.texture_tile_px", 2048, I(256, 16384),
      "side of one lazily made texture tile (~2 s and ~200 MB to make one)"),
    # [sweep]
    K("sweep.workers", 0, I(0, 4096),
      "worker processes of the local Dask cluster; 0 = one per core, 1 = serial in-process"),
    K("sweep.plots", True, B(),
      "plots of every metric against every swept parameter"),
    K("sweep.seeds", "0", Ints(0, 2**32 - 1),
      "comma-separated seeds (a simulated survey's seed; the mapper's seed otherwise)"),
    # [tune]
    K("tune.objective", "auto", S("truth", "nll", "auto"),
      "truth (trajectory error; needs ground truth) | nll (innovation likelihood) | auto"),
    K("tune.params", "pixel_noise,virtual_std", Names(*TUNABLE),
      "comma-separated: " + ", ".join(TUNABLE)),
    K("tune.steps", 40, I(0, 1_000_000),
      "gradient steps (Adam on log-parameters)"),
    K("tune.learning_rate", 0.1, F(0, 100, lo_open=True),
      "Adam step size, in log units (0.1 = about 10 % per step)"),
    K("tune.max_log_change", 4.0, F(0, 50, lo_open=True),
      "log-parameters stay within +-this of their start (e^4 ~ 55x)"),
    K("tune.target", "online", S("online", "final"),
      "trajectory error of online estimates (each frame when the next arrives) or of the final state"),
    K("tune.select", "auto", S("auto", "training", "validation"),
      "keep the step of the lowest validation (start included) or training objective; auto: validation if given"),
    K("tune.prior", 0.0, F(0, 1e6),
      "Gaussian prior on the tuned log-parameters around the start, x |objective(start)| (0: none)"),
    K("tune.observation_scale", [1.0, 1.0, 1.0, 1.0], L(float, 0, 1e6, length=4, lo_open=True),
      "per-component std scale of real-observation noise (s, theta, tx, ty)"),
    # [offline]
    K("offline.workers", 2, I(1, 4096),
      "processes matching pairs in parallel"),
    K("offline.chunk_pairs", 256, I(1, 10**7),
      "pairs sent to a worker at a time"),
    K("offline.similarity_min_matches", 12, I(1, 100_000),
      "offline: ratio-test matches for a pair to be an edge of the similarity graph"),
    K("offline.min_predicted_overlap", 0.05, F(0, 1),
      "offline: try every pair the aligned trajectory predicts to overlap this much"),
    K("offline.refine_rounds", 2, I(0, 100),
      "offline: align -> try predicted overlaps, repeated"),
)


def _ldb_levels(levels: list, samples: int) -> str | None:
    if max(levels) <= samples // 2:
        return None
    return (f"frontend.ldb_levels must be grid sizes of at most frontend.ldb_patch_samples / 2 = {samples // 2}, "
            f"got {levels!r}")


def _ldb_bits(bits: int, levels: list) -> str | None:
    from .features._ldb import full_bit_count

    full = full_bit_count(tuple(levels))
    if bits == 0 or (bits % 8 == 0 and bits <= full):
        return None
    return f"frontend.ldb_bits must be 0 (all) or a multiple of 8 of at most {full} for levels {levels!r}, got {bits}"


def _tiled_method(tiled: str, method: str) -> str | None:
    if tiled not in ("tiff", "dzi", "both") or method in ("multiband", "nearest"):
        return None
    return f"mosaic.tiled = {tiled!r} needs mosaic.method \"multiband\" or \"nearest\" (tile by tile), got {method!r}"


def _tiled_blend(tiled: str, blend: bool) -> str | None:
    if tiled not in ("tiff", "dzi", "both") or not blend:
        return None
    return f"mosaic.tiled = {tiled!r} needs mosaic.blend = false (blend draws one feathered canvas)"


RULES: tuple[Rule, ...] = (
    Rule(("frontend.ldb_levels", "frontend.ldb_patch_samples"), _ldb_levels),
    Rule(("frontend.ldb_bits", "frontend.ldb_levels"), _ldb_bits),
    Rule(("mosaic.tiled", "mosaic.method"), _tiled_method),
    Rule(("mosaic.tiled", "mosaic.blend"), _tiled_blend),
)
