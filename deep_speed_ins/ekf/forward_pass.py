"""The forward pass of the fix-point experiment: the filter run sample by sample over a recording, with
speeds and fixes applied on time, recording what the smoothers need (:class:`ForwardPass`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from deep_speed_ins.ekf.config import EkfConfig, SpeedMode
from deep_speed_ins.ekf.filter import InsEkf
from deep_speed_ins.ekf.records import ForwardRecord, SpeedMeasurement

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class ForwardPass:
    """What the smoother needs from the forward filter, one row per record step (n rows).

    record: the filter's record; imu (n, 6) the raw ``[gyro, accel]`` sample of each step (step 0:
    the sample the filter started at); still (n,) the still detector's decision at each step;
    fixes: (step, position (3,), covariance (3, 3)) of every fix the filter applied; speeds: the
    speeds handed to the filter (mode ``cnn``).
    """

    record: ForwardRecord
    imu: FloatArray
    still: BoolArray
    fixes: list[tuple[int, FloatArray, FloatArray]]
    speeds: list[SpeedMeasurement]


def forward_pass(  # noqa: PLR0917 - the arguments of reconstruct_path
    t: IntArray,
    g: FloatArray,
    a: FloatArray,
    speeds: Sequence[SpeedMeasurement],
    ft: IntArray,
    fp: FloatArray,
    cfg: EkfConfig,
    fix_cov: FloatArray,
    initial: tuple[FloatArray, FloatArray, FloatArray, ArrayLike | None] | None,
) -> ForwardPass:
    """Sample by sample (the still decisions are read after each), each speed and fix applied right
    after the first sample at or after its time (speeds: ``t_end``), as the filter would on time."""
    filt = InsEkf(cfg, record=True)
    n = t.shape[0]
    rows: list[int] = []
    still: list[bool] = []
    start = 0
    if initial is not None:
        p0, v0, q0, cov0 = initial
        filt.initialize(int(t[0]), p0, v0, q0, covariance=cov0)
        rows.append(0)
        still.append(False)
        start = 1
    events: list[tuple[int, int, int]] = [(m.t_end_ns, 1, i) for i, m in enumerate(speeds)]
    events += [(int(tf), 0, i) for i, tf in enumerate(ft)]
    events.sort()
    ev_t = np.array([e[0] for e in events], dtype=np.int64)
    # the sample after which each event is applied (events past the last sample stay pending)
    after = np.maximum(np.searchsorted(t, ev_t, side="left"), start - 1) if events else ev_t
    fixes: list[tuple[int, FloatArray, FloatArray]] = []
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
                fixes.append((len(rows) - 1, fp[idx].copy(), fix_cov))

    if start == 1:
        apply_events(0)
    for i in range(start, n):
        was_initialized = filt.initialized
        used = filt.on_imu(int(t[i]), g[i], a[i])
        if (used and was_initialized) or (filt.initialized and not was_initialized):
            rows.append(i)
            still.append(filt.is_still)
        apply_events(i)
    record = filt.record
    if len(record) != len(rows):  # the filter's bookkeeping and ours must agree
        raise AssertionError(f"forward pass: {len(record)} record steps for {len(rows)} used samples")
    idx = np.array(rows, dtype=np.int64)
    imu = np.concatenate([g[idx], a[idx]], axis=1)
    used_speeds = list(speeds) if cfg.speed_mode == SpeedMode.CNN else []
    return ForwardPass(record, imu, np.array(still, dtype=np.bool_), fixes, used_speeds)
