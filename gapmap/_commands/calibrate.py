"""`gapmap calibrate IMAGES_OR_VIDEO --board SPEC --out FILE`: a lens calibration from views of a chessboard or
ChArUco board (`gapmap.io._board`), written in the format `gapmap run --calibration` reads (INTERFACE.md, Files)."""

from __future__ import annotations

import argparse
import sys

from .run import add_camera_arguments

DEFAULT_MAX_VIEWS = 40


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", metavar="IMAGES_OR_VIDEO",
                        help="folder of images, glob pattern (quoted) or video of the board")
    parser.add_argument("--board", required=True, metavar="SPEC",
                        help="chessboard:COLSxROWS:SQUARE (inner corners, e.g. chessboard:9x6:0.025) or "
                             "charuco:COLSxROWS:SQUARE:MARKER:DICT (squares, e.g. "
                             "charuco:11x8:0.015:0.011:DICT_5X5_100)")
    parser.add_argument("--out", required=True, metavar="FILE", help="calibration file to write (.yaml, .yml or .json)")
    model = parser.add_mutually_exclusive_group()
    model.add_argument("--fisheye", action="store_true", help="the fisheye model (cv2.fisheye, 4 coefficients)")
    model.add_argument("--rational", action="store_true", help="the rational model (8 coefficients)")
    parser.add_argument("--max-views", type=int, default=DEFAULT_MAX_VIEWS, metavar="N",
                        help=f"look at N frames at most, evenly spread over the input (default {DEFAULT_MAX_VIEWS})")
    add_camera_arguments(parser, calibration=False)
    parser.add_argument("--force", action="store_true", help="overwrite an existing FILE")
    parser.add_argument("--quiet", action="store_true", help="print nothing but errors")


def main(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .._errors import ConfigError, InputError
    from ..io import open_frames, save_calibration
    from ..io._board import calibrate_views, find_views, parse_board

    board = parse_board(args.board)
    out = Path(args.out)
    if out.suffix.lower() not in (".yaml", ".yml", ".json"):
        raise ConfigError(f"--out: a calibration file is .yaml, .yml or .json, got {out.name}")
    if out.exists() and not args.force:
        raise InputError(f"{out} exists (use --force to overwrite it)")
    if not out.parent.is_dir():
        raise InputError(f"--out: folder not found: {out.parent}")
    if args.max_views < 1:
        raise ConfigError(f"--max-views must be >= 1, got {args.max_views}")
    # a bag's camera_info would undistort the board views
    source = open_frames(args.input, camera_info=False, topic=args.topic)
    try:
        every = max(1, -(-len(source) // args.max_views))
    except TypeError:  # a video that does not say how many frames it has
        every = 1
    if every > 1:
        source = open_frames(args.input, every=every, camera_info=False, topic=args.topic)
    views = find_views(source, board)
    for name, reason in source.skipped[:3]:
        print(f"gapmap: skipped {name}: {reason}", file=sys.stderr)
    model = "fisheye" if args.fisheye else "rational_polynomial" if args.rational else "plumb_bob"
    result = calibrate_views(views, board, model)
    cal = result.calibration
    save_calibration(cal, out, extra={"rms_reprojection_error_px": result.rms_px, "views": len(views.names),
                                      "board": str(board)})
    if not args.quiet:
        K, (w, h) = cal.camera_matrix, cal.image_size
        worst = int(result.view_rms_px.argmax())
        print(f"calibrated {model} ({w}x{h}) from {len(views.names)} of {views.tried} views: RMS reprojection "
              f"error {result.rms_px:.3f} px (worst view {views.names[worst]}: {result.view_rms_px[worst]:.3f} px)")
        print(f"  fx {K[0, 0]:.2f}  fy {K[1, 1]:.2f}  cx {K[0, 2]:.2f}  cy {K[1, 2]:.2f}  distortion "
              + " ".join(f"{v:.5g}" for v in cal.distortion))
        print(f"  wrote {out} (use: gapmap run INPUT --calibration {out})")
    return 0
