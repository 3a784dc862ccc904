"""A simulated recording written to a bag: the simulator's output in the package's message layouts."""

from __future__ import annotations

from pathlib import Path

from deep_speed_ins.bags.codec import encode_imu_batch, encode_odometry_batch, encode_pressure_batch
from deep_speed_ins.bags.messages import (
    MSGTYPE_FLUID_PRESSURE,
    MSGTYPE_IMU,
    MSGTYPE_ODOMETRY,
    TOPIC_GROUND_TRUTH,
    TOPIC_IMU,
    TOPIC_PRESSURE,
    stamps_ns,
)
from deep_speed_ins.bags.reader import BagSummary, summarize_bag
from deep_speed_ins.bags.writer import BagWriter
from deep_speed_ins.errors import BagError
from deep_speed_ins.geometry import quat_conj, quat_rotate
from deep_speed_ins.sim.simulator import SimRecording

__all__ = ["write_recording"]


def write_recording(
    path: str | Path,
    recording: SimRecording,
    storage: str = "mcap",
    *,
    ground_truth_every: int = 1,
    barometer: bool = False,
) -> BagSummary:
    """Write a :class:`deep_speed_ins.sim.simulator.SimRecording` to a new bag and summarise it.

    ``/imu``: the measured samples (header stamp = ``imu_t_ns``, frame ``imu_link``, covariance diagonal
    = the white-noise variance of the noise model). ``/ground_truth/odom``: every
    ``ground_truth_every``-th truth sample, pose in ``odom`` (the ENU navigation frame), twist in the
    device frame ``imu_link``, covariances zero. With ``barometer``, ``/pressure``
    (``sensor_msgs/FluidPressure``, Pa, frame ``barometer``): :meth:`SimRecording.barometer`'s 1 Hz
    readings, the variance its 0.5 Pa noise.
    """
    if not isinstance(ground_truth_every, int) or ground_truth_every < 1:
        raise BagError(f"ground_truth_every must be a positive int, got {ground_truth_every!r}")
    rec = recording
    noise = rec.config.noise
    gyro_var = noise.gyro_noise_std_rad_s(rec.imu_rate_hz) ** 2
    accel_var = noise.accel_noise_std_mps2(rec.imu_rate_hz) ** 2
    sel = slice(None, None, ground_truth_every)
    q = rec.orientation_wxyz[sel]
    velocity_body = quat_rotate(quat_conj(q), rec.velocity_mps[sel])
    imu = encode_imu_batch(
        rec.imu_t_ns,
        rec.gyro_rad_s,
        rec.accel_mps2,
        frame_id="imu_link",
        gyro_variance=gyro_var,
        accel_variance=accel_var,
    )
    truth_t = stamps_ns("write_recording", rec.truth_t_ns[sel])
    truth = encode_odometry_batch(
        truth_t,
        rec.position_m[sel],
        q,
        velocity_body,
        rec.angular_rate_body_rad_s[sel],
        frame_id="odom",
        child_frame_id="imu_link",
    )
    batches = [
        (TOPIC_IMU, MSGTYPE_IMU, stamps_ns("write_recording", rec.imu_t_ns), imu),
        (TOPIC_GROUND_TRUTH, MSGTYPE_ODOMETRY, truth_t, truth),
    ]
    if barometer:
        t_p, pa = rec.barometer()
        batches.append(
            (TOPIC_PRESSURE, MSGTYPE_FLUID_PRESSURE, t_p, encode_pressure_batch(t_p, pa, variance_pa2=0.25))
        )
    with BagWriter(path, storage) as writer:
        writer.write_raw(batches)
    return summarize_bag(path)
