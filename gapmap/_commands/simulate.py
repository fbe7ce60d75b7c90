"""`gapmap simulate OUT_DIR`: write a synthetic survey with exact ground truth (see gapmap.simulate)."""

from __future__ import annotations

import argparse
import time

from .._errors import ConfigError


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 512x384, got {text!r}") from None
    return w, h


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..simulate._trajectory import PRESETS
    from ..simulate._video import PRESET_DESCRIPTION

    described = {k: v.description for k, v in PRESETS.items()} | {"video": PRESET_DESCRIPTION}
    parser.add_argument("out_dir", metavar="OUT_DIR", help="folder to write (must be empty unless --force)")
    parser.add_argument("--preset", default="dense", choices=list(described),
                        help="survey scenario (default: dense). " + "; ".join(
                            f"{k}: {v}" for k, v in described.items()).replace("%", "%%"))  # argparse formats help with %
    parser.add_argument("--seed", type=int, default=0, help="random seed (same seed, same bytes)")
    parser.add_argument("--frames", type=int, default=None, help="number of frames (default: the preset's)")
    parser.add_argument("--source", default=None, metavar="IMAGE",
                        help="texture image (e.g. a large seafloor mosaic) instead of the procedural seabed")
    parser.add_argument("--size", type=_size, default=None, metavar="WxH",
                        help="original frame size (default: the preset's, 512x384 for most, 256x192 for dive, "
                             "1920x1080 for video)")
    video = parser.add_argument_group("video preset")
    video.add_argument("--duration", type=float, default=None, metavar="SECONDS",
                       help="length of the video (default 60; or --frames)")
    video.add_argument("--fps", type=float, default=None, help="frame rate (default 30)")
    video.add_argument("--distortion", type=float, default=None, metavar="STRENGTH",
                       help="barrel lens strength, k1 = -STRENGTH, k2 = 0.15 STRENGTH (0-0.3, default 0.12; 0: none)")
    video.add_argument("--no-distortion", action="store_true",
                       help="the same survey through a lens without distortion (as --distortion 0)")
    parser.add_argument("--side-overlap", type=float, default=None, metavar="FRAC",
                        help="overlap of neighbouring lawnmower tracks, fraction of the frame width (0.05-0.95; "
                             "default: the preset's, e.g. sidelap 0.3)")
    parser.add_argument("--shuffle", action="store_true", help="random acquisition order")
    parser.add_argument("--overview", action="store_true", help="also write overview.png (trajectory over texture)")
    parser.add_argument("--clean", action="store_true",
                        help="no underwater degradations (light fall-off, colour cast, noise, blur)")
    parser.add_argument("--config", default=None, help="TOML config file (its [simulate] section is used)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config key, e.g. simulate.noise_std=5")
    parser.add_argument("--force", action="store_true", help="overwrite a non-empty OUT_DIR")


def main(args: argparse.Namespace) -> int:
    from .._config import load_config
    from ..simulate import simulate_survey

    if args.frames is not None and args.frames < 2:
        raise ConfigError(f"--frames must be at least 2, got {args.frames}")
    if args.no_distortion and args.distortion not in (None, 0.0):
        raise ConfigError("--no-distortion and --distortion contradict each other")
    cfg = load_config(args.config, args.set)
    t0 = time.perf_counter()
    meta = simulate_survey(args.out_dir, preset=args.preset, seed=args.seed, n_frames=args.frames,
                           source=args.source, shuffle=args.shuffle, overview=args.overview,
                           image_size=args.size, force=args.force, degrade=not args.clean, config=cfg,
                           side_overlap=args.side_overlap, duration_s=args.duration, fps=args.fps,
                           distortion=0.0 if args.no_distortion else args.distortion)
    if args.preset == "video":
        lens = meta["lens"]
        print(f"wrote {args.out_dir}/video.mp4: {meta['frames']} frames ({meta['image_size'][0]}x"
              f"{meta['image_size'][1]}, {meta['fps']:g} fps, {meta['duration_s']:g} s) in "
              f"{time.perf_counter() - t0:.1f} s through a {lens['model']} lens of strength {lens['strength']:g} "
              f"(corners {lens['corner_shift_px']:.1f} px; calibration.yaml): {meta['jumps']} jumps, "
              f"{meta['blurred']} blurred, {meta['components']} component(s) at >= "
              f"{meta['component_min_overlap']:.0%} overlap")
        return 0
    print(f"wrote {meta['frames']} frames ({meta['image_size'][0]}x{meta['image_size'][1]}) to {args.out_dir} "
          f"in {time.perf_counter() - t0:.1f} s: {meta['jumps']} jumps, {meta['blurred']} blurred, "
          f"{meta['low_texture']} low-texture, {meta['non_overlapping_consecutive_pairs']} non-overlapping "
          f"consecutive pairs, {meta['overlapping_pairs']} overlapping pairs, {meta['components']} component(s)")
    return 0
