"""The deep-speed-ins command line: simulate and demo end to end, one-line errors, exit statuses."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from deep_speed_ins import cli
from deep_speed_ins.bags.messages import TOPIC_GROUND_TRUTH, TOPIC_IMU
from deep_speed_ins.bags.reader import read_imu, read_odometry, read_speed, summarize_bag
from deep_speed_ins.metrics import path_length_m
from deep_speed_ins.sim.simulator import ImuNoiseConfig, SimConfig, simulate

REPO_ROOT = Path(__file__).resolve().parent.parent


def _one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("deep-speed-ins: error: ")
    assert "Traceback" not in err
    return lines[0]


def test_simulate_writes_the_bag_it_describes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = tmp_path / "walk"
    argv = ["simulate", "--out", str(bag), "--duration-s", "6", "--scenario", "walk_turns", "--seed", "3"]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    expected = simulate("walk_turns", 6.0, seed=3)
    imu = read_imu(bag)
    np.testing.assert_array_equal(imu.t_ns, expected.imu_t_ns)
    np.testing.assert_array_equal(imu.accel_mps2, expected.accel_mps2)
    np.testing.assert_array_equal(read_odometry(bag, TOPIC_GROUND_TRUTH).position_m, expected.position_m)
    assert f"{TOPIC_IMU} {expected.imu_t_ns.shape[0]} x sensor_msgs/msg/Imu" in out
    assert f"{TOPIC_GROUND_TRUTH} 601 x nav_msgs/msg/Odometry" in out
    assert "6.00 s" in out
    assert f"Walked {expected.walked_distance_m():.1f} m" in out
    assert summarize_bag(bag).storage == "mcap"


def test_simulate_options(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = tmp_path / "stairs"
    argv = [
        "simulate",
        "--out",
        str(bag),
        "--duration-s",
        "4",
        "--scenario",
        "stairs",
        "--storage",
        "sqlite3",
    ]
    assert cli.main([*argv, "--rate-hz", "200", "--noiseless", "--speed-mps", "1.1"]) == 0
    assert "noiseless IMU" in capsys.readouterr().out
    summary = summarize_bag(bag)
    assert summary.storage == "sqlite3"
    assert summary.count(TOPIC_IMU) == summary.count(TOPIC_GROUND_TRUTH) == 801
    config = SimConfig(imu_rate_hz=200.0, noise=ImuNoiseConfig.noiseless(), walking_speed_mps=1.1)
    np.testing.assert_array_equal(read_imu(bag).gyro_rad_s, simulate("stairs", 4.0, 0, config).gyro_rad_s)


@pytest.mark.parametrize(
    "argv",
    [
        ["simulate", "--out", "x", "--duration-s", "abc"],
        ["simulate", "--out", "x", "--duration-s", "-3"],
        ["simulate", "--out", "x", "--scenario", "jog"],
        ["simulate", "--duration-s", "5"],
        ["simulate", "--out", "x", "--storage", "rosbag1"],
        ["fly"],
        [],
    ],
)
def test_bad_arguments_exit_2_with_one_line(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(argv) == 2
    captured = capsys.readouterr()
    _one_error_line(captured.err)
    assert captured.out == ""


def test_user_errors_exit_2_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    existing = tmp_path / "exists"
    existing.mkdir()
    assert cli.main(["simulate", "--out", str(existing), "--duration-s", "1"]) == 2
    assert "already exists" in _one_error_line(capsys.readouterr().err)
    # A configuration the core rejects (ConfigError) is a user error too.
    assert cli.main(["simulate", "--out", str(tmp_path / "r"), "--rate-hz", "5"]) == 2
    assert "imu_rate_hz" in _one_error_line(capsys.readouterr().err)


def test_ctrl_c_exits_130(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from deep_speed_ins.commands import simulate as simulate_command

    def interrupted(*args: object, **kwargs: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(simulate_command, "simulate", interrupted)
    assert cli.main(["simulate", "--out", str(tmp_path / "b")]) == 130
    assert "interrupted" in _one_error_line(capsys.readouterr().err)


def test_demo_writes_and_replaces_its_bag(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The offline demo (the live one over DDS is exercised by test_nodes_bag_replay)."""
    out_dir = tmp_path / "demo-out"
    assert cli.main(["demo", "--out", str(out_dir), "--offline"]) == 0
    first = capsys.readouterr().out
    bag = out_dir / "walk.mcap"
    summary = summarize_bag(bag)
    assert summary.count(TOPIC_IMU) > 5900
    assert summary.count(TOPIC_GROUND_TRUTH) == 6001
    assert summary.duration_s == pytest.approx(60.0, abs=0.01)
    for word in (
        "standing",
        "walking",
        "stairs",
        "turn",
        TOPIC_IMU,
        TOPIC_GROUND_TRUTH,
        "Walked",
        "baseline",
        "Oracle speeds",
        "Oracle velocity",
        "CNN velocity",
    ):
        assert word in first
    for name in (
        "odometry.mcap",
        "baseline_constant.mcap",
        "baseline_oracle.mcap",
        "baseline_oracle_velocity.mcap",
        "odometry_velocity.mcap",
        "demo.png",
        "summary.json",
    ):
        assert (out_dir / name).exists(), name
    report = json.loads((out_dir / "summary.json").read_text())
    for run in ("cnn", "constant_baseline", "oracle", "oracle_velocity", "cnn_velocity"):
        assert math.isfinite(report[run]["final_position_error_percent"]), run
    # the direction of motion: the velocity model and its oracle well ahead of the constant
    constant_pct = report["constant_baseline"]["final_position_error_percent"]
    assert report["cnn_velocity"]["final_position_error_percent"] < 0.5 * constant_pct
    assert report["oracle_velocity"]["final_position_error_percent"] < 3.0
    assert report["oracle"]["sigma_mps"] == 0.1
    # the oracle replay got the exact speed of every window the CNN run got a speed for
    oracle_speed = read_speed(out_dir / "baseline_oracle.mcap")
    np.testing.assert_array_equal(oracle_speed.t_ns, read_speed(out_dir / "odometry.mcap").t_ns)
    assert bag.is_file()  # a single-file MCAP bag
    # An older release's demo bag (a rosbag2 folder of the same name) is replaced too.
    bag.unlink()
    bag.mkdir()
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    (bag / "stale.txt").write_text("from an old run")
    assert cli.main(["demo", "--out", str(out_dir), "--offline"]) == 0
    assert bag.is_file()
    assert sorted(p.name for p in out_dir.iterdir() if p.suffix == ".mcap") == sorted(
        [
            "walk.mcap",
            "odometry.mcap",
            "baseline_constant.mcap",
            "baseline_oracle.mcap",
            "baseline_oracle_velocity.mcap",
            "odometry_velocity.mcap",
        ]
    )  # single files, nothing else
    assert capsys.readouterr().out == first  # deterministic
    # Something at OUT/walk.mcap that is not a bag is never removed.
    other = tmp_path / "other"
    other.mkdir()
    (other / "walk.mcap").write_text("my notes")
    assert cli.main(["demo", "--out", str(other), "--offline"]) == 2
    assert "not removing" in _one_error_line(capsys.readouterr().err)
    assert (other / "walk.mcap").read_text() == "my notes"


def test_runs_as_a_module() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "deep_speed_ins.cli", "simulate", "--out", "unused", "--duration-s", "x"],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 2
    assert "--duration-s" in _one_error_line(proc.stderr)
    assert not (REPO_ROOT / "unused").exists()


@pytest.mark.parametrize(("storage", "suffix"), [("mcap", ".mcap"), ("sqlite3", ".db3")])
def test_simulate_out_follows_rosbag2_naming(
    tmp_path: Path, storage: str, suffix: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--out NAME``: the folder NAME/ with NAME_0.mcap (.db3) and metadata.yaml, as ``ros2 bag record
    -o NAME``; ``--out NAME.mcap`` (.db3): that single file. Both read back and replay."""
    expected = simulate("walk", 5.0, seed=1)
    base = ["simulate", "--duration-s", "5", "--scenario", "walk", "--seed", "1", "--storage", storage]
    folder = tmp_path / "walk"
    assert cli.main([*base, "--out", str(folder)]) == 0
    assert sorted(p.name for p in folder.iterdir()) == sorted([f"walk_0{suffix}", "metadata.yaml"])
    single = tmp_path / f"single{suffix}"
    assert cli.main([*base, "--out", str(single)]) == 0
    assert f"Wrote {single} ({storage}," in capsys.readouterr().out
    assert single.is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["walk", single.name])
    for bag in (folder, single):
        assert summarize_bag(bag).storage == storage
        np.testing.assert_array_equal(read_imu(bag).t_ns, expected.imu_t_ns)
        np.testing.assert_array_equal(read_odometry(bag, TOPIC_GROUND_TRUTH).position_m, expected.position_m)
    # replay reads both and writes the same naming; its summary measures the simulator's ground truth.
    for bag, out in ((folder, tmp_path / "replayed"), (single, tmp_path / f"replayed{suffix}")):
        js = tmp_path / f"{out.name}.json"
        argv = ["replay", str(bag), "--out", str(out), "--storage", storage, "--speed-mode", "constant"]
        assert cli.main([*argv, "--quiet", "--summary-json", str(js)]) == 0
        capsys.readouterr()
        assert out.is_file() == (out.suffix == suffix)
        assert read_odometry(out).t_ns.shape[0] > 300
        report = json.loads(js.read_text())
        assert report["ground_truth_path_length_m"] == pytest.approx(
            path_length_m(expected.position_m), abs=1e-6
        )
        walked_m = expected.walked_distance_m()  # the walker's 5.3 m; the phone's path a few % longer
        assert walked_m < report["ground_truth_path_length_m"] < 1.05 * walked_m


def test_simulate_out_with_the_other_storages_suffix_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["simulate", "--out", str(tmp_path / "walk.db3"), "--duration-s", "2"]) == 2
    assert "names a sqlite3 file but the storage is mcap" in _one_error_line(capsys.readouterr().err)
    argv = ["simulate", "--out", str(tmp_path / "walk.mcap"), "--duration-s", "2", "--storage", "sqlite3"]
    assert cli.main(argv) == 2
    _one_error_line(capsys.readouterr().err)
    assert list(tmp_path.iterdir()) == []
