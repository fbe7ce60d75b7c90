"""`gapmap demo [--out DIR]`: the whole pipeline on the built-in synthetic seabed survey, no data needed.

Simulates the ``demo`` preset (procedural seabed, lawnmower with jumps, blurred and textureless frames),
maps it online (``DIR/proposed``), runs the image-to-image baseline (``DIR/iti``), evaluates both against
the ground truth and prints a table like the paper's Table 1. Pictures: ``DIR/*/mosaic.png`` (the simulator's
light fall-off, colour cast and exposure flicker are on, and removed by the mosaic's illumination correction),
its ``seams.png`` and ``flatfield.png``, and ``DIR/*/trajectory.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..simulate import PRESETS

    parser.add_argument("--out", default="gapmap-demo", metavar="DIR", help="output folder (default ./gapmap-demo)")
    parser.add_argument("--preset", default="demo", choices=list(PRESETS), help="survey preset (default demo)")
    parser.add_argument("--seed", type=int, default=0, help="survey seed")
    parser.add_argument("--config", default=None, metavar="FILE", help="TOML config file")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    parser.add_argument("--force", action="store_true", help="overwrite a non-empty DIR")
    parser.add_argument("--quiet", action="store_true", help="only the final table")


def main(args: argparse.Namespace) -> int:
    from .._config import load_config
    from .._mapper import piece_frames
    from .._run import prepare_out_dir, run_mapping
    from ..baselines import run_baseline
    from ..simulate import simulate_survey
    from ..evaluation import evaluate_run
    from .eval import table

    cfg = load_config(args.config, args.set)
    out = prepare_out_dir(args.out, force=args.force)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr))
    t0 = time.perf_counter()
    survey = out / "survey"
    meta = simulate_survey(survey, preset=args.preset, seed=args.seed, force=True, config=cfg)
    say(f"simulated {meta['frames']} frames ({meta['non_overlapping_consecutive_pairs']} non-overlapping "
        f"consecutive pairs, {len(meta.get('blurred_frames', []))} blurred, "
        f"{len(meta.get('low_texture_frames', []))} textureless) in {survey}")
    images, truth = survey / "images", survey / "groundtruth.csv"
    cache = out / "cache"  # shared: ITI reuses the mapper's features and consecutive matches
    rows = {}
    say("mapping online (proposed method) ...")
    run_mapping(images, out / "proposed", cfg, cache_dir=cache, force=True, quiet=args.quiet, seed=args.seed)
    rows["proposed"] = evaluate_run(out / "proposed", truth)
    say("image-to-image baseline (ITI) ...")
    run_baseline("iti", images, out / "iti", cfg, cache_dir=cache, force=True, quiet=args.quiet, seed=args.seed)
    rows["ITI"] = evaluate_run(out / "iti", truth)
    print(f"\n{meta['frames']}-frame simulated survey with gaps: errors in px (paper Table 1 columns)")
    print(table(rows))
    p = rows["proposed"]
    print(f"\nproposed: {p['virtual_links_added']} virtual links added, {p['virtual_links_removed']} removed, "
          f"{p['corrections']} corrections")
    rep = json.loads((out / "proposed" / "report.json").read_text())
    apart = "; ".join(f"frames {piece_frames(a)}: {a['why']}" for a in rep.get("unattached", []))
    print(f"map: {rep['components']} piece(s), largest {max(rep['component_sizes'])} of {rep['frames']} frames "
          f"({meta['jumps']} gaps at ~{100 * meta.get('side_overlap', 0):.0f} % side overlap; loop path: "
          f"{rep.get('second_chance_matched', 0)} of {rep.get('second_chance_attempts', 0)} second chances joined "
          f"pieces)" + (f"; apart: {apart}" if apart else ""))
    print(f"pictures: {out / 'proposed' / 'mosaic.png'} (seams.png, flatfield.png beside it), "
          f"{out / 'proposed' / 'trajectory.png'} "
          f"(and {out / 'iti'}/); {time.perf_counter() - t0:.0f} s in all")
    return 0
