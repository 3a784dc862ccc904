"""Diagnostics helpers shared by the nodes: rates, latency percentiles and ``DiagnosticStatus`` building.

The nodes publish ``diagnostic_msgs/DiagnosticArray`` on ``/diagnostics`` about once a second. What a
status says is decided here, from plain numbers, so it can be tested without starting rclpy:

* :class:`RateMeter` turns a running message count into a rate between two reports (monotonic clock).
* :class:`LatencyStats` keeps the last few hundred latencies in a preallocated ring buffer and reports
  p50 / p99 / max.
* :class:`StampAge` judges how far behind its header stamps a stream is taken in: the age of each
  message (the node clock at receipt minus its stamp) above the smallest age seen, so that a constant
  offset between the sender's clock and the node's cancels and what remains is queueing (a backlog).
* :func:`rate_shortfall` compares the intake rate with the rate the stamps say is sent.
* :func:`make_status` builds one ``DiagnosticStatus`` with sorted, stringified key/values.

Levels follow ``diagnostic_msgs/DiagnosticStatus``: ``OK`` (nothing to do), ``WARN`` (degraded: no input,
fallback pseudo-speed, windows dropped), ``ERROR`` (the node cannot do its job).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

__all__ = [
    "LEVEL_ERROR",
    "LEVEL_OK",
    "LEVEL_WARN",
    "LatencyStats",
    "RateMeter",
    "StampAge",
    "format_value",
    "make_array",
    "make_status",
    "rate_shortfall",
    "worst_level",
]

LEVEL_OK = int.from_bytes(DiagnosticStatus.OK, "little")
LEVEL_WARN = int.from_bytes(DiagnosticStatus.WARN, "little")
LEVEL_ERROR = int.from_bytes(DiagnosticStatus.ERROR, "little")


class RateMeter:
    """Rate of a monotonically increasing count between successive :meth:`rate_hz` calls.

    ``rate_hz(count)`` returns ``(count - previous count) / (now - previous now)`` with ``now`` from
    ``time.monotonic_ns`` (or the ``now_ns`` given), i.e. the arrival rate over the last report period.
    The first call returns 0.0.
    """

    def __init__(self) -> None:
        self._last_count: int | None = None
        self._last_ns = 0

    def rate_hz(self, count: int, now_ns: int | None = None) -> float:
        """Rate (1/s) of ``count`` since the previous call; 0.0 on the first call or a zero interval."""
        t_ns = time.monotonic_ns() if now_ns is None else now_ns
        last_count, last_ns = self._last_count, self._last_ns
        self._last_count, self._last_ns = count, t_ns
        if last_count is None or t_ns <= last_ns:
            return 0.0
        return (count - last_count) * 1e9 / (t_ns - last_ns)


class LatencyStats:
    """Ring buffer of the last ``capacity`` latencies (ms) with percentile summaries.

    Args:
        capacity: how many of the most recent values are kept (preallocated ``(capacity,)`` float64).
    """

    def __init__(self, capacity: int = 512) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self._buf = np.zeros(capacity, dtype=np.float64)
        self._next = 0
        self._size = 0
        self.count = 0

    def add(self, latency_ms: float) -> None:
        """Record one latency in milliseconds (non-finite values are ignored)."""
        if not math.isfinite(latency_ms):
            return
        self._buf[self._next] = latency_ms
        self._next = (self._next + 1) % self._buf.shape[0]
        self._size = min(self._size + 1, self._buf.shape[0])
        self.count += 1

    def percentile_ms(self, q: float) -> float:
        """The ``q``-th percentile (0..100) of the kept values; NaN when none were recorded."""
        if self._size == 0:
            return math.nan
        return float(np.percentile(self._buf[: self._size], q))

    def max_ms(self) -> float:
        """Largest kept value; NaN when none were recorded."""
        return float(np.max(self._buf[: self._size])) if self._size else math.nan

    def summary(self, prefix: str) -> dict[str, float]:
        """``{prefix_p50_ms, prefix_p99_ms, prefix_max_ms}`` of the kept values."""
        return {
            f"{prefix}_p50_ms": self.percentile_ms(50.0),
            f"{prefix}_p99_ms": self.percentile_ms(99.0),
            f"{prefix}_max_ms": self.max_ms(),
        }


class StampAge:
    """Ages of received messages relative to their header stamps: ``age = clock_ns - stamp_ns`` at
    receipt, on the node's clock (ROS time: sim time under ``use_sim_time``).

    The smallest age seen since the last :meth:`restart` is the baseline: it holds the offset between
    the sender's clock and the node's plus the fastest transport, so :attr:`backlog_ns` (the newest
    message's age above it) is how far the intake has fallen behind the stream. Ages themselves go to a
    :class:`LatencyStats` (``input_age_*`` in the diagnostics); they mean latency only where the clocks
    agree.
    """

    def __init__(self, capacity: int = 512) -> None:
        self.ages = LatencyStats(capacity)
        self._min_age_ns: int | None = None
        self._last_age_ns: int | None = None

    def restart(self) -> None:
        """Forget the baseline (a clock reset: the sender's clock may have a new offset)."""
        self._min_age_ns = None
        self._last_age_ns = None

    def offer(self, clock_ns: int, stamp_ns: int) -> None:
        age = int(clock_ns) - int(stamp_ns)
        self._last_age_ns = age
        if self._min_age_ns is None or age < self._min_age_ns:
            self._min_age_ns = age
        self.ages.add(age / 1e6)

    @property
    def backlog_ns(self) -> int | None:
        """The newest message's age above the baseline (None before the first message)."""
        if self._last_age_ns is None or self._min_age_ns is None:
            return None
        return self._last_age_ns - self._min_age_ns


def rate_shortfall(rate_hz: float, expected_hz: float, min_fraction: float = 0.8) -> bool:
    """Whether ``rate_hz`` taken in falls short of ``min_fraction`` of the ``expected_hz`` the stamps
    say is sent (False when either is unknown: NaN or not positive)."""
    if not (math.isfinite(rate_hz) and math.isfinite(expected_hz)) or expected_hz <= 0.0:
        return False
    return rate_hz < min_fraction * expected_hz


def format_value(value: object) -> str:
    """A diagnostic value as text: floats with 4 significant digits, bools as true/false."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.4g}"
    return str(value)


def worst_level(*levels: int) -> int:
    """The most severe of ``levels`` (OK < WARN < ERROR)."""
    return max(levels, default=LEVEL_OK)


def make_status(
    name: str, hardware_id: str, level: int, message: str, values: Mapping[str, object]
) -> DiagnosticStatus:
    """One ``DiagnosticStatus``; ``values`` become key/value pairs sorted by key."""
    status = DiagnosticStatus()
    status.level = bytes([level])
    status.name = name
    status.hardware_id = hardware_id
    status.message = message
    status.values = [KeyValue(key=k, value=format_value(values[k])) for k in sorted(values)]
    return status


def make_array(stamp: object, statuses: list[DiagnosticStatus]) -> DiagnosticArray:
    """A ``DiagnosticArray`` with ``header.stamp = stamp`` (a ``builtin_interfaces/Time``)."""
    array = DiagnosticArray()
    array.header.stamp = stamp
    array.status = statuses
    return array
