"""`gapmap eval OUT_DIR --truth groundtruth.csv`: the paper's three errors of a run against ground truth, and / or
(``--aga AGA_OUT_DIR``) its scores on the correspondences of an AGA run. The evaluation is `gapmap.evaluation`
(`evaluate_folder`, which writes ``OUT_DIR/metrics.json``); this module parses the arguments and prints a table.
"""

from __future__ import annotations

import argparse
from pathlib import Path

ERRORS = (("centre_error", "image centre"), ("transfer_error", "symmetric transfer"),
          ("mosaic_error", "mosaic frame"))
AGA_ERRORS = (("aga_centre_error", "centre vs AGA"), ("aga_transfer_error", "symmetric transfer"),
              ("aga_mosaic_error", "mosaic frame"))


def table(rows: dict[str, dict]) -> str:
    """A paper-style table (Table 1): one row per method."""
    head = (f"{'method':<10} {'matched':>8} {'failed':>7} | " +
            " | ".join(f"{label:^26}" for _, label in ERRORS))
    sub = f"{'':<10} {'pairs':>8} {'tries':>7} | " + " | ".join(f"{'mean':>8} {'std':>8} {'max':>8}" for _ in ERRORS)
    lines = [head, sub, "-" * len(head)]
    for name, m in rows.items():
        cells = " | ".join(f"{m[k]['mean']:8.2f} {m[k]['std']:8.2f} {m[k]['max']:8.2f}" for k, _ in ERRORS)
        lines.append(f"{name:<10} {m.get('successfully_matched_pairs', ''):>8} {m.get('unsuccessful_attempts', ''):>7}"
                     f" | {cells}")
    return "\n".join(lines)


def _print_aga(m: dict) -> None:
    print("on AGA correspondences (px):        " + " | ".join(f"{label:^26}" for _, label in AGA_ERRORS))
    print("                                    " + " | ".join(
        f"{m[k]['mean']:8.2f} {m[k]['std']:8.2f} {m[k]['max']:8.2f}" for k, _ in AGA_ERRORS))
    print(f"({m['aga_pairs']} AGA pairs, {m['aga_correspondences']} correspondences from {m['aga_dir']})")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out_dir", metavar="OUT_DIR", help="output folder of gapmap run / baseline")
    parser.add_argument("--truth", default=None, metavar="CSV", help="groundtruth.csv (INTERFACE.md columns)")
    parser.add_argument("--aga", default=None, metavar="AGA_OUT_DIR",
                        help="score without truth: errors on the correspondences of a `gapmap baseline aga` run")


def main(args: argparse.Namespace) -> int:
    from ..evaluation import evaluate_folder

    m = evaluate_folder(args.out_dir, truth=args.truth, aga=args.aga)
    written = Path(args.out_dir) / "metrics.json"
    if args.aga is not None:
        _print_aga(m)
    if args.truth is None:
        print(f"(written to {written})")
        return 0
    print(table({m.get("method", Path(args.out_dir).name): m}))
    print(f"(px; {m['frames']} frames, {m['overlapping_pairs']} truly overlapping pairs; written to {written})")
    return 0
