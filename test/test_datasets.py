"""Loaders on small generated fixtures of each format (ADVIO, Aalto merged CSV, rosbag2)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from deep_speed_ins.data.datasets import (
    UNKNOWN_MODE,
    WindowingConfig,
    WindowSet,
    concat_window_sets,
    resolve_data_dir,
)
from deep_speed_ins.data.loaders import (
    discover_sequences,
    load_aalto_sequence,
    load_advio_sequence,
    load_bag,
    load_many,
)
from deep_speed_ins.errors import BagError, ConfigError, DataError

DURATION_S = 16.0
STILL_S = 5.0
V_H = 1.2  # horizontal speed while walking (m/s)
V_UP = 0.1  # climb rate while walking (m/s)
SPEED = float(np.hypot(V_H, V_UP))
T0_S = 100.0  # recording clock offset (labels are relative to the first IMU sample)


def _position(t_s: np.ndarray, up_axis: int) -> np.ndarray:
    """Still until STILL_S, then constant velocity (horizontal V_H along one axis, V_UP up)."""
    moving = np.clip(t_s - T0_S - STILL_S, 0.0, None)
    p = np.zeros((t_s.size, 3))
    horiz = [k for k in range(3) if k != up_axis]
    p[:, horiz[0]] = V_H * moving
    p[:, up_axis] = V_UP * moving
    return p


def _imu(t_s: np.ndarray, up_axis: int, sign: float = 1.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    gyro = 0.01 * rng.standard_normal((t_s.size, 3)) + 0.3 * np.sin(2 * np.pi * 1.8 * t_s)[:, None]
    accel = 0.05 * rng.standard_normal((t_s.size, 3))
    accel[:, up_axis] += sign * 9.81
    return gyro, accel


def _csv(path: Path, rows: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, rows, delimiter=",", fmt="%.9f")


def _labels(folder: Path) -> None:
    (folder / "labels.csv").write_text(
        f"start_s,end_s,mode\n0,{STILL_S:g},standing\n{STILL_S:g},end,walking\n"
    )


def make_advio(folder: Path, *, accel_sign: float = 1.0, arkit_jump_s: float = 12.0) -> Path:
    """ADVIO-shaped folder: accel ~102 Hz and gyro 100 Hz at different instants, pose 100 Hz, ARKit 60 Hz."""
    t_acc = T0_S + np.arange(0.0, DURATION_S, 1 / 102.0) + 0.0031
    t_gyr = T0_S + np.arange(0.0, DURATION_S, 0.01) + 0.0007
    g, _ = _imu(t_gyr, 1)
    _, a = _imu(t_acc, 1, accel_sign, seed=1)
    _csv(folder / "iphone" / "accelerometer.csv", np.column_stack([t_acc, a]))
    _csv(folder / "iphone" / "gyro.csv", np.column_stack([t_gyr, g]))
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (1, 1))
    t_gt = T0_S + np.arange(-0.5, DURATION_S + 0.5, 0.01)
    _csv(
        folder / "ground-truth" / "pose.csv",
        np.column_stack([t_gt, _position(t_gt, 1), quat.repeat(t_gt.size, 0)]),
    )
    t_ar = T0_S + np.arange(-0.5, DURATION_S + 0.5, 1 / 60.0)
    p_ar = _position(t_ar, 1)
    p_ar[np.argmin(np.abs(t_ar - arkit_jump_s - T0_S)), 0] += 4.0  # a tracking glitch: 4 m for one frame
    _csv(folder / "iphone" / "arkit.csv", np.column_stack([t_ar, p_ar, quat.repeat(t_ar.size, 0)]))
    _labels(folder)
    return folder


def make_aalto(folder: Path) -> Path:
    """Aalto merged file: kind 34 IMU rows (100 Hz) and kind 7 ARKit pose rows (60 Hz), interleaved."""
    t_imu = T0_S + np.arange(0.0, DURATION_S, 0.01) + 0.0002
    g, a = _imu(t_imu, 1)
    imu = np.zeros((t_imu.size, 13))
    imu[:, 0], imu[:, 1], imu[:, 2:5], imu[:, 5:8] = t_imu, 34, g, a
    t_pose = T0_S + np.arange(-0.2, DURATION_S + 0.2, 1 / 60.0)
    pose = np.zeros((t_pose.size, 13))
    pose[:, 0], pose[:, 1], pose[:, 2], pose[:, 3:6] = t_pose, 7, np.arange(t_pose.size), _position(t_pose, 1)
    rows = np.concatenate([imu, pose])
    rows = rows[np.argsort(rows[:, 0], kind="stable")]
    _csv(folder / "iphone" / "imu-gyro.csv", rows)
    _labels(folder)
    return folder


def make_bag(path: Path) -> Path:
    """rosbag2 with /imu (sensor_msgs/Imu, 100 Hz) and /odom (nav_msgs/Odometry, 50 Hz, ENU z up)."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    Imu, Odometry = ts.types["sensor_msgs/msg/Imu"], ts.types["nav_msgs/msg/Odometry"]
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    Vector3, Quaternion = ts.types["geometry_msgs/msg/Vector3"], ts.types["geometry_msgs/msg/Quaternion"]
    Point, Pose = ts.types["geometry_msgs/msg/Point"], ts.types["geometry_msgs/msg/Pose"]
    PoseCov, Twist = ts.types["geometry_msgs/msg/PoseWithCovariance"], ts.types["geometry_msgs/msg/Twist"]
    TwistCov = ts.types["geometry_msgs/msg/TwistWithCovariance"]

    def header(t_s: float) -> Any:
        ns = round(t_s * 1e9)
        return Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id="imu")

    t_imu = T0_S + np.arange(0.0, DURATION_S, 0.01) + 0.0004
    g, a = _imu(t_imu, 2)
    t_odom = T0_S + np.arange(-0.2, DURATION_S + 0.2, 0.02)
    p = _position(t_odom, 2)
    cov9 = np.zeros(9)
    cov36 = np.zeros(36)
    q = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
    with Writer(path, version=9) as writer:
        c_imu = writer.add_connection("/imu", Imu.__msgtype__, typestore=ts)
        c_odom = writer.add_connection("/odom", Odometry.__msgtype__, typestore=ts)
        events = [(t, 0, i) for i, t in enumerate(t_imu)] + [(t, 1, i) for i, t in enumerate(t_odom)]
        for t, kind, i in sorted(events):
            if kind == 0:
                msg = Imu(
                    header=header(t),
                    orientation=q,
                    orientation_covariance=cov9,
                    angular_velocity=Vector3(x=g[i, 0], y=g[i, 1], z=g[i, 2]),
                    angular_velocity_covariance=cov9,
                    linear_acceleration=Vector3(x=a[i, 0], y=a[i, 1], z=a[i, 2]),
                    linear_acceleration_covariance=cov9,
                )
                writer.write(c_imu, round(t * 1e9), ts.serialize_cdr(msg, Imu.__msgtype__))
            else:
                pose = Pose(position=Point(x=p[i, 0], y=p[i, 1], z=p[i, 2]), orientation=q)
                msg = Odometry(
                    header=header(t),
                    child_frame_id="base",
                    pose=PoseCov(pose=pose, covariance=cov36),
                    twist=TwistCov(
                        twist=Twist(
                            linear=Vector3(x=0.0, y=0.0, z=0.0), angular=Vector3(x=0.0, y=0.0, z=0.0)
                        ),
                        covariance=cov36,
                    ),
                )
                writer.write(c_odom, round(t * 1e9), ts.serialize_cdr(msg, Odometry.__msgtype__))
    return path


CFG = WindowingConfig(hop_s=0.5)


def _check_common(ws: WindowSet, up_axis_accel: int = 1, modes: bool = True) -> None:
    b = len(ws)
    assert b > 10
    assert ws.windows.shape == (b, 200, 6)
    assert ws.windows.dtype == np.float32
    assert np.all(ws.t_end_ns % 500_000_000 == 0)
    assert np.all(np.diff(ws.t_end_ns) > 0)
    mean_acc = ws.windows[:, :, 3:6].mean(axis=(0, 1))
    assert mean_acc[up_axis_accel] == pytest.approx(9.81, abs=0.05)
    t_end_s = ws.t_end_ns / 1e9 - T0_S
    still = t_end_s <= STILL_S
    walking = t_end_s - 2.0 >= STILL_S
    assert still.sum() >= 4
    assert walking.sum() >= 10
    np.testing.assert_allclose(ws.speed_mps[still], 0.0, atol=1e-6)
    np.testing.assert_allclose(ws.speed_mps[walking], SPEED, rtol=1e-5)
    np.testing.assert_allclose(ws.horizontal_mps[walking], V_H, rtol=1e-5)
    np.testing.assert_allclose(ws.vertical_mps[walking], V_UP, rtol=1e-4)
    mid_s = t_end_s - 1.0
    if modes:
        assert set(ws.mode[mid_s < STILL_S]) == {"standing"}
        assert set(ws.mode[mid_s > STILL_S + 0.01]) == {"walking"}
    transition = ~still & ~walking
    assert np.all((ws.speed_mps[transition] > 0.0) & (ws.speed_mps[transition] < SPEED))


def test_advio_pose_ground_truth(tmp_path: Path) -> None:
    folder = make_advio(tmp_path / "advio-07")
    ws = load_advio_sequence(folder, config=CFG)
    _check_common(ws)
    assert set(ws.sequence) == {"advio-07"}
    report = ws.reports[0]
    assert report.ground_truth == "pose"
    assert report.n_screened == 0
    assert report.accel_check is not None
    assert report.accel_check.rep145
    assert report.accel_check.dominant_axis == 1
    assert report.accel_check.norm_mps2 == pytest.approx(9.81, abs=0.05)
    # Windows lie inside the IMU recording (which starts at T0 + 0.0007 s).
    assert ws.t_end_ns.min() >= round((T0_S + 2.0) * 1e9)


def test_advio_arkit_tracking_loss_is_screened(tmp_path: Path) -> None:
    folder = make_advio(tmp_path / "advio-07", arkit_jump_s=12.0)
    ws = load_advio_sequence(folder, ground_truth="arkit", config=CFG)
    t_end_s = ws.t_end_ns / 1e9 - T0_S
    # Every window containing the glitch at 12 s (ends 12.0 .. 14.0) is gone, the others are kept.
    assert not np.any((t_end_s >= 12.0 - 1e-9) & (t_end_s <= 14.0 + 0.02))
    assert ws.reports[0].n_screened >= 4
    assert ws.speed_mps.max() < 1.3
    walking = t_end_s - 2.0 >= STILL_S
    np.testing.assert_allclose(ws.speed_mps[walking], SPEED, rtol=1e-4)
    with pytest.raises(ConfigError):
        load_advio_sequence(folder, ground_truth="vicon")


def test_advio_accel_sign_check_and_conversion(tmp_path: Path) -> None:
    folder = make_advio(tmp_path / "advio-09", accel_sign=-1.0)
    flipped = load_advio_sequence(folder, config=CFG)
    check = flipped.reports[0].accel_check
    assert check is not None
    assert not check.rep145
    assert check.dominant_sign == -1
    fixed = load_advio_sequence(folder, config=WindowingConfig(hop_s=0.5, accel_sign=-1))
    check = fixed.reports[0].accel_check
    assert check is not None
    assert check.rep145
    assert check.applied_sign == -1
    _check_common(fixed)


def test_aalto_merged_file(tmp_path: Path) -> None:
    ws = load_aalto_sequence(make_aalto(tmp_path / "swing-07"), config=CFG)
    _check_common(ws)
    assert ws.reports[0].source == "aalto"
    assert ws.reports[0].ground_truth == "arkit"


def test_rosbag2_imu_and_odometry(tmp_path: Path) -> None:
    bag = make_bag(tmp_path / "walk_bag")
    ws = load_bag(bag, imu_topic="/imu", pose_topic="/odom", config=CFG)
    _check_common(ws, up_axis_accel=2, modes=False)
    assert set(ws.mode) == {UNKNOWN_MODE}
    with pytest.raises(BagError, match="no topic '/gps'"):
        load_bag(bag, imu_topic="/imu", pose_topic="/gps", config=CFG)
    with pytest.raises(BagError, match="not a pose"):
        load_bag(bag, imu_topic="/imu", pose_topic="/imu", config=CFG)
    with pytest.raises(BagError, match="does not exist"):
        load_bag(tmp_path / "nope", imu_topic="/imu", pose_topic="/odom")


def test_discovery_concat_and_data_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    make_advio(tmp_path / "data" / "advio" / "advio-01")
    make_aalto(tmp_path / "data" / "aalto" / "static-09")
    found = discover_sequences(tmp_path / "data")
    assert [p.name for p in found] == ["static-09", "advio-01"] or sorted(p.name for p in found) == [
        "advio-01",
        "static-09",
    ]
    ws = load_many([tmp_path / "data"], config=CFG)
    assert set(ws.sequence_names()) == {"advio-01", "static-09"}
    assert len(ws) == sum(r.n_windows for r in ws.reports)
    both = concat_window_sets([ws, ws])
    assert len(both) == 2 * len(ws)
    monkeypatch.setenv("DEEP_SPEED_INS_DATA", str(tmp_path / "data"))
    assert resolve_data_dir() == tmp_path / "data"
    with pytest.raises(DataError):
        resolve_data_dir(tmp_path / "missing")
    with pytest.raises(DataError):
        load_many([tmp_path / "empty"])


def test_malformed_inputs_are_data_errors(tmp_path: Path) -> None:
    folder = make_advio(tmp_path / "advio-02")
    (folder / "iphone" / "gyro.csv").write_text("t,gx,gy,gz\nnot,numbers,at,all\n")
    with pytest.raises(DataError, match=r"gyro\.csv"):
        load_advio_sequence(folder)
    with pytest.raises(ConfigError):
        WindowingConfig(window_s=2.005)
