"""Helpers of the replay, play, import and bag-replay tests (bags, predictors, readers), and their checks.

* :class:`OraclePredictor`: a "speed model" that returns the simulator's true window speeds (it looks
  windows up by content), so filter behaviour can be tested without any trained network.
* :func:`tiny_model`: a small, freshly initialised default network saved as a real model file (for
  code paths that load a model file; its speeds are meaningless).
* bag builders for the input layouts the replay accepts (combined, split, looped) and a raw reader.
"""

from __future__ import annotations

import dataclasses
import hashlib
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray
from rosbags.rosbag2 import Reader

from deep_speed_ins.bags.codec import encode_imu_batch, encode_odometry_batch, encode_vector_batch
from deep_speed_ins.bags.messages import (
    MSGTYPE_ACCEL_STAMPED,
    MSGTYPE_IMU,
    MSGTYPE_ODOMETRY,
    MSGTYPE_TWIST_STAMPED,
    TOPIC_GROUND_TRUTH,
    TOPIC_IMU,
)
from deep_speed_ins.bags.writer import BagWriter
from deep_speed_ins.imu.config import ImuStreamConfig
from deep_speed_ins.imu.stream import ImuStream
from deep_speed_ins.sim.simulator import ImuNoiseConfig, SimConfig, SimRecording, simulate

F32 = NDArray[np.float32]


@dataclass(frozen=True)
class Prediction:
    """The fields of :class:`deep_speed_ins.speed.inference.SpeedPrediction`."""

    speed_mps: F32
    variance_mps2: F32
    horizontal_mps: F32 | None = None
    horizontal_variance_mps2: F32 | None = None
    vertical_mps: F32 | None = None
    vertical_variance_mps2: F32 | None = None
    velocity_mps: F32 | None = None
    velocity_covariance_mps2: F32 | None = None


def _key(window: F32) -> bytes:
    return hashlib.sha1(np.ascontiguousarray(window, dtype=np.float32).tobytes()).digest()


class OraclePredictor:
    """True window speeds of ``recording`` (found by window content), variance ``sigma_mps**2``.

    ``nan_after_ns``: windows ending after this get NaN (a speed node that breaks), to test the
    fallback. Windows it has never seen (another stream configuration) get NaN too. ``velocity``: also
    the true window velocity in the body frame (covariance ``sigma_mps**2 I``), a model with the head.
    """

    window_s = 2.0
    rate_hz = 100.0
    window_samples = 200

    def __init__(
        self,
        recording: SimRecording,
        sigma_mps: float = 0.1,
        nan_after_ns: int | None = None,
        components: bool = True,
        velocity: bool = False,
    ) -> None:
        stream = ImuStream(ImuStreamConfig(), emit_samples=False, emit_windows=True)
        stream.push_imu_batch(recording.imu_t_ns, recording.gyro_rad_s, recording.accel_mps2)
        windows = stream.pop_windows()
        t_end = np.array([w.t_end_ns for w in windows], dtype=np.int64)
        total, horizontal, vertical = recording.window_speed_parts_mps(t_end, self.window_s)
        vel = recording.window_velocity_body_mps(t_end, self.window_s)
        self._table = {
            _key(w.data): (int(t), float(s), float(h), float(v), *vel[i].tolist())
            for i, (w, t, s, h, v) in enumerate(zip(windows, t_end, total, horizontal, vertical, strict=True))
        }
        self.provides_velocity = velocity
        self._var = np.float32(sigma_mps**2)
        self._nan_after = nan_after_ns
        self._components = components
        self.calls = 0

    def predict(self, windows: F32) -> Prediction:
        self.calls += 1
        rows = [self._table.get(_key(w), (0, *[np.nan] * 6)) for w in windows]
        arr = np.array([r[1:] for r in rows], dtype=np.float32)
        if self._nan_after is not None:
            late = np.array([r[0] > self._nan_after for r in rows])
            arr[late] = np.nan
        var = np.full(len(rows), self._var, dtype=np.float32)
        if not self._components:
            return Prediction(arr[:, 0].copy(), var)
        out = Prediction(arr[:, 0].copy(), var, arr[:, 1].copy(), var.copy(), arr[:, 2].copy(), var.copy())
        if not self.provides_velocity:
            return out
        cov = np.repeat((np.eye(3, dtype=np.float32) * self._var)[None], len(rows), axis=0)
        return dataclasses.replace(out, velocity_mps=arr[:, 3:6].copy(), velocity_covariance_mps2=cov)


def tiny_model(path: Path, seed: int = 0) -> Path:
    """A small untrained default network saved as a model file at ``path``."""
    import torch

    from deep_speed_ins.speed.architecture import DefaultSpeedNetConfig
    from deep_speed_ins.speed.model_file import save_model
    from deep_speed_ins.speed.network import DefaultSpeedNet

    config = DefaultSpeedNetConfig(window_samples=200, width=8, depth=2, kernel=5, hidden=8)
    torch.manual_seed(seed)
    net = DefaultSpeedNet(config)
    save_model(
        path,
        net,
        architecture="default",
        hyperparameters=config.hyperparameters(),
        window_s=2.0,
        rate_hz=100.0,
        normalization=config.normalization,
    )
    return path


def walk(
    duration_s: float = 20.0, seed: int = 3, scenario: str = "walk_stops", **noise: float
) -> SimRecording:
    """A simulated recording (phone-grade noise unless overridden) that starts standing."""
    return simulate(scenario, duration_s, seed=seed, config=SimConfig(noise=ImuNoiseConfig(**noise)))


def write_imu_bag(
    path: Path, rec: SimRecording, storage: str = "mcap", *, ground_truth: bool = True, topic: str = TOPIC_IMU
) -> Path:
    """``rec`` as ``/imu`` (and ``/ground_truth/odom``), written with the fast encoders."""
    streams = [
        (topic, MSGTYPE_IMU, rec.imu_t_ns, encode_imu_batch(rec.imu_t_ns, rec.gyro_rad_s, rec.accel_mps2))
    ]
    if ground_truth:
        zeros = np.zeros((rec.truth_t_ns.shape[0], 3))
        raws = encode_odometry_batch(rec.truth_t_ns, rec.position_m, rec.orientation_wxyz, zeros, zeros)
        streams.append((TOPIC_GROUND_TRUTH, MSGTYPE_ODOMETRY, rec.truth_t_ns, raws))
    with BagWriter(path, storage) as writer:
        writer.write_raw(streams)
    return path


def write_split_bag(path: Path, rec: SimRecording, storage: str = "mcap") -> Path:
    """``rec`` as split ``/phone/accel`` (AccelStamped) and ``/phone/gyro`` (TwistStamped)."""
    t = rec.imu_t_ns
    with BagWriter(path, storage) as writer:
        writer.write_raw(
            [
                (
                    "/phone/gyro",
                    MSGTYPE_TWIST_STAMPED,
                    t,
                    encode_vector_batch(MSGTYPE_TWIST_STAMPED, t, rec.gyro_rad_s),
                ),
                (
                    "/phone/accel",
                    MSGTYPE_ACCEL_STAMPED,
                    t,
                    encode_vector_batch(MSGTYPE_ACCEL_STAMPED, t, rec.accel_mps2),
                ),
            ]
        )
    return path


def write_looped_bag(path: Path, rec: SimRecording, passes: int = 2) -> Path:
    """``rec`` played ``passes`` times: header stamps restart, log times keep increasing."""
    span = int(rec.imu_t_ns[-1] - rec.imu_t_ns[0]) + 1_000_000_000
    raws = encode_imu_batch(rec.imu_t_ns, rec.gyro_rad_s, rec.accel_mps2)
    with BagWriter(path) as writer:
        for k in range(passes):
            writer.write_raw([(TOPIC_IMU, MSGTYPE_IMU, rec.imu_t_ns + k * span, raws)])
    return path


def zero_padding(raw: bytes, strings: int = 1) -> bytes:
    """CDR bytes of a header-first message (``strings`` strings, then float64s) with the alignment
    padding zeroed: rclpy's serializer leaves those bytes uninitialised; they carry no data."""
    out = bytearray(raw)
    off = 8  # payload offset after the stamp
    for _ in range(strings):
        pad = -off % 4
        out[4 + off : 4 + off + pad] = b"\0" * pad
        off += pad
        (length,) = struct.unpack_from("<I", raw, 4 + off)
        off += 4 + length
    pad = -off % 8
    out[4 + off : 4 + off + pad] = b"\0" * pad
    return bytes(out)


def raw_messages(path: Path, topic: str) -> list[tuple[int, bytes]]:
    """(log time, CDR bytes) of every message on ``topic``."""
    with Reader(path) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        return [(t, bytes(raw)) for _, t, raw in reader.messages(connections=conns)]


# ------------------------------------------------------------------------------ the helpers' own checks


def test_oracle_predicts_the_true_window_speed() -> None:
    rec = walk(8.0)
    oracle = OraclePredictor(rec)
    stream = ImuStream(ImuStreamConfig(), emit_samples=False, emit_windows=True)
    stream.push_imu_batch(rec.imu_t_ns, rec.gyro_rad_s, rec.accel_mps2)
    windows = stream.pop_windows()
    pred = oracle.predict(np.stack([w.data for w in windows]))
    truth = rec.window_speed_mps(np.array([w.t_end_ns for w in windows]), 2.0)
    np.testing.assert_allclose(pred.speed_mps, truth, rtol=1e-6, atol=1e-6)
    assert pred.horizontal_mps is not None
    assert np.all(pred.horizontal_mps <= pred.speed_mps + 1e-6)
    unseen = oracle.predict(np.zeros((1, 200, 6), dtype=np.float32))
    assert np.isnan(unseen.speed_mps[0])


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_bag_builders_round_trip(tmp_path: Path, storage: str) -> None:
    from deep_speed_ins.bags.reader import read_imu, read_odometry

    rec = walk(3.0)
    bag = write_imu_bag(tmp_path / "b", rec, storage)
    imu = read_imu(bag)
    np.testing.assert_array_equal(imu.t_ns, rec.imu_t_ns)
    np.testing.assert_array_equal(imu.accel_mps2, rec.accel_mps2)
    gt = read_odometry(bag, TOPIC_GROUND_TRUTH)
    np.testing.assert_array_equal(gt.position_m, rec.position_m)
    looped = write_looped_bag(tmp_path / "loop", rec)
    stamps = read_imu(looped).t_ns
    assert stamps.shape[0] == 2 * rec.imu_t_ns.shape[0]
    assert int(np.sum(np.diff(stamps) < 0)) == 1
