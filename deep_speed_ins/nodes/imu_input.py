"""IMU intake shared by both nodes: subscriptions, message conversion, counters.

:class:`ImuInput` subscribes either ``imu`` (``sensor_msgs/Imu``) or the split phone-bridge topics
``accel`` (``AccelStamped`` / ``Vector3Stamped``) and ``gyro`` (``TwistStamped`` / ``Vector3Stamped``),
all with SensorDataQoS (best effort) and a configurable depth, and remappable. Each message is turned
into arrays (header stamp, never arrival time) and pushed into the node's processing chain, a
:class:`~deep_speed_ins.pipeline.SpeedPipeline` or :class:`~deep_speed_ins.pipeline.OdometryPipeline`
(the code the offline replay runs too), which applies the device-to-body rotation and feeds its
:class:`~deep_speed_ins.imu_stream.ImuStream` (validation, resampling, counters). The owner's
``on_output`` then processes what the chain produced. A backward stamp jump that the stream treats as a
clock reset (a looped bag) calls ``on_time_reset`` first.

Bad data never raises here: the stream counts it (``rejected_*``), and :meth:`ImuInput.status` reports
it with the message counts, gaps, input rate and time resets.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Protocol

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import AccelStamped, TwistStamped, Vector3Stamped
from numpy.typing import NDArray
from rclpy.callback_groups import CallbackGroup
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Imu

from deep_speed_ins.imu_stream import ImuStream
from deep_speed_ins.nodes.conversions import accel_msg_to_arrays, gyro_msg_to_arrays, imu_msg_to_arrays
from deep_speed_ins.nodes.diagnostics import LEVEL_OK, LEVEL_WARN, RateMeter, make_status
from deep_speed_ins.nodes.parameters import InputConfig

__all__ = ["STREAM_REJECTION_COUNTERS", "ImuInput", "ImuSink", "sensor_qos"]

FloatArray = NDArray[np.float64]

STREAM_REJECTION_COUNTERS: tuple[str, ...] = (
    "rejected_non_finite",
    "rejected_malformed",
    "rejected_out_of_order",
    "rejected_duplicate",
)
"""Stream counters of rejected samples, one per reason."""

_WARN_REJECTED_FRACTION = 0.1


class ImuSink(Protocol):
    """Where the IMU goes: the push methods and the stream of a :mod:`deep_speed_ins.pipeline` chain."""

    @property
    def stream(self) -> ImuStream: ...
    def push_imu(self, t_ns: int, gyro_rad_s: FloatArray, accel: FloatArray) -> None: ...
    def push_gyro(self, t_ns: int, gyro_rad_s: FloatArray) -> None: ...
    def push_accel(self, t_ns: int, accel: FloatArray) -> None: ...


def sensor_qos(depth: int) -> QoSProfile:
    """SensorDataQoS (best effort, volatile, keep last) with ``depth``."""
    return QoSProfile(  # type: ignore[no-untyped-call]
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE,
    )


class ImuInput:
    """Subscriptions of one node's IMU input, feeding ``sink`` (see the module docstring).

    Args:
        node: the node that owns the subscriptions.
        inputs: topics, message types, queue depth (the sink applies the rotation).
        sink: the processing chain; only this object pushes into it, under :attr:`lock`.
        callback_group: group of the subscription callbacks.
        on_output: called (under :attr:`lock`) after every accepted-or-not offer; pops stream output.
        on_time_reset: called (under :attr:`lock`) when the stream detected a clock reset.
    """

    def __init__(
        self,
        node: Node,
        inputs: InputConfig,
        sink: ImuSink,
        *,
        callback_group: CallbackGroup,
        on_output: Callable[[int], None],
        on_time_reset: Callable[[], None],
    ) -> None:
        self.lock = threading.Lock()
        self._node = node
        self._inputs = inputs
        self._sink = sink
        self._stream = sink.stream
        self._on_output = on_output
        self._on_time_reset = on_time_reset
        self._time_resets = 0
        self._rate = RateMeter()
        self._prev_rejected = 0
        self._prev_offers = 0
        self.frame_id = ""
        self.messages_in = 0
        self.messages_by_topic: dict[str, int] = {}
        self.last_arrival_ns: int | None = None
        qos = sensor_qos(inputs.imu_queue_depth)
        if inputs.input_mode == "imu":
            self.topics: tuple[str, ...] = ("imu",)
            self.messages_by_topic = {"imu": 0}
            node.create_subscription(Imu, "imu", self._on_imu, qos, callback_group=callback_group)
        else:
            self.topics = ("accel", "gyro")
            self.messages_by_topic = {"accel": 0, "gyro": 0}
            accel_type = AccelStamped if inputs.accel_msg_type == "accel_stamped" else Vector3Stamped
            gyro_type = TwistStamped if inputs.gyro_msg_type == "twist_stamped" else Vector3Stamped
            node.create_subscription(accel_type, "accel", self._on_accel, qos, callback_group=callback_group)
            node.create_subscription(gyro_type, "gyro", self._on_gyro, qos, callback_group=callback_group)

    @property
    def stream(self) -> ImuStream:
        """The stream core (read it under :attr:`lock`)."""
        return self._stream

    def _arrived(self, topic: str, frame_id: str) -> int:
        now = time.monotonic_ns()
        self.messages_in += 1
        self.messages_by_topic[topic] += 1
        self.last_arrival_ns = now
        if frame_id:
            self.frame_id = frame_id
        return now

    def _after_push(self, arrival_ns: int) -> None:
        resets = self._stream.counters["time_resets"]
        if resets != self._time_resets:
            self._time_resets = resets
            self._on_time_reset()
        self._on_output(arrival_ns)

    def _on_imu(self, msg: Imu) -> None:
        t_ns, gyro, accel = imu_msg_to_arrays(msg)
        with self.lock:
            arrival = self._arrived("imu", msg.header.frame_id)
            self._sink.push_imu(t_ns, gyro, accel)
            self._after_push(arrival)

    def _on_accel(self, msg: AccelStamped | Vector3Stamped) -> None:
        t_ns, accel = accel_msg_to_arrays(msg)
        with self.lock:
            arrival = self._arrived("accel", msg.header.frame_id)
            self._sink.push_accel(t_ns, accel)
            self._after_push(arrival)

    def _on_gyro(self, msg: TwistStamped | Vector3Stamped) -> None:
        t_ns, gyro = gyro_msg_to_arrays(msg)
        with self.lock:
            arrival = self._arrived("gyro", msg.header.frame_id)
            self._sink.push_gyro(t_ns, gyro)
            self._after_push(arrival)

    def status(self, now_ns: int | None = None) -> tuple[int, dict[str, object], str]:
        """``(level, values, message)`` of the input for the diagnostics (call about once a period).

        WARN when no message arrived for ``no_input_timeout_s`` (or none ever), or when more than 10 %
        of the offers since the last call were rejected.
        """
        now = time.monotonic_ns() if now_ns is None else now_ns
        with self.lock:
            counters = self._stream.counters
            messages = self.messages_in
            by_topic = dict(self.messages_by_topic)
            last = self.last_arrival_ns
        rejected = sum(counters[k] for k in STREAM_REJECTION_COUNTERS)
        offers = counters["gyro_in"] + counters["accel_in"] if len(self.topics) == 2 else counters["gyro_in"]
        prev_rejected, prev_offers = self._prev_rejected, self._prev_offers
        self._prev_rejected, self._prev_offers = rejected, offers
        values: dict[str, object] = {
            "topics": ", ".join(self._node.resolve_topic_name(t) for t in self.topics),
            "messages_in": messages,
            "input_rate_hz": self._rate.rate_hz(messages, now),
            "frame_id": self.frame_id,
            "rejected_total": rejected,
        }
        for topic, count in by_topic.items():
            values[f"messages_in_{topic}"] = count
        for key in (*STREAM_REJECTION_COUNTERS, "gaps", "grid_lost", "grid_lost_to_lag", "time_resets"):
            values[key] = counters[key]
        values["grid_samples_out"] = counters["samples_out"]
        values["windows_out"] = counters["windows_out"]
        timeout_ns = round(self._inputs.no_input_timeout_s * 1e9)
        if last is None:
            return LEVEL_WARN, values, f"no IMU input yet on {values['topics']}"
        idle_s = (now - last) / 1e9
        values["seconds_since_last_message"] = idle_s
        if now - last > timeout_ns:
            return LEVEL_WARN, values, f"no IMU input for {idle_s:.1f} s"
        new_offers = offers - prev_offers
        if new_offers > 0 and (rejected - prev_rejected) > _WARN_REJECTED_FRACTION * new_offers:
            return (
                LEVEL_WARN,
                values,
                f"{rejected - prev_rejected} of {new_offers} IMU samples rejected",
            )
        return LEVEL_OK, values, "IMU input OK"

    def diagnostic(self, name: str, hardware_id: str) -> DiagnosticStatus:
        """The input ``DiagnosticStatus`` (see :meth:`status`)."""
        level, values, message = self.status()
        return make_status(name, hardware_id, level, message, values)
