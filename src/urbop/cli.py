"""The ``urbop`` command line.

Each command lives in ``urbop.commands.<name>`` with ``register(subparsers)`` and
``run(args) -> int``. Bad input never shows a traceback: the project's exceptions and
argparse's complaints become one line on stderr and a non-zero exit (2 for bad input, 1 for a
failure while running, 130 for Ctrl-C).
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import re
import sys
from typing import Sequence

from urbop import __version__
from urbop.errors import UrbopError

COMMANDS = ("sim", "run", "replay", "track", "calibrate", "sweep", "vurc", "init-rig", "view")


class OneLineParser(argparse.ArgumentParser):
    """argparse, but an error is one line naming the command, the problem and where to look.

    Values that are lists of numbers starting with a minus (``--start -50,0``,
    ``--poles -3,-4``) are taken as values, not as unknown options.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        # argparse only treats "-5" or "-.5" as a value; widen that to comma-separated numbers.
        self._negative_number_matcher = re.compile(r"^-\d*\.?\d+([eE][-+]?\d+)?(,-?\d*\.?\d+([eE][-+]?\d+)?)*$")

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"{self.prog}: error: {message} (see '{self.prog} --help')\n")
        raise SystemExit(2)


# -- argument types shared by commands ----------------------------------------------------
def pair_mm(text: str) -> tuple[float, float]:
    """``X,Y`` in millimetres."""
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != 2 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected X_MM,Y_MM (two numbers), got {text!r}")
    return values  # type: ignore[return-value]


def pair_poles(text: str) -> tuple[float, float]:
    """``P1,P2``: two different negative numbers (closed-loop poles, 1/s)."""
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if (len(values) != 2 or not all(math.isfinite(v) and v < 0 for v in values)
            or values[0] == values[1]):
        raise argparse.ArgumentTypeError(f"expected P1,P2 (two different negative numbers, 1/s), got {text!r}")
    return values  # type: ignore[return-value]


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def nonneg_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


def nonneg_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="urbop", description="Balance a ping-pong ball on a plate held by a UR3e, by "
                                                     "visual servoing; and the simulated twin to do it without one.")
    parser.add_argument("--version", action="version", version=f"urbop {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    for name in COMMANDS:
        importlib.import_module(f"urbop.commands.{name.replace('-', '_')}").register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    # OpenCV's own log lines ("[ WARN:0@0.03] global cap_v4l.cpp ...") would break the
    # one-line error rule; urbop reports what went wrong itself. (Set OPENCV_LOG_LEVEL to see them.)
    os.environ.setdefault("OPENCV_LOG_LEVEL", "OFF")
    # Nor FFmpeg's ("[matroska,webm @ 0x...] File ended prematurely" on a truncated video).
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    prog = f"urbop {args.command}"
    _stacks_on_sigusr1()
    code = _run_command(args, prog)
    return code


def _stacks_on_sigusr1() -> None:
    """``kill -USR1 PID`` prints every thread's stack to stderr and lets the command go on: what
    a run that does not stop is doing, without a debugger (the tests send it before they kill a
    child that overran its time)."""
    import faulthandler
    import signal

    if hasattr(signal, "SIGUSR1") and not faulthandler.is_enabled():
        try:
            faulthandler.register(signal.SIGUSR1, all_threads=True, chain=False)
        except (ValueError, RuntimeError, OSError):
            pass            # not the main thread, or no usable stderr: nothing to print to


def _run_command(args: argparse.Namespace, prog: str) -> int:
    try:
        return int(args.func(args) or 0)
    except UrbopError as exc:
        sys.stderr.write(f"{prog}: error: {exc}\n")
        return 2 if isinstance(exc, (ValueError, OSError)) else 1
    except KeyboardInterrupt:
        sys.stderr.write(f"{prog}: interrupted\n")
        return 130
    except BrokenPipeError:
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
