"""The filter's history bookkeeping (``ekf/rollback.py``): the hold queue and the rollback's replay order.

The filter-level behaviour (a late speed gives the on-time state, a held one is applied when the IMU
reaches it) is tested in ``test_ekf.py``; these pin the bookkeeping both of its users rely on.
"""

from __future__ import annotations

import numpy as np

from deep_speed_ins.ekf.records import MeasurementResult, SpeedMeasurement
from deep_speed_ins.ekf.rollback import FixEvent, Measurement, RollbackLog, Snapshot, TimeQueue


def test_time_queue_releases_in_time_order_and_keeps_arrival_order_among_equal_times() -> None:
    q: TimeQueue[str] = TimeQueue()
    for t, item in ((30, "c"), (10, "a1"), (20, "b"), (10, "a2"), (40, "d")):
        q.push(t, item)
    assert len(q) == 5
    assert q.first_t_ns() == 10
    assert q.pop_due(9) == []
    assert q.pop_due(20) == ["a1", "a2", "b"]
    assert q.first_t_ns() == 30
    q.drop_first()
    assert q.pop_due(10**9) == ["d"]
    assert len(q) == 0
    q.push(5, "e")
    q.clear()
    assert len(q) == 0
    assert not q


def _fix(t_ns: int) -> FixEvent:
    return FixEvent(t_ns, np.zeros(3), np.eye(3))


def test_rollback_replays_logged_measurements_and_the_late_one_in_sample_order() -> None:
    """From a snapshot after sample 10: the measurements logged at samples 10, 12 and 15 and the late
    one at sample 12 (after the one already there) are applied between the right sample replays."""
    log = RollbackLog()
    early, at12, at15, at10 = _fix(1), _fix(2), _fix(3), _fix(4)
    log.events = [(8, early), (10, at10), (12, at12), (15, at15)]
    late = SpeedMeasurement(0, 2_000_000_000, 1.0, 0.01)
    trace: list[tuple[str, object]] = []

    def apply(m: Measurement) -> MeasurementResult:
        trace.append(("apply", m))
        return MeasurementResult(True, "applied" if m is late else "logged")

    def replay(first: int, last: int) -> None:
        trace.append(("samples", (first, last)))

    snap = Snapshot(10, np.zeros(1), np.zeros(1, dtype=np.int64))
    result = log.insert_and_replay(snap, 12, 17, late, apply=apply, replay_samples=replay)
    assert result.reason == "applied"
    assert trace == [
        ("apply", at10),
        ("samples", (11, 12)),
        ("apply", at12),
        ("apply", late),
        ("samples", (13, 15)),
        ("apply", at15),
        ("samples", (16, 17)),
    ]
    assert [e for _, e in log.events] == [early, at10, at12, late, at15]
    assert [s for s, _ in log.events] == [8, 10, 12, 12, 15]
