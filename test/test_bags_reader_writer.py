"""Bag writing and reading: round trips in mcap and sqlite3, message layouts, one-line BagErrors."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from rosbags.rosbag2 import Reader

from deep_speed_ins.bags.messages import (
    MSGTYPE_IMU,
    MSGTYPE_ODOMETRY,
    TOPIC_GROUND_TRUTH,
    TOPIC_IMU,
    TOPIC_ODOM,
    TOPIC_SPEED,
    typestore,
)
from deep_speed_ins.bags.reader import read_imu, read_odometry, read_speed, summarize_bag
from deep_speed_ins.bags.storage import STORAGE_SUFFIXES, STORAGES, is_rosbag2
from deep_speed_ins.bags.stream import BagStream
from deep_speed_ins.bags.writer import BagFiles, BagWriter, bag_files
from deep_speed_ins.errors import BagError
from deep_speed_ins.geometry import quat_conj, quat_rotate
from deep_speed_ins.sim.recording_bag import write_recording
from deep_speed_ins.sim.simulator import ImuNoiseConfig, SimConfig, SimRecording, simulate


@pytest.fixture(scope="module")
def recording() -> SimRecording:
    # Noisy, with jitter and dropouts, so stamps are irregular.
    return simulate(
        "walk_turns", 8.0, seed=21, config=SimConfig(noise=ImuNoiseConfig(dropout_probability=0.02))
    )


def _raw(path: Path, topic: str) -> list[tuple[int, Any]]:
    """(log time, deserialised message) of every message on ``topic``, straight from rosbags."""
    with Reader(path) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        return [
            (t, typestore().deserialize_cdr(raw, c.msgtype))
            for c, t, raw in reader.messages(connections=conns)
        ]


@pytest.mark.parametrize("storage", STORAGES)
def test_recording_round_trip(tmp_path: Path, recording: SimRecording, storage: str) -> None:
    bag = tmp_path / "rec"
    summary = write_recording(bag, recording, storage=storage)
    assert summary.storage == storage
    assert summary.count(TOPIC_IMU) == recording.imu_t_ns.shape[0]
    assert summary.count(TOPIC_GROUND_TRUTH) == recording.truth_t_ns.shape[0]
    assert {t.name: t.msgtype for t in summary.topics} == {
        TOPIC_IMU: MSGTYPE_IMU,
        TOPIC_GROUND_TRUTH: MSGTYPE_ODOMETRY,
    }
    assert summary.start_ns == min(recording.imu_t_ns[0], recording.truth_t_ns[0])
    assert summary.duration_s == pytest.approx(recording.duration_s, abs=0.01)

    imu = read_imu(bag)  # the only Imu topic is found by type
    np.testing.assert_array_equal(imu.t_ns, recording.imu_t_ns)
    np.testing.assert_array_equal(imu.gyro_rad_s, recording.gyro_rad_s)
    np.testing.assert_array_equal(imu.accel_mps2, recording.accel_mps2)
    t_ns, gyro, accel = read_imu(bag, TOPIC_IMU)  # unpacks as a triple
    assert t_ns.dtype == np.int64
    assert gyro.shape == accel.shape == (t_ns.shape[0], 3)

    odom = read_odometry(bag, TOPIC_GROUND_TRUTH)
    np.testing.assert_array_equal(odom.t_ns, recording.truth_t_ns)
    np.testing.assert_array_equal(odom.position_m, recording.position_m)
    np.testing.assert_array_equal(odom.orientation_wxyz, recording.orientation_wxyz)
    np.testing.assert_array_equal(odom.angular_rate_body_rad_s, recording.angular_rate_body_rad_s)
    v_nav = quat_rotate(recording.orientation_wxyz, odom.velocity_body_mps)
    np.testing.assert_allclose(v_nav, recording.velocity_mps, atol=1e-12)
    assert (odom.frame_id, odom.child_frame_id) == ("odom", "imu_link")
    assert np.all(odom.pose_covariance == 0.0)
    assert odom.twist_covariance.shape == (odom.t_ns.shape[0], 6, 6)

    # Log time equals the header stamp and messages come out in time order across topics.
    with Reader(bag) as reader:
        log_times = [t for _, t, _ in reader.messages()]
    assert log_times == sorted(log_times)
    raw_imu = _raw(bag, TOPIC_IMU)
    assert [t for t, _ in raw_imu] == imu.t_ns.tolist()


def test_imu_message_layout(tmp_path: Path, recording: SimRecording) -> None:
    bag = tmp_path / "layout"
    write_recording(bag, recording)
    _, msg = _raw(bag, TOPIC_IMU)[0]
    noise = recording.config.noise
    assert msg.orientation_covariance[0] == -1.0
    gyro_cov = np.asarray(msg.angular_velocity_covariance).reshape(3, 3)
    np.testing.assert_allclose(np.diag(gyro_cov), noise.gyro_noise_std_rad_s(100.0) ** 2, rtol=1e-12)
    assert np.count_nonzero(gyro_cov - np.diag(np.diag(gyro_cov))) == 0
    accel_cov = np.asarray(msg.linear_acceleration_covariance).reshape(3, 3)
    np.testing.assert_allclose(np.diag(accel_cov), noise.accel_noise_std_mps2(100.0) ** 2, rtol=1e-12)
    assert msg.header.frame_id == "imu_link"

    other = tmp_path / "with_orientation"
    t = np.array([5, 2_000_000_007], dtype=np.int64)
    q = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    with BagWriter(other, "sqlite3") as writer:
        writer.write_imu(
            "/phone/imu",
            t,
            np.ones((2, 3)),
            np.zeros((2, 3)),
            frame_id="phone",
            gyro_variance=0.1,
            accel_variance=[1.0, 2.0, 3.0],
            orientation_wxyz=q,
        )
    (_, m0), (_, m1) = _raw(other, "/phone/imu")
    assert (m1.header.stamp.sec, m1.header.stamp.nanosec) == (2, 7)
    assert m1.orientation.z == 1.0
    assert m0.orientation_covariance[0] == 0.0  # an orientation was given
    accel_cov0 = np.asarray(m0.linear_acceleration_covariance, dtype=np.float64)
    np.testing.assert_array_equal(accel_cov0[[0, 4, 8]], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(read_imu(other).t_ns, t)


def test_ground_truth_decimation(tmp_path: Path, recording: SimRecording) -> None:
    summary = write_recording(tmp_path / "dec", recording, storage="sqlite3", ground_truth_every=10)
    assert summary.count(TOPIC_GROUND_TRUTH) == (recording.truth_t_ns.shape[0] + 9) // 10
    odom = read_odometry(tmp_path / "dec", TOPIC_GROUND_TRUTH)
    np.testing.assert_array_equal(odom.t_ns, recording.truth_t_ns[::10])


@pytest.mark.parametrize("storage", STORAGES)
def test_speed_and_odometry_round_trip(tmp_path: Path, storage: str) -> None:
    bag = tmp_path / "speed"
    n = 7
    t = 1_700_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 500_000_000
    speed = np.linspace(0.0, 1.5, n)
    var = np.full(n, 0.04)
    pose_cov = np.diag(np.arange(1.0, 7.0))
    rng = np.random.default_rng(0)
    q = rng.standard_normal((n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    p, v, w = rng.standard_normal((3, n, 3))
    with BagWriter(bag, storage) as writer:
        writer.write_speed(TOPIC_SPEED, t, speed, var, horizontal=(0.9 * speed, 0.5 * var))
        writer.write_speed(
            "/speed_full",
            t,
            speed,
            var,
            frame_id="base",
            horizontal=(0.8 * speed, var),
            vertical=(0.1 * speed, 2 * var),
        )
        writer.write_odometry(TOPIC_ODOM, t, p, q, v, w, pose_covariance=pose_cov, child_frame_id="imu_link")
    got = read_speed(bag)
    np.testing.assert_array_equal(got.t_ns, t)
    np.testing.assert_array_equal(got.speed_mps, speed)
    np.testing.assert_array_equal(got.variance_mps2, var)
    np.testing.assert_array_equal(got.horizontal_mps, 0.9 * speed)
    np.testing.assert_array_equal(got.horizontal_variance_mps2, 0.5 * var)
    assert np.all(np.isnan(got.vertical_mps))
    assert np.all(got.vertical_variance_mps2 == -1.0)
    full = read_speed(bag, "/speed_full")
    np.testing.assert_array_equal(full.vertical_mps, 0.1 * speed)
    np.testing.assert_array_equal(full.vertical_variance_mps2, 2 * var)
    assert full.frame_id == "base"
    _, raw = _raw(bag, TOPIC_SPEED)[0]
    cov = np.asarray(raw.twist.covariance)
    # The speed node's layout (README): the angular part and every other covariance entry are 0.
    angular = raw.twist.twist.angular
    assert (angular.x, angular.y, angular.z) == (0.0, 0.0, 0.0)
    assert cov[0] == var[0]
    assert cov[7] == 0.5 * var[0]
    assert cov[14] == -1.0
    others = np.delete(cov, [0, 7, 14])
    assert np.all(others == 0.0)
    odom = read_odometry(bag)
    np.testing.assert_array_equal(odom.position_m, p)
    np.testing.assert_array_equal(odom.orientation_wxyz, q)
    np.testing.assert_array_equal(odom.velocity_body_mps, v)
    np.testing.assert_array_equal(odom.angular_rate_body_rad_s, w)
    np.testing.assert_array_equal(odom.pose_covariance, np.broadcast_to(pose_cov, (n, 6, 6)))
    assert (odom.frame_id, odom.child_frame_id) == ("odom", "imu_link")
    # The velocity is a body-frame twist: rotate it with the pose to get the navigation-frame one.
    assert quat_rotate(quat_conj(q), quat_rotate(q, v)) == pytest.approx(v)


def _assert_one_line_bag_error(excinfo: pytest.ExceptionInfo[BagError]) -> None:
    text = str(excinfo.value)
    assert text
    assert "\n" not in text


def test_bag_errors_are_one_line(tmp_path: Path, recording: SimRecording) -> None:
    with pytest.raises(BagError, match="does not exist") as exc:
        read_imu(tmp_path / "missing")
    _assert_one_line_bag_error(exc)

    garbage_dir = tmp_path / "garbage"
    garbage_dir.mkdir()
    (garbage_dir / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n")
    with pytest.raises(BagError) as exc:
        read_imu(garbage_dir)
    _assert_one_line_bag_error(exc)

    garbage_file = tmp_path / "noise.mcap"
    garbage_file.write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 4)
    with pytest.raises(BagError) as exc:
        read_imu(garbage_file)
    _assert_one_line_bag_error(exc)

    unknown = tmp_path / "file.bag2"
    unknown.write_bytes(b"hello")
    with pytest.raises(BagError) as exc:
        summarize_bag(unknown)
    _assert_one_line_bag_error(exc)

    for storage in STORAGES:
        bag = tmp_path / f"truncated_{storage}"
        write_recording(bag, recording, storage=storage)
        data_file = next(f for f in bag.iterdir() if f.suffix in (".mcap", ".db3"))
        data_file.write_bytes(data_file.read_bytes()[: data_file.stat().st_size // 3])
        with pytest.raises(BagError) as exc:
            read_imu(bag)
        _assert_one_line_bag_error(exc)

    good = tmp_path / "good"
    write_recording(good, recording)
    with pytest.raises(BagError, match="already exists"):
        write_recording(good, recording)
    with pytest.raises(BagError, match="no topic /nope"):
        read_odometry(good, "/nope")
    with pytest.raises(BagError, match="expected nav_msgs/msg/Odometry"):
        read_odometry(good, TOPIC_IMU)
    with pytest.raises(BagError, match="unknown bag storage"):
        BagWriter(tmp_path / "x", storage="rosbag1")


def test_topic_must_be_named_when_ambiguous(tmp_path: Path) -> None:
    bag = tmp_path / "two_imus"
    t = np.array([1, 2], dtype=np.int64)
    with BagWriter(bag) as writer:
        writer.write_imu("/imu_a", t, np.zeros((2, 3)), np.zeros((2, 3)))
        writer.write_imu("/imu_b", t, np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(BagError, match="exactly one sensor_msgs/msg/Imu topic"):
        read_imu(bag)
    assert read_imu(bag, "/imu_b").t_ns.tolist() == [1, 2]


def test_writer_validates_and_cleans_up(tmp_path: Path) -> None:
    bag = tmp_path / "bad"
    with pytest.raises(BagError, match=r"gyro_rad_s must have shape \(2, 3\)"), BagWriter(bag) as writer:
        writer.write_imu(TOPIC_IMU, np.array([1, 2]), np.zeros((3, 3)), np.zeros((2, 3)))
    assert not bag.exists()  # an aborted bag is removed
    with BagWriter(bag) as writer:
        writer.write_imu(TOPIC_IMU, np.array([1]), np.zeros((1, 3)), np.zeros((1, 3)))
        with pytest.raises(BagError, match="already holds"):
            writer.write_speed(TOPIC_IMU, np.array([1]), np.zeros(1), np.zeros(1))
    assert read_imu(bag).t_ns.tolist() == [1]  # the bag itself is fine
    bag = tmp_path / "bad2"
    with pytest.raises(BagError, match="integer"), BagWriter(bag) as writer:
        writer.write_speed(TOPIC_SPEED, np.array([0.5]), np.zeros(1), np.zeros(1))
    with pytest.raises(BagError, match="non-negative"), BagWriter(bag) as writer:
        writer.write_speed(TOPIC_SPEED, np.array([-1]), np.zeros(1), np.zeros(1))
    assert not bag.exists()
    with pytest.raises(BagError, match="not open"):
        BagWriter(bag).write_speed(TOPIC_SPEED, np.array([1]), np.zeros(1), np.zeros(1))


def _write_tiny(path: Path, storage: str) -> None:
    with BagWriter(path, storage) as writer:
        # While it is written the data file already has its name (a killed write leaves it there).
        assert writer.files.data_file.is_file()
        writer.write_imu(TOPIC_IMU, np.array([1, 2, 3]), np.zeros((3, 3)), np.ones((3, 3)))


@pytest.mark.parametrize("storage", STORAGES)
def test_a_bag_folder_is_named_as_ros2_bag_record_names_it(tmp_path: Path, storage: str) -> None:
    """``NAME`` -> ``NAME/NAME_0.mcap`` (``.db3``) and a metadata.yaml that lists it, nothing else."""
    suffix = STORAGE_SUFFIXES[storage]
    bag = tmp_path / "walk"
    assert bag_files(bag, storage) == BagFiles(bag / f"walk_0{suffix}", bag / "metadata.yaml")
    _write_tiny(bag, storage)
    assert sorted(p.name for p in bag.iterdir()) == sorted([f"walk_0{suffix}", "metadata.yaml"])
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["storage_identifier"] == storage
    assert info["relative_file_paths"] == [f"walk_0{suffix}"]
    assert [f["path"] for f in info["files"]] == [f"walk_0{suffix}"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["walk"]  # no staging folder left
    assert read_imu(bag).t_ns.tolist() == [1, 2, 3]
    assert summarize_bag(bag).storage == storage
    with BagStream(bag) as stream:
        assert not stream.salvaged  # read through its metadata, not salvaged
        assert sum(len(c) for c in stream.batches()) == 3
    # A folder name with a dot that is no storage suffix is still a folder name.
    dotted = tmp_path / "walk.v2"
    _write_tiny(dotted, storage)
    assert (dotted / f"walk.v2_0{suffix}").is_file()


@pytest.mark.parametrize("storage", STORAGES)
def test_a_name_with_the_storage_suffix_is_a_single_file(tmp_path: Path, storage: str) -> None:
    suffix = STORAGE_SUFFIXES[storage]
    bag = tmp_path / f"walk{suffix}"
    assert bag_files(bag, storage) == BagFiles(bag, None)
    _write_tiny(bag, storage)
    assert bag.is_file()
    assert is_rosbag2(bag)
    assert sorted(p.name for p in tmp_path.iterdir()) == [bag.name]  # the staging folder is gone
    assert read_imu(bag).t_ns.tolist() == [1, 2, 3]
    assert summarize_bag(bag).storage == storage
    with BagStream(bag) as stream:
        assert not stream.salvaged
        assert sum(len(c) for c in stream.batches()) == 3
    with Reader(bag) as reader:  # rosbags opens it as a bag by itself
        assert reader.message_count == 3
    # An aborted single-file bag leaves nothing behind.
    failed = tmp_path / f"failed{suffix}"
    with pytest.raises(BagError, match="shape"), BagWriter(failed, storage) as writer:
        writer.write_imu(TOPIC_IMU, np.array([1, 2]), np.zeros((3, 3)), np.zeros((2, 3)))
    assert sorted(p.name for p in tmp_path.iterdir()) == [bag.name]


def test_the_other_storages_suffix_is_refused(tmp_path: Path) -> None:
    with pytest.raises(BagError, match=r"walk\.db3 names a sqlite3 file but the storage is mcap"):
        BagWriter(tmp_path / "walk.db3", "mcap")
    with pytest.raises(BagError, match=r"names a mcap file but the storage is sqlite3"):
        bag_files(tmp_path / "walk.mcap", "sqlite3")
    with pytest.raises(BagError, match="unknown bag storage"):
        bag_files(tmp_path / "walk", "rosbag1")
    assert list(tmp_path.iterdir()) == []


def test_is_rosbag2_needs_the_format_not_the_name(tmp_path: Path) -> None:
    notes = tmp_path / "notes.mcap"
    notes.write_text("my notes")
    folder = tmp_path / "folder"
    folder.mkdir()
    assert not is_rosbag2(notes)
    assert not is_rosbag2(folder)
    assert not is_rosbag2(tmp_path / "missing.mcap")
    _write_tiny(tmp_path / "bag", "mcap")
    assert is_rosbag2(tmp_path / "bag")
