"""``ekf_node``: IMU and speed in, ``nav_msgs/Odometry`` out (strapdown error-state EKF with ZUPTs).

Topics (all remappable):

* in ``imu`` (``sensor_msgs/Imu``, SensorDataQoS), or with ``input_mode:=split`` ``accel`` and ``gyro``;
* in ``speed`` (``geometry_msgs/TwistWithCovarianceStamped`` from ``speed_node``; only with
  ``speed_mode:=cnn``);
* in ``velocity`` (``geometry_msgs/TwistWithCovarianceStamped`` from ``speed_node`` with a model that has
  the velocity head: the window's mean velocity in the IMU frame at its end, 3 x 3 covariance; only with
  ``speed_mode:=velocity``);
* out ``odom`` (``nav_msgs/Odometry``, depth 50): one message per IMU grid sample (or the grid decimated
  to ``publish_rate_hz``), ``frame_id`` ``odom_frame_id``, ``child_frame_id`` ``base_frame_id``, REP-103
  covariances; optionally ``/tf`` ``odom -> base_link`` (``publish_tf``, needs ``tf2_ros``);
* out ``/diagnostics`` about once a second.

``speed_mode``: ``cnn`` applies the received window speeds (late ones by rollback inside the filter);
``velocity`` the received window velocities (a learned direction of motion; same timing rules);
``constant`` applies the pedestrian pseudo-speed ``constant_speed_mps`` inside the filter; ``none`` is
pure INS with ZUPTs. In ``cnn`` mode, when no speed arrives for ``speed_timeout_s`` of IMU time, the node
falls back to the constant pseudo-speed (the same window-speed measurement, at every hop while not
still), reports WARN in diagnostics, and returns to the CNN speeds as soon as one arrives.

A backward jump of the IMU stamps beyond ``backward_jump_reset_s`` (a looped bag) resets the stream and
the filter and is logged and counted; a forward jump is a gap (the stream restarts its windows, the
filter inflates its covariance). This module never imports torch.

The node is a shell: everything above except the ROS plumbing is
:class:`~deep_speed_ins.pipeline.odometry.OdometryPipeline`, the code ``deep-speed-ins replay`` runs offline.
A speed received before the filter reached its window end waits in the pipeline and is applied right
after the sample at that end, one received later is applied by the filter's rollback.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

from geometry_msgs.msg import TwistWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node

from deep_speed_ins.ekf import compiled
from deep_speed_ins.ekf.config import SpeedMode
from deep_speed_ins.errors import ConfigError
from deep_speed_ins.nodes.conversions import (
    estimate_to_odometry,
    estimate_to_transform,
    speed_msg_to_measurement,
    velocity_msg_to_measurement,
)
from deep_speed_ins.nodes.diagnostics import (
    LEVEL_ERROR,
    LEVEL_OK,
    LEVEL_WARN,
    LatencyStats,
)
from deep_speed_ins.nodes.imu_input import ImuInput
from deep_speed_ins.nodes.node_main import run_node, send, start_diagnostics
from deep_speed_ins.nodes.parameters import EKF_NODE_SPECS, declare_and_read, ekf_node_parameters
from deep_speed_ins.pipeline.odometry import OdometryPipeline, warm_up

_REPORTED_FILTER_COUNTERS = (
    "zupts",
    "gaps",
    "speed_in",
    "speed_applied",
    "speed_rejected_gate",
    "speed_rejected_non_finite",
    "speed_rejected_invalid",
    "speed_misaligned",
    "speed_no_clone",
    "speed_too_late",
    "speed_held",
    "speed_not_initialized",
    "speed_near_zero",
    "velocity_in",
    "velocity_applied",
    "velocity_rejected_gate",
    "velocity_rejected_non_finite",
    "velocity_rejected_invalid",
    "velocity_too_late",
    "constant_speed_applied",
    "rejected_non_finite",
    "rejected_dt_nonpositive",
    "rollbacks",
    "initializations",
)


def _make_tf_broadcaster(node: Node) -> Any:
    try:
        from tf2_ros import TransformBroadcaster  # noqa: PLC0415  (optional: absent on the pip path)
    except ImportError as err:
        raise ConfigError(
            "publish_tf is true but tf2_ros is not importable (the pip path has no tf2_ros); "
            "install ROS 2 tf2_ros or set publish_tf:=false"
        ) from err
    return TransformBroadcaster(node)


class EkfNode(Node):
    """The EKF node (module docstring). ``node_kwargs`` go to ``rclpy.node.Node``.

    Raises ConfigError for bad parameters or ``publish_tf`` without tf2_ros.
    """

    def __init__(self, node_name: str = "ekf_node", **node_kwargs: Any) -> None:
        super().__init__(node_name, **node_kwargs)
        self._log = self.get_logger()  # type: ignore[no-untyped-call]  # rclpy is not annotated
        params = ekf_node_parameters(declare_and_read(self, EKF_NODE_SPECS))
        self._params = params
        self._tf = _make_tf_broadcaster(self) if params.node.publish_tf else None
        warm_up(params.stream, params.ekf)  # load the filter's kernels before the first IMU message
        self._pipeline = OdometryPipeline(
            params.stream,
            params.ekf,
            speed_timeout_s=params.node.speed_timeout_s,
            publish_rate_hz=params.node.publish_rate_hz,
            device_to_body_rpy_rad=params.inputs.device_to_body_rpy_rad,
        )
        self._mode = params.ekf.speed_mode
        self._window_ns = params.stream.window_ns
        self._odom_published = 0
        self._speed_msgs_in = 0
        self._speed_errors = 0
        self._latency = LatencyStats()  # node clock at publishing minus the IMU stamp of the row
        self._processing = LatencyStats()  # from the IMU message's arrival to publishing

        filter_group = MutuallyExclusiveCallbackGroup()  # type: ignore[no-untyped-call]
        self._odom_pub = self.create_publisher(Odometry, "odom", 50)
        self._odom_msg = Odometry()  # filled and published for every row (publish serialises at once)
        self._input = ImuInput(
            self,
            params.inputs,
            self._pipeline,
            callback_group=filter_group,
            on_output=self._on_stream_output,
            on_time_reset=self._on_time_reset,
        )
        topic = {SpeedMode.CNN: "speed", SpeedMode.VELOCITY: "velocity"}.get(self._mode)
        if topic is not None:
            self.create_subscription(
                TwistWithCovarianceStamped, topic, self._on_speed, 50, callback_group=filter_group
            )
        period_s = params.inputs.diagnostics_period_s
        start_diagnostics(self, self._input, "filter", self._filter_status, period_s)
        speeds = f" from {self.resolve_topic_name(topic)}" if topic is not None else ""
        rate = (
            f"{params.node.publish_rate_hz:g} Hz" if params.node.publish_rate_hz > 0 else "every grid sample"
        )
        self._log.info(
            f"{self._input.describe()}; speed_mode {self._mode.value}{speeds}; odom "
            f"{params.node.odom_frame_id} -> {params.node.base_frame_id} on "
            f"{self.resolve_topic_name('odom')} at {rate}, tf {'on' if self._tf is not None else 'off'}; "
            f"filter kernels {compiled.BACKEND} ({compiled.BACKEND_REASON})"
        )

    # ------------------------------------------------------------------------------------------ filter

    def _send(self, publish: Callable[[Any], None], msg: Any) -> None:
        send(self, publish, msg)

    def _log_events(self) -> None:
        """Log what the pipeline reported (fallback on/off, non-finite resets; clock resets are logged by
        :meth:`_on_time_reset`)."""
        for event in self._pipeline.pop_events():
            if event.kind in ("fallback_on", "non_finite_reset"):
                (self._log.warning if event.kind == "fallback_on" else self._log.error)(event.detail)
            elif event.kind == "fallback_off":
                self._log.info(event.detail)

    def _on_time_reset(self) -> None:
        """The IMU clock jumped back (looped bag): the pipeline restarts the filter at the next sample."""
        self._log.warning("IMU stamps jumped backward (clock reset, e.g. a looped bag): filter reset")

    def _on_stream_output(self, arrival_ns: int) -> None:
        """Run the pipeline over what the last IMU message produced and publish (under the input lock)."""
        rows = self._pipeline.process()
        frame, child = self._params.node.odom_frame_id, self._params.node.base_frame_id
        for estimate in rows.rows():
            self._send(self._odom_pub.publish, estimate_to_odometry(estimate, frame, child, self._odom_msg))
            if self._tf is not None:
                self._send(self._tf.sendTransform, estimate_to_transform(estimate, frame, child))
            self._odom_published += 1
            self._processing.add((time.monotonic_ns() - arrival_ns) / 1e6)
            clock_ns = int(self.get_clock().now().nanoseconds)
            if clock_ns > 0:  # sim time is 0 until /clock arrives
                self._latency.add((clock_ns - estimate.t_ns) / 1e6)
        self._log_events()

    def _on_speed(self, msg: TwistWithCovarianceStamped) -> None:
        with self._input.lock:
            self._speed_msgs_in += 1
            try:
                if self._mode is SpeedMode.VELOCITY:
                    self._pipeline.push_speed(velocity_msg_to_measurement(msg, self._window_ns))
                else:
                    self._pipeline.push_speed(speed_msg_to_measurement(msg, self._window_ns))
            except Exception as err:  # never die on data: count, log, go on
                self._speed_errors += 1
                self._log.error(f"speed message could not be used: {err}")
                return
            self._log_events()

    # ------------------------------------------------------------------------------------- diagnostics

    def _filter_status(self) -> tuple[int, dict[str, object], str]:
        with self._input.lock:
            pipe = self._pipeline
            counters = pipe.counters
            nis = pipe.ekf.nis_summary()
            initialized = pipe.ekf.initialized
            t_ns = pipe.ekf.t_ns
            fallback = pipe.fallback_active
            speed_age_s = pipe.last_speed_age_s if initialized else math.nan
            held = pipe.held_speeds
            units_problems = pipe.stream.units.problems()
        non_finite_resets = counters["non_finite_resets"]
        values: dict[str, object] = {
            "speed_mode": self._mode.value,
            "filter_kernels": compiled.BACKEND,
            "initialized": initialized,
            "fallback_active": fallback,
            "fallback_entries": counters["fallback_activations"],
            "fallback_speeds_applied": counters["fallback_speeds_applied"],
            "speed_age_s": speed_age_s,
            "speed_messages_in": self._speed_msgs_in,
            "speed_message_errors": self._speed_errors,
            "speeds_waiting_for_imu": held,
            "speeds_dropped_stale": counters["speeds_dropped_stale"],
            "speeds_rejected_duplicate": counters["speeds_rejected_duplicate"],
            "odom_published": self._odom_published,
            "time_resets": counters["time_resets"],
            "non_finite_resets": non_finite_resets,
            **self._latency.summary("odom_latency"),
            **self._processing.summary("odom_processing"),
        }
        for key in _REPORTED_FILTER_COUNTERS:
            values[f"filter_{key}"] = counters.get(f"ekf_{key}", 0)
        for kind, summary in nis.items():
            values[f"nis_{kind}_mean"] = summary["mean_nis"]
            values[f"nis_{kind}_count"] = int(summary["count"])
        if initialized:
            values["filter_time_ns"] = t_ns
        if not initialized:
            if units_problems:
                return LEVEL_ERROR, values, f"not initialised: {units_problems[0].message}"
            return LEVEL_WARN, values, "not initialised: hold the device still for initialisation"
        if fallback:
            return (
                LEVEL_WARN,
                values,
                f"degraded: no speed for {speed_age_s:.1f} s, constant pseudo-speed in use",
            )
        if non_finite_resets:
            return (
                LEVEL_ERROR,
                values,
                f"filter was reset {non_finite_resets} time(s) (non-finite)",
            )
        return LEVEL_OK, values, f"tracking ({self._mode.value} speed)"


def main(args: list[str] | None = None) -> None:
    """Entry point (``ros2 run deep_speed_ins ekf_node``, ``python -m deep_speed_ins.nodes.ekf_node``)."""
    run_node(EkfNode, "ekf_node", num_threads=1, args=args)


if __name__ == "__main__":
    main()
