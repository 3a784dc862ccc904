"""The IMU intake's lost-message inference (:class:`~deep_speed_ins.nodes.imu_input.MissingCounter`).

Plain numbers, no DDS: the counter sees header stamps only. The live accounting (published = received +
``imu_missing`` through a real overflowing queue) is in test_faults_load.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from deep_speed_ins.nodes.imu_input import MissingCounter

MS = 1_000_000


def _feed(counter: MissingCounter, stamps: np.ndarray) -> None:
    for t in stamps.tolist():
        counter.offer(int(t))


@pytest.mark.parametrize("period_ns", [50 * MS, 10 * MS, 1 * MS, 500_000])
def test_random_losses_are_counted_exactly_at_any_rate(period_ns: int) -> None:
    rng = np.random.default_rng(period_ns)
    n = 20_000
    kept = rng.random(n) > 0.05  # 5 % lost, single and in runs
    kept[rng.integers(1000, n - 300, 20)[:, None] + np.arange(50)] = False  # 20 bursts of 50
    kept[0] = kept[-1] = True  # the first and last message arrive (nothing before or after is knowable)
    grid = 1_700_000_000_000_000_000 + np.arange(n, dtype=np.int64) * period_ns
    jitter = rng.integers(-period_ns // 20, period_ns // 20 + 1, n)  # +-5 % stamp jitter
    counter = MissingCounter()
    _feed(counter, (grid + jitter)[kept])
    assert counter.missing == int(np.count_nonzero(~kept))
    assert counter.period_ns is not None
    assert abs(counter.period_ns - period_ns) < 0.002 * period_ns
    assert counter.pauses == 0


@pytest.mark.parametrize("pattern", ["overflowing queue", "one-message queue", "starved one-message queue"])
def test_losing_most_messages_is_still_counted_exactly(pattern: str) -> None:
    """A full KEEP_LAST queue keeps runs of consecutive messages; a one-message queue keeps a random
    subset. Either way most intervals are gaps, and the count must stay exact."""
    rng = np.random.default_rng(7)
    n = 60_000
    if pattern == "overflowing queue":
        kept = np.zeros(n, dtype=bool)
        start = 0
        while start < n:
            kept[start : start + 20] = True  # the queue's 20 newest messages
            start += 20 + int(rng.integers(1, 200))
    elif pattern == "starved one-message queue":  # 5 % single intervals, most two or three periods
        steps = rng.choice([1, 2, 3], size=n // 2, p=[0.05, 0.6, 0.35])
        kept = np.zeros(n, dtype=bool)
        kept[np.cumsum(steps)[np.cumsum(steps) < n]] = True
    else:
        kept = rng.random(n) < 0.3
        kept[20_000:30_000] = False  # 10 s starved: one message in 2 to 6 taken
        kept[20_000 + np.cumsum(rng.integers(2, 7, 2500))[:2000]] = True
    kept[0] = kept[-1] = True
    assert np.count_nonzero(kept) < 0.5 * n
    counter = MissingCounter()
    _feed(counter, np.arange(n, dtype=np.int64)[kept] * MS)
    assert counter.missing == int(np.count_nonzero(~kept))
    assert counter.period_ns == pytest.approx(MS)


def test_a_loss_before_the_period_is_known_is_counted() -> None:
    stamps = np.concatenate([[0], np.arange(300, 320)]).astype(np.int64) * MS  # 299 lost after the first
    counter = MissingCounter()
    _feed(counter, stamps)
    assert counter.missing == 299


def test_a_slower_rate_is_adopted_only_after_adopt_slower_after_intervals() -> None:
    counter = MissingCounter(adopt_slower_after=1024)
    fast = np.arange(1000, dtype=np.int64) * 10 * MS
    slow = fast[-1] + np.arange(1, 3001, dtype=np.int64) * 20 * MS  # the sensor halves its rate
    _feed(counter, np.concatenate([fast, slow]))
    assert counter.period_ns == pytest.approx(20 * MS)
    # Until then every 20 ms interval looked like one lost message (1024 + the last refresh + a window).
    assert 1024 <= counter.missing <= 1024 + 16 + 256


def test_duplicates_out_of_order_and_pauses_are_not_losses() -> None:
    counter = MissingCounter(max_gap_ns=2_000_000_000)
    base = np.arange(100, dtype=np.int64) * 10 * MS
    _feed(counter, base)
    for t in (int(base[-1]), int(base[-5]), int(base[-1]) + 10 * MS):  # duplicate, late, next
        counter.offer(t)
    counter.offer(int(base[-1]) + 10 * MS + 3_000_000_000)  # the publisher paused for 3 s
    counter.offer(int(base[-1]) + 20 * MS + 3_000_000_000)
    assert counter.missing == 0
    assert counter.pauses == 1


def test_restart_after_a_clock_reset_starts_from_the_new_stamp() -> None:
    counter = MissingCounter()
    _feed(counter, np.arange(50, dtype=np.int64) * 10 * MS + 100_000_000_000)
    counter.restart(5 * MS)  # a looped bag: the stream reset at this stamp
    _feed(counter, np.array([15, 25, 45, 55], dtype=np.int64) * MS)  # one missing (35 ms)
    assert counter.missing == 1


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="min_intervals"):
        MissingCounter(window=4, min_intervals=8)
    with pytest.raises(ValueError, match="max_gap_ns"):
        MissingCounter(max_gap_ns=0)
    with pytest.raises(ValueError, match="adopt_slower_after"):
        MissingCounter(adopt_slower_after=0)
