"""Visual-similarity search: the inverted-file `SimilarityIndex` against the exhaustive `DescriptorBank`.

Recall: online, as the mapper queries (frame k against frames 0..k-1), the candidates
`gapmap._mapper.similar_frames` picks from the index's counts against the ones it picks from the exhaustive
counts ("all"), and against those of them whose footprints truly overlap (true_pairs.csv; "true": the others are
look-alike counts of 4-7 on frames that do not overlap, which an index cannot be expected to find).
Timing: per-query wall and CPU (process) ms at 1000 / 5000 / 10000 frames, the larger banks synthesised by
reusing the real frames' descriptors (timing only). CPU ms is the steadier figure on a shared machine.

    .venv/bin/python benchmarks/bench_index.py --survey large --survey sidelap:1000 --survey real:scene1 \
        --sizes 1000,5000,10000 --work /tmp/bench_index

Surveys: ``PRESET`` or ``PRESET:FRAMES`` (procedural texture) or ``real:sceneN`` (the sidelap preset on
``../shared/data/seabed_pair/sceneN.png``), all at 256x192, features from ``make_extractor(load_config())``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

import gapmap
from gapmap._config import load_config
from gapmap._mapper import similar_frames
from gapmap.features import DescriptorBank, Features, SimilarityIndex, index_settings, make_extractor
from gapmap.io import read_table
from gapmap.simulate import simulate_survey

REPO = Path(__file__).resolve().parents[1]


def _save(path: Path, desc: list[np.ndarray]) -> None:
    counts = np.array([len(d) for d in desc])
    D = np.zeros((len(desc), counts.max(), desc[0].shape[1]), np.uint8)
    for i, d in enumerate(desc):
        D[i, : len(d)] = d
    np.savez(path, desc=D, counts=counts)


def survey_features(spec: str, work: Path, cfg) -> tuple[list[Features], set]:
    """Features of every frame of the survey ``spec`` and its overlapping pairs ``{(i, j)}`` (cached in ``work``)."""
    out = work / spec.replace(":", "_")
    cache = out / "descriptors.npz"
    name, _, arg = spec.partition(":")
    if name == "dir":  # an existing survey folder (e.g. `gapmap simulate --preset dive`), FOLDER[:FRAMES]
        folder, _, frames = arg.partition(":")
        out = Path(folder)
        cache = work / f"{out.name}_{frames or 'all'}.npz"
    if not cache.exists() and name == "dir":
        files = sorted((out / "images").glob("frame_*.png"))[: int(frames) if frames else None]
        _save(cache, [make_extractor(cfg).extract(cv2.imread(str(f))).descriptors for f in files])
    if not cache.exists():
        if name == "real":
            kw = dict(source=REPO.parent / "shared" / "data" / "seabed_pair" / f"{arg}.png")
            name = "sidelap"
        else:
            kw = dict(n_frames=int(arg)) if arg else {}
        simulate_survey(out, name, seed=0, image_size=(256, 192), force=True, **kw)
        ex = make_extractor(cfg)
        _save(cache, [ex.extract(cv2.imread(str(f))).descriptors for f in sorted((out / "images").glob("frame_*.png"))])
    z = np.load(cache)
    desc = z["desc"]  # once: every z["desc"] reads the whole array again (1000 frames x 8 MB held by the views)
    feats = [Features(np.zeros((c, 2)), desc[i, :c], True, (256, 192), 1.0) for i, c in enumerate(z["counts"])]
    t = read_table(out / "true_pairs.csv", ["i", "j"])
    return feats, {(int(i), int(j)) for i, j in zip(t["i"], t["j"])}


def recall(feats, overlapping, cfg, variants: dict) -> list[dict]:
    """Online recall of each index variant against the exhaustive bank's candidates."""
    s = cfg["search"]
    ratio, mc, mm = s["similarity_ratio"], s["similarity_max_candidates"], s["similarity_min_matches"]
    bank = DescriptorBank(64)
    idx = {name: SimilarityIndex(64, **kw) for name, kw in variants.items()}
    stats = {name: dict(hit=0, tot=0, thit=0, ttot=0, cpu=0.0, wall=0.0, add=0.0, short=0) for name in variants}
    ex_cpu = 0.0
    for k, f in enumerate(feats):
        if k >= 2:
            c0 = time.process_time()
            want = similar_frames(bank.similarity(f, ratio), k, mc, mm)
            ex_cpu += time.process_time() - c0
            true = [c for c in want if (c, k) in overlapping]
            for name, ix in idx.items():
                st = stats[name]
                c0, w0 = time.process_time(), time.perf_counter()
                got = similar_frames(ix.similarity(f, ratio), k, mc, mm)
                st["cpu"] += time.process_time() - c0
                st["wall"] += time.perf_counter() - w0
                st["short"] += len(ix.shortlist(f, ratio))
                st["hit"] += len(set(got) & set(want))
                st["tot"] += len(want)
                st["thit"] += len(set(got) & set(true))
                st["ttot"] += len(true)
        bank.add(f)
        for name, ix in idx.items():
            c0 = time.process_time()
            ix.add(f)
            stats[name]["add"] += time.process_time() - c0
    n = len(feats)
    rows = [dict(variant="exhaustive", recall=1.0, recall_true=1.0, cpu_ms=1e3 * ex_cpu / n, shortlist=n / 2)]
    for name, st in stats.items():
        rows.append(dict(variant=name, recall=st["hit"] / max(st["tot"], 1), recall_true=st["thit"] / max(st["ttot"], 1),
                         cpu_ms=1e3 * st["cpu"] / n, add_ms=1e3 * st["add"] / n, shortlist=st["short"] / n,
                         candidates=st["tot"]))
    return rows


def timing(feats, cfg, sizes: list[int], queries: int) -> list[dict]:
    """Per-query cost at each bank size (frames beyond the survey reuse its descriptors, rolled bit-wise per
    copy so no two frames are identical)."""
    ratio = cfg["search"]["similarity_ratio"]
    rows = []
    rng = np.random.default_rng(0)
    for n in sizes:
        bank, ix = DescriptorBank(n), SimilarityIndex(n, **index_settings(cfg))
        t_add = 0.0
        for k in range(n):
            f = feats[k % len(feats)]
            if k >= len(feats):  # a different copy: flip a few random bits of each descriptor
                d = f.descriptors.copy()
                d[np.arange(len(d)), rng.integers(0, d.shape[1], len(d))] ^= np.uint8(1 << int(rng.integers(8)))
                f = Features(f.keypoints, d, True, f.image_size, f.scale)
            bank.add(f)
            c0 = time.process_time()
            ix.add(f)
            t_add += time.process_time() - c0
        qs = [feats[int(i)] for i in rng.choice(len(feats), queries, replace=False)]
        bank.similarity(qs[0], ratio), ix.similarity(qs[0], ratio)  # compiled, warm
        for name, store in (("exhaustive", bank), ("ivf", ix)):
            c0, w0 = time.process_time(), time.perf_counter()
            for q in qs:
                store.similarity(q, ratio)
            cpu, wall = (time.process_time() - c0) / queries, (time.perf_counter() - w0) / queries
            mem = store.bank._bank.nbytes if name == "ivf" else bank._bank.nbytes
            extra = ix.memory_bytes() if name == "ivf" else 0
            rows.append(dict(frames=n, variant=name, cpu_ms=1e3 * cpu, wall_ms=1e3 * wall,
                             add_ms=1e3 * t_add / n if name == "ivf" else 0.0,
                             bank_mb=mem / 2**20, index_mb=extra / 2**20))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--survey", action="append", default=None, help="PRESET[:FRAMES] or real:sceneN (repeatable)")
    ap.add_argument("--sizes", default="1000,5000,10000", help="bank sizes for the timing table ('' = none)")
    ap.add_argument("--queries", type=int, default=40, help="queries per timing")
    ap.add_argument("--work", default="/tmp/bench_index", help="survey + descriptor cache folder")
    ap.add_argument("--variants", default="default", help="comma list of index variants: default, words=N, "
                    "probes=N, shortlist=N, dist=F, desc=M (index only each frame's strongest M descriptors), noexpand; "
                    "joined by + to change several settings of the default at once (probes=4+desc=200)")
    ap.add_argument("--timing-only", action="store_true", help="skip the recall table (descriptors of the first survey)")
    args = ap.parse_args(argv)
    cfg = load_config()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    base = index_settings(cfg)
    variants = {}
    for v in args.variants.split(","):
        kw = dict(base)
        for part in v.split("+"):  # several changes at once: probes=4+desc=200
            if part.startswith("words="):
                kw["n_words"] = int(part[6:])
            elif part.startswith("probes="):
                kw["probes"] = int(part[7:])
            elif part.startswith("shortlist="):
                kw["shortlist"] = int(part[10:])
            elif part.startswith("dist="):
                kw["max_distance_frac"] = float(part[5:])
            elif part.startswith("desc="):
                kw["max_descriptors"] = int(part[5:])
            elif part.startswith("minvotes="):
                kw["min_votes"] = int(part[9:])
            elif part.startswith("top="):
                kw["expand_top"] = int(part[4:])
            elif part == "bycounts":
                kw["expand_by"] = "counts"
            elif part == "noexpand":
                kw["expand_top"] = 0
            elif part != "default":
                ap.error(f"unknown variant {part!r}")
        variants[f"ivf {v}"] = kw
    print(f"gapmap {gapmap.__version__}; settings {base}; timings are noisy on a shared machine", flush=True)
    surveys = args.survey or ["real:scene1", "large", "sidelap:1000"]
    feats0 = None
    print("| survey | frames | variant | recall (all) | recall (true overlaps) | candidates | shortlist | "
          "CPU ms/query (mean over the survey) | add ms |")
    print("|---|---|---|---|---|---|---|---|---|")
    for spec in surveys:
        feats, overlapping = survey_features(spec, work, cfg)
        feats0 = feats0 if feats0 is not None and len(feats0) >= len(feats) else feats
        if args.timing_only:
            break
        for r in recall(feats, overlapping, cfg, variants):
            print(f"| {spec} | {len(feats)} | {r['variant']} | {r['recall']:.3f} | {r['recall_true']:.3f} | "
                  f"{r.get('candidates', '')} | {r['shortlist']:.0f} | {r['cpu_ms']:.2f} | {r.get('add_ms', 0):.2f} |",
                  flush=True)
    sizes = [int(s) for s in args.sizes.split(",") if s]
    if sizes:
        print("\n| frames | search | CPU ms/query | wall ms/query | add ms/frame | bank MB | index MB |")
        print("|---|---|---|---|---|---|---|")
        for r in timing(feats0, cfg, sizes, args.queries):
            print(f"| {r['frames']} | {r['variant']} | {r['cpu_ms']:.2f} | {r['wall_ms']:.2f} | {r['add_ms']:.2f} | "
                  f"{r['bank_mb']:.0f} | {r['index_mb']:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
