"""The EKF's still initialisation: attitude and gyro bias from the first still interval."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.ekf.config import EkfConfig, to_ns
from deep_speed_ins.ekf.layout import ErrorState
from deep_speed_ins.geometry import quat_from_euler_rpy, roll_pitch_from_accel

__all__ = ["StillInitializer", "StillStart"]

FloatArray = NDArray[np.float64]

_INT64_MIN = int(np.iinfo(np.int64).min)


@dataclass(frozen=True, eq=False)
class StillStart:
    """Where a still interval starts the filter: ``q_nb`` (4,) from the accelerometer mean (roll, pitch)
    and the configured yaw, gyro bias (3,), core covariance (15, 15), the interval's samples (n, 6)
    ``[gyro, accel]``, oldest first."""

    orientation_wxyz: FloatArray
    gyro_bias_rad_s: FloatArray
    covariance: FloatArray
    samples: FloatArray


class StillInitializer:
    """Collects the last ``init_still_window_s`` of samples (restarting after a gap) and tells when
    they are still: accelerometer spread, gyro norm and gravity magnitude within the configured
    thresholds."""

    def __init__(self, config: EkfConfig) -> None:
        self._cfg = config
        n = round(config.init_still_window_s * config.rate_hz)
        self._t = np.zeros(n, dtype=np.int64)
        self._u = np.zeros((n, 6))
        self._count = 0
        self._last_t = _INT64_MIN

    @property
    def last_t_ns(self) -> int:
        """Time of the newest collected sample (int64 min before the first)."""
        return self._last_t

    def push(self, t_ns: int, gyro: FloatArray, accel: FloatArray) -> StillStart | None:
        """Collect a finite sample (3,), (3,) later than :attr:`last_t_ns`; the start once the window
        is full and still, else None."""
        cfg = self._cfg
        n = self._t.shape[0]
        if self._count > 0 and t_ns - self._last_t > to_ns(cfg.max_dt_s):
            self._count = 0
        self._last_t = t_ns
        k = self._count % n
        self._t[k] = t_ns
        self._u[k, :3] = gyro
        self._u[k, 3:] = accel
        self._count += 1
        if self._count < n:
            return None
        order = (np.arange(n) + self._count) % n
        u = self._u[order]
        acc = u[:, 3:]
        mean_a = acc.mean(axis=0)
        std_a = math.sqrt(float(np.sum(acc.var(axis=0))))
        gyro_max = float(np.max(np.linalg.norm(u[:, :3], axis=1)))
        norm_a = float(np.linalg.norm(mean_a))
        if not (
            std_a <= cfg.still_accel_std_max_mps2
            and gyro_max <= cfg.still_gyro_norm_max_rad_s
            and abs(norm_a - cfg.gravity_mps2) <= 0.1 * cfg.gravity_mps2
        ):
            return None
        roll, pitch = roll_pitch_from_accel(mean_a)
        q = quat_from_euler_rpy(roll, pitch, cfg.initial_yaw_rad)
        bg, var_bg = self._gyro_bias(u[:, :3])
        P0 = cfg.initial_covariance()
        P0[ErrorState.GYRO_BIAS, ErrorState.GYRO_BIAS] = np.diag(var_bg)
        return StillStart(q, bg, P0, u)

    def _gyro_bias(self, gyro: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Gyro bias (3,) and its variance (3,) from a still interval ``gyro`` (n, 3).

        The interval mean is a measurement of the bias whose variance is ``s^2 / n_eff`` per axis, with
        ``s^2`` the sample variance and ``n_eff = n * min(1, white / s^2)`` (``white`` the per-sample
        white-noise variance): on a table the spread is the sensor noise and the mean is good to
        ``sigma / sqrt(n)``; in a hand, the spread is real rotation (tremor), the samples are
        correlated and the mean says little. It is fused with the prior ``N(0, initial sigma^2)``.
        """
        cfg = self._cfg
        n = gyro.shape[0]
        mean = gyro.mean(axis=0)
        s2 = np.maximum(gyro.var(axis=0), 1e-30)
        white = max(cfg.gyro_noise_density_rad_s_rthz**2 * cfg.rate_hz, 1e-30)
        n_eff = n * np.minimum(1.0, white / s2)
        var_m = s2 / n_eff
        var_p = cfg.initial_gyro_bias_sigma_rad_s**2
        gain = var_p / (var_p + var_m)
        return np.asarray(gain * mean, dtype=np.float64), np.asarray(gain * var_m, dtype=np.float64)
