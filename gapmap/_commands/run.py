"""`gapmap run INPUT --out OUT_DIR`: online mapping of a folder of images, a glob, a video, a ROS bag, or a live
input: a camera (``/dev/video0``, ``camera:0``), a stream URL, ``gst:PIPELINE``, ``--follow FOLDER``
(gapmap._run, gapmap.io._sources)."""

from __future__ import annotations

import argparse
import sys


def add_input_arguments(parser: argparse.ArgumentParser) -> None:
    """The options `run` and `baseline` share: input selection, config, output folder, cache."""
    parser.add_argument("input", metavar="INPUT", help="folder of images, glob pattern (quoted), video file or ROS bag "
                                                       "(.bag, ROS 2 bag folder, .mcap, .db3); for run also a "
                                                       "camera (/dev/video0, camera:0), a stream URL (rtsp://, "
                                                       "udp://, http://...) or gst:PIPELINE")
    parser.add_argument("--out", required=True, metavar="OUT_DIR", help="output folder")
    parser.add_argument("--config", default=None, metavar="FILE", help="TOML config file (defaults: gapmap/data/default.toml)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config key, e.g. --set search.subset_size=3 (repeatable)")
    parser.add_argument("--every", type=int, default=1, metavar="K", help="use every K-th frame")
    parser.add_argument("--start", default=None,
                        help="first frame: a frame number, or for a video a time (12.5s, MM:SS or HH:MM:SS.fff)")
    parser.add_argument("--end", default=None, help="end frame, exclusive (a frame number or, for a video, a time)")
    parser.add_argument("--cache-dir", default=None, metavar="DIR",
                        help="match cache folder (default OUT_DIR/cache; share it between runs and sweeps)")
    parser.add_argument("--seed", type=int, default=0, help="MSAC seed (runs are deterministic for a seed)")
    parser.add_argument("--force", action="store_true", help="overwrite the outputs in a non-empty OUT_DIR")
    parser.add_argument("--quiet", action="store_true", help="no progress bar or summary (for scripts)")
    parser.add_argument("--no-pictures", action="store_true", help="skip mosaic.png and trajectory.png")
    add_camera_arguments(parser)


def add_camera_arguments(parser: argparse.ArgumentParser, calibration: bool = True) -> None:
    """The options `run`, `baseline`, `tune` and (``calibration=False``) `calibrate` share: the lens and a ROS
    bag's topics."""
    if calibration:
        parser.add_argument("--calibration", default=None, metavar="FILE",
                            help="lens calibration (OpenCV YAML/JSON or ROS camera_info YAML, e.g. from gapmap "
                                 "calibrate): every frame is undistorted first")
    parser.add_argument("--topic", default=None, metavar="NAME",
                        help="ROS bag: the image topic (sensor_msgs/Image or CompressedImage; default: the only one)")
    if calibration:
        parser.add_argument("--camera-info", default=None, metavar="TOPIC",
                            help="ROS bag: the sensor_msgs/CameraInfo topic used as the calibration when no "
                                 "--calibration is given (default: the one beside the image topic; 'none': frames "
                                 "as recorded)")


def bag_options(args: argparse.Namespace) -> dict:
    """``topic`` and ``camera_info`` for `open_frames` from ``--topic`` / ``--camera-info`` (``none``: False)."""
    info = args.camera_info
    return {"topic": args.topic, "camera_info": False if info is not None and info.lower() == "none" else info}


def camera_options(args: argparse.Namespace) -> dict:
    """`bag_options` and ``calibration`` (``--calibration``): what `run_mapping` takes about the camera."""
    return {"calibration": args.calibration, **bag_options(args)}


def _position(text):
    if text is None:
        return None
    t = str(text).strip()
    return int(t) if t.lstrip("+-").isdigit() else t


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_input_arguments(parser)
    parser.add_argument("--resume", action="store_true",
                        help="continue the interrupted run in OUT_DIR (a live input: keep its map and go on with "
                             "what arrives now)")
    parser.add_argument("--follow", action="store_true",
                        help="INPUT is a folder frames are still being written into: map new files as they appear, "
                             "end after live.quiet_s without one, or on Ctrl-C")
    parser.add_argument("--realtime", action="store_true",
                        help="read a video at its own frame rate, dropping frames the mapper has no time for "
                             "(live.drop_policy): a rehearsal of a live run")
    parser.add_argument("--live", nargs="?", type=int, const=8765, default=None, metavar="PORT",
                        help="serve a live view of the map on http://127.0.0.1:PORT/ (default 8765; 0: a free port; "
                             "the address: --set run.live_host=...); after the run it keeps showing the final map "
                             "until Ctrl-C (see --live-linger)")
    parser.add_argument("--live-linger", type=float, default=None, metavar="SECONDS",
                        help="with --live: keep serving the final map this long after the run, then exit "
                             "(0: exit at once; default: until Ctrl-C)")


def summary(rep: dict, out) -> str:
    from .._mapper import piece_frames
    lat = rep.get("latency_ms") or {}
    lines = [f"mapped {rep['frames']} frames into {out} in {rep.get('wall_s', rep['runtime_s']):.1f} s",
             f"  matched pairs {rep['successfully_matched_pairs']}, unsuccessful attempts "
             f"{rep['unsuccessful_attempts']}, virtual links {rep['virtual_links_added']} added / "
             f"{rep['virtual_links_removed']} removed, corrections {rep['corrections']}"]
    kf = rep.get("keyframes") or {}
    if kf.get("enabled"):
        why = ", ".join(f"{n} {r}" for r, n in kf["reasons"].items() if n)
        every = int(kf.get("track_every", 1))
        lines.append(f"  keyframes: {kf['keyframes']} of {kf['frames_read']} frames read ({why}); {kf['tracked']} "
                     f"tracked, {kf['untracked']} failed to track"
                     + (f"; every {_ordinal(every)} frame read (keyframes.track_rate)" if every > 1 else ""))
    if "drop_policy" in rep:
        lines.append(f"  frames received {rep['frames_received']}, mapped {rep['frames']}, dropped "
                     f"{rep['frames_dropped']} (live.drop_policy = {rep['drop_policy']})"
                     + (f"; input ended: {rep['input_ended']}" if rep.get("input_ended") else ""))
    if rep.get("camera"):
        cam = rep["camera"]
        lines.append(f"  frames undistorted ({cam['model']}, {cam['coefficients']} coefficients) with {cam['file']}")
    if lat:
        lines.append(f"  per-frame latency: median {lat['median']:.0f} ms, p95 {lat['p95']:.0f} ms")
    if rep.get("components", 1) > 1:
        lines.append(f"  {rep['components']} pieces (sizes {rep.get('component_sizes')})")
        for piece in rep.get("unattached", [])[:5]:
            lines.append(f"    frames {piece_frames(piece)} ({piece['size']}) apart: {piece['why']}"
                         + (f" ({piece['attempts']} attempts)" if piece["attempts"] else ""))
    if rep.get("skipped_frames"):
        lines.append(f"  skipped {len(rep['skipped_frames'])} frame(s): "
                     + "; ".join(f"{s['name']}: {s['reason']}" for s in rep["skipped_frames"][:3]))
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    from .._config import load_config
    from .._errors import ConfigError
    from .._run import run_mapping

    if args.resume and args.force:
        raise ConfigError("--resume and --force exclude each other")
    cfg = load_config(args.config, args.set)
    live = _live_server(args, cfg)  # binds its port now: a port in use fails before any mapping
    rep = None
    try:
        rep = run_mapping(args.input, args.out, cfg, cache_dir=args.cache_dir, seed=args.seed, resume=args.resume,
                          force=args.force, quiet=args.quiet, every=args.every, start=_position(args.start),
                          end=_position(args.end), render=not args.no_pictures,
                          follow=args.follow, realtime=args.realtime, watch=None if live is None else live.attach,
                          **camera_options(args))
        if not args.quiet:
            print(summary(rep, args.out), file=sys.stderr)
        if live is not None:
            live.finish_run(rep)
            live.linger(args.live_linger)
    finally:
        if live is not None:
            if rep is None:
                live.finish_run(None)
            live.close()
    return 0


def _live_server(args: argparse.Namespace, cfg):
    """The `gapmap.live.LiveServer` of ``--live PORT`` (None without it), its address printed."""
    from .._errors import ConfigError

    if args.live is None:
        if args.live_linger is not None:
            raise ConfigError("--live-linger needs --live")
        return None
    if not 0 <= args.live <= 65535:
        raise ConfigError(f"--live: port {args.live} is not a port number (0-65535)")
    if args.live_linger is not None and not args.live_linger >= 0:
        raise ConfigError("--live-linger: give a number of seconds >= 0")
    from ..live import LiveServer

    r = cfg["run"]
    live = LiveServer(r["live_host"], args.live, r["live_preview_px"], r["live_max_pixels"])
    print(f"gapmap: live view at {live.url}", file=sys.stderr, flush=True)
    return live


def _ordinal(k: int) -> str:
    return f"{k}" + ("th" if 10 <= k % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(k % 10, "th"))
