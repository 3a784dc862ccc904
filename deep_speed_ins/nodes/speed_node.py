"""``speed_node``: IMU windows in, CNN speed out (``geometry_msgs/TwistWithCovarianceStamped`` on ``speed``).

Topics (all remappable):

* in ``imu`` (``sensor_msgs/Imu``, SensorDataQoS), or with ``input_mode:=split`` ``accel`` and ``gyro``;
* in ``pressure`` (``sensor_msgs/FluidPressure``, Pa, SensorDataQoS), only when the model file carries a
  barometer correction and ``use_barometer`` is true: climbing windows get corrected speeds
  (:class:`~deep_speed_ins.speed.barometer_correction.BarometerCorrection`);
* out ``speed`` (reliable, depth 10): one message per window end, every ``hop_s`` of IMU time (mapping in
  :mod:`deep_speed_ins.nodes.conversions`), ``header.stamp`` = window end, ``frame_id`` = IMU frame;
* out ``/diagnostics`` about once a second.

Threads: the IMU callbacks (a SingleThreadedExecutor, with the diagnostics timer) only feed the stream
core and queue complete windows, then wake the inference thread (a plain thread of this node), which runs
the model on all queued windows as one batch and publishes; so IMU intake never waits for inference (numpy
releases the GIL in its matrix products). rclpy's MultiThreadedExecutor is not used: in rclpy 7.1 it re-yields
queued tasks while its spin thread holds the GIL and was measured starving the intake. When inference
falls behind, at most ``max_pending_windows`` wait; older ones are dropped and counted.

Start-up refuses (one line on stderr, exit status 2) bad parameters and a model whose window length or
rate differs from the shared ``window_s`` / ``rate_hz``.

The node is a shell around :class:`~deep_speed_ins.pipeline.speed.SpeedPipeline` (the code ``deep-speed-ins
replay`` runs offline): the intake takes its windows, the inference thread has it predict them. A model
output that is not finite is not published (counted as ``speeds_non_finite``), nor is a speed of a window
whose gravity is far off (``windows_refused_gravity``, WARN: input in the wrong units). The IMU input's
diagnostic judges the units from the first seconds (ERROR with the parameter to set).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
from geometry_msgs.msg import TwistWithCovarianceStamped
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import FluidPressure

from deep_speed_ins.imu.stream import ImuWindow
from deep_speed_ins.nodes.conversions import (
    pressure_msg_to_sample,
    speed_measurement_to_msg,
    velocity_measurement_to_msg,
)
from deep_speed_ins.nodes.diagnostics import (
    LEVEL_ERROR,
    LEVEL_OK,
    LEVEL_WARN,
    LatencyStats,
)
from deep_speed_ins.nodes.imu_input import ImuInput, sensor_qos
from deep_speed_ins.nodes.node_main import run_node, send, start_diagnostics
from deep_speed_ins.nodes.parameters import SPEED_NODE_SPECS, declare_and_read, speed_node_parameters
from deep_speed_ins.pipeline.speed import WINDOW_GRAVITY_FRACTION, SpeedPipeline
from deep_speed_ins.speed.inference import SpeedEstimator
from deep_speed_ins.speed.model_file import default_model_path


class _Queued:
    """A window waiting for inference, with the IMU frame and the arrival time of its last sample."""

    __slots__ = ("arrival_ns", "frame_id", "window")

    def __init__(self, window: ImuWindow, frame_id: str, arrival_ns: int) -> None:
        self.window = window
        self.frame_id = frame_id
        self.arrival_ns = arrival_ns


class SpeedNode(Node):
    """The speed node (module docstring). ``node_kwargs`` go to ``rclpy.node.Node``.

    Raises ConfigError (bad parameters) or ModelFileError (missing, corrupt or mismatching model).
    """

    def __init__(self, node_name: str = "speed_node", **node_kwargs: Any) -> None:
        super().__init__(node_name, **node_kwargs)
        self._log = self.get_logger()  # type: ignore[no-untyped-call]  # rclpy is not annotated
        params = speed_node_parameters(declare_and_read(self, SPEED_NODE_SPECS))
        self._params = params
        stream_cfg = params.stream
        model_path = params.node.model_path or str(default_model_path())
        self._estimator = SpeedEstimator.load(
            model_path,
            num_threads=params.node.num_threads,
            expected_window_s=stream_cfg.window_s,
            expected_rate_hz=stream_cfg.rate_hz,
        )
        self._model_path = model_path
        # One inference now: the first call touches every weight page and BLAS's buffers, which would
        # otherwise delay the first speeds on a busy machine.
        self._estimator.predict(np.zeros((1, self._estimator.window_samples, 6), dtype=np.float32))
        barometer = self._estimator.barometer_correction if params.node.use_barometer else None
        self._pipeline = SpeedPipeline(
            stream_cfg,
            self._estimator,
            device_to_body_rpy_rad=params.inputs.device_to_body_rpy_rad,
            barometer_correction=barometer,
        )
        self._pending: deque[_Queued] = deque()
        self._pending_lock = threading.Lock()
        self._windows_dropped = 0
        self._windows_dropped_reset = 0
        self._speeds_published = 0
        self._inference_errors = 0
        self._errors_reported = 0
        self._dropped_reported = 0
        self._last_window_end_ns: int | None = None
        self._latency = LatencyStats()  # from the window's last IMU message's arrival to publishing
        self._speed_latency = LatencyStats()  # node clock at publishing minus the window end
        self._model_time = LatencyStats()

        intake_group = MutuallyExclusiveCallbackGroup()  # type: ignore[no-untyped-call]
        self._speed_pub = self.create_publisher(TwistWithCovarianceStamped, "speed", 10)
        self._provides_velocity = bool(getattr(self._estimator, "provides_velocity", False))
        self._velocity_pub = (
            self.create_publisher(TwistWithCovarianceStamped, "velocity", 10)
            if self._provides_velocity
            else None
        )
        self._velocities_published = 0
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._inference_thread = threading.Thread(
            target=self._inference_loop, name="speed_inference", daemon=True
        )
        self._inference_thread.start()
        self._input = ImuInput(
            self,
            params.inputs,
            self._pipeline,
            callback_group=intake_group,
            on_output=self._on_stream_output,
            on_time_reset=self._on_time_reset,
        )
        self._uses_barometer = barometer is not None
        if barometer is not None:  # in the intake's group: the pipeline takes pressure and IMU in one thread
            self.create_subscription(
                FluidPressure,
                "pressure",
                self._on_pressure,
                sensor_qos(params.inputs.imu_queue_depth),
                callback_group=intake_group,
            )
        period_s = params.inputs.diagnostics_period_s
        start_diagnostics(self, self._input, "speed inference", self._inference_status, period_s)
        components = "yes" if self._estimator.provides_components else "no"
        self._log.info(
            f"{self._input.describe()}; model {model_path} ({self._estimator.architecture}, components "
            f"{components}); speed every {stream_cfg.hop_s:g} s on {self.resolve_topic_name('speed')}"
            + (f", velocity on {self.resolve_topic_name('velocity')}" if self._provides_velocity else "")
            + (f"; barometer on {self.resolve_topic_name('pressure')}" if self._uses_barometer else "")
        )
        self._refused_reported = 0

    # ------------------------------------------------------------------------------------------ intake

    def _send(self, publish: Callable[[Any], None], msg: Any) -> None:
        send(self, publish, msg)

    def _on_stream_output(self, arrival_ns: int) -> None:
        """Queue the windows the last IMU message completed (called under the input lock)."""
        windows = self._pipeline.take_windows()
        if not windows:
            return
        frame_id = self._input.frame_id
        with self._pending_lock:
            for window in windows:
                if len(self._pending) >= self._params.node.max_pending_windows:
                    self._pending.popleft()
                    self._windows_dropped += 1
                self._pending.append(_Queued(window, frame_id, arrival_ns))
        self._wake.set()

    def _on_pressure(self, msg: FluidPressure) -> None:
        """One barometer reading (refused and counted by the pipeline when bad)."""
        t_ns, pressure_pa = pressure_msg_to_sample(msg)
        with self._input.lock:
            self._pipeline.push_pressure(t_ns, pressure_pa)

    def _on_time_reset(self) -> None:
        """The IMU clock jumped back (looped bag): drop the windows of the old epoch."""
        with self._pending_lock:
            self._windows_dropped_reset += len(self._pending)
            self._pending.clear()
        self._log.warning("IMU stamps jumped backward (clock reset, e.g. a looped bag): stream reset")

    # --------------------------------------------------------------------------------------- inference

    def _inference_loop(self) -> None:
        """The inference thread: wait for queued windows, predict and publish them, until stopped."""
        while not self._stopping.is_set():
            if self._wake.wait(timeout=0.1):
                self._wake.clear()
                self._run_inference()

    def destroy_node(self) -> None:
        """Stop the inference thread (it finishes the batch it is running), then destroy the node."""
        self._stopping.set()
        self._wake.set()
        self._inference_thread.join(timeout=2.0)
        super().destroy_node()  # type: ignore[no-untyped-call]

    def _run_inference(self) -> None:
        """Run the model on every queued window (one batch at a time) and publish the speeds."""
        while True:
            with self._pending_lock:
                batch = list(self._pending)
                self._pending.clear()
            if not batch:
                return
            start_ns = time.monotonic_ns()
            try:
                speeds = self._pipeline.predict([q.window for q in batch])
            except Exception as err:  # never die on data: count, log, go on
                self._inference_errors += 1
                self._log.error(f"inference failed on {len(batch)} window(s): {err}")
                continue
            self._model_time.add((time.monotonic_ns() - start_ns) / 1e6)
            queued_by_end = {q.window.t_end_ns: q for q in batch}
            for measurement in speeds:
                queued = queued_by_end[measurement.t_end_ns]
                self._send(self._speed_pub.publish, speed_measurement_to_msg(measurement, queued.frame_id))
                self._speeds_published += 1
                if self._velocity_pub is not None and measurement.velocity is not None:
                    msg = velocity_measurement_to_msg(measurement.velocity, queued.frame_id)
                    self._send(self._velocity_pub.publish, msg)
                    self._velocities_published += 1
                self._last_window_end_ns = measurement.t_end_ns
                self._latency.add((time.monotonic_ns() - queued.arrival_ns) / 1e6)
                clock_ns = int(self.get_clock().now().nanoseconds)
                if clock_ns > 0:  # sim time is 0 until /clock arrives
                    self._speed_latency.add((clock_ns - measurement.t_end_ns) / 1e6)

    # ------------------------------------------------------------------------------------- diagnostics

    def _inference_status(self) -> tuple[int, dict[str, object], str]:
        with self._pending_lock:
            pending = len(self._pending)
        counters = self._pipeline.counters
        refused = counters["windows_refused_gravity"]
        values: dict[str, object] = {
            "model_path": self._model_path,
            "architecture": self._estimator.architecture,
            "provides_components": self._estimator.provides_components,
            "speeds_published": self._speeds_published,
            "provides_velocity": self._provides_velocity,
            "velocities_published": self._velocities_published,
            "velocities_invalid": counters["velocities_invalid"],
            "speed_subscribers": self._speed_pub.get_subscription_count(),
            "windows_pending": pending,
            "windows_dropped_backlog": self._windows_dropped,
            "windows_dropped_time_reset": self._windows_dropped_reset,
            "inference_errors": self._inference_errors,
            "speeds_non_finite": counters["speeds_non_finite"],
            "windows_refused_gravity": refused,
            "uses_barometer": self._uses_barometer,
            "pressure_in": counters["pressure_in"],
            "pressure_rejected": counters["pressure_rejected"],
            "speeds_barometer_corrected": counters["speeds_barometer_corrected"],
            **self._latency.summary("inference_latency"),
            **self._speed_latency.summary("speed_latency"),
            **self._model_time.summary("model_time"),
        }
        if self._last_window_end_ns is not None:
            values["last_window_end_ns"] = self._last_window_end_ns
        errors, self._errors_reported = self._inference_errors - self._errors_reported, self._inference_errors
        dropped, self._dropped_reported = (
            self._windows_dropped - self._dropped_reported,
            self._windows_dropped,
        )
        new_refused, self._refused_reported = refused - self._refused_reported, refused
        if errors > 0:
            return LEVEL_ERROR, values, f"inference failed {errors} time(s)"
        if new_refused > 0:
            message = (
                f"{new_refused} window(s) not used: their mean accelerometer magnitude is more than "
                f"{WINDOW_GRAVITY_FRACTION:.0%} off gravity (check accel_units); no speed published for them"
            )
            return LEVEL_WARN, values, message
        if dropped > 0:
            return LEVEL_WARN, values, f"inference behind, {dropped} window(s) dropped"
        return LEVEL_OK, values, f"{self._speeds_published} speeds published"


def main(args: list[str] | None = None) -> None:
    """Entry point (``ros2 run deep_speed_ins speed_node``, ``python -m deep_speed_ins.nodes.speed_node``)."""
    run_node(SpeedNode, "speed_node", num_threads=1, args=args)


if __name__ == "__main__":
    main()
