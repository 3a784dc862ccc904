"""The ``deep-speed-ins`` command line: ``deep-speed-ins <command> [options]``.

Each command lives in ``deep_speed_ins/commands/<name>.py`` and exposes ``register(subparsers)``;
adding one is one line in :data:`COMMAND_MODULES`. Errors a user can cause (every
:class:`~deep_speed_ins.errors.DeepSpeedInsError`, an ``OSError`` such as a read-only folder, a bad
argument) print one line ``deep-speed-ins: error: ...`` on stderr and exit with status 2; Ctrl-C exits
with 130. No traceback for any of them. Also runs as ``python -m deep_speed_ins.cli``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import NoReturn

from deep_speed_ins import __version__
from deep_speed_ins.errors import DeepSpeedInsError

__all__ = ["COMMAND_MODULES", "EXIT_ERROR", "EXIT_INTERRUPTED", "PROG", "build_parser", "main"]

PROG = "deep-speed-ins"
EXIT_ERROR = 2
EXIT_INTERRUPTED = 130

COMMAND_MODULES: tuple[str, ...] = (
    "simulate",
    "demo",
    "train",
    "bench",
    "run",
    "replay",
    "play",
    "import_cmd",
    "evaluate",
    "fit_simulator",
)
"""Modules of :mod:`deep_speed_ins.commands`, in the order ``--help`` lists them."""


def _one_line(text: str) -> str:
    return " ".join(text.split())


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line on stderr (exit status 2)."""

    def error(self, message: str) -> NoReturn:
        where = self.prog.removeprefix(PROG).strip()
        prefix = f"{where}: " if where else ""
        self.exit(EXIT_ERROR, f"{PROG}: error: {prefix}{_one_line(message)} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every command of :data:`COMMAND_MODULES` registered."""
    parser = _Parser(
        prog=PROG,
        description="CNN speed-constrained strapdown inertial odometry for handheld IMUs.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        module = importlib.import_module(f"deep_speed_ins.commands.{name}")
        module.register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help / --version (0) or a usage error (2, already printed)
        return exc.code if isinstance(exc.code, int) else 0
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        print(f"{PROG}: error: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (DeepSpeedInsError, OSError) as err:
        print(f"{PROG}: error: {_one_line(str(err)) or type(err).__name__}", file=sys.stderr)
        return EXIT_ERROR


if __name__ == "__main__":
    raise SystemExit(main())
