"""``replay`` on a bag in the wrong units (issue #15): one error line that names the option to set, exit
status 3 when the filter never initialised, no speeds from garbage; ``--accel-units`` / ``--gyro-units``
(and the node parameters in a ``--params-file``) read such a bag as the m/s^2, rad/s one."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from deep_speed_ins import cli
from deep_speed_ins.bags.messages import TOPIC_SPEED
from deep_speed_ins.bags.reader import read_odometry, summarize_bag
from deep_speed_ins.sim.recording_bag import write_recording
from deep_speed_ins.sim.simulator import SimRecording, simulate

G = 9.80665


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The same simulated walk (still start) in m/s^2 + rad/s, in g, and with the gyro in deg/s."""
    rec: SimRecording = simulate("mixed", 30.0, seed=3)
    root = tmp_path_factory.mktemp("units")
    out = {}
    for name, accel_scale, gyro_scale in (
        ("si", 1.0, 1.0),
        ("g", 1.0 / G, 1.0),
        ("deg_s", 1.0, 180.0 / math.pi),
    ):
        scaled = dataclasses.replace(
            rec, accel_mps2=rec.accel_mps2 * accel_scale, gyro_rad_s=rec.gyro_rad_s * gyro_scale
        )
        out[name] = root / name
        write_recording(out[name], scaled)
    return out


def _replay(bag: Path, out: Path, *extra: str) -> int:
    return cli.main(
        ["replay", str(bag), "--out", str(out), "--quiet", "--summary-json", str(out) + ".json", *extra]
    )


def _one_error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("deep-speed-ins: error: ")
    return lines[0]


@pytest.mark.parametrize(
    ("bag", "hint"),
    [
        ("g", "the input is in g; set accel_units:=g"),
        ("deg_s", "the input looks like deg/s; set gyro_units:=deg_s"),
    ],
)
def test_a_bag_in_the_wrong_units_exits_3_with_the_setting_named(
    bags: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str], bag: str, hint: str
) -> None:
    out = tmp_path / "out"
    assert _replay(bags[bag], out) == 3
    captured = capsys.readouterr()
    line = _one_error_line(captured.err)
    assert "never initialised" in line
    assert hint in line
    assert any(w.startswith("Warning: ") and hint in w for w in captured.out.splitlines())
    summary = json.loads(Path(str(out) + ".json").read_text())
    assert any(hint in w for w in summary["warnings"])
    assert summary["messages_out"].get("/odom", 0) == 0
    if bag == "g":  # no speed from an accelerometer read 9.8 times too small
        assert summary["messages_out"].get(TOPIC_SPEED, 0) == 0
        assert summary["counters"]["speed_pipeline_windows_refused_gravity"] > 50
        assert any("got no speed" in w for w in summary["warnings"])


@pytest.mark.parametrize(
    ("bag", "option"),
    [("g", ["--accel-units", "g"]), ("deg_s", ["--gyro-units", "deg_s"]), ("g", ["--params-file", "PARAMS"])],
)
def test_the_units_options_read_the_bag_as_the_si_one(
    bags: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str], bag: str, option: list[str]
) -> None:
    reference = tmp_path / "si"
    assert _replay(bags["si"], reference) == 0
    if option[0] == "--params-file":
        params = tmp_path / "params.yaml"
        params.write_text("/**:\n  ros__parameters:\n    accel_units: g\n")
        option = ["--params-file", str(params)]
    out = tmp_path / "converted"
    assert _replay(bags[bag], out, *option) == 0
    capsys.readouterr()
    summary = json.loads(Path(str(out) + ".json").read_text())
    assert summary["warnings"] == []
    a, b = read_odometry(reference), read_odometry(out)
    np.testing.assert_array_equal(a.t_ns, b.t_ns)
    # m/s^2 -> g -> m/s^2 and rad -> deg -> rad round to a few ulp; the tracks agree to micrometres
    assert float(np.max(np.abs(a.position_m - b.position_m))) < 1e-3
    assert summarize_bag(out).count(TOPIC_SPEED) == summarize_bag(reference).count(TOPIC_SPEED) > 40
