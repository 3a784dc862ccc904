"""The fix-point experiment's forward pass as it was before it ran through the odometry pipeline: the
:class:`~deep_speed_ins.ekf.filter.InsEkf` driven sample by sample, each speed and fix applied right
after the first sample at or after its time (speeds: ``t_end``), in the order (time, fixes before
speeds, given order), inputs before initialisation dropped. The tests hold
:func:`deep_speed_ins.evaluation.forward.forward_pass` (through
:class:`~deep_speed_ins.pipeline.odometry.OdometryPipeline`) to it bit for bit."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from deep_speed_ins.ekf.config import EkfConfig
from deep_speed_ins.ekf.filter import InsEkf
from deep_speed_ins.ekf.records import ForwardRecord, SpeedMeasurement

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def reference_forward_pass(  # noqa: PLR0917 - the arguments of forward_pass
    t: IntArray,
    g: FloatArray,
    a: FloatArray,
    speeds: Sequence[SpeedMeasurement],
    ft: IntArray,
    fp: FloatArray,
    cfg: EkfConfig,
    fix_cov: FloatArray,
    initial: tuple[FloatArray, FloatArray, FloatArray, ArrayLike | None] | None,
) -> tuple[ForwardRecord, NDArray[np.bool_], list[int]]:
    """The filter's record, the still decision read after each recorded sample, and the record step
    of every accepted fix."""
    filt = InsEkf(cfg, record=True)
    n = t.shape[0]
    still: list[bool] = []
    start = 0
    if initial is not None:
        p0, v0, q0, cov0 = initial
        filt.initialize(int(t[0]), p0, v0, q0, covariance=cov0)
        still.append(False)
        start = 1
    events = sorted(
        [(m.t_end_ns, 1, i) for i, m in enumerate(speeds)] + [(int(x), 0, i) for i, x in enumerate(ft)]
    )
    after = np.maximum(np.searchsorted(t, np.array([e[0] for e in events], dtype=np.int64)), start - 1)
    fixes: list[int] = []
    q = 0

    def apply_events(i: int) -> None:
        nonlocal q
        while q < len(events) and after[q] <= i:
            _, kind, idx = events[q]
            q += 1
            if not filt.initialized:
                continue
            if kind == 1:
                filt.on_speed(speeds[idx])
            elif filt.on_position_fix(int(ft[idx]), fp[idx], fix_cov).accepted:
                fixes.append(len(still) - 1)

    if start == 1:
        apply_events(0)
    for i in range(start, n):
        was_initialized = filt.initialized
        used = filt.on_imu(int(t[i]), g[i], a[i])
        if (used and was_initialized) or (filt.initialized and not was_initialized):
            still.append(filt.is_still)
        apply_events(i)
    return filt.record, np.array(still, dtype=np.bool_), fixes
