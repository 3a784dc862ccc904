"""Subcommands of ``deep-speed-ins``.

Each module here exposes ``register(subparsers) -> None``: it adds its parser to ``subparsers`` and sets
``func`` (``Callable[[argparse.Namespace], int]``, the exit status) with ``set_defaults``. ``func`` turns
the parsed arguments into typed values at once and calls the core; the ``Namespace`` goes no further.
:mod:`deep_speed_ins.cli` lists the modules. The helpers below are argparse ``type=`` converters.
"""

from __future__ import annotations

import argparse
import math
from typing import TYPE_CHECKING

__all__ = ["non_negative_int", "positive_float"]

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
