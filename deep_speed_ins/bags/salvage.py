"""Salvage of rosbag2 bags that rosbags refuses to open, so that what can be read is read.

* A sqlite3 bag (damaged pages, a truncated file, a lost ``metadata.yaml``): its ``.db3`` file is opened
  directly with the stdlib ``sqlite3`` driver (read-only, immutable) and read row by row in row order
  (:class:`SqliteSalvage`).
* An mcap bag folder whose ``metadata.yaml`` is lost or unreadable: its only ``.mcap`` file is read by
  rosbags on its own (:func:`lone_mcap_file`).

:class:`~deep_speed_ins.bags.stream.BagStream` uses both and says so (``salvaged``).
"""

from __future__ import annotations

import sqlite3
from collections.abc import Collection, Iterator
from pathlib import Path
from typing import Any

from deep_speed_ins.bags.storage import one_line
from deep_speed_ins.errors import BagError

__all__ = ["SqliteSalvage", "db3_file", "lone_mcap_file"]


def db3_file(path: Path) -> Path | None:
    """The ``.db3`` file of the bag ``path`` (the file itself, or the first in the folder), or None."""
    if path.is_file():
        return path if path.suffix == ".db3" else None
    if path.is_dir():
        files = sorted(path.glob("*.db3"))
        return files[0] if files else None
    return None


def lone_mcap_file(path: Path) -> Path | None:
    """The only ``.mcap`` file of the bag folder ``path`` (None when there are none or several)."""
    if not path.is_dir():
        return None
    files = sorted(path.glob("*.mcap"))
    return files[0] if len(files) == 1 and files[0].is_file() else None


class SqliteSalvage:
    """A sqlite3 bag that rosbags refused, opened with the stdlib driver; its topics must be readable.

    ``topics`` maps topic ids to ``(name, msgtype)``; ``counts`` (topic id -> messages) and the log-time
    span ``start_ns`` / ``end_ns`` are what the file still tells (empty / 0 when that part is damaged).
    ``bag`` and ``first_error`` (what rosbags raised) only word the BagError when even this fails.
    """

    def __init__(self, db3: Path, bag: Path, first_error: BaseException) -> None:
        try:
            db = sqlite3.connect(f"file:{db3}?mode=ro&immutable=1", uri=True)
            # A truncated file's header claims more pages than the file has, which sqlite treats as
            # corrupt unless the schema is writable; the connection is read-only and immutable, so this
            # only lets the pages that exist be read.
            db.execute("PRAGMA writable_schema=ON")
            rows = db.execute("SELECT id, name, type FROM topics ORDER BY id").fetchall()
            db.execute("SELECT topic_id, timestamp, data FROM messages LIMIT 0").fetchall()
        except sqlite3.Error as err:
            raise BagError(
                f"cannot open bag {bag}: {one_line(first_error)} (sqlite3: {one_line(err)})"
            ) from err
        if not rows or not all(
            isinstance(i, int) and isinstance(name, str) and name and isinstance(kind, str) and kind
            for i, name, kind in rows
        ):
            db.close()
            raise BagError(
                f"cannot open bag {bag}: {one_line(first_error)} "
                "(sqlite3: the topics table is empty or damaged)"
            )
        self._db: sqlite3.Connection | None = db
        self.topics = {int(i): (str(name), str(msgtype)) for i, name, msgtype in rows}
        self.counts: dict[int, int] = {}
        try:
            for topic_id, n in db.execute("SELECT topic_id, count(*) FROM messages GROUP BY topic_id"):
                self.counts[int(topic_id)] = int(n)
            span = db.execute("SELECT MIN(timestamp), MAX(timestamp) FROM messages").fetchone()
        except sqlite3.Error:
            span = (None, None)  # the counts are unknown; reading still goes as far as it can
        self.start_ns = int(span[0]) if span[0] is not None else 0
        self.end_ns = int(span[1]) if span[1] is not None else 0

    def messages(self, wanted: Collection[str] | None) -> Iterator[tuple[str, str, int, Any]]:
        """``(topic, msgtype, log time ns, data)`` of the topics ``wanted`` (None: all) in row order;
        ``data`` is whatever the row holds (bytes, or text in a damaged file)."""
        assert self._db is not None
        ids = [i for i, (name, _) in self.topics.items() if wanted is None or name in wanted]
        if not ids:
            return
        marks = ",".join("?" for _ in ids)
        # Row order (insertion order, which recorders keep in log-time order): a table scan stops at the
        # first unreadable page, while the timestamp index of a damaged file may itself be damaged.
        query = f"SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN ({marks}) ORDER BY id"
        topics = self.topics
        for topic_id, t_ns, raw in self._db.execute(query, ids):
            name, msgtype = topics[int(topic_id)]
            yield name, msgtype, int(t_ns), raw

    def close(self) -> None:
        """Close the file (idempotent)."""
        db, self._db = self._db, None
        if db is not None:
            db.close()
