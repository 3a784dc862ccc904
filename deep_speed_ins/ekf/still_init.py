"""How the EKF gets its first state: from the first still interval (:class:`StillInitializer`: attitude
and gyro bias), or given explicitly (:func:`explicit_start`, validated)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from deep_speed_ins.ekf.config import EkfConfig, as_float_array, to_ns
from deep_speed_ins.ekf.layout import CORE_DIM, ErrorState
from deep_speed_ins.errors import ConfigError
from deep_speed_ins.geometry import quat_from_euler_rpy, quat_normalize, roll_pitch_from_accel

__all__ = ["StillInitializer", "StillStart", "explicit_start"]

FloatArray = NDArray[np.float64]

_INT64_MIN = int(np.iinfo(np.int64).min)


def explicit_start(  # noqa: PLR0917 - InsEkf.initialize's arguments, in its order
    position_m: ArrayLike,
    velocity_mps: ArrayLike,
    orientation_wxyz: ArrayLike,
    accel_bias_mps2: ArrayLike | None,
    gyro_bias_rad_s: ArrayLike | None,
    covariance: ArrayLike,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """``(p, v, q_nb, ba, bg, P0)`` of :meth:`~deep_speed_ins.ekf.filter.InsEkf.initialize`: biases
    default to zero, ``q`` is normalised and ``P0`` (15, 15) symmetrised; ConfigError unless every
    value is finite, ``q`` (close to) a unit quaternion and ``P0`` symmetric positive definite."""
    p = as_float_array("position_m", position_m, (3,))
    v = as_float_array("velocity_mps", velocity_mps, (3,))
    q = as_float_array("orientation_wxyz", orientation_wxyz, (4,))
    ba = np.zeros(3) if accel_bias_mps2 is None else as_float_array("accel_bias_mps2", accel_bias_mps2, (3,))
    bg = np.zeros(3) if gyro_bias_rad_s is None else as_float_array("gyro_bias_rad_s", gyro_bias_rad_s, (3,))
    P0 = as_float_array("covariance", covariance, (CORE_DIM, CORE_DIM))
    if not all(np.all(np.isfinite(a)) for a in (p, v, q, ba, bg, P0)):
        raise ConfigError("initialize: every value must be finite")
    if np.linalg.norm(q) < 0.5:
        raise ConfigError("initialize: orientation_wxyz must be (close to) a unit quaternion")
    if not np.allclose(P0, P0.T, atol=1e-12 * max(1.0, float(np.max(np.abs(P0))))):
        raise ConfigError("initialize: covariance must be symmetric")
    if np.min(np.linalg.eigvalsh(0.5 * (P0 + P0.T))) <= 0.0:
        raise ConfigError("initialize: covariance must be positive definite")
    return p, v, quat_normalize(q), ba, bg, 0.5 * (P0 + P0.T)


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
