"""Clock epochs of pushed stamps (deep_speed_ins.imu.epochs): the stream's clock-reset rule."""

from __future__ import annotations

import numpy as np
import pytest

from deep_speed_ins.imu.epochs import EpochBreak, epoch_breaks

RESET = 1_000


def _reference(stamps: list[int], newest: int) -> tuple[list[EpochBreak], int]:
    """The rule one stamp at a time."""
    out = []
    for i, t in enumerate(stamps):
        if newest >= 0 and t < newest - RESET:
            out.append(EpochBreak(i, newest))
            newest = t
        elif t > newest:
            newest = t
    return out, newest


@pytest.mark.parametrize(
    ("stamps", "newest"),
    [
        ([5, 6, 7], -1),
        ([5, 6, 7], 3),
        ([10_000, 20_000, 500, 600, 19_000], -1),  # a jump inside the first push
        ([9_500, 9_000, 8_999], 10_000),  # out of order within the bound: no reset
        ([8_000, 9_000, 200], 10_000),  # two resets
        ([200_000, 300_000, 150_000], 100_000),  # behind the run's newest, not the pushed-before one
        ([7], 10_000),
        ([9_500], 10_000),
    ],
)
def test_breaks_follow_the_rule_stamp_by_stamp(stamps: list[int], newest: int) -> None:
    assert epoch_breaks(np.array(stamps, dtype=np.int64), newest, RESET) == _reference(stamps, newest)


def test_random_runs_equal_the_reference() -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        stamps = rng.integers(0, 20_000, size=int(rng.integers(1, 12))).tolist()
        newest = int(rng.integers(-1, 20_000))
        assert epoch_breaks(np.array(stamps, dtype=np.int64), newest, RESET) == _reference(stamps, newest)
