"""speed_node with a barometer (branch `barometer`): a model file carrying a correction makes the node
subscribe ``pressure`` (``sensor_msgs/FluidPressure``) and publish the speeds the offline speed chain
computes from the same IMU and pressure; ``use_barometer:=false`` publishes the network's own speeds.

A simulated stairs walk, published flow-controlled, its barometer readings (1 Hz, from the true
altitude) interleaved in stamp order as a bridge sends them (each chunk's readings a moment before its
IMU); the offline chain is given all readings first. The track holds the newest reading at or before a
window's ends, so both see the same vertical speeds."""

from __future__ import annotations

import math
import time
from functools import partial
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import TwistWithCovarianceStamped
from sensor_msgs.msg import FluidPressure, Imu
from test_barometer import MINUS_0_2, _model_with_correction
from test_nodes_harness import (
    NodeProcess,
    RosTester,
    at_least,
    chunks,
    flow,
    imu_msg,
    node_command,
    prime,
    require_dds,
    wait_matched,
    wait_published,
    wait_until,
)

from deep_speed_ins.imu.config import ImuStreamConfig
from deep_speed_ins.nodes.conversions import ns_to_stamp, speed_msg_to_measurement
from deep_speed_ins.pipeline.speed import SpeedPipeline
from deep_speed_ins.sim.simulator import simulate
from deep_speed_ins.speed.inference import SpeedEstimator

SPEED_NODE = "deep_speed_ins.nodes.speed_node"
HOP_NS = 500_000_000
P0 = 101_325.0
CORRECTION = MINUS_0_2


def _model(path: Path) -> Path:
    return _model_with_correction(path, CORRECTION)


@pytest.mark.dds
def test_speed_node_corrects_climbing_windows_as_the_offline_chain_does(tmp_path: Path) -> None:
    require_dds()
    model = _model(tmp_path / "m.safetensors")
    rec = simulate("stairs", 30.0, seed=2)
    t_b = np.arange(rec.truth_t_ns[0], rec.truth_t_ns[-1], 1_000_000_000)
    z = np.interp(t_b, rec.truth_t_ns, rec.position_m[:, 2])
    pressure = P0 * (1.0 - z / 44_330.0) ** 5.255
    estimator = SpeedEstimator.load(model)
    assert estimator.barometer_correction == CORRECTION
    offline = SpeedPipeline(ImuStreamConfig(), estimator, barometer_correction=CORRECTION)
    plain = SpeedPipeline(ImuStreamConfig(), estimator)
    for t, p in zip(t_b.tolist(), pressure.tolist(), strict=True):
        offline.push_pressure(t, p)
    for pipe in (offline, plain):
        pipe.push_imu_batch(rec.imu_t_ns, rec.gyro_rad_s, rec.accel_mps2)
    expected = {m.t_end_ns: m for m in offline.process()}
    uncorrected = {m.t_end_ns: m for m in plain.process()}
    n_corrected = offline.counters["speeds_barometer_corrected"]
    assert n_corrected > 10

    params = {"model_path": str(model), "diagnostics_period_s": 0.25}
    nodes = {
        "baro": NodeProcess(
            node_command(SPEED_NODE, params, {"speed": "speed_baro"}, "speed_baro"), tmp_path / "b.log"
        ),
        "off": NodeProcess(
            node_command(SPEED_NODE, {**params, "use_barometer": False}, {"speed": "speed_off"}, "speed_off"),
            tmp_path / "o.log",
        ),
    }
    tester = RosTester("baro_tester")
    try:
        got = {key: tester.collect(TwistWithCovarianceStamped, f"speed_{key}", depth=500) for key in nodes}
        for key, node in nodes.items():
            assert wait_published(tester, f"speed_{key}", node), node.log()
        imu_pub = tester.publisher(Imu, "imu")
        baro_pub = tester.publisher(FluidPressure, "pressure")
        assert wait_matched(imu_pub)
        assert wait_matched(baro_pub)  # only the node with the barometer subscribes
        assert wait_until(lambda: baro_pub.get_subscription_count() == 1, 5.0)
        t0 = int(rec.imu_t_ns[0])
        prime(
            tester,
            {f"/speed_{k}: IMU input": ["imu"] for k in nodes},
            lambda: imu_pub.publish(imu_msg(t0, [math.nan] * 3, [math.nan] * 3)),
        )
        sent_b = 0
        ends = np.array(sorted(expected), dtype=np.int64)
        for start, stop in chunks(rec.imu_t_ns, HOP_NS):
            while sent_b < t_b.size and t_b[sent_b] <= rec.imu_t_ns[stop - 1]:
                msg = FluidPressure()
                msg.header.stamp = ns_to_stamp(int(t_b[sent_b]))
                msg.fluid_pressure = float(pressure[sent_b])
                baro_pub.publish(msg)
                sent_b += 1
            time.sleep(0.05)  # the readings are in before the IMU that follows them (a bridge's order)
            for i in range(start, stop):
                imu_pub.publish(imu_msg(int(rec.imu_t_ns[i]), rec.gyro_rad_s[i], rec.accel_mps2[i]))
            due = int(np.count_nonzero(ends <= rec.imu_t_ns[stop - 1]))
            flow(partial(at_least, got.values(), due), HOP_NS)
        wait_until(lambda: all(len(c) >= len(expected) for c in got.values()), 10.0)
        status = tester.wait_status(
            "/speed_baro: speed inference",
            lambda s: s.number("speeds_barometer_corrected") >= n_corrected,
            5.0,
        )
        off_status = tester.latest_status("/speed_off: speed inference")
    finally:
        tester.close()
        for node in nodes.values():
            node.stop()
    assert status is not None
    assert status.number("pressure_in") == len(t_b)
    assert status.number("speeds_barometer_corrected") == n_corrected
    assert off_status is not None
    assert off_status.values["uses_barometer"] == "false"
    for key, reference in (("baro", expected), ("off", uncorrected)):
        msgs = got[key].items
        assert len(msgs) == len(reference)
        for msg in msgs:
            m = speed_msg_to_measurement(msg, 2_000_000_000)
            r = reference[m.t_end_ns]
            for name in ("speed_mps", "horizontal_mps", "vertical_mps", "variance_mps2"):
                assert getattr(m, name) == pytest.approx(getattr(r, name), abs=1e-5), name
