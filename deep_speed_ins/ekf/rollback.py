"""The filter's history for exact late measurements: snapshots of its state at clone instants and the
measurements applied since the oldest, so that a measurement for a past instant is applied by rolling
back to the newest snapshot before it and replaying the logged IMU samples and measurements in order
(:meth:`deep_speed_ins.ekf.filter.InsEkf.on_speed`); and :class:`TimeQueue`, the one hold queue of
measurements that arrive before the filter reaches their time (the filter's, and the odometry pipeline's
for speeds). Plain Python bookkeeping; the kernels do the maths."""

from __future__ import annotations

import bisect
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.ekf.records import MeasurementResult, SpeedMeasurement, VelocityMeasurement

__all__ = ["FixEvent", "Measurement", "RollbackLog", "Snapshot", "TimeQueue"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True, eq=False)
class FixEvent:
    """A navigation-frame position fix at ``t_ns`` with its covariance (3, 3)."""

    t_ns: int
    position_m: FloatArray
    covariance_m2: FloatArray


Measurement = SpeedMeasurement | VelocityMeasurement | FixEvent


T = TypeVar("T")


class TimeQueue(Generic[T]):
    """Items held until a time is reached, kept sorted by that time (arrival order among equal times)."""

    def __init__(self) -> None:
        self._times_ns: list[int] = []
        self._items: list[T] = []

    def __len__(self) -> int:
        return len(self._items)

    def push(self, t_ns: int, item: T) -> None:
        """Hold ``item`` until ``t_ns``."""
        j = bisect.bisect_right(self._times_ns, t_ns)
        self._times_ns.insert(j, t_ns)
        self._items.insert(j, item)

    def first_t_ns(self) -> int:
        """The earliest time held (the queue must not be empty)."""
        return self._times_ns[0]

    def drop_first(self) -> None:
        """Forget the earliest item."""
        del self._times_ns[0]
        del self._items[0]

    def pop_due(self, t_ns: int) -> list[T]:
        """The items held until ``t_ns`` or earlier, earliest first, removed from the queue."""
        if not self._times_ns or self._times_ns[0] > t_ns:
            return []  # the common case, once per IMU sample on the live path
        j = bisect.bisect_right(self._times_ns, t_ns)
        due = self._items[:j]
        del self._times_ns[:j]
        del self._items[:j]
        return due

    def clear(self) -> None:
        self._times_ns = []
        self._items = []


@dataclass
class Snapshot:
    """The kernel state after log sample ``seq``."""

    seq: int
    fstate: FloatArray
    istate: IntArray


class RollbackLog:
    """Snapshots by time (ascending, one per clone instant) and the applied measurements by the log
    sequence number of the sample they were applied after (ascending, in application order)."""

    def __init__(self) -> None:
        self.times_ns: list[int] = []
        self.snapshots: list[Snapshot] = []
        self.events: list[tuple[int, Measurement]] = []

    def clear(self) -> None:
        self.times_ns = []
        self.snapshots = []
        self.events = []

    def take(self, t_ns: int, snapshot: Snapshot, oldest_t_ns: int, oldest_seq: int) -> None:
        """Store ``snapshot`` for ``t_ns`` (replacing one at the same time), then drop snapshots older
        than ``oldest_t_ns`` or before log sample ``oldest_seq`` (always keeping the newest) and the
        measurements before the oldest snapshot kept."""
        j = bisect.bisect_left(self.times_ns, t_ns)
        if j < len(self.times_ns) and self.times_ns[j] == t_ns:
            self.snapshots[j] = snapshot
            return
        self.times_ns.insert(j, t_ns)
        self.snapshots.insert(j, snapshot)
        drop = 0
        while drop < len(self.times_ns) - 1 and (
            self.times_ns[drop] < oldest_t_ns or self.snapshots[drop].seq < oldest_seq
        ):
            drop += 1
        if drop:
            del self.times_ns[:drop]
            del self.snapshots[:drop]
            keep = bisect.bisect_left([e[0] for e in self.events], self.snapshots[0].seq)
            del self.events[:keep]

    def at_time(self, t_ns: int) -> Snapshot | None:
        """The snapshot taken at exactly ``t_ns``, if still kept."""
        j = bisect.bisect_left(self.times_ns, t_ns)
        if j == len(self.times_ns) or self.times_ns[j] != t_ns:
            return None
        return self.snapshots[j]

    def latest_at_or_before(self, seq: int) -> Snapshot:
        """The newest snapshot taken at or before log sample ``seq``."""
        j = bisect.bisect_right([s.seq for s in self.snapshots], seq) - 1
        return self.snapshots[j]

    def first_event_at_or_after(self, seq: int) -> int:
        """Index into :attr:`events` of the first measurement applied at or after sample ``seq``."""
        return bisect.bisect_left([e[0] for e in self.events], seq)

    def insert_and_replay(
        self,
        snap: Snapshot,
        target_seq: int,
        newest_seq: int,
        event: Measurement,
        *,
        apply: Callable[[Measurement], MeasurementResult],
        replay_samples: Callable[[int, int], None],
    ) -> MeasurementResult:
        """The rollback of a late ``event``, from the filter restored to ``snap``: at every logged sample
        from ``snap.seq`` on, ``apply`` the measurements logged there in order, and at ``target_seq``
        then ``event`` (logged there too); between, ``replay_samples(first, last)`` re-runs the samples,
        up to ``newest_seq``. Returns what ``apply`` returned for ``event``."""
        events = self.events
        ev_i = self.first_event_at_or_after(snap.seq)
        cur = snap.seq
        result: MeasurementResult | None = None
        while True:
            while ev_i < len(events) and events[ev_i][0] == cur:
                apply(events[ev_i][1])
                ev_i += 1
            if cur == target_seq and result is None:
                result = apply(event)
                events.insert(ev_i, (cur, event))
                ev_i += 1
            if cur >= newest_seq:
                break
            nxt = events[ev_i][0] if ev_i < len(events) else newest_seq
            if result is None:
                nxt = min(nxt, target_seq)
            nxt = min(nxt, newest_seq)
            replay_samples(cur + 1, nxt)
            cur = nxt
        assert result is not None
        return result
