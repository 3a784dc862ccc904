"""IMU intake shared by both nodes: subscriptions, message conversion, counters.

:class:`ImuInput` subscribes either ``imu`` (``sensor_msgs/Imu``) or the split phone-bridge topics
``accel`` (``AccelStamped`` / ``Vector3Stamped``) and ``gyro`` (``TwistStamped`` / ``Vector3Stamped``),
all with SensorDataQoS (best effort) and a configurable depth, and remappable. Each message is turned
into arrays (header stamp, never arrival time) and pushed into the node's processing chain, a
:class:`~deep_speed_ins.pipeline.speed.SpeedPipeline` or
:class:`~deep_speed_ins.pipeline.odometry.OdometryPipeline`
(the code the offline replay runs too), which applies the device-to-body rotation and feeds its
:class:`~deep_speed_ins.imu.stream.ImuStream` (validation, resampling, counters). The owner's
``on_output`` then processes what the chain produced. A backward stamp jump that the stream treats as a
clock reset (a looped bag) calls ``on_time_reset`` first.

Backlogs. rclpy's executor rebuilds its wait set for every message it hands out, which made it most of
the intake's cost at high rates; each subscription callback therefore goes on to take the messages
already queued on the IMU subscriptions itself (:meth:`ImuInput._received`, bounded by
:data:`DRAIN_ROUNDS`).

Bad data never raises here: the stream counts it (``rejected_*``), and :meth:`ImuInput.status` reports
it with the message counts, gaps, input rate and time resets.

Lost messages. A best-effort subscription whose queue (``imu_queue_depth``) overflows while the node is
busy drops the oldest messages silently, and the middleware does not say so: Fast DDS (rmw_fastrtps 8.4,
Jazzy) raises the ``message_lost`` QoS event only for sequence-number gaps on the wire (a best-effort
sample the transport lost), never for a sample it received and then overwrote in the reader's history
(measured: a depth-10 reader behind a 2000-message burst received 303, lost 1697, ``message_lost``
total 0). Both are reported:

* ``dds_messages_lost``: the ``message_lost`` event's total, per subscription (transport losses only);
* ``imu_missing`` (and ``imu_missing_<topic>``): messages inferred missing from the header stamps by
  :class:`MissingCounter`, whatever lost them (queue overflow, transport, or the sensor itself: a
  recording with dropouts counts them too). This is the counter that accounts for queue overflow.
"""

from __future__ import annotations

import bisect
import math
import threading
import time
from collections.abc import Callable
from functools import partial
from typing import Any, NamedTuple, Protocol

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import AccelStamped, TwistStamped, Vector3Stamped
from numpy.typing import NDArray
from rclpy.callback_groups import CallbackGroup
from rclpy.event_handler import QoSMessageLostInfo, SubscriptionEventCallbacks
from rclpy.exceptions import InvalidHandle
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.subscription import Subscription
from sensor_msgs.msg import Imu

from deep_speed_ins.imu.stream import ImuStream
from deep_speed_ins.nodes.conversions import accel_msg_to_arrays, gyro_msg_to_arrays, imu_msg_to_arrays
from deep_speed_ins.nodes.diagnostics import (
    LEVEL_ERROR,
    LEVEL_OK,
    LEVEL_WARN,
    RateMeter,
    StampAge,
    make_status,
    rate_shortfall,
)
from deep_speed_ins.nodes.parameters import InputConfig

__all__ = [
    "DRAIN_ROUNDS",
    "STREAM_REJECTION_COUNTERS",
    "ImuInput",
    "ImuSink",
    "MissingCounter",
    "TopicExpectation",
    "sensor_qos",
    "take_queued",
    "topic_type_hints",
    "topics_elsewhere_hints",
]

FloatArray = NDArray[np.float64]

STREAM_REJECTION_COUNTERS: tuple[str, ...] = (
    "rejected_non_finite",
    "rejected_saturated",
    "rejected_malformed",
    "rejected_out_of_order",
    "rejected_duplicate",
)
"""Stream counters of rejected samples, one per reason."""

_WARN_REJECTED_FRACTION = 0.1
_WARN_MISSING_FRACTION = 0.1
WARN_BACKLOG_S = 0.25
"""Input taken in this far behind its stamps (above the smallest delay seen) is a backlog: WARN."""
WARN_RATE_FRACTION = 0.8
"""Input taken in at less than this fraction of the rate its stamps say is sent: WARN."""


class MissingCounter:
    """Messages missing from one topic, inferred from its header stamps (integer ns).

    The input period is estimated robustly from the last ``window`` positive stamp intervals: their
    10th percentile gives the first estimate, and the period is the mean of the single-period intervals
    (below 1.5 x the estimate, then below 1.5 x their mean), refreshed every 16 intervals against the
    current period. So it follows the sensor's actual rate, 20 Hz to 2 kHz, without configuration; gaps
    do not move it, and the mean of consecutive intervals averages the stamp jitter away. A faster rate
    is taken as soon as a tenth of the window is faster; a slower one only after ``adopt_slower_after``
    intervals without a single-period one (a sensor that halves its rate looks exactly like one that
    loses every other message, as behind a one-message queue on a busy machine).

    An interval ``d`` longer than ``1.5 x period`` counts ``round(d / period) - 1`` missing messages: a
    2 ms interval at 1 kHz is one missing message. The first ``min_intervals`` intervals are judged as
    soon as the first estimate exists (it needs single-period intervals among them), so a loss right at
    the start is counted too.

    Limits (by construction, stamps are all it sees): messages lost before the first one received, or
    after the last one received, are not counted until a later message arrives; an interval longer than
    ``max_gap_ns`` is a pause of the sensor or publisher (counted in :attr:`pauses`), not lost messages;
    stamp jitter above a quarter period can miscount, and a gap of ``k`` periods is counted exactly only
    while ``k`` times the relative error of the period estimate stays below 0.5 (with +-5 % jitter and
    5 % of the messages lost the estimate is within 0.2 %); after the sensor changes its rate, up to
    ``window / 2`` intervals (a faster rate) or ``adopt_slower_after`` intervals (a slower one) are
    judged against the old period. Duplicate and out-of-order stamps (counted by the stream) are
    ignored; :meth:`restart` after a clock reset.
    """

    def __init__(
        self,
        *,
        window: int = 256,
        min_intervals: int = 8,
        max_gap_ns: int = 5_000_000_000,
        adopt_slower_after: int = 4096,
    ) -> None:
        if not 1 <= min_intervals <= window:
            raise ValueError("need 1 <= min_intervals <= window")
        if max_gap_ns <= 0 or adopt_slower_after < 1:
            raise ValueError("max_gap_ns and adopt_slower_after must be positive")
        self._intervals = [0] * window
        self._size = 0
        self._next = 0
        self._min_intervals = min_intervals
        self._max_gap_ns = max_gap_ns
        self._pending: list[int] = []
        self._since_estimate = 0
        self._slower_refreshes = 0
        self._adopt_slower_after = adopt_slower_after
        self._last_ns: int | None = None
        self.period_ns: float | None = None
        """The current input period estimate (ns), None until ``min_intervals`` intervals were seen."""
        self.missing = 0
        """Messages inferred missing so far."""
        self.pauses = 0
        """Intervals longer than ``max_gap_ns`` (not counted as missing)."""

    def restart(self, t_ns: int) -> None:
        """A clock reset: ``t_ns`` is the first stamp of the new epoch (the period estimate is kept)."""
        self._last_ns = t_ns

    def offer(self, t_ns: int) -> None:
        """One received message's header stamp."""
        last = self._last_ns
        if last is None:
            self._last_ns = t_ns
            return
        d = t_ns - last
        if d <= 0:
            return  # duplicate or out of order: the newest stamp stays the reference
        self._last_ns = t_ns
        if d > self._max_gap_ns:
            self.pauses += 1
            return
        self._intervals[self._next] = d
        self._next = (self._next + 1) % len(self._intervals)
        self._size = min(self._size + 1, len(self._intervals))
        if self.period_ns is None:
            self._pending.append(d)
            if self._size < self._min_intervals:
                return
            self._estimate()
            for waiting in self._pending:
                self._count(waiting)
            self._pending = []
            return
        self._since_estimate += 1
        if self._since_estimate >= 16:  # the estimate moves slowly: refresh it every 16 intervals
            self._estimate()
        self._count(d)

    @staticmethod
    def _single_mean(intervals: list[int], anchor: float) -> float:
        """Mean of the sorted ``intervals`` below 1.5 x ``anchor``, refined once more the same way."""
        period = anchor
        for _ in range(2):
            singles = intervals[: bisect.bisect_left(intervals, 1.5 * period)]
            if not singles:
                return period
            period = sum(singles) / len(singles)
        return period

    def _estimate(self) -> None:
        intervals = sorted(self._intervals[: self._size])
        low = float(intervals[len(intervals) // 10])
        current = self.period_ns
        self._since_estimate = 0
        if current is None or low < current / 1.5:  # the first estimate, or a faster sensor rate
            self.period_ns = self._single_mean(intervals, low)
            self._slower_refreshes = 0
            return
        # Refine from the intervals that are single periods of the current estimate. When most messages
        # are lost (a one-message queue behind a busy node) the low percentile may be two periods, and
        # a sensor that halves its rate looks exactly like one losing every other message: keep the
        # period while any single-period interval is left in the window, and take a slower one only
        # after ``adopt_slower_after`` intervals without one.
        if intervals[0] < 1.5 * current:
            self.period_ns = self._single_mean(intervals, current)
            self._slower_refreshes = 0
            return
        self._slower_refreshes += 16
        if self._slower_refreshes >= self._adopt_slower_after:
            self.period_ns = self._single_mean(intervals, low)
            self._slower_refreshes = 0

    def _count(self, d: int) -> None:
        period = self.period_ns
        if period is not None and d > 1.5 * period:
            self.missing += round(d / period) - 1


class TopicExpectation(NamedTuple):
    """One subscribed topic: its name in the node (``local``, what a remap names) and resolved, the ROS
    type name it is read as (``pkg/msg/Type``), the parameter that chooses the type (None: fixed) and
    that parameter's value for each type it accepts."""

    local: str
    topic: str
    type_name: str
    parameter: str | None
    accepted: dict[str, str]


def topic_type_hints(expected: list[TopicExpectation], graph: list[tuple[str, list[str]]]) -> list[str]:
    """One line for each expected topic that ``graph`` (``(name, [type names])`` of the topics with
    publishers) lists only with other message types: what it carries and the parameter value that
    reads it (or that no setting does). Topics absent from the graph give no line (nothing is
    published there yet)."""
    types_of = dict(graph)
    hints: list[str] = []
    for e in expected:
        types = types_of.get(e.topic)
        if not types:
            continue
        if e.type_name in types:
            continue
        fix = next(
            (f"set {e.parameter}:={e.accepted[t]}" for t in types if t in e.accepted and e.parameter), None
        )
        hints.append(
            f"topic {e.topic} carries {', '.join(types)}, not {e.type_name}: "
            + (fix if fix is not None else "no setting reads that type here; remap the topic or convert it")
        )
    return hints


def topics_elsewhere_hints(expected: list[TopicExpectation], graph: list[tuple[str, list[str]]]) -> list[str]:
    """For each expected topic absent from ``graph``, the other topics that carry its message type, as
    the remap that would read them (``remap imu:=/phone/imu``)."""
    present = {name for name, _ in graph}
    hints: list[str] = []
    for e in expected:
        if e.topic in present:
            continue
        others = sorted(name for name, types in graph if e.type_name in types and name != e.topic)
        if others:
            hints.append(f"{e.type_name} is published on {', '.join(others)}: remap {e.local}:={others[0]}")
    return hints


class ImuSink(Protocol):
    """Where the IMU goes: the push methods and the stream of a :mod:`deep_speed_ins.pipeline` chain."""

    @property
    def stream(self) -> ImuStream: ...
    def push_imu(self, t_ns: int, gyro_rad_s: FloatArray, accel: FloatArray) -> None: ...
    def push_gyro(self, t_ns: int, gyro_rad_s: FloatArray) -> None: ...
    def push_accel(self, t_ns: int, accel: FloatArray) -> None: ...


DRAIN_ROUNDS = 32
"""Most rounds of already-queued messages one subscription callback takes (:meth:`ImuInput._received`)."""


def take_queued(sub: Subscription) -> Any:
    """The next message already queued on ``sub`` (taken as the executor takes it), or None."""
    try:
        with sub.handle:
            taken = sub.handle.take_message(sub.msg_type, sub.raw)
    except InvalidHandle:  # destroyed while going down
        return None
    return None if taken is None else taken[0]


def _type_name(msg_type: Any) -> str:
    """``pkg/msg/Type`` of a generated message class (as the ROS graph names it)."""
    module = msg_type.__module__.split(".")[0]
    return f"{module}/msg/{msg_type.__name__}"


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
        self._clock = node.get_clock()
        self._arrival_clock_ns = 0
        self._rejected_before = 0
        self.stamp_age = StampAge()
        self._prev_rejected = 0
        self._prev_offers = 0
        self._prev_missing = 0
        self._prev_messages = 0
        self.frame_id = ""
        self.messages_in = 0
        self.messages_by_topic: dict[str, int] = {}
        self.last_arrival_ns: int | None = None
        qos = sensor_qos(inputs.imu_queue_depth)
        if inputs.input_mode == "imu":
            self.topics: tuple[str, ...] = ("imu",)
            subscriptions: list[tuple[str, Any, Callable[[Any], None]]] = [("imu", Imu, self._on_imu)]
            self._expected = [
                TopicExpectation("imu", node.resolve_topic_name("imu"), _type_name(Imu), None, {})
            ]
        else:
            self.topics = ("accel", "gyro")
            accel_type = AccelStamped if inputs.accel_msg_type == "accel_stamped" else Vector3Stamped
            gyro_type = TwistStamped if inputs.gyro_msg_type == "twist_stamped" else Vector3Stamped
            subscriptions = [("accel", accel_type, self._on_accel), ("gyro", gyro_type, self._on_gyro)]
            self._expected = [
                TopicExpectation(
                    "accel",
                    node.resolve_topic_name("accel"),
                    _type_name(accel_type),
                    "accel_msg_type",
                    {
                        _type_name(AccelStamped): "accel_stamped",
                        _type_name(Vector3Stamped): "vector3_stamped",
                    },
                ),
                TopicExpectation(
                    "gyro",
                    node.resolve_topic_name("gyro"),
                    _type_name(gyro_type),
                    "gyro_msg_type",
                    {
                        _type_name(TwistStamped): "twist_stamped",
                        _type_name(Vector3Stamped): "vector3_stamped",
                    },
                ),
            ]
        self._logged: set[str] = set()
        self.messages_by_topic = dict.fromkeys(self.topics, 0)
        self._missing = {topic: MissingCounter() for topic in self.topics}
        self._dds_lost = dict.fromkeys(self.topics, 0)
        self._handlers = [callback for _, _, callback in subscriptions]
        self._subscriptions: list[Subscription] = []
        for index, (topic, msg_type, _) in enumerate(subscriptions):
            events = SubscriptionEventCallbacks(message_lost=partial(self._on_message_lost, topic))
            self._subscriptions.append(
                node.create_subscription(
                    msg_type,
                    topic,
                    partial(self._received, index),
                    qos,
                    callback_group=callback_group,
                    event_callbacks=events,
                )
            )

    @property
    def stream(self) -> ImuStream:
        """The stream core (read it under :attr:`lock`)."""
        return self._stream

    def describe(self) -> str:
        """The input in one line: mode, topics with their message types, units, grid."""
        cfg = self._stream.config
        topics = ", ".join(f"{e.topic} ({e.type_name})" for e in self._expected)
        return (
            f"input {self._inputs.input_mode}: {topics}; accel_units {cfg.accel_units}, gyro_units "
            f"{cfg.gyro_units}; grid {cfg.rate_hz:g} Hz, window {cfg.window_s:g} s every {cfg.hop_s:g} s"
        )

    def _topic_hints(self) -> tuple[list[str], list[str]]:
        """From rclpy's graph of publishers (this node's own subscriptions do not count): subscribed
        topics published with another message type only, and remaps to topics published with the type
        of one that has no publisher."""
        node = self._node
        published = [
            (name, sorted({info.topic_type for info in node.get_publishers_info_by_topic(name)}))
            for name, _ in node.get_topic_names_and_types()
        ]
        graph = [(name, types) for name, types in published if types]
        return topic_type_hints(self._expected, graph), topics_elsewhere_hints(self._expected, graph)

    def _on_message_lost(self, topic: str, info: QoSMessageLostInfo) -> None:
        self._dds_lost[topic] = int(info.total_count)

    def _arrived(self, topic: str, frame_id: str, t_ns: int) -> int:
        now = time.monotonic_ns()
        self._arrival_clock_ns = int(self._clock.now().nanoseconds)
        self._rejected_before = self._rejected_total()
        self.messages_in += 1
        self.messages_by_topic[topic] += 1
        self._missing[topic].offer(t_ns)
        self.last_arrival_ns = now
        if frame_id:
            self.frame_id = frame_id
        return now

    def _rejected_total(self) -> int:
        counters = self._stream.counters
        return sum(counters[k] for k in STREAM_REJECTION_COUNTERS)

    def _after_push(self, arrival_ns: int, t_ns: int) -> None:
        # The age of an accepted sample only (a rejected stamp, e.g. garbage far ahead, says nothing
        # about the intake), and only once the node clock runs (sim time is 0 until /clock arrives).
        if self._arrival_clock_ns > 0 and self._rejected_total() == self._rejected_before:
            self.stamp_age.offer(self._arrival_clock_ns, t_ns)
        resets = self._stream.counters["time_resets"]
        if resets != self._time_resets:
            self._time_resets = resets
            for counter in self._missing.values():
                counter.restart(t_ns)  # the other topic's next stamp starts its new epoch too
            self.stamp_age.restart()
            self._on_time_reset()
        self._on_output(arrival_ns)

    def _received(self, index: int, msg: Any) -> None:
        """The executor's callback: ``msg`` of subscription ``index``, then what is already queued.

        rclpy's executor rebuilds its wait set for every message it hands out (measured: 10.8 of
        ``ekf_node``'s 20.7 s at a 2 kHz intake, under cProfile), so once messages queue up the
        node takes them itself: up to :data:`DRAIN_ROUNDS` rounds of one message per subscription
        (the order the executor would hand them out), until every queue is empty. At a steady
        100 Hz a queue rarely holds a second message and nothing changes; under a backlog each
        executor round serves many messages. The bound leaves the executor its turn for the speed
        subscription and the diagnostics timer.
        """
        self._handlers[index](msg)
        for _ in range(DRAIN_ROUNDS):
            taken = False
            for sub, handle in zip(self._subscriptions, self._handlers, strict=True):
                queued = take_queued(sub)
                if queued is not None:
                    handle(queued)
                    taken = True
            if not taken:
                return

    def _on_imu(self, msg: Imu) -> None:
        t_ns, gyro, accel = imu_msg_to_arrays(msg)
        with self.lock:
            arrival = self._arrived("imu", msg.header.frame_id, t_ns)
            self._sink.push_imu(t_ns, gyro, accel)
            self._after_push(arrival, t_ns)

    def _on_accel(self, msg: AccelStamped | Vector3Stamped) -> None:
        t_ns, accel = accel_msg_to_arrays(msg)
        with self.lock:
            arrival = self._arrived("accel", msg.header.frame_id, t_ns)
            self._sink.push_accel(t_ns, accel)
            self._after_push(arrival, t_ns)

    def _on_gyro(self, msg: TwistStamped | Vector3Stamped) -> None:
        t_ns, gyro = gyro_msg_to_arrays(msg)
        with self.lock:
            arrival = self._arrived("gyro", msg.header.frame_id, t_ns)
            self._sink.push_gyro(t_ns, gyro)
            self._after_push(arrival, t_ns)

    def status(self, now_ns: int | None = None) -> tuple[int, dict[str, object], str]:
        """``(level, values, message)`` of the input for the diagnostics (call about once a period).

        WARN when no message arrived for ``no_input_timeout_s`` (or none ever), when the newest message
        was taken in more than :data:`WARN_BACKLOG_S` later after its stamp than the quickest one
        (``input_backlog_ms``: a backlog, the node cannot keep up), when the intake since the last call
        fell below :data:`WARN_RATE_FRACTION` of the rate the stamps say is sent (``input_rate_hz``
        against ``expected_rate_hz``), when more than 10 % of the offers since the last call were
        rejected, or when more than 10 % of the messages due since the last call are missing
        (``imu_missing``). ``input_age_*_ms``: the node clock at receipt minus the stamp (a latency
        where the sender's clock and the node's agree).
        """
        now = time.monotonic_ns() if now_ns is None else now_ns
        with self.lock:
            counters = self._stream.counters
            messages = self.messages_in
            by_topic = dict(self.messages_by_topic)
            last = self.last_arrival_ns
            missing_by_topic = {topic: c.missing for topic, c in self._missing.items()}
            pauses = sum(c.pauses for c in self._missing.values())
            periods = [c.period_ns for c in self._missing.values() if c.period_ns is not None]
            backlog_ns = self.stamp_age.backlog_ns
            ages = self.stamp_age.ages.summary("input_age")
            units = self._stream.units
            accel_finding, gyro_finding, problems = units.accel, units.gyro, units.problems()
        rejected = sum(counters[k] for k in STREAM_REJECTION_COUNTERS)
        offers = counters["gyro_in"] + counters["accel_in"] if len(self.topics) == 2 else counters["gyro_in"]
        prev_rejected, prev_offers = self._prev_rejected, self._prev_offers
        self._prev_rejected, self._prev_offers = rejected, offers
        prev_missing, prev_messages = self._prev_missing, self._prev_messages
        self._prev_missing = sum(missing_by_topic.values())
        self._prev_messages = messages
        rate_hz = self._rate.rate_hz(messages, now)
        expected_hz = sum(1e9 / p for p in periods) if len(periods) == len(self.topics) else math.nan
        values: dict[str, object] = {
            "topics": ", ".join(self._node.resolve_topic_name(t) for t in self.topics),
            "messages_in": messages,
            "input_rate_hz": rate_hz,
            "expected_rate_hz": expected_hz,
            "input_backlog_ms": math.nan if backlog_ns is None else backlog_ns / 1e6,
            **ages,
            "frame_id": self.frame_id,
            "rejected_total": rejected,
        }
        for topic, count in by_topic.items():
            values[f"messages_in_{topic}"] = count
        missing = sum(missing_by_topic.values())
        values["imu_missing"] = missing
        for topic, count in missing_by_topic.items():
            values[f"imu_missing_{topic}"] = count
        values["imu_pauses"] = pauses
        values["input_period_ms"] = max(periods) / 1e6 if periods else math.nan
        values["dds_messages_lost"] = sum(self._dds_lost.values())
        for key in (*STREAM_REJECTION_COUNTERS, "gaps", "grid_lost", "grid_lost_to_lag", "time_resets"):
            values[key] = counters[key]
        values["grid_samples_out"] = counters["samples_out"]
        values["windows_out"] = counters["windows_out"]
        cfg = self._stream.config
        values["accel_units"] = cfg.accel_units
        values["gyro_units"] = cfg.gyro_units
        values["accel_magnitude_mps2"] = math.nan if accel_finding is None else accel_finding.value
        values["gyro_max_rad_s"] = math.nan if gyro_finding is None else gyro_finding.value
        timeout_ns = round(self._inputs.no_input_timeout_s * 1e9)
        elsewhere: list[str] = []
        if any(count == 0 for count in by_topic.values()):
            wrong_type, elsewhere = self._topic_hints()
            if wrong_type:
                self._log_once("topic:" + wrong_type[0], wrong_type[0])
                return LEVEL_ERROR, values, wrong_type[0]
        if last is None:
            hint = f"; {elsewhere[0]}" if elsewhere else ""
            return LEVEL_WARN, values, f"no IMU input yet on {values['topics']}{hint}"
        for finding in problems:
            self._log_once(finding.code, finding.message)
        if problems:
            return LEVEL_ERROR, values, problems[0].message
        idle_s = (now - last) / 1e9
        values["seconds_since_last_message"] = idle_s
        if now - last > timeout_ns:
            return LEVEL_WARN, values, f"no IMU input for {idle_s:.1f} s"
        if backlog_ns is not None and backlog_ns > WARN_BACKLOG_S * 1e9:
            return (
                LEVEL_WARN,
                values,
                f"IMU input {backlog_ns / 1e9:.2f} s behind its stamps (a backlog: not keeping up)",
            )
        # Judged over a whole period of flowing input: messages before the last report, one just now.
        flowing = prev_messages > 0 and idle_s * expected_hz < 2.0
        if flowing and rate_shortfall(rate_hz, expected_hz, WARN_RATE_FRACTION):
            return (
                LEVEL_WARN,
                values,
                f"IMU input taken in at {rate_hz:.0f} of {expected_hz:.0f} messages/s sent",
            )
        new_offers = offers - prev_offers
        if new_offers > 0 and (rejected - prev_rejected) > _WARN_REJECTED_FRACTION * new_offers:
            return (
                LEVEL_WARN,
                values,
                f"{rejected - prev_rejected} of {new_offers} IMU samples rejected",
            )
        new_missing = missing - prev_missing
        if new_missing > _WARN_MISSING_FRACTION * (new_missing + messages - prev_messages):
            return (
                LEVEL_WARN,
                values,
                f"{new_missing} IMU messages missing (stamp gaps; queue overflow or lost on the way)",
            )
        return LEVEL_OK, values, "IMU input OK"

    def _log_once(self, key: str, message: str) -> None:
        if key not in self._logged:
            self._logged.add(key)
            self._node.get_logger().error(message)  # type: ignore[no-untyped-call]

    def diagnostic(self, name: str, hardware_id: str) -> DiagnosticStatus:
        """The input ``DiagnosticStatus`` (see :meth:`status`)."""
        level, values, message = self.status()
        return make_status(name, hardware_id, level, message, values)
