"""``deep-speed-ins import``: ADVIO / Aalto folders to bags. A synthetic ADVIO-format folder (made from the
simulator, so every value is known) always runs; the real recordings in ../shared/data when present."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import shared_data_dir
from test_replay_harness import raw_messages

from deep_speed_ins import cli
from deep_speed_ins.bags.messages import (
    MSGTYPE_ACCEL_STAMPED,
    MSGTYPE_TWIST_STAMPED,
    TOPIC_GROUND_TRUTH,
    TOPIC_IMU,
    typestore,
)
from deep_speed_ins.bags.reader import read_imu, read_odometry, read_speed, summarize_bag
from deep_speed_ins.data.datasets import WindowingConfig
from deep_speed_ins.data.importers import TOPIC_ACCEL, TOPIC_GYRO, import_advio, y_up_to_z_up
from deep_speed_ins.data.loaders import load_advio_sequence
from deep_speed_ins.errors import ModelFileError
from deep_speed_ins.geometry import quat_conj, quat_mul
from deep_speed_ins.imu.config import ImuStreamConfig
from deep_speed_ins.imu.stream import ImuStream
from deep_speed_ins.replay.bag_replay import replay_bag
from deep_speed_ins.replay.options import ReplayOptions
from deep_speed_ins.sim.simulator import ImuNoiseConfig, SimConfig, SimRecording, simulate

_Q_X90 = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0])


def _write_csv(path: Path, t_ns: np.ndarray, t0_ns: int, values: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    t_s = (t_ns - t0_ns) / 1e9
    np.savetxt(path, np.column_stack((t_s, values)), delimiter=",", fmt="%.9f")


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, SimRecording, SimRecording]:
    """An ADVIO-format folder: gyro and accelerometer of the same trajectory sampled at different
    instants (two jitter draws), ground truth in a y-up frame, seconds from the start."""
    gyro_rec = simulate(
        "walk_stops", 12.0, seed=5, config=SimConfig(noise=ImuNoiseConfig(stamp_jitter_s=5e-4))
    )
    accel_rec = simulate(
        "walk_stops",
        12.0,
        seed=6,
        config=SimConfig(noise=ImuNoiseConfig(stamp_jitter_s=2e-3, dropout_probability=0.0)),
    )
    root = tmp_path_factory.mktemp("advio") / "advio-99"
    t0 = int(gyro_rec.truth_t_ns[0])
    _write_csv(root / "iphone" / "gyro.csv", gyro_rec.imu_t_ns, t0, gyro_rec.gyro_rad_s)
    _write_csv(
        root / "iphone" / "accelerometer.csv", accel_rec.imu_t_ns + 3_000_000, t0, accel_rec.accel_mps2
    )
    p = gyro_rec.position_m
    p_yup = np.column_stack((p[:, 0], p[:, 2], -p[:, 1]))
    q_yup = quat_mul(quat_conj(_Q_X90), gyro_rec.orientation_wxyz)
    _write_csv(root / "ground-truth" / "pose.csv", gyro_rec.truth_t_ns, t0, np.hstack((p_yup, q_yup)))
    (root / "labels.csv").write_text("start_s,end_s,mode\n0,2,standing\n2,end,walking\n")
    return root, gyro_rec, accel_rec


def test_y_up_to_z_up_is_a_proper_rotation() -> None:
    rng = np.random.default_rng(0)
    p = rng.normal(size=(5, 3))
    q = rng.normal(size=(5, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    pz, qz = y_up_to_z_up(p, q)
    np.testing.assert_allclose(pz[:, 2], p[:, 1])  # y up becomes z up
    np.testing.assert_allclose(np.linalg.norm(pz, axis=1), np.linalg.norm(p, axis=1))
    assert qz is not None
    a, b = p[0], p[1]
    np.testing.assert_allclose(
        np.cross(pz[0], pz[1]), y_up_to_z_up(np.cross(a, b)[None, :])[0][0], atol=1e-12
    )


def test_advio_grid_import(tmp_path: Path, synthetic: tuple[Path, SimRecording, SimRecording]) -> None:
    root, gyro_rec, _ = synthetic
    bag = tmp_path / "grid"
    summary = import_advio(root, bag)
    assert summary.imu_layout == "grid"
    assert summary.accel_check["norm_mps2"] == pytest.approx(9.81, abs=0.2)  # the standing start
    # /imu: the stream's grid samples of the two recorded streams, bit for bit, on 10 ms instants.
    stream = ImuStream(ImuStreamConfig())
    gyro_csv = np.loadtxt(root / "iphone" / "gyro.csv", delimiter=",")
    accel_csv = np.loadtxt(root / "iphone" / "accelerometer.csv", delimiter=",")
    stream.push_gyro_batch(np.round(gyro_csv[:, 0] * 1e9).astype(np.int64), gyro_csv[:, 1:])
    stream.push_accel_batch(np.round(accel_csv[:, 0] * 1e9).astype(np.int64), accel_csv[:, 1:])
    expected = stream.pop_samples()
    imu = read_imu(bag)
    assert imu.t_ns.shape[0] > 1100
    np.testing.assert_array_equal(imu.t_ns, expected.t_ns)
    assert np.all(imu.t_ns % 10_000_000 == 0)
    np.testing.assert_array_equal(imu.gyro_rad_s, expected.gyro_rad_s)
    np.testing.assert_array_equal(imu.accel_mps2, expected.accel_mps2)
    # REP-145: no orientation.
    first: Any = typestore().deserialize_cdr(raw_messages(bag, TOPIC_IMU)[0][1], "sensor_msgs/msg/Imu")
    assert first.orientation_covariance[0] == -1.0
    assert first.header.frame_id == "imu_link"
    # Ground truth back in the simulator's z-up frame (CSV precision 1e-9 m).
    gt = read_odometry(bag, TOPIC_GROUND_TRUTH)
    np.testing.assert_allclose(gt.position_m, gyro_rec.position_m, atol=2e-9)
    dots = np.abs(np.sum(gt.orientation_wxyz * gyro_rec.orientation_wxyz, axis=1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-8)
    assert summarize_bag(bag).count(TOPIC_GROUND_TRUTH) == gyro_rec.truth_t_ns.shape[0]
    # The imported bag replays (no model needed with the constant pseudo-speed).
    result = replay_bag(bag, tmp_path / "replayed", ReplayOptions(speed_mode="constant"))
    assert result.complete
    assert result.counters["ekf_initializations"] == 1
    assert result.estimated_path_length_m > 5.0


def test_advio_split_import_replays_as_split_input(
    tmp_path: Path, synthetic: tuple[Path, SimRecording, SimRecording], capsys: pytest.CaptureFixture[str]
) -> None:
    root, gyro_rec, accel_rec = synthetic
    bag = tmp_path / "split"
    assert cli.main(["import", "advio", str(root), "--out", str(bag), "--split", "--storage", "sqlite3"]) == 0
    assert "IMU split" in capsys.readouterr().out
    summary = summarize_bag(bag)
    types = {t.name: t.msgtype for t in summary.topics}
    assert types[TOPIC_ACCEL] == MSGTYPE_ACCEL_STAMPED
    assert types[TOPIC_GYRO] == MSGTYPE_TWIST_STAMPED
    assert summary.count(TOPIC_ACCEL) == accel_rec.imu_t_ns.shape[0]
    assert summary.count(TOPIC_GYRO) == gyro_rec.imu_t_ns.shape[0]
    # Replaying the raw streams gives what replaying the grid import gives: the same resampling.
    grid = tmp_path / "grid"
    import_advio(root, grid)
    a = replay_bag(grid, tmp_path / "a", ReplayOptions(speed_mode="constant"))
    b = replay_bag(bag, tmp_path / "b", ReplayOptions(speed_mode="constant"))
    assert b.imu_topics == (TOPIC_ACCEL, TOPIC_GYRO)
    odo_a, odo_b = read_odometry(tmp_path / "a"), read_odometry(tmp_path / "b")
    np.testing.assert_array_equal(odo_a.t_ns, odo_b.t_ns)
    np.testing.assert_allclose(odo_a.position_m, odo_b.position_m, rtol=0, atol=1e-9)
    assert a.complete
    assert b.complete


def test_import_errors_are_one_line(
    tmp_path: Path, synthetic: tuple[Path, SimRecording, SimRecording], capsys: pytest.CaptureFixture[str]
) -> None:
    root, _, _ = synthetic
    cases = [
        (["import", "advio", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x")], "missing file"),
        (["import", "aalto", str(root), "--out", str(tmp_path / "y"), "--split"], "advio only"),
        (["import", "aalto", str(root), "--out", str(tmp_path / "z")], "missing file"),
    ]
    (tmp_path / "exists").mkdir()
    cases.append((["import", "advio", str(root), "--out", str(tmp_path / "exists")], "already exists"))
    for argv, message in cases:
        assert cli.main(argv) == 2, argv
        err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert len(err) == 1, err
        assert message in err[0], err


# ------------------------------------------------------------------------------------- real recordings


@pytest.mark.shared_data
def test_real_advio_import_matches_the_training_windows_and_replays(tmp_path: Path) -> None:
    """advio-15 (office, 52 s: standing, walking, standing). The grid import reproduces the training
    loader's windows bit for bit; replayed with the shipped model, the window speeds are compared with
    the labels of iphone/arkit.csv (the source the shipped model was trained on) and, for the record,
    of ground-truth/pose.csv (the two references differ by 0.15-0.4 m/s RMS indoors, data README)."""
    root = shared_data_dir() / "advio" / "advio-15"
    bag = tmp_path / "advio15"
    summary = import_advio(root, bag)
    assert summary.accel_check["rep145"]
    assert 9.5 < summary.accel_check["norm_mps2"] < 10.1
    reference = load_advio_sequence(root, config=WindowingConfig(hop_s=0.5))
    stream = ImuStream(ImuStreamConfig(), emit_samples=False)
    imu = read_imu(bag)
    stream.push_imu_batch(imu.t_ns, imu.gyro_rad_s, imu.accel_mps2)
    windows = {w.t_end_ns: w.data for w in stream.pop_windows()}
    assert len(reference) > 80
    for i, t_end in enumerate(reference.t_end_ns.tolist()):
        np.testing.assert_array_equal(windows[t_end], reference.windows[i])
    gt = read_odometry(bag, TOPIC_GROUND_TRUTH)
    assert float(np.ptp(gt.position_m[:, 2])) < 1.0  # one floor: z (was y) is up
    try:
        result = replay_bag(bag, tmp_path / "replayed", ReplayOptions(speed_mode="cnn"))
    except ModelFileError as err:
        pytest.skip(f"no shipped speed model to replay with: {err}")
    assert result.complete
    speed = read_speed(tmp_path / "replayed")
    rmse = {}
    for source in ("arkit", "pose"):
        labelled = load_advio_sequence(root, ground_truth=source, config=WindowingConfig(hop_s=0.5))
        labels = dict(zip(labelled.t_end_ns.tolist(), labelled.speed_mps.tolist(), strict=True))
        common = [i for i, t in enumerate(speed.t_ns.tolist()) if t in labels]
        assert len(common) > 80
        truth = np.array([labels[int(t)] for t in speed.t_ns[common]])
        rmse[source] = float(np.sqrt(np.mean((speed.speed_mps[common] - truth) ** 2)))
        rmse[f"{source}_constant_0.75"] = float(np.sqrt(np.mean((truth - 0.75) ** 2)))
    print("advio-15 replay, speed RMSE (m/s): " + ", ".join(f"{k} {v:.3f}" for k, v in rmse.items()))
    # Measured: 0.18 against ARKit (the constant 0.75 m/s pseudo-speed: 0.44), 0.25 against pose.csv.
    # The leave-sequences-out RMSE of the model is 0.17 m/s; 0.25 leaves room for this one sequence
    # and still catches a broken pipeline (untrained or misaligned windows score 0.4 and more).
    assert rmse["arkit"] < 0.25
    assert rmse["arkit"] < 0.7 * rmse["arkit_constant_0.75"]
