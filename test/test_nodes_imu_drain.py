"""The IMU intake takes a queued backlog itself (issue #14, intake limit): one executor round hands the
node one message, and the node then takes what is already queued, in order, up to its bound.

In-process rclpy (own context), loopback DDS; the publisher and the intake share the process but not the
executor, which is spun by hand one round at a time, so the test sees exactly what one round takes."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest
from test_nodes_harness import imu_msg, require_dds, wait_until

from deep_speed_ins.imu.config import ImuStreamConfig
from deep_speed_ins.imu.stream import ImuStream

PERIOD_NS = 10_000_000


class _Recorder:
    """An :class:`~deep_speed_ins.nodes.imu_input.ImuSink` that keeps the stamps pushed into it."""

    def __init__(self) -> None:
        self._stream = ImuStream(ImuStreamConfig())
        self.stamps: list[int] = []

    @property
    def stream(self) -> ImuStream:
        return self._stream

    def push_imu(self, t_ns: int, gyro_rad_s: Any, accel: Any) -> None:
        self.stamps.append(t_ns)

    def push_gyro(self, t_ns: int, gyro_rad_s: Any) -> None:
        self.stamps.append(t_ns)

    def push_accel(self, t_ns: int, accel: Any) -> None:
        self.stamps.append(t_ns)


@pytest.mark.dds
@pytest.mark.parametrize(("burst", "first_round"), [(20, 20), (200, 33)])
def test_one_executor_round_takes_the_queued_messages_in_order_up_to_the_bound(
    burst: int, first_round: int
) -> None:
    require_dds()
    import rclpy
    from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    from rclpy.utilities import try_shutdown
    from sensor_msgs.msg import Imu

    from deep_speed_ins.nodes.imu_input import DRAIN_ROUNDS, ImuInput, sensor_qos
    from deep_speed_ins.nodes.parameters import InputConfig

    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("drain_intake", context=context)
    sender = rclpy.create_node("drain_sender", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        sink = _Recorder()
        intake = ImuInput(
            node,
            InputConfig(imu_queue_depth=1000),
            sink,
            callback_group=MutuallyExclusiveCallbackGroup(),  # type: ignore[no-untyped-call]
            on_output=lambda arrival_ns: None,
            on_time_reset=lambda: None,
        )
        pub = sender.create_publisher(Imu, "imu", sensor_qos(1000))
        assert wait_until(lambda: pub.get_subscription_count() > 0, 30.0)
        t0 = (time.time_ns() // PERIOD_NS) * PERIOD_NS
        sent = [t0 + k * PERIOD_NS for k in range(burst)]
        rng = np.random.default_rng(burst)
        for t_ns in sent:
            pub.publish(imu_msg(t_ns, rng.normal(0, 0.01, 3).tolist(), (0.0, 0.0, 9.81)))
        time.sleep(1.0)  # loopback delivery of the whole burst into the reader's queue
        executor.spin_once(timeout_sec=5.0)
        # One executor round: its message, then DRAIN_ROUNDS (32) more from the queue (all, when fewer).
        assert DRAIN_ROUNDS == 32
        assert len(sink.stamps) == first_round
        deadline = time.monotonic() + 10.0
        while len(sink.stamps) < burst and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.5)
        assert sink.stamps == sent  # every message, once, in the order sent
        assert intake.messages_in == burst
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()  # type: ignore[no-untyped-call]
        sender.destroy_node()  # type: ignore[no-untyped-call]
        try_shutdown(context=context)
