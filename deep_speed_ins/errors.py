"""Exception types of deep_speed_ins.

Every error a user can cause (bad input file, bad configuration, bad model file) is one of these, so
command-line tools can print a one-line message instead of a traceback. Bad *data samples* are never
raised: the stream and the filter reject and count them.
"""

from __future__ import annotations

__all__ = [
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
