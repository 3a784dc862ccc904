"""The filter's history for exact late measurements: snapshots of its state at clone instants and the
measurements applied since the oldest, so that a measurement for a past instant is applied by rolling
back to the newest snapshot before it and replaying the logged IMU samples and measurements in order
(:meth:`deep_speed_ins.ekf.filter.InsEkf.on_speed`). Plain Python bookkeeping; the kernels do the maths."""

from __future__ import annotations

import bisect
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.ekf.records import SpeedMeasurement, VelocityMeasurement

__all__ = ["FixEvent", "HeldMeasurement", "Measurement", "RollbackLog", "Snapshot"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True, eq=False)
class FixEvent:
    """A navigation-frame position fix at ``t_ns`` with its covariance (3, 3)."""

    t_ns: int
    position_m: FloatArray
    covariance_m2: FloatArray


Measurement = SpeedMeasurement | VelocityMeasurement | FixEvent


@dataclass
class HeldMeasurement:
    """A measurement for the future, applied when the IMU reaches ``t_apply_ns``."""

    t_apply_ns: int
    event: Measurement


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
