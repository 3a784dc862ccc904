"""Units judged from the data (issue #15): an accelerometer in g, a gyro in deg/s, a wrong scale.

Simulated walks (exact units known) pushed through :class:`~deep_speed_ins.imu.stream.ImuStream` as the
nodes and ``replay`` do; the verdicts and the speed pipeline's refusal of windows whose gravity is far
off. The nodes' diagnostics and ``replay`` are tested in test_nodes_units.py and test_replay_units.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from deep_speed_ins.imu.config import ImuStreamConfig
from deep_speed_ins.imu.stream import ImuStream
from deep_speed_ins.imu.units_check import (
    ACCEL_CHECK_S,
    GYRO_CHECK_S,
    UnitsCheck,
    judge_accel_magnitude,
)
from deep_speed_ins.pipeline.speed import WINDOW_GRAVITY_FRACTION, SpeedPipeline
from deep_speed_ins.sim.simulator import SimRecording, simulate
from deep_speed_ins.speed.inference import SpeedEstimator
from deep_speed_ins.speed.model_file import default_model_path

G = 9.80665
DEG = math.pi / 180.0


@pytest.fixture(scope="module")
def walk() -> SimRecording:
    """Walking from the first sample (no still start): the accelerometer verdict must hold anyway."""
    return simulate("walk_turns", 40.0, seed=5)


@pytest.fixture(scope="module")
def mixed() -> SimRecording:
    return simulate("mixed", 40.0, seed=2)


def _stream(rec: SimRecording, *, accel_scale: float = 1.0, gyro_scale: float = 1.0, **cfg: str) -> ImuStream:
    stream = ImuStream(ImuStreamConfig(**cfg), emit_windows=False)  # type: ignore[arg-type]
    stream.push_imu_batch(rec.imu_t_ns, rec.gyro_rad_s * gyro_scale, rec.accel_mps2 * accel_scale)
    return stream


@pytest.mark.parametrize("scenario", ["walk", "mixed"])
def test_the_right_units_are_judged_ok_still_or_walking(
    scenario: str, walk: SimRecording, mixed: SimRecording
) -> None:
    rec = walk if scenario == "walk" else mixed
    units = _stream(rec).units
    assert units.accel is not None
    assert units.accel.ok, units.accel
    assert units.gyro is not None
    assert units.gyro.ok, units.gyro
    assert abs(units.accel.value - G) < 0.5
    assert units.problems() == []


@pytest.mark.parametrize(
    ("accel_scale", "accel_units", "code", "hint"),
    [
        (1.0 / G, "mps2", "accel_in_g", "set accel_units:=g"),
        (1.0, "g", "accel_already_mps2", "set accel_units:=mps2"),
        (1000.0 / G, "mps2", "accel_scale", "far from gravity"),  # milli-g
        (0.5, "mps2", "accel_scale", "far from gravity"),
    ],
)
def test_a_wrong_accelerometer_unit_is_named_with_the_parameter_to_set(
    walk: SimRecording, accel_scale: float, accel_units: str, code: str, hint: str
) -> None:
    units = _stream(walk, accel_scale=accel_scale, accel_units=accel_units).units
    assert units.accel is not None
    assert not units.accel.ok
    assert units.accel.code == code
    assert hint in units.accel.message
    assert "\n" not in units.accel.message
    assert units.problems()[0] is units.accel


def test_accel_in_g_with_accel_units_g_is_ok_and_converted(walk: SimRecording) -> None:
    units = _stream(walk, accel_scale=1.0 / G, accel_units="g").units
    assert units.accel is not None
    assert units.accel.ok
    assert units.accel.value == pytest.approx(_stream(walk).units.accel.value, rel=1e-9)  # type: ignore[union-attr]


def test_a_gyro_in_deg_s_is_found_once_the_device_turns(walk: SimRecording) -> None:
    units = _stream(walk, gyro_scale=1.0 / DEG).units
    assert units.gyro is not None
    assert units.gyro.code == "gyro_in_deg_s"
    assert "set gyro_units:=deg_s" in units.gyro.message
    # the same samples converted by gyro_units deg_s: OK, and the stream's output equals the rad/s one
    deg = _stream(walk, gyro_scale=1.0 / DEG, gyro_units="deg_s")
    assert deg.units.gyro is not None
    assert deg.units.gyro.ok
    rad = _stream(walk)
    a, b = deg.pop_samples(), rad.pop_samples()
    np.testing.assert_array_equal(a.t_ns, b.t_ns)
    np.testing.assert_allclose(a.gyro_rad_s, b.gyro_rad_s, rtol=1e-12, atol=1e-15)


def test_a_device_at_rest_cannot_tell_deg_s_and_waits_for_the_whole_span() -> None:
    rate = 100.0
    rng = np.random.default_rng(0)
    check = UnitsCheck(rate, G, "mps2")
    n = round(GYRO_CHECK_S * rate)
    still_deg_s = rng.normal(0.0, 0.3, (n - 1, 3))  # 0.3 deg/s of noise read as rad/s
    check.offer(still_deg_s, np.tile([0.0, 0.0, G], (n - 1, 1)))
    assert check.accel is not None
    assert check.accel.ok
    assert check.gyro is None
    assert not check.done
    check.offer(still_deg_s[:1], None)
    assert check.gyro is not None
    assert check.gyro.ok
    assert check.done


def test_split_single_pushes_give_the_batch_verdict(walk: SimRecording) -> None:
    batch = _stream(walk, accel_scale=1.0 / G).units
    stream = ImuStream(ImuStreamConfig(), emit_windows=False)
    n = round(ACCEL_CHECK_S * 100) + 50
    for i in range(n):
        t = int(walk.imu_t_ns[i])
        stream.push_gyro(t, walk.gyro_rad_s[i])
        stream.push_accel(t, walk.accel_mps2[i] / G)
    assert stream.units.accel is not None
    assert batch.accel is not None
    assert stream.units.accel.code == batch.accel.code == "accel_in_g"
    assert stream.units.accel.value == pytest.approx(batch.accel.value, rel=1e-12)


def test_non_finite_rows_are_not_judged() -> None:
    check = UnitsCheck(100.0, G, "mps2")
    rows = np.tile([0.0, 0.0, G], (250, 1))
    rows[::2] = np.nan
    check.offer(None, rows)
    assert check.accel is None  # 125 finite rows: not yet 2 s
    check.offer(None, rows)
    assert check.accel is not None
    assert check.accel.value == pytest.approx(G)


def test_the_verdict_bands() -> None:
    assert judge_accel_magnitude(G * 1.14, G, "mps2").ok
    assert not judge_accel_magnitude(G * 1.16, G, "mps2").ok
    assert judge_accel_magnitude(1.25, G, "mps2").code == "accel_in_g"
    assert judge_accel_magnitude(1.25, G, "g").code == "accel_scale"
    assert judge_accel_magnitude(G * G * 0.8, G, "g").code == "accel_already_mps2"
    assert judge_accel_magnitude(math.nan, G, "mps2").code == "accel_scale"


def test_the_speed_pipeline_refuses_windows_whose_gravity_is_far_off(mixed: SimRecording) -> None:
    model = SpeedEstimator.load(default_model_path())
    cfg = ImuStreamConfig()
    good = SpeedPipeline(cfg, model)
    good.push_imu_batch(mixed.imu_t_ns, mixed.gyro_rad_s, mixed.accel_mps2)
    speeds = good.process()
    assert len(speeds) > 50
    assert good.counters["windows_refused_gravity"] == 0
    bad = SpeedPipeline(cfg, model)
    bad.push_imu_batch(mixed.imu_t_ns, mixed.gyro_rad_s, mixed.accel_mps2 / G)
    assert bad.process() == []
    assert bad.counters["windows_refused_gravity"] == len(speeds)
    assert bad.counters["speeds_out"] == 0
    # Half the windows scaled: exactly those are refused, the others give the same speeds.
    half = mixed.accel_mps2.copy()
    cut = mixed.imu_t_ns.shape[0] // 2
    half[cut:] *= 1.0 + 1.5 * WINDOW_GRAVITY_FRACTION
    part = SpeedPipeline(cfg, model)
    part.push_imu_batch(mixed.imu_t_ns, mixed.gyro_rad_s, half)
    kept = part.process()
    refused = part.counters["windows_refused_gravity"]
    assert 0 < refused < len(speeds)
    assert len(kept) + refused == len(speeds)
    t_cut = int(mixed.imu_t_ns[cut])
    by_end = {m.t_end_ns: m for m in speeds}
    kept_ends = {m.t_end_ns for m in kept}
    for m in speeds:
        if m.t_end_ns < t_cut:  # wholly before the scaled part: kept, the same speed
            assert m.t_end_ns in kept_ends
        elif m.t_end_ns - cfg.window_ns > t_cut:  # wholly inside it: refused
            assert m.t_end_ns not in kept_ends
    for m in kept:
        if m.t_end_ns < t_cut:
            assert m.speed_mps == by_end[m.t_end_ns].speed_mps
