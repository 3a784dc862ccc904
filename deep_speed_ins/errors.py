"""Exception types of deep_speed_ins.

Every error a user can cause (bad input file, bad configuration, bad model file) is one of these, so
command-line tools can print a one-line message instead of a traceback. Bad *data samples* are never
raised: the stream and the filter reject and count them.
"""

from __future__ import annotations

__all__ = [
    "PROG_ENV",
    "READY_FILE_ENV",
    "BagError",
    "ConfigError",
    "DataError",
    "DeepSpeedInsError",
    "ModelFileError",
]


class DeepSpeedInsError(Exception):
    """Base class of every error this package raises on purpose."""


class ConfigError(DeepSpeedInsError, ValueError):
    """A configuration value or parameter is invalid (wrong type, out of range, inconsistent)."""


class ModelFileError(DeepSpeedInsError):
    """A model file is missing, unreadable, tampered with, or does not match what the caller needs."""


class DataError(DeepSpeedInsError):
    """A recording or dataset folder is missing, malformed, or has no usable samples."""


class BagError(DeepSpeedInsError):
    """A bag is unreadable, corrupt, truncated, or lacks the topics asked for."""


PROG_ENV = "DEEP_SPEED_INS_PROG"
"""Environment variable naming the program in a refused start-up's one error line (``deep-speed-ins
run`` sets it for its two node processes); unset, a node names itself."""

READY_FILE_ENV = "DEEP_SPEED_INS_READY_FILE"
"""Environment variable with a path a node creates once it has started (``deep-speed-ins run`` waits for
both before it shows their output, so a refused start-up prints only its error line)."""
