"""speed_node as a real process over DDS: rate, stamps, frames, values, split topics, bad data, exit.

One simulated 20 s walk is published (flow-controlled, faster than real time) to three speed nodes at
once: ``imu`` input with a small random default-architecture model, split ``accel``/``gyro`` input with
the same model, and ``imu`` input with a ``paper`` model (no horizontal/vertical components). An
untrained model's accuracy cannot be bounded, so its output is checked against the same model run
offline on the windows of the offline stream core (the node must be a faithful shell); accuracy against
the simulated speed is checked only with the shipped trained model.
"""

from __future__ import annotations

import math
import signal
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from geometry_msgs.msg import TwistStamped, TwistWithCovarianceStamped, Vector3Stamped
from sensor_msgs.msg import Imu
from test_nodes_harness import (
    IMU_FRAME,
    Collector,
    NodeProcess,
    RosTester,
    Status,
    accel_msg,
    at_least,
    chunks,
    flow,
    gyro_msg,
    imu_msg,
    node_command,
    prime,
    require_dds,
    wait_matched,
    wait_published,
    wait_until,
)

from deep_speed_ins.bags.messages import stamp_to_ns
from deep_speed_ins.imu.config import ImuStreamConfig
from deep_speed_ins.imu.stream import ImuStream, ImuWindow
from deep_speed_ins.sim.simulator import SimRecording, simulate
from deep_speed_ins.speed.architecture import DefaultSpeedNetConfig
from deep_speed_ins.speed.inference import SpeedEstimator, SpeedPrediction
from deep_speed_ins.speed.model_file import (
    DEFAULT_MODEL_FILENAME,
    DEFAULT_VELOCITY_MODEL_FILENAME,
    save_model,
)
from deep_speed_ins.speed.network import DefaultSpeedNet, PaperSpeedNet

SPEED_NODE = "deep_speed_ins.nodes.speed_node"
HOP_NS = 500_000_000
WINDOW_S = 2.0
INJECT_NAN = 7
INJECT_OUT_OF_ORDER = 5
INJECT_DUPLICATE = 3
FAST_DIAGNOSTICS = {"diagnostics_period_s": 0.25, "no_input_timeout_s": 0.5}


def save_small_model(path: Path, window_samples: int = 200, rate_hz: float = 100.0) -> Path:
    """A small randomly initialised default-architecture model, saved through the model-file API."""
    torch.manual_seed(0)
    cfg = DefaultSpeedNetConfig(window_samples=window_samples, width=8, depth=2, hidden=8)
    save_model(
        path,
        DefaultSpeedNet(cfg),
        architecture="default",
        hyperparameters=cfg.hyperparameters(),
        window_s=window_samples / rate_hz,
        rate_hz=rate_hz,
        storage_dtype="float32",
    )
    return path


def save_paper_model(path: Path) -> Path:
    """A randomly initialised ``paper`` model (speed only; variance from the stored CV RMSE)."""
    torch.manual_seed(1)
    save_model(
        path,
        PaperSpeedNet(),
        architecture="paper",
        hyperparameters={"window_samples": 200},
        window_s=2.0,
        rate_hz=100.0,
        extra_metadata={"metrics": {"variance_rmse_mps": 0.25}},
    )
    return path


def offline_windows(rec: SimRecording) -> list[ImuWindow]:
    stream = ImuStream(ImuStreamConfig(max_stream_lag_s=1.0), emit_samples=False)
    stream.push_imu_batch(rec.imu_t_ns, rec.gyro_rad_s, rec.accel_mps2)
    return stream.pop_windows()


@dataclass
class SpeedRun:
    rec: SimRecording
    windows: list[ImuWindow]
    reference: SpeedPrediction
    paper_reference: SpeedPrediction
    speeds: dict[str, list[TwistWithCovarianceStamped]]
    statuses: dict[str, list[Status]]
    no_input: dict[str, Status | None]
    imu_messages: int
    primers: dict[str, int]
    exits: dict[str, tuple[int, float]]
    logs: dict[str, str]


def _feed(
    tester: RosTester, rec: SimRecording, expected_ends: np.ndarray, collectors: dict[str, Collector]
) -> tuple[int, dict[str, int]]:
    """Publish ``rec`` on imu (with injected bad samples) and accel/gyro.

    Returns the imu messages sent after priming and the primers each node received per topic.
    """
    imu_pub = tester.publisher(Imu, "imu")
    accel_pub = tester.publisher(Vector3Stamped, "accel")
    gyro_pub = tester.publisher(TwistStamped, "gyro")
    for pub in (imu_pub, accel_pub, gyro_pub):
        assert wait_matched(pub), "node subscriptions not matched"
    t0 = int(rec.imu_t_ns[0])
    nan3 = [math.nan] * 3

    def primer() -> None:
        imu_pub.publish(imu_msg(t0, nan3, nan3))
        accel_pub.publish(accel_msg(t0, nan3, Vector3Stamped))
        gyro_pub.publish(gyro_msg(t0, nan3, TwistStamped))

    inputs = {"imu": ["imu"], "split": ["accel", "gyro"], "paper": ["imu"]}
    counts = prime(tester, {f"/speed_{key}: IMU input": topics for key, topics in inputs.items()}, primer)
    primers = {
        f"{key}/{topic}": count
        for key in inputs
        for topic, count in counts[f"/speed_{key}: IMU input"].items()
    }
    n = rec.imu_t_ns.shape[0]
    rng = np.random.default_rng(7)
    picks = rng.choice(
        np.arange(300, n - 300), INJECT_NAN + INJECT_OUT_OF_ORDER + INJECT_DUPLICATE, replace=False
    )
    kinds = ["nan"] * INJECT_NAN + ["ooo"] * INJECT_OUT_OF_ORDER + ["dup"] * INJECT_DUPLICATE
    rng.shuffle(kinds)
    inject = dict(zip(sorted(picks.tolist()), kinds, strict=True))
    sent = 0
    for start, stop in chunks(rec.imu_t_ns, HOP_NS):
        for i in range(start, stop):
            t = int(rec.imu_t_ns[i])
            g, a = rec.gyro_rad_s[i], rec.accel_mps2[i]
            imu_pub.publish(imu_msg(t, g, a))
            accel_pub.publish(accel_msg(t, a, Vector3Stamped))
            gyro_pub.publish(gyro_msg(t, g, TwistStamped))
            sent += 1
            kind = inject.get(i)
            if kind == "nan":
                imu_pub.publish(imu_msg(t + 1_000_000, g, [math.nan, a[1], a[2]]))
            elif kind == "ooo":
                imu_pub.publish(imu_msg(t - 300_000_000, g, a))
            elif kind == "dup":
                imu_pub.publish(imu_msg(t, g, a))
            if kind:
                sent += 1
        due = int(np.count_nonzero(expected_ends <= rec.imu_t_ns[stop - 1]))
        flow(partial(at_least, collectors.values(), due), HOP_NS)
    return sent, primers


@pytest.fixture(scope="module")
def speed_run(tmp_path_factory: pytest.TempPathFactory) -> SpeedRun:
    require_dds()
    tmp = tmp_path_factory.mktemp("speed_nodes")
    small = save_small_model(tmp / "small.safetensors")
    paper = save_paper_model(tmp / "paper.safetensors")
    rec = simulate("walk", 20.0, seed=5)
    windows = offline_windows(rec)
    data = np.stack([w.data for w in windows])
    reference = SpeedEstimator.load(small).predict(data)
    paper_reference = SpeedEstimator.load(paper).predict(data)
    expected_ends = np.array([w.t_end_ns for w in windows], dtype=np.int64)

    nodes = {
        "imu": NodeProcess(
            node_command(
                SPEED_NODE,
                {"model_path": str(small), **FAST_DIAGNOSTICS},
                {"speed": "speed_imu"},
                "speed_imu",
            ),
            tmp / "imu.log",
        ),
        "split": NodeProcess(
            node_command(
                SPEED_NODE,
                {
                    "model_path": str(small),
                    "input_mode": "split",
                    "accel_msg_type": "vector3_stamped",
                    "gyro_msg_type": "twist_stamped",
                    **FAST_DIAGNOSTICS,
                },
                {"speed": "speed_split"},
                "speed_split",
            ),
            tmp / "split.log",
        ),
        "paper": NodeProcess(
            node_command(
                SPEED_NODE,
                {"model_path": str(paper), **FAST_DIAGNOSTICS},
                {"speed": "speed_paper"},
                "speed_paper",
            ),
            tmp / "paper.log",
        ),
    }
    tester = RosTester("speed_tester")
    try:
        collectors = {
            key: tester.collect(TwistWithCovarianceStamped, f"speed_{key}", depth=500) for key in nodes
        }
        for key, node in nodes.items():
            assert wait_published(tester, f"speed_{key}", node), node.log()
        sent, primers = _feed(tester, rec, expected_ends, collectors)
        wait_until(lambda: all(len(c) >= len(windows) for c in collectors.values()), 10.0)
        no_input = {
            key: tester.wait_status(f"/speed_{key}: IMU input", lambda s: "no IMU input" in s.message, 5.0)
            for key in nodes
        }
        statuses = {key: tester.statuses(f"/speed_{key}:") for key in nodes}
        speeds = {key: c.items for key, c in collectors.items()}
    finally:
        tester.close()
    exits = {
        "imu": nodes["imu"].stop(signal.SIGINT),
        "split": nodes["split"].stop(signal.SIGTERM),
        "paper": nodes["paper"].stop(signal.SIGINT),
    }
    logs = {key: node.log() for key, node in nodes.items()}
    for node in nodes.values():
        node.kill()
    return SpeedRun(
        rec, windows, reference, paper_reference, speeds, statuses, no_input, sent, primers, exits, logs
    )


@pytest.mark.dds
def test_one_speed_per_window_end_at_the_hop_rate(speed_run: SpeedRun) -> None:
    expected = [w.t_end_ns for w in speed_run.windows]
    # A 20 s walk has (20 - 2) / 0.5 + 1 = 37 windows, minus what dropouts cost at the start.
    assert len(expected) >= 35
    for key in ("imu", "split", "paper"):
        stamps = [stamp_to_ns(m.header.stamp) for m in speed_run.speeds[key]]
        assert stamps == expected, speed_run.logs[key]
        assert np.all(np.diff(stamps) == HOP_NS)
        assert all(m.header.frame_id == IMU_FRAME for m in speed_run.speeds[key])


@pytest.mark.dds
def test_speeds_equal_the_model_run_offline_on_the_same_windows(speed_run: SpeedRun) -> None:
    msgs = speed_run.speeds["imu"]
    ref = speed_run.reference
    assert ref.horizontal_mps is not None
    assert ref.vertical_mps is not None
    assert ref.horizontal_variance_mps2 is not None
    assert ref.vertical_variance_mps2 is not None
    got = np.array([[m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z] for m in msgs])
    cov = np.array([m.twist.covariance for m in msgs])
    want = np.stack([ref.speed_mps, ref.horizontal_mps, ref.vertical_mps], axis=1)
    want_var = np.stack([ref.variance_mps2, ref.horizontal_variance_mps2, ref.vertical_variance_mps2], axis=1)
    # float32 network, batched differently in the node: agreement to ~1e-6 relative.
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(cov[:, [0, 7, 14]], want_var, rtol=1e-5, atol=1e-9)
    assert np.all(cov[:, [0, 7, 14]] > 0.0)
    others = np.delete(cov, [0, 7, 14], axis=1)
    assert np.all(others == 0.0)


@pytest.mark.dds
def test_split_accel_and_gyro_topics_give_the_same_speeds(speed_run: SpeedRun) -> None:
    imu = speed_run.speeds["imu"]
    split = speed_run.speeds["split"]
    assert len(imu) == len(split)
    a = np.array([[m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z] for m in imu])
    b = np.array([[m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z] for m in split])
    np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)


@pytest.mark.dds
def test_components_a_model_does_not_provide_are_nan_with_variance_minus_one(speed_run: SpeedRun) -> None:
    msgs = speed_run.speeds["paper"]
    speeds = np.array([m.twist.twist.linear.x for m in msgs])
    np.testing.assert_allclose(speeds, speed_run.paper_reference.speed_mps, rtol=1e-5, atol=1e-6)
    assert all(math.isnan(m.twist.twist.linear.y) and math.isnan(m.twist.twist.linear.z) for m in msgs)
    assert all(m.twist.covariance[7] == -1.0 and m.twist.covariance[14] == -1.0 for m in msgs)
    np.testing.assert_allclose([m.twist.covariance[0] for m in msgs], 0.25**2, rtol=1e-6)


@pytest.mark.dds
def test_bad_imu_samples_are_counted_exactly_and_never_kill_the_node(speed_run: SpeedRun) -> None:
    imu = [s for s in speed_run.statuses["imu"] if s.name.endswith("IMU input")][-1]
    split = [s for s in speed_run.statuses["split"] if s.name.endswith("IMU input")][-1]
    n = speed_run.rec.imu_t_ns.shape[0]
    injected = INJECT_NAN + INJECT_OUT_OF_ORDER + INJECT_DUPLICATE
    primed = speed_run.primers["imu/imu"]
    assert speed_run.imu_messages == n + injected
    assert imu.number("messages_in") == primed + n + injected
    # NaN primers (see test_nodes_harness.prime) are bad samples too, and counted as such.
    assert imu.number("rejected_non_finite") == primed + INJECT_NAN
    assert imu.number("rejected_out_of_order") == INJECT_OUT_OF_ORDER
    assert imu.number("rejected_duplicate") == INJECT_DUPLICATE
    assert imu.number("rejected_total") == primed + injected
    split_primed = speed_run.primers["split/accel"] + speed_run.primers["split/gyro"]
    assert split.number("messages_in") == split_primed + 2 * n
    assert split.number("rejected_total") == split_primed == split.number("rejected_non_finite")
    # The node survived: it published every window after the bad data (checked above) and exits cleanly.
    assert speed_run.exits["imu"][0] == 0


@pytest.mark.dds
def test_diagnostics_report_inference_and_warn_when_input_stops(speed_run: SpeedRun) -> None:
    for key in ("imu", "split", "paper"):
        inference = [s for s in speed_run.statuses[key] if s.name.endswith("speed inference")]
        assert inference, speed_run.logs[key]
        last = inference[-1]
        assert last.level == 0
        assert last.number("speeds_published") == len(speed_run.windows)
        assert last.number("windows_dropped_backlog") == 0
        assert 0.0 < last.number("inference_latency_p50_ms") <= last.number("inference_latency_p99_ms")
        assert last.number("inference_latency_p99_ms") < 2000.0
        stale = speed_run.no_input[key]
        assert stale is not None, "no WARN after the IMU stopped"
        assert stale.level == 1
    imu_input = [s for s in speed_run.statuses["imu"] if s.name.endswith("IMU input")]
    assert any(s.level == 0 and s.number("input_rate_hz") > 0.0 for s in imu_input)


@pytest.mark.dds
@pytest.mark.faults
def test_sigint_and_sigterm_exit_zero_within_two_seconds(speed_run: SpeedRun, fault_record: Any) -> None:
    for key, (rc, seconds) in speed_run.exits.items():
        assert rc == 0, speed_run.logs[key]
        assert seconds < 2.0, f"{key} took {seconds:.2f} s to exit"
        assert "Traceback" not in speed_run.logs[key]
    fault_record(
        "signals",
        "SIGINT / SIGTERM to speed_node after its input stopped (two SIGINT, one SIGTERM)",
        len(speed_run.exits),
        "exit status 0 within 2 s, no traceback (while processing: test_faults_signals.py)",
    )


def _feed_one_node(
    tester: RosTester, rec: SimRecording, ends: np.ndarray, collectors: list[Collector]
) -> None:
    """Prime the speed node on ``imu``, then publish the recording hop by hop, each time waiting until
    every collector holds the outputs of the windows that ended (flow control)."""
    pub = tester.publisher(Imu, "imu")
    assert wait_matched(pub)
    nan3 = [math.nan] * 3
    prime(
        tester,
        {"/speed_node: IMU input": ["imu"]},
        lambda: pub.publish(imu_msg(int(ends[0]), nan3, nan3)),
    )
    for start, stop in chunks(rec.imu_t_ns, HOP_NS):
        for i in range(start, stop):
            pub.publish(imu_msg(int(rec.imu_t_ns[i]), rec.gyro_rad_s[i], rec.accel_mps2[i]))
        due = int(np.count_nonzero(ends <= rec.imu_t_ns[stop - 1]))
        flow(partial(at_least, collectors, due), HOP_NS)


@pytest.mark.dds
def test_trained_model_tracks_the_simulated_speed(tmp_path: Path) -> None:
    """With the shipped model: speed error within 3x its own cross-validated RMSE (at least 0.2 m/s)."""
    model = Path(__file__).resolve().parent.parent / "models" / DEFAULT_MODEL_FILENAME
    if not model.is_file():
        pytest.skip(f"no trained model at {model}")
    estimator = SpeedEstimator.load(model)
    rmse = float((estimator.metadata.get("metrics") or {}).get("rmse_mps", 0.2))
    rec = simulate("walk_stops", 20.0, seed=11)
    windows = offline_windows(rec)
    ends = np.array([w.t_end_ns for w in windows], dtype=np.int64)
    node = NodeProcess(
        node_command(SPEED_NODE, {"model_path": str(model), **FAST_DIAGNOSTICS}), tmp_path / "trained.log"
    )
    tester = RosTester("trained_tester")
    try:
        speeds = tester.collect(TwistWithCovarianceStamped, "speed", depth=500)
        wait_until(lambda: tester.node.count_publishers("speed") > 0 or not node.running, 60.0)
        assert node.running, node.log()
        _feed_one_node(tester, rec, ends, [speeds])
        got = {stamp_to_ns(m.header.stamp): m.twist.twist.linear.x for m in speeds.items}
    finally:
        tester.close()
        rc, _ = node.stop()
        node.kill()
    assert rc == 0
    assert sorted(got) == ends.tolist()
    truth = rec.window_speed_mps(ends, WINDOW_S)
    err = np.sqrt(np.mean((np.array([got[int(t)] for t in ends]) - truth) ** 2))
    assert err < max(0.2, 3.0 * rmse)


@pytest.mark.dds
def test_a_model_with_the_velocity_head_also_publishes_the_window_velocity(tmp_path: Path) -> None:
    """The shipped velocity model: one ``velocity`` message per ``speed`` message, equal to the model run
    offline on the same windows (mean velocity in the IMU frame, 3 x 3 covariance in the linear block)."""
    model = Path(__file__).resolve().parent.parent / "models" / DEFAULT_VELOCITY_MODEL_FILENAME
    if not model.is_file():
        pytest.skip(f"no velocity model at {model}")
    estimator = SpeedEstimator.load(model)
    assert estimator.provides_velocity
    rec = simulate("walk_turns", 12.0, seed=12)
    windows = offline_windows(rec)
    ends = np.array([w.t_end_ns for w in windows], dtype=np.int64)
    offline = estimator.predict(np.stack([w.data for w in windows]))
    assert offline.velocity_mps is not None
    assert offline.velocity_covariance_mps2 is not None
    node = NodeProcess(
        node_command(SPEED_NODE, {"model_path": str(model), **FAST_DIAGNOSTICS}), tmp_path / "velocity.log"
    )
    tester = RosTester("velocity_tester")
    try:
        speeds = tester.collect(TwistWithCovarianceStamped, "speed", depth=500)
        velocities = tester.collect(TwistWithCovarianceStamped, "velocity", depth=500)
        wait_until(lambda: tester.node.count_publishers("velocity") > 0 or not node.running, 60.0)
        assert node.running, node.log()
        _feed_one_node(tester, rec, ends, [speeds, velocities])
        got = {stamp_to_ns(m.header.stamp): m for m in velocities.items}
        n_speeds = len(speeds.items)
    finally:
        tester.close()
        rc, _ = node.stop()
        node.kill()
    assert rc == 0
    assert sorted(got) == ends.tolist()
    assert n_speeds == len(got)
    for k, t in enumerate(ends.tolist()):
        m = got[int(t)]
        assert m.header.frame_id == IMU_FRAME
        lin = m.twist.twist.linear
        np.testing.assert_allclose([lin.x, lin.y, lin.z], offline.velocity_mps[k], atol=1e-5)
        cov = np.array(m.twist.covariance).reshape(6, 6)
        np.testing.assert_allclose(cov[:3, :3], offline.velocity_covariance_mps2[k], rtol=1e-4, atol=1e-9)
        assert np.all(cov[3:, :] == 0.0)
        assert np.all(cov[:, 3:] == 0.0)


@pytest.mark.dds
def test_refuses_a_mismatching_model_and_bad_parameters_with_one_line(tmp_path: Path) -> None:
    small = save_small_model(tmp_path / "small.safetensors")
    one_second = save_small_model(tmp_path / "w1s.safetensors", window_samples=100)
    cases: list[tuple[dict[str, object], str]] = [
        ({"model_path": str(one_second)}, "model window_s is 1 s, but 2 s is expected"),
        ({"model_path": str(small), "rate_hz": 50.0}, "model rate_hz is 100 Hz, but 50 Hz is expected"),
        ({"model_path": str(tmp_path / "missing.safetensors")}, "missing.safetensors"),
        ({"model_path": str(small), "input_mode": "bluetooth"}, "input_mode must be one of imu, split"),
        ({"model_path": str(small), "num_threads": 0}, "parameter num_threads must be within [1, 64], got 0"),
        ({"model_path": str(small), "window_s": "two"}, "parameter window_s must be a double"),
    ]
    # Without the shared file: rcl keeps a file's double beside a -p string of the same name.
    procs = [
        NodeProcess(node_command(SPEED_NODE, p, params_files=()), tmp_path / f"bad{i}.log")
        for i, (p, _) in enumerate(cases)
    ]
    try:
        for proc, (params, expected) in zip(procs, cases, strict=True):
            rc = proc.wait(90.0)
            lines = [line for line in proc.log().splitlines() if line.strip()]
            assert rc == 2, (params, proc.log())
            assert len(lines) == 1, (params, lines)
            assert lines[0].startswith("speed_node: error: ")
            assert expected in lines[0], (params, lines[0])
    finally:
        for proc in procs:
            proc.kill()


def test_speed_node_does_not_import_the_filter_kernels() -> None:
    """The speed node needs the speed record, not the filter: numba, the filter and the simulator stay
    out (measured: importing numba costs the node about 64 MB resident, issue #14)."""
    from test_nodes_harness import modules_imported_by

    unused = ("numba", "llvmlite", "gtsam", "matplotlib", "deep_speed_ins.ekf.filter", "deep_speed_ins.sim")
    assert modules_imported_by("deep_speed_ins.nodes.speed_node", unused) == []
