"""The `gapmap` command line: a thin argparse front over `gapmap._commands.*`.

Every user error (`GapmapError`) becomes one line on stderr and exit status 2; Ctrl-C exits 130, SIGTERM 143
(`gapmap run` first saves its progress: `gapmap._interrupt`).
A command that maps starts the numba warm-up in the background when numba's cache is cold (`gapmap._warmup`).
Each sub-command lives in its own module ``gapmap/_commands/<name>.py`` exposing
``add_arguments(parser)`` and ``main(args) -> int``; modules are imported only when their command runs,
so ``gapmap --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from ._environment import check_environment
from ._errors import GapmapError

COMMANDS = {
    "simulate": "write a synthetic survey with ground truth",
    "run": "online mapping of a folder of images, a glob, a video, a ROS bag or a live camera / stream",
    "baseline": "the comparison methods: iti, aga, offline",
    "calibrate": "a lens calibration file from views of a chessboard or ChArUco board",
    "eval": "errors of a run against ground truth (or on AGA correspondences)",
    "sweep": "parameter sweeps over configs, surveys and seeds",
    "tune": "gradient-based tuning of noise covariances",
    "demo": "the whole pipeline on a built-in synthetic survey",
    "warmup": "compile the numba kernels into numba's cache (once, after installing)",
}
# Commands that run the numba kernels: on a cold cache they start the background warm-up (gapmap._warmup).
_WARMS_UP = ("run", "baseline", "sweep", "tune", "demo")


def _module(name: str):
    return importlib.import_module(f"gapmap._commands.{name}")


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one clear line, exit 2 (argparse's own convention)
        self.exit(2, f"gapmap: {message}\n")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    parser = _Parser(prog="gapmap", description="Online underwater optical mapping through trajectory gaps.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, help_ in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        if name == command:  # only the chosen command's module is imported
            _module(name).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    command = next((a for a in argv if not a.startswith("-")), None)
    if command is not None and command not in COMMANDS:
        print(f"gapmap: unknown command {command!r} (choose from {', '.join(COMMANDS)})", file=sys.stderr)
        return 2
    parser = build_parser(command)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    from ._interrupt import immediate_signals, pause_point

    try:
        check_environment()  # numba / JAX settings that would fail mid-command
        with immediate_signals():  # Ctrl-C before `gapmap run` defers it is never lost in a JAX callback
            pause_point("start")
            if args.command in _WARMS_UP:
                from ._warmup import start_background
                start_background()
            return int(_module(args.command).main(args) or 0)
    except GapmapError as e:
        print(f"gapmap: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:  # gapmap._interrupt.Interrupted: the driver already said what it saved
        if not getattr(e, "told", False):
            print("gapmap: interrupted", file=sys.stderr)
        return 128 + int(getattr(e, "signum", 2))


if __name__ == "__main__":
    sys.exit(main())
