"""Joining at low overlap (issue 11): pair recall and false matches by true overlap, candidate recall of the
visual-similarity search, and the pieces of the online map against the truth graph.

    .venv/bin/python benchmarks/bench_recall.py [--per-bin 40] [--backends surf_ldb,orb,akaze,sift]
                                                [--surveys sim,scene1,scene2] [--no-online] [--out DIR]
                                                [--bins 0.1-0.2,0.3-0.4] [--only-default] [--no-candidates]
                                                [--loop-set key=value ...] [--size 960x540]

``--size 960x540`` (or 1920x1080) renders the same surveys at a video's frame size (the photograph upsampled to
it, as a video crop of it would be) instead of 256x192: the front-end still processes them at 256x192 at most.

A quick check while tuning the loop path: ``--per-bin 20 --surveys scene1,scene2 --bins 0.1-0.2,0.3-0.4
--only-default --no-candidates --no-online --no-sparus`` (``--loop-set ratio=0.85`` tries a ``[loop]`` value).

Surveys (simulated, 256x192 frames, every degradation on: vignetting, haze, colour cast, noise, blur, 3 jumps or
more, blurred and low-texture frames): ``sim`` the `sidelap` preset on the built-in texture (200 frames), and
``scene1`` / ``scene2`` the `sidelap_scene` preset on the real seabed photographs of ../shared/data/seabed_pair
(100 frames); tracks overlap ~30 % at their sides and every jump can only be bridged by such side pairs. Plus the
real Sparus AUV video (no truth: matched pairs by frame distance).

Pair recall: all-against-all on a seeded sample of up to ``--per-bin`` pairs per bin of true
overlap (intersection / the smaller footprint), for each front-end option with its defaults (the fast path
alone) and for the default loop path (fast path, then the ``[loop]`` second chance where it failed). A matched
pair counts as false when a corner of frame j lands > 3 px (processing px: 11 px at 960x540) from where the truth puts it, as WRONG when that error
is also beyond 3 sigma of the link's own first-order covariance (an imprecise link says so, a wrong one does
not) and as GROSS beyond 20 px; 300 pairs that do not overlap at all are tried too (any match there is
gross). Candidate recall: for each truly
overlapping non-consecutive pair ``(i, j)``, whether the visual-similarity search of frame j (against frames
< j, `DescriptorBank`, the mapper's settings) lists i among its candidates. Online: `gapmap.OnlineMapper` with
the defaults, front-end computed for every frame (no match cache), pieces against the truth graph at >= 25 %
overlap (all frames, and without the frames the simulator ruined on purpose: 41-px motion blur or no texture).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

import gapmap
from gapmap._cache import CachedFrontEnd
from gapmap._mapper import bank_view, similar_frames
from gapmap.features import DescriptorBank
from gapmap.features._covariance import corner_std
from gapmap.geometry import corners, host
from gapmap.io import open_frames, read_trajectory
from gapmap.simulate import simulate_survey
from gapmap.simulate._overlap import components

HERE = Path(__file__).resolve().parent
DATA = Path(os.environ.get("GAPMAP_SHARED_DATA", HERE.parents[1] / "shared" / "data"))
BINS = [(round(a, 1), round(a + 0.1, 1)) for a in np.arange(0.1, 1.0, 0.1)]
SURVEYS = {
    "sim": dict(preset="sidelap", seed=0, source=None),
    "scene1": dict(preset="sidelap_scene", seed=1, source="seabed_pair/scene1.png"),
    "scene2": dict(preset="sidelap_scene", seed=2, source="seabed_pair/scene2.png"),
}


# ---------------------------------------------------------------------------------------------- surveys
class Survey:
    """A simulated survey on disk with its truth: params ``(N, 4)``, pairwise overlaps, ruined frames."""

    def __init__(self, root: Path, name: str, spec: dict, size: tuple[int, int] = (256, 192)):
        self.name, self.dir = name, root / name
        src = None if spec["source"] is None else DATA / spec["source"]
        self.meta = simulate_survey(self.dir, preset=spec["preset"], seed=spec["seed"], source=src,
                                    image_size=size, force=True)
        self.names, self.truth, extra = read_trajectory(self.dir / "groundtruth.csv")
        self.w, self.h = self.meta["image_size"]
        # original px per processing px (frames fit 256x192): the 3 px / 20 px error bounds are processing px
        self.px = max(self.w / 256.0, self.h / 192.0, 1.0)
        self.ruined = set(self.meta["blurred_frames"]) | set(self.meta["low_texture_frames"])
        tp = np.genfromtxt(self.dir / "true_pairs.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
        area = self.truth[:, 0] ** 2 * (self.w - 1) * (self.h - 1)
        i, j = tp["i"].astype(int), tp["j"].astype(int)
        self.overlap = {(int(a), int(b)): float(x / min(area[a], area[b]))
                        for a, b, x in zip(i, j, tp["intersection_px"])}

    def images(self):
        return [cv2.imread(str(self.dir / "images" / n), cv2.IMREAD_COLOR) for n in self.names]

    def truth_pieces(self, min_overlap: float, drop_ruined: bool) -> int:
        keep = [k for k in range(len(self.names)) if not (drop_ruined and k in self.ruined)]
        index = {k: m for m, k in enumerate(keep)}
        pairs = np.array([(index[a], index[b]) for (a, b), o in self.overlap.items()
                          if o >= min_overlap and a in index and b in index], np.int64).reshape(-1, 2)
        return int(components(len(keep), pairs).max() + 1)

    def corner_error(self, i: int, j: int, params: np.ndarray) -> float:
        """Largest distance (px) between where ``params`` (iHj) and the truth put frame j's corners in frame i."""
        c = np.asarray(corners(self.w, self.h))
        true = host.relative(self.truth[i], self.truth[j])
        return float(np.linalg.norm(host.transform_points(true, c) - host.transform_points(params, c), axis=1).max())


def _base_config(**sets) -> dict:
    cfg = gapmap.load_config()
    for key, v in sets.items():
        sec, k = key.split("__")
        cfg[sec][k] = v
    return cfg


# ------------------------------------------------------------------------------------------- pair recall
def sample_pairs(sv: Survey, per_bin: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    out = {}
    for lo, hi in BINS:
        ps = sorted(p for p, o in sv.overlap.items() if lo <= o < hi)  # consecutive pairs too: the high bins
        rng.shuffle(ps)
        out[(lo, hi)] = ps[:per_bin]
    n = len(sv.names)
    non = [(a, b) for a in range(n) for b in range(a + 2, n) if (a, b) not in sv.overlap]
    rng.shuffle(non)
    return out, non[:300]


def pair_recall(sv: Survey, images, cfg: dict, loop_path: bool, per_bin: int, only_bins=None) -> dict:
    """Recall / false rate per bin for one front-end configuration (``loop_path``: then the second chance).
    ``only_bins``: the bins to sample (None: all); the others stay empty. Each cell also counts the recall over
    the pairs without a frame the simulator ruined on purpose (``recall_clean``: what can be matched at all)."""
    fe = CachedFrontEnd(cfg)
    t = time.perf_counter()
    frames = [fe.features(n, im) for n, im in zip(sv.names, images)]
    t_extract = (time.perf_counter() - t) / len(frames)
    bins, non = sample_pairs(sv, per_bin)
    if only_bins is not None:
        bins = {b: (ps if b in only_bins else []) for b, ps in bins.items()}
    stats, t_fast, t_strong, n_fast, n_strong = {}, 0.0, 0.0, 0, 0
    t_strong_feat = 0.0
    for key, ps in list(bins.items()) + [("none", non)]:
        ok = false = wrong = gross = ok_clean = n_clean = 0
        for i, j in ps:
            clean = i not in sv.ruined and j not in sv.ruined
            n_clean += clean
            t = time.perf_counter()
            r = fe.match(frames[i], frames[j])
            t_fast += time.perf_counter() - t
            n_fast += 1
            if not r.success and loop_path:
                t = time.perf_counter()
                fe.strong_features(frames[i]), fe.strong_features(frames[j])
                t_strong_feat += time.perf_counter() - t
                t = time.perf_counter()
                r = fe.match_strong(frames[i], frames[j])
                t_strong += time.perf_counter() - t
                n_strong += 1
            if not r.success:
                continue
            if key == "none":
                gross += 1
                continue
            err = sv.corner_error(i, j, r.params)
            std = corner_std(r.params, r.cov, (sv.w, sv.h))
            tol = 3.0 * sv.px
            ok += err <= tol
            ok_clean += err <= tol and clean
            false += err > tol
            wrong += err > max(tol, 3.0 * std)
            gross += err > 20.0 * sv.px
        stats[key] = dict(n=len(ps), recall=ok / max(len(ps), 1), false=false, wrong=wrong, gross=gross,
                          n_clean=n_clean, recall_clean=ok_clean / max(n_clean, 1))
    n_strong_frames = len(getattr(fe, "_strong", {}))
    return dict(bins=stats, extract_ms=1e3 * t_extract, fast_pair_ms=1e3 * t_fast / max(n_fast, 1),
                strong_pair_ms=1e3 * t_strong / max(n_strong, 1), strong_pairs=n_strong,
                strong_features_ms=1e3 * t_strong_feat / max(n_strong_frames, 1))


def candidate_recall(sv: Survey, images, cfg: dict) -> dict:
    """Fraction of truly overlapping non-consecutive pairs (i < j) whose i is among frame j's similarity
    candidates (the mapper's rule: the best ``similarity_max_candidates`` with >= ``similarity_min_matches``)."""
    s = cfg["search"]
    fe = CachedFrontEnd(copy.deepcopy(cfg) | {"loop": dict(cfg["loop"], second_chance=False)})
    bank = DescriptorBank(len(images))
    listed = {}
    for j, (n, im) in enumerate(zip(sv.names, images)):
        f = bank_view(fe.features(n, im).features, int(s["similarity_max_descriptors"]))  # what the mapper's bank holds
        if j >= 2:
            sims = bank.similarity(f, float(s["similarity_ratio"]))
            listed[j] = set(similar_frames(sims, j, int(s["similarity_max_candidates"]),
                                           int(s["similarity_min_matches"])))
        bank.add(f)
    out = {}
    for lo, hi in BINS:
        ps = [p for p, o in sv.overlap.items() if lo <= o < hi and p[1] - p[0] > 1]
        hit = sum(p[0] in listed.get(p[1], ()) for p in ps)
        out[(lo, hi)] = dict(n=len(ps), recall=hit / max(len(ps), 1))
    return out


# ----------------------------------------------------------------------------------------------- online
def online(sv: Survey, images, cfg: dict) -> dict:
    mapper = gapmap.OnlineMapper(cfg)
    t = time.perf_counter()
    for n, im in zip(sv.names, images):
        mapper.add_frame(im, n)
    mapper.finish()
    wall = time.perf_counter() - t
    rep = mapper.report()
    comps = mapper.components()
    kept = [k for k in range(len(comps)) if k not in sv.ruined]
    est = mapper.trajectory()
    big = np.bincount(comps).argmax()
    members = np.flatnonzero(comps == big)
    err = [sv.corner_error(0, int(k), est[k]) for k in members] if comps[0] == big else []
    return dict(pieces=rep["components"], pieces_unruined=len(set(comps[kept].tolist())),
                truth25=sv.truth_pieces(0.25, False), truth25_unruined=sv.truth_pieces(0.25, True),
                largest=int(np.bincount(comps).max()), frames=len(comps), matched=rep["successfully_matched_pairs"],
                failed=rep["unsuccessful_attempts"], second=rep["second_chance_attempts"],
                second_ok=rep["second_chance_matched"], corrections=rep["corrections"],
                open_virtual=rep["virtual_links_open"], p50=rep["latency_ms"]["median"],
                p95=rep["latency_ms"]["p95"], wall=wall,
                max_corner_err=float(np.max(err)) if err else float("nan"))


# ------------------------------------------------------------------------------------------------ sparus
def sparus_pairs(cfg: dict, loop_path: bool) -> dict:
    fe = CachedFrontEnd(cfg)
    frames = [fe.features(fr.name, fr.image) for fr in open_frames(DATA / "sparus" / "sparus_snippet.mp4")]
    by_gap: dict[str, list[int]] = {"1": [0, 0], "2-4": [0, 0], "5-9": [0, 0], ">=10": [0, 0]}
    for i in range(len(frames)):
        for j in range(i + 1, len(frames)):
            g = j - i
            key = "1" if g == 1 else "2-4" if g < 5 else "5-9" if g < 10 else ">=10"
            r = fe.match(frames[i], frames[j])
            if not r.success and loop_path:
                r = fe.match_strong(frames[i], frames[j])
            by_gap[key][0] += int(r.success)
            by_gap[key][1] += 1
    return by_gap


# ------------------------------------------------------------------------------------------------- main
def _fmt_bins(stats: dict) -> str:
    cells = []
    for lo, hi in BINS:
        s = stats[(lo, hi)]
        if s["n"] == 0:
            cells.append("-")
            continue
        clean = "" if s["n_clean"] == s["n"] else f" [{100 * s['recall_clean']:.0f}%]"
        cells.append(f"{100 * s['recall']:.0f}%{clean} ({s['false']}/{s['wrong']}/{s['gross']})")
    return " | ".join(cells)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--per-bin", type=int, default=40)
    ap.add_argument("--backends", default="surf_ldb,orb,akaze,sift")
    ap.add_argument("--surveys", default="sim,scene1,scene2")
    ap.add_argument("--no-online", action="store_true")
    ap.add_argument("--no-sparus", action="store_true")
    ap.add_argument("--no-candidates", action="store_true", help="skip the candidate recall of the similarity search")
    ap.add_argument("--bins", default=None, help="only these overlap bins, e.g. 0.1-0.2,0.3-0.4 (pair recall)")
    ap.add_argument("--only-default", action="store_true", help="pair recall of the default loop path only")
    ap.add_argument("--loop-set", action="append", default=[], metavar="KEY=VALUE",
                    help="a [loop] value for every configuration of this run (repeatable), e.g. ratio=0.85")
    ap.add_argument("--size", default="256x192", help="frame size of the simulated surveys, e.g. 960x540")
    ap.add_argument("--out", default=None, help="also write the tables and raw numbers (recall.md, recall.json) here")
    args = ap.parse_args()
    only_bins = None if args.bins is None else {tuple(round(float(v), 1) for v in b.split("-"))
                                                for b in args.bins.split(",")}
    if only_bins is not None and not only_bins <= set(BINS):
        ap.error(f"--bins: known bins are {', '.join(f'{a}-{b}' for a, b in BINS)}")
    loop_defaults, loop_sets = gapmap.load_config()["loop"], {}
    for kv in args.loop_set:
        k, _, v = kv.partition("=")
        if k not in loop_defaults:
            ap.error(f"--loop-set: no [loop] key {k!r}")
        kind = type(loop_defaults[k])
        loop_sets[f"loop__{k}"] = (v.lower() in ("1", "true", "yes")) if kind is bool else kind(v)

    def _config(**sets):  # this run's configuration: the defaults, the --loop-set values, then ``sets``
        return _base_config(**{**loop_sets, **sets})
    lines = [f"load average at start: {os.getloadavg()[0]:.1f}", ""]
    raw: dict = {}

    def emit(s=""):
        print(s, flush=True)
        lines.append(s)

    head = "| survey | front-end | " + " | ".join(f"{lo:.1f}-{hi:.1f}" for lo, hi in BINS) + \
           " | non-overlapping: matched | extract ms/frame | ms/pair |"
    with tempfile.TemporaryDirectory() as tmp:
        size = tuple(int(v) for v in args.size.lower().split("x"))
        emit(f"frame size {size[0]}x{size[1]}")
        surveys = [Survey(Path(tmp), n, SURVEYS[n], size) for n in args.surveys.split(",")]
        emit("## Pair recall by true overlap (cell: recall within 3 px [the same over the pairs without a frame the "
             "simulator ruined on purpose, where some are] (corner error > 3 px / > 3 px and > 3 sigma of the link's "
             "own covariance / > 20 px))")
        if loop_sets:
            emit()
            emit("[loop] values of this run: " + ", ".join(f"{k[6:]} = {v}" for k, v in loop_sets.items()))
        emit()
        emit(head)
        emit("|" + "---|" * (head.count("|") - 1))
        for sv in surveys:
            images = sv.images()
            variants = [(f"{b} (fast path)", _config(frontend__backend=b), False) for b in args.backends.split(",")]
            variants.append(("default: surf_ldb + loop path", _config(), True))
            variants.insert(0, ("surf_ldb, no illumination flattening",
                                _config(frontend__illumination_sigma_proc_px=0.0), False))
            if args.only_default:
                variants = variants[-1:]
            for tag, cfg, lp in variants:
                r = pair_recall(sv, images, cfg, lp, args.per_bin, only_bins)
                raw.setdefault(sv.name, {})[tag] = {**r, "bins": {f"{k[0]}-{k[1]}" if isinstance(k, tuple) else k: v
                                                                  for k, v in r["bins"].items()}}
                cost = f"{r['fast_pair_ms']:.2f}"
                if lp:
                    cost += f" (+ loop path {r['strong_pair_ms']:.1f} ms/pair on {r['strong_pairs']} pairs, " \
                            f"{r['strong_features_ms']:.0f} ms/frame features)"
                emit(f"| {sv.name} | {tag} | {_fmt_bins(r['bins'])} | {r['bins']['none']['gross']}/"
                     f"{r['bins']['none']['n']} | {r['extract_ms']:.1f} | {cost} |")
        if not args.no_candidates:
            emit()
            emit("## Candidate recall of the visual-similarity search (pair listed among frame j's candidates)")
            emit()
            emit("| survey | " + " | ".join(f"{lo:.1f}-{hi:.1f}" for lo, hi in BINS) + " |")
            emit("|" + "---|" * (len(BINS) + 1))
            for sv in surveys:
                c = candidate_recall(sv, sv.images(), _config())
                emit(f"| {sv.name} | " + " | ".join("-" if c[b]["n"] == 0 else
                                                    f"{100 * c[b]['recall']:.0f}% of {c[b]['n']}" for b in BINS) + " |")
        if not args.no_online:
            emit()
            emit("## Online map (defaults, front-end every frame): pieces against the truth graph at >= 25 % overlap")
            emit()
            emit("| survey | front-end | frames | pieces (truth) | pieces without ruined frames (truth) | largest | "
                 "matched / failed | second chances (matched) | corrections | open virtual | max corner err px "
                 "(largest piece) | p50 / p95 ms |")
            emit("|" + "---|" * 12)
            for sv in surveys:
                images = sv.images()
                for tag, cfg in [("default", _config()),
                                 ("no loop path", _config(loop__second_chance=False)),
                                 ("previous default (no flattening, no loop path)",
                                  _config(loop__second_chance=False, frontend__illumination_sigma_proc_px=0.0))]:
                    o = online(sv, images, cfg)
                    raw.setdefault(sv.name, {})[f"online {tag}"] = o
                    emit(f"| {sv.name} | {tag} | {o['frames']} | {o['pieces']} ({o['truth25']}) | "
                         f"{o['pieces_unruined']} ({o['truth25_unruined']}) | {o['largest']} | {o['matched']} / "
                         f"{o['failed']} | {o['second']} ({o['second_ok']}) | {o['corrections']} | "
                         f"{o['open_virtual']} | {o['max_corner_err']:.1f} | {o['p50']:.0f} / {o['p95']:.0f} |")
    if not args.no_sparus and (DATA / "sparus" / "sparus_snippet.mp4").exists():
        emit()
        emit("## Real Sparus AUV video (22 frames, no truth): matched / attempted pairs by frame distance")
        emit()
        emit("| front-end | 1 | 2-4 | 5-9 | >= 10 |")
        emit("|---|---|---|---|---|")
        for tag, cfg, lp in [("surf_ldb, no flattening", _config(frontend__illumination_sigma_proc_px=0.0), False),
                             ("surf_ldb (fast path)", _config(), False), ("default: + loop path", _config(), True)]:
            g = sparus_pairs(cfg, lp)
            emit(f"| {tag} | " + " | ".join(f"{a}/{b}" for a, b in g.values()) + " |")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "recall.md").write_text("\n".join(lines) + "\n")
        (out / "recall.json").write_text(json.dumps(raw, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
