"""Bag storages: which formats a bag can be in, how one is recognised, and what reading a damaged one
raises.

rosbag2 bags are ``"mcap"`` or ``"sqlite3"`` (read and written); a ROS 1 bag (a file named ``.bag`` or
starting with the ``#ROSBAG V2.0`` magic) is ``"rosbag1"``, read only (:mod:`deep_speed_ins.bags.ros1`).
Every failure to open, write or parse a bag is reported as :class:`~deep_speed_ins.errors.BagError` with
one line (:func:`one_line`).
"""

from __future__ import annotations

import sqlite3
import struct
from pathlib import Path

from rosbags.rosbag1 import ReaderError as Ros1ReaderError
from rosbags.rosbag2 import ReaderError, StoragePlugin
from rosbags.serde import SerdeError

__all__ = [
    "READ_ERRORS",
    "STORAGES",
    "STORAGE_PLUGINS",
    "STORAGE_ROS1",
    "STORAGE_SUFFIXES",
    "is_ros1_bag",
    "is_rosbag2",
    "one_line",
    "storage_of",
    "stream_errors",
]

STORAGES: tuple[str, ...] = ("mcap", "sqlite3")
"""The rosbag2 storages, read and written."""
STORAGE_PLUGINS = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
STORAGE_SUFFIXES = {"mcap": ".mcap", "sqlite3": ".db3"}
"""The data file suffix of each rosbag2 storage."""
STORAGE_ROS1 = "rosbag1"
"""The storage name of a ROS 1 bag (read only; never an output storage)."""
_STORAGE_OF_SUFFIX = {suffix: storage for storage, suffix in STORAGE_SUFFIXES.items()}
_ROS1_MAGIC = b"#ROSBAG V2.0\n"
_DATA_FILE_MAGIC = {".mcap": b"\x89MCAP0\r\n", ".db3": b"SQLite format 3\x00"}

READ_ERRORS: tuple[type[BaseException], ...] = (
    ReaderError,
    Ros1ReaderError,
    SerdeError,  # malformed CDR in a message that must be deserialised
    OSError,
    ValueError,
    KeyError,
    IndexError,
    TypeError,
    AssertionError,
    EOFError,
    struct.error,
    OverflowError,  # rosbags seeking by a garbage record length in a damaged mcap chunk
    RuntimeError,  # lz4.frame reporting a damaged compressed chunk (ROS 1 or mcap)
)
"""What a corrupt or truncated bag makes rosbags raise besides its own errors."""


def stream_errors() -> tuple[type[BaseException], ...]:
    """What reading a damaged bag can raise: rosbags' own errors, sqlite (stdlib and apsw), I/O."""
    errors: list[type[BaseException]] = [*READ_ERRORS, sqlite3.Error]
    try:
        import apsw  # noqa: PLC0415  (rosbags' sqlite driver; its errors escape mid-iteration)
    except ImportError:  # pragma: no cover - rosbags depends on it
        pass
    else:
        errors.append(apsw.Error)
    return tuple(errors)


def one_line(err: BaseException, limit: int = 240) -> str:
    """``err`` as one line of at most ``limit`` characters (its type name when it has no text)."""
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def is_ros1_bag(path: Path) -> bool:
    """Whether ``path`` is a ROS 1 bag file: named ``.bag``, or starting with the ROS 1 magic."""
    if not path.is_file():
        return False
    return path.suffix == ".bag" or _starts_with(path, _ROS1_MAGIC)


def _starts_with(path: Path, magic: bytes) -> bool:
    """Whether the file ``path`` starts with ``magic`` (False when it cannot be read)."""
    try:
        with path.open("rb") as f:
            return f.read(len(magic)) == magic
    except OSError:
        return False


def is_rosbag2(path: Path) -> bool:
    """Whether ``path`` is a rosbag2 bag: a folder with a ``metadata.yaml``, or a single ``.mcap`` /
    ``.db3`` file that starts with its format's magic bytes (not followed through symlinks)."""
    if path.is_symlink():
        return False
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    magic = _DATA_FILE_MAGIC.get(path.suffix)
    return magic is not None and path.is_file() and _starts_with(path, magic)


def storage_of(path: Path) -> str:
    """The storage of the bag at ``path`` (a ROS 1 file, a rosbag2 folder or data file), or ``"unknown"``."""
    if is_ros1_bag(path):
        return STORAGE_ROS1
    files = [path] if path.is_file() else sorted(path.iterdir())
    for f in files:
        if f.suffix in _STORAGE_OF_SUFFIX:
            return _STORAGE_OF_SUFFIX[f.suffix]
    return "unknown"
