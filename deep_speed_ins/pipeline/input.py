"""The IMU input both pipelines share: the fixed device-to-body rotation and the stream's push paths.

Vectors are rotated by ``R_bd`` (``device_to_body_rpy_rad``, ``R = Rz(yaw) Ry(pitch) Rx(roll)``,
``v_body = R_bd v_device``) before the :class:`~deep_speed_ins.imu.stream.ImuStream`; the identity leaves
them untouched (no copy). ``push_*`` only buffer; the pipelines' ``process`` does the work, so a caller
may push a whole batch first.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from deep_speed_ins.errors import ConfigError
from deep_speed_ins.geometry import quat_from_euler_rpy, quat_to_rotmat
from deep_speed_ins.imu.stream import ImuStream

__all__ = ["BodyFrameInput", "device_rotation"]

FloatArray = NDArray[np.float64]


def device_rotation(rpy_rad: Sequence[float]) -> FloatArray | None:
    """``R_bd`` (3, 3) of ``(roll, pitch, yaw)`` (``Rz Ry Rx``); None for the identity (all zero)."""
    if len(rpy_rad) != 3 or not all(math.isfinite(float(a)) for a in rpy_rad):
        raise ConfigError(f"device_to_body_rpy_rad must be three finite angles, got {tuple(rpy_rad)!r}")
    if all(float(a) == 0.0 for a in rpy_rad):
        return None
    roll, pitch, yaw = (float(a) for a in rpy_rad)
    return quat_to_rotmat(quat_from_euler_rpy(roll, pitch, yaw))


def _stamps_of_one(t_ns: object) -> NDArray[np.int64]:
    """The stamp of one pushed sample as a (1,) array; (0,) when it is not an integer (the stream
    rejects and counts such a sample, so it tells nothing about the clock)."""
    return np.array([t_ns]) if isinstance(t_ns, (int, np.integer)) else np.zeros(0, np.int64)


class BodyFrameInput:
    """IMU input of a pipeline: rotates every vector into the body frame and pushes it to ``stream``.

    Subclasses that need to know every pushed stamp (the odometry pipeline follows the clock epochs)
    override :meth:`_on_stamps_pushed`, which is called before the stream sees the samples.
    """

    def __init__(self, stream: ImuStream, rpy_rad: Sequence[float]) -> None:
        self._stream = stream
        self._rotation = device_rotation(rpy_rad)
        self._rotation_t = None if self._rotation is None else np.ascontiguousarray(self._rotation.T)

    def _rotate_vector(self, v: ArrayLike) -> ArrayLike:
        if self._rotation is None:
            return v
        arr = np.asarray(v, dtype=np.float64)
        return self._rotation @ arr if arr.shape == (3,) else arr  # malformed: the stream counts it

    def _rotate_rows(self, v: ArrayLike) -> ArrayLike:
        if self._rotation_t is None:
            return v
        arr = np.asarray(v, dtype=np.float64)
        return arr @ self._rotation_t if arr.ndim == 2 and arr.shape[1] == 3 else arr

    def _on_stamps_pushed(self, t_ns: ArrayLike) -> None:
        """Called with the stamps of every push before the stream gets them; does nothing here."""

    def push_imu(self, t_ns: int, gyro_rad_s: ArrayLike, accel: ArrayLike) -> None:
        """One combined sample: gyro (3,) rad/s, accel (3,) in the stream's ``accel_units``."""
        self._on_stamps_pushed(_stamps_of_one(t_ns))
        self._stream.push_imu(t_ns, self._rotate_vector(gyro_rad_s), self._rotate_vector(accel))

    def push_gyro(self, t_ns: int, gyro_rad_s: ArrayLike) -> None:
        """One gyro sample (3,) rad/s of a split stream."""
        self._on_stamps_pushed(_stamps_of_one(t_ns))
        self._stream.push_gyro(t_ns, self._rotate_vector(gyro_rad_s))

    def push_accel(self, t_ns: int, accel: ArrayLike) -> None:
        """One accelerometer sample (3,) of a split stream."""
        self._on_stamps_pushed(_stamps_of_one(t_ns))
        self._stream.push_accel(t_ns, self._rotate_vector(accel))

    def push_imu_batch(self, t_ns: ArrayLike, gyro_rad_s: ArrayLike, accel: ArrayLike) -> None:
        """``(n,)`` stamps with ``(n, 3)`` gyro and accel (same result as ``n`` :meth:`push_imu` calls)."""
        self._on_stamps_pushed(t_ns)
        self._stream.push_imu_batch(t_ns, self._rotate_rows(gyro_rad_s), self._rotate_rows(accel))

    def push_gyro_batch(self, t_ns: ArrayLike, gyro_rad_s: ArrayLike) -> None:
        """``(n,)`` stamps with ``(n, 3)`` gyro of a split stream."""
        self._on_stamps_pushed(t_ns)
        self._stream.push_gyro_batch(t_ns, self._rotate_rows(gyro_rad_s))

    def push_accel_batch(self, t_ns: ArrayLike, accel: ArrayLike) -> None:
        """``(n,)`` stamps with ``(n, 3)`` accel of a split stream."""
        self._on_stamps_pushed(t_ns)
        self._stream.push_accel_batch(t_ns, self._rotate_rows(accel))

    @property
    def stream(self) -> ImuStream:
        """The IMU stream (for its counters and configuration)."""
        return self._stream
