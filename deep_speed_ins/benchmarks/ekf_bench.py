"""Timing of the error-state EKF (numba kernels).

:func:`run` returns microseconds (``*_us``) per IMU sample or per update on one core:

* ``propagation_us_per_sample``: ``on_imu_batch`` on a walk (no still samples, so no ZUPT) with the
  clones of normal operation (``max_clones`` of them, 11 by default); ``propagation_on_imu_us_per_sample``
  the same through the per-sample ``on_imu`` call; ``propagation_batch_states_us_per_sample`` through
  ``on_imu_batch_states`` in 50-sample runs, returning every sample's state and covariance (the
  odometry pipeline's batch path, what offline replay runs);
* ``speed_update_us``: one ``on_speed`` arriving 0.1 s late (rollback, update, 10 samples replayed);
  ``speed_update_on_time_us``: one arriving on time;
* ``velocity_update_on_time_us``: one ``on_velocity`` (speed mode ``velocity``, the 3-D window-velocity
  update) arriving on time, after one untimed call (every timing but ``first_use_s`` is of loaded kernels);
* ``zupt_us``: one ZUPT kernel call on a state with every clone;
* ``ekf_us_per_sample``: the whole filter at 100 Hz through the per-sample API, with a speed every
  0.5 s arriving 0.1 s late (what the ROS node does); ``ekf_batch_us_per_sample``: the same with the
  IMU given in 10-sample batches; ``realtime_factor`` = 1e4 / ``ekf_us_per_sample``;
* ``first_use_s``: time of the first filter call in this process (numba cache load, or compilation
  when the cache is cold).
"""

from __future__ import annotations

import copy
import dataclasses
import time

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.ekf.compiled import zupt_update
from deep_speed_ins.ekf.config import EkfConfig, SpeedMode
from deep_speed_ins.ekf.filter import InsEkf
from deep_speed_ins.ekf.layout import KIND_ZUPT
from deep_speed_ins.ekf.records import SpeedMeasurement, VelocityMeasurement
from deep_speed_ins.sim.simulator import ImuNoiseConfig, SimConfig, simulate

__all__ = ["run"]

FloatArray = NDArray[np.float64]
_LATENCY_NS = 100_000_000


def _walk(
    duration_s: float,
) -> tuple[NDArray[np.int64], FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    noise = dataclasses.replace(ImuNoiseConfig(), stamp_jitter_s=0.0, dropout_probability=0.0)
    rec = simulate("walk", duration_s, seed=7, config=SimConfig(noise=noise))
    k0 = 300  # walking already
    return (
        np.asarray(rec.imu_t_ns[k0:], dtype=np.int64),
        np.asarray(rec.gyro_rad_s[k0:]),
        np.asarray(rec.accel_mps2[k0:]),
        np.asarray(rec.position_m[k0]),
        np.asarray(rec.velocity_mps[k0]),
        np.asarray(rec.orientation_wxyz[k0]),
    )


def _speeds(t: NDArray[np.int64], cfg: EkfConfig) -> list[tuple[int, SpeedMeasurement]]:
    """(arrival time, measurement) for every window inside ``t``, 0.1 s late."""
    hop, win = cfg.clone_interval_ns, cfg.window_ns
    first = (int(t[0]) // hop + 1) * hop + win
    out = []
    for te in range(first, int(t[-1]) - _LATENCY_NS, hop):
        out.append((te + _LATENCY_NS, SpeedMeasurement(te - win, te, 1.3, 0.01)))
    return out


def _start(
    cfg: EkfConfig, data: tuple[NDArray[np.int64], FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]
) -> InsEkf:
    t, _, _, p0, v0, q0 = data
    f = InsEkf(cfg)
    f.initialize(int(t[0]) - cfg.period_ns, p0, v0, q0)
    return f


def _whole_filter(
    cfg: EkfConfig,
    data: tuple[NDArray[np.int64], FloatArray, FloatArray, FloatArray, FloatArray, FloatArray],
    batch: int,
) -> float:
    t, g, a = data[0], data[1], data[2]
    speeds = _speeds(t, cfg)
    f = _start(cfg, data)
    n = t.shape[0]
    k = 0
    t0 = time.perf_counter()
    if batch == 1:
        for i in range(n):
            f.on_imu(int(t[i]), g[i], a[i])
            while k < len(speeds) and speeds[k][0] <= t[i]:
                f.on_speed(speeds[k][1])
                k += 1
    else:
        for i in range(0, n, batch):
            j = min(i + batch, n)
            f.on_imu_batch(t[i:j], g[i:j], a[i:j])
            while k < len(speeds) and speeds[k][0] <= t[j - 1]:
                f.on_speed(speeds[k][1])
                k += 1
    return float((time.perf_counter() - t0) / n * 1e6)


def run() -> dict[str, float]:
    """Run every timing (about 10 s); see the module docstring for the keys."""
    cfg = EkfConfig()
    walk_cfg = dataclasses.replace(cfg, zupt_enabled=False)
    data = _walk(65.0)
    t, g, a = data[0], data[1], data[2]
    out: dict[str, float] = {}

    t0 = time.perf_counter()
    f = _start(walk_cfg, data)
    f.on_imu_batch(t[:60], g[:60], a[:60])
    f.on_imu(int(t[60]), g[60], a[60])
    f.on_speed(
        SpeedMeasurement(
            int(t[50]) // cfg.clone_interval_ns * cfg.clone_interval_ns - cfg.window_ns,
            int(t[50]) // cfg.clone_interval_ns * cfg.clone_interval_ns,
            1.0,
            0.01,
        )
    )
    out["first_use_s"] = time.perf_counter() - t0

    # propagation with the clones of normal operation
    f = _start(walk_cfg, data)
    t0 = time.perf_counter()
    f.on_imu_batch(t, g, a)
    out["propagation_us_per_sample"] = (time.perf_counter() - t0) / t.shape[0] * 1e6
    out["clones_in_state"] = float(f.clone_times_ns().shape[0])
    f = _start(walk_cfg, data)
    t0 = time.perf_counter()
    for i in range(t.shape[0]):
        f.on_imu(int(t[i]), g[i], a[i])
    out["propagation_on_imu_us_per_sample"] = (time.perf_counter() - t0) / t.shape[0] * 1e6
    f = _start(walk_cfg, data)
    t0 = time.perf_counter()
    for i in range(0, t.shape[0], 50):  # the odometry pipeline's runs: one hop of samples at a time
        f.on_imu_batch_states(t[i : i + 50], g[i : i + 50], a[i : i + 50])
    out["propagation_batch_states_us_per_sample"] = (time.perf_counter() - t0) / t.shape[0] * 1e6

    # speed updates: 0.1 s late (rollback + replay of 10 samples) and on time
    speeds = _speeds(t, walk_cfg)
    f = _start(walk_cfg, data)
    late_s = 0.0
    on_time_s = 0.0
    n_late = 0
    i = 0
    for arrival, m in speeds:
        j = int(np.searchsorted(t, m.t_end_ns, side="right"))
        f.on_imu_batch(t[i:j], g[i:j], a[i:j])
        i = j
        on_time = copy.deepcopy(f)  # timed on a copy: f itself gets the speed late, below
        t0 = time.perf_counter()
        on_time.on_speed(m)
        on_time_s += time.perf_counter() - t0
        j = int(np.searchsorted(t, arrival, side="right"))
        f.on_imu_batch(t[i:j], g[i:j], a[i:j])
        i = j
        t0 = time.perf_counter()
        f.on_speed(m)
        late_s += time.perf_counter() - t0
        n_late += 1
    out["speed_update_us"] = late_s / n_late * 1e6
    out["speed_update_on_time_us"] = on_time_s / n_late * 1e6

    # window-velocity updates on time (speed mode velocity)
    vel_cfg = dataclasses.replace(walk_cfg, speed_mode=SpeedMode.VELOCITY)
    cov = np.diag([0.02, 0.02, 0.01])
    first = speeds[0][1]
    f = _start(vel_cfg, data)  # the first call loads (or compiles) the kernels: first_use_s's business
    f.on_imu_batch(*(x[: int(np.searchsorted(t, first.t_end_ns, side="right"))] for x in (t, g, a)))
    f.on_velocity(VelocityMeasurement(first.t_start_ns, first.t_end_ns, np.array([1.0, 0.0, 0.0]), cov))
    f = _start(vel_cfg, data)
    vel_s = 0.0
    i = 0
    for _, m in speeds:
        j = int(np.searchsorted(t, m.t_end_ns, side="right"))
        f.on_imu_batch(t[i:j], g[i:j], a[i:j])
        i = j
        v = VelocityMeasurement(m.t_start_ns, m.t_end_ns, np.array([m.speed_mps, 0.0, 0.0]), cov)
        t0 = time.perf_counter()
        f.on_velocity(v)
        vel_s += time.perf_counter() - t0
    out["velocity_update_on_time_us"] = vel_s / len(speeds) * 1e6

    # one ZUPT on a state with every clone
    reps = 2000
    buffers = f.kernel_buffers()
    zupt_update(*buffers, cfg.zupt_sigma_mps**2, KIND_ZUPT, False)  # loaded before it is timed
    t0 = time.perf_counter()
    for _ in range(reps):
        zupt_update(*buffers, cfg.zupt_sigma_mps**2, KIND_ZUPT, False)
    out["zupt_us"] = (time.perf_counter() - t0) / reps * 1e6

    # the whole filter at 100 Hz, speed every 0.5 s, 0.1 s late
    out["ekf_us_per_sample"] = _whole_filter(cfg, data, batch=1)
    out["ekf_batch_us_per_sample"] = _whole_filter(cfg, data, batch=10)
    out["realtime_factor"] = 1e4 / out["ekf_us_per_sample"]
    return out


if __name__ == "__main__":
    for key, value in run().items():
        print(f"{key:40s} {value:12.3f}")
