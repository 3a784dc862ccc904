"""Clock epochs of a run of IMU stamps: where a clock reset (a looped bag, a restarted publisher) starts
a new one.

The rule is :class:`~deep_speed_ins.imu.stream.ImuStream`'s: a stamp more than ``backward_jump_reset_ns``
behind the newest stamp before it starts a new epoch. The stream applies it to the accepted stamps of
each of its inputs (and resets itself); :func:`epoch_breaks` applies it to every pushed stamp, for the
callers that must know the epochs before or beside the stream: the odometry pipeline (held speeds of an
old epoch) and the replay (output log times of a looped bag).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["EpochBreak", "epoch_breaks"]


class EpochBreak(NamedTuple):
    """Stamp ``first_index`` of the run starts a new epoch; ``previous_newest_ns``: the old epoch's newest."""

    first_index: int
    previous_newest_ns: int


def epoch_breaks(stamps: ArrayLike, newest_ns: int, reset_ns: int) -> tuple[list[EpochBreak], int]:
    """The epoch breaks of integer stamps ``(n,)`` in push order, after stamps whose newest is
    ``newest_ns`` (-1: none yet), and the newest stamp after the run (of its last epoch)."""
    t = np.asarray(stamps, dtype=np.int64)
    if t.shape[0] == 1:  # a live node: one sample per push
        stamp = int(t[0])
        if newest_ns >= 0 and stamp < newest_ns - reset_ns:
            return [EpochBreak(0, newest_ns)], stamp
        return [], max(newest_ns, stamp)
    breaks: list[EpochBreak] = []
    newest = newest_ns
    start = 0
    while start < t.shape[0]:
        run = t[start:]
        # The newest stamp before each one, within the current epoch.
        before = np.maximum.accumulate(np.concatenate(([newest], run[:-1])))
        jump = (before >= 0) & (run < before - reset_ns)
        if not bool(jump.any()):
            newest = max(newest, int(run.max()))
            break
        k = int(np.argmax(jump))
        breaks.append(EpochBreak(start + k, int(before[k])))
        newest = int(run[k])
        start += k + 1
    return breaks, newest
