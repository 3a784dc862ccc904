"""Subcommands of ``deep-speed-ins``.

Each module here exposes ``register(subparsers) -> None``: it adds its parser to ``subparsers`` and sets
``func`` (``Callable[[argparse.Namespace], int]``, the exit status) with ``set_defaults``. ``func`` turns
the parsed arguments into typed values at once and calls the core; the ``Namespace`` goes no further.
:mod:`deep_speed_ins.cli` lists the modules. The helpers below are argparse ``type=`` converters, and
:data:`OUT_BAG_HELP` the help of every ``--out`` that writes a bag.
"""

from __future__ import annotations

import argparse
import math
from typing import TYPE_CHECKING

__all__ = ["OUT_BAG_HELP", "non_negative_int", "positive_float"]

OUT_BAG_HELP = (
    "bag to create (it must not exist): NAME gives the folder NAME/ holding NAME_0.mcap (sqlite3: "
    "NAME_0.db3) and metadata.yaml, as 'ros2 bag record -o NAME' does; NAME.mcap (sqlite3: NAME.db3) "
    "gives that single file, which rosbag2, rosbags and Foxglove open as a bag"
)
"""What an output bag path means (the naming rule of :func:`deep_speed_ins.bags.writer.bag_files`)."""

if TYPE_CHECKING:
    Subparsers = argparse._SubParsersAction[argparse.ArgumentParser]


def positive_float(text: str) -> float:
    """A finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def non_negative_int(text: str) -> int:
    """An integer >= 0."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return value
