"""Offline bag replay: the nodes' processing chains (:mod:`deep_speed_ins.pipeline`) over a bag, as fast as
the machine allows, deterministically and streaming (no rclpy).

:func:`replay_bag` reads the input bag a chunk at a time (:class:`~deep_speed_ins.bags.stream.BagStream`),
decodes the IMU messages of a chunk in one vectorised pass, pushes them as batches into a
:class:`~deep_speed_ins.pipeline.speed.SpeedPipeline` (``speed_mode`` cnn) and an
:class:`~deep_speed_ins.pipeline.odometry.OdometryPipeline` (each with its own IMU stream, as the two nodes
have), and writes what they produce before reading on, so memory stays flat however long the bag is:

* ``/speed`` (``geometry_msgs/TwistWithCovarianceStamped``): one message per window end, byte for byte
  the layout of ``speed_node`` (:mod:`deep_speed_ins.nodes.conversions`), ``frame_id`` = the IMU frame;
* ``/odom`` (``nav_msgs/Odometry``): the rows of the odometry pipeline, the layout of ``ekf_node``;
* with ``include_inputs``, every input topic copied unchanged (except input topics named like an output).

Given speeds: ``replay_bag(..., speeds=...)`` replaces the speed chain (``speed_mode`` cnn, no model
loaded) with a list of :class:`~deep_speed_ins.ekf.filter.SpeedMeasurement` s made elsewhere (the demo's
ground-truth oracle speeds): each is pushed to the odometry pipeline with the chunk whose IMU stamps
reach its ``t_end`` and written to ``/speed``, so the filter applies it exactly when it would apply a
CNN speed of that window. They are for one clock epoch (a bag without clock resets).

Output log times are the header stamps (data time), shifted after each clock reset of a looped bag so
that they keep increasing (the epochs stay in order for readers). Latency model: the speed of the window
ending at ``t_end`` reaches the filter right after the IMU grid sample at ``t_end`` (see the pipeline
module: zero inference latency, which a live run with latency reproduces exactly after each speed's
arrival).

Options: :class:`~deep_speed_ins.replay.options.ReplayOptions`; what happened:
:class:`~deep_speed_ins.replay.summary.ReplaySummary`, with the path length of the estimate and, when the
bag has a ground-truth topic (``ground_truth_topic``, ``/ground_truth/odom`` by default, as the simulator
and the importers write it), the path length of the ground truth, read with the IMU a chunk at a time
(:class:`~deep_speed_ins.metrics.PathLength`).

Input topics: ``imu_topic`` (``sensor_msgs/Imu``) or split ``accel_topic`` and ``gyro_topic``, named or
found automatically (:func:`~deep_speed_ins.replay.topics.find_imu_topics`). Split topics are pushed in
slices of at most :data:`SPLIT_SLICE_S` of stamps (gyro then accel), below the stream's lag bound, so no
grid instant is lost to the order of the two pushes. A backward jump of the stamps (a looped bag) splits
the pushes there, so every speed is held in its own epoch. A chunk's speeds are pushed before its IMU
is processed and wait in the odometry pipeline's hold queue, so every push also spans at most half as
many hops as that queue holds (a 30 Hz IMU among other topics put 130 s, 260 window ends, into one
4096-message chunk of a real ROS 1 bag, and 30 speeds were dropped): offline, no speed is ever dropped.

Determinism: the same input and options give byte-identical outputs (no wall clock, no threads; one
BLAS thread; a window's speed does not depend on the batch it is predicted in).

Input: a rosbag2 bag (mcap or sqlite3) or a ROS 1 ``.bag`` file, whose messages
:class:`~deep_speed_ins.bags.stream.BagStream` converts to ROS 2 CDR as they are read, so a ROS 1 bag gives
byte for byte the outputs of a rosbag2 bag with the same messages. Output is always rosbag2.

Damage: a bag that cannot be opened raises :class:`~deep_speed_ins.errors.BagError`; one damaged
while reading (a corrupt sqlite3 page, a broken mcap chunk) is processed up to the damage and the
summary says where reading stopped (:attr:`ReplaySummary.damage`). ``KeyboardInterrupt`` ends the loop
and the output bag is still closed properly (:attr:`ReplaySummary.interrupted`).
"""

from __future__ import annotations

import bisect
import gc
import itertools
import sys
import time
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.bags.codec import (
    decode_accel_batch,
    decode_gyro_batch,
    decode_imu_batch,
    decode_odometry_batch,
    decode_pressure_batch,
    encode_odometry_batch,
    encode_speed_batch,
    encode_velocity_batch,
)
from deep_speed_ins.bags.messages import MSGTYPE_FLUID_PRESSURE, MSGTYPE_ODOMETRY, MSGTYPE_SPEED, typestore
from deep_speed_ins.bags.stream import BagStream, RawBatch
from deep_speed_ins.bags.writer import BagWriter, bag_files
from deep_speed_ins.ekf.config import SpeedMode
from deep_speed_ins.ekf.records import SpeedMeasurement
from deep_speed_ins.errors import BagError, ConfigError
from deep_speed_ins.imu.epochs import epoch_breaks
from deep_speed_ins.metrics import PathLength
from deep_speed_ins.pipeline.odometry import OdometryBatch, OdometryPipeline
from deep_speed_ins.pipeline.speed import WINDOW_GRAVITY_FRACTION, SpeedPipeline, SpeedPredictor
from deep_speed_ins.replay.options import ReplayOptions
from deep_speed_ins.replay.summary import ReplaySummary
from deep_speed_ins.replay.topics import ImuTopics, find_imu_topics
from deep_speed_ins.units import NS_PER_S

__all__ = ["NEVER_INITIALISED", "NO_IMU", "SPLIT_SLICE_S", "replay_bag"]

IntArray = NDArray[np.int64]
FloatArray = NDArray[np.float64]

NEVER_INITIALISED: Final = "the filter never initialised"
"""How the summary's warning starts when the filter never initialised (``replay`` then exits 3)."""
NO_IMU: Final = "no IMU messages on"
"""How the summary's warning starts when no IMU message was read."""
SPLIT_SLICE_S: Final = 0.5
"""Longest stamp span of one gyro/accel batch pair when the input is split (below the lag bound)."""
_KIND_IMU, _KIND_ACCEL, _KIND_GYRO = 0, 1, 2


# -------------------------------------------------------------------------------------------- replay


class _Collector:
    """Outputs of one chunk: speeds and odometry rows (arrays); the estimate's path length so far."""

    def __init__(self) -> None:
        self.speeds: list[SpeedMeasurement] = []
        self.speed_log_offsets: list[int] = []
        self.odometry: list[OdometryBatch] = []
        self.odometry_log_offsets: list[int] = []
        self.log_offset_ns = 0  # added to data time to make output log times: see _Replayer.segments
        self.path = PathLength()
        self.last_p: FloatArray | None = None

    def add_odometry(self, batch: OdometryBatch) -> None:
        if len(batch) == 0:
            return
        self.odometry.append(batch)
        self.odometry_log_offsets.append(self.log_offset_ns)
        self.path.add(batch.t_ns, batch.position_m)  # a step across a clock reset is not travel
        self.last_p = batch.position_m[-1].copy()


def _speed_arrays(speeds: Sequence[SpeedMeasurement]) -> dict[str, Any]:
    n = len(speeds)
    t = np.fromiter((m.t_end_ns for m in speeds), dtype=np.int64, count=n)
    s = np.fromiter((m.speed_mps for m in speeds), dtype=np.float64, count=n)
    v = np.fromiter((m.variance_mps2 for m in speeds), dtype=np.float64, count=n)

    def part(value: str, variance: str) -> tuple[FloatArray, FloatArray] | None:
        if n == 0 or any(getattr(m, value) is None or getattr(m, variance) is None for m in speeds):
            return None
        return (
            np.fromiter((getattr(m, value) for m in speeds), dtype=np.float64, count=n),
            np.fromiter((getattr(m, variance) for m in speeds), dtype=np.float64, count=n),
        )

    return {
        "t_ns": t,
        "speed_mps": s,
        "variance_mps2": v,
        "horizontal": part("horizontal_mps", "horizontal_variance_mps2"),
        "vertical": part("vertical_mps", "vertical_variance_mps2"),
    }


def _concat_odometry(batches: Sequence[OdometryBatch]) -> OdometryBatch:
    if len(batches) == 1:
        return batches[0]
    return OdometryBatch(
        *(np.concatenate([getattr(b, f.name) for b in batches]) for f in fields(OdometryBatch))
    )


class _Replayer:
    """The replay loop's state (one instance per :func:`replay_bag` call)."""

    def __init__(
        self,
        options: ReplayOptions,
        topics: ImuTopics,
        predictor: SpeedPredictor | None,
        given: Sequence[SpeedMeasurement] | None = None,
        pressure_topic: str | None = None,
    ) -> None:
        self.options = options
        self.topics = topics
        self.pressure_topic = pressure_topic
        stream = options.stream
        ekf = options.ekf_config
        rpy = options.device_to_body_rpy_rad
        self.odometry = OdometryPipeline(
            stream,
            ekf,
            speed_timeout_s=options.speed_timeout_s,
            publish_rate_hz=options.publish_rate_hz,
            device_to_body_rpy_rad=rpy,
        )
        barometer = getattr(predictor, "barometer_correction", None) if pressure_topic else None
        self.speed = (
            None
            if predictor is None
            else SpeedPipeline(stream, predictor, device_to_body_rpy_rad=rpy, barometer_correction=barometer)
        )
        # The chunk's pressure messages not yet pushed: chunk positions (log order), stamps, pascals.
        self.pressure_rows: IntArray = np.zeros(0, dtype=np.int64)
        self.pressure_t_ns: IntArray = np.zeros(0, dtype=np.int64)
        self.pressure_pa: FloatArray = np.zeros(0)
        self.given = None if given is None else sorted(given, key=lambda m: m.t_end_ns)
        self.given_ends = [] if self.given is None else [m.t_end_ns for m in self.given]
        self.given_next = 0
        self.reset_ns = stream.backward_jump_reset_ns
        self.hold_slice_ns = self.odometry.max_held // 2 * stream.hop_ns
        self.slice_ns = min(round(SPLIT_SLICE_S * NS_PER_S), self.hold_slice_ns)
        self.newest_ns = -1
        self.epoch_start_ns = -1
        self.duration_ns = 0
        self.log_offset_ns = 0
        self.frame_id = ""
        self.undecodable: dict[str, int] = {}
        self.imu_messages = 0

    def decode(self, chunk: RawBatch) -> tuple[IntArray, IntArray, FloatArray, IntArray]:
        """IMU messages of a chunk in log order: kind (m,), header stamp (m,), values (m, 6) (split
        topics fill columns 0:3), position in the chunk (m,). Undecodable messages are dropped and
        counted per topic."""
        tp = self.topics
        groups: dict[str, IntArray] = {}
        for name in tp.names:
            found = chunk.rows_of(name)
            if found.shape[0]:
                groups[name] = found
        m = sum(int(rows.shape[0]) for rows in groups.values())
        self.imu_messages += m
        position = np.full(len(chunk), -1, dtype=np.int64)
        kinds = np.empty(m, dtype=np.int64)
        stamps = np.empty(m, dtype=np.int64)
        values = np.zeros((m, 6))
        order = np.empty(m, dtype=np.int64)  # chunk position of each decoded row, for log order
        n = 0
        for topic, rows in groups.items():
            matrix = chunk.matrix(rows)  # equal-length messages: decoded without a copy per message
            raws = matrix if matrix is not None else chunk.raws(rows)
            if topic == tp.imu:
                decoded, kind, width = decode_imu_batch(raws), _KIND_IMU, 6
            elif topic == tp.accel:
                assert tp.accel_type is not None
                decoded, kind, width = decode_accel_batch(raws, tp.accel_type), _KIND_ACCEL, 3
            else:
                assert tp.gyro_type is not None
                decoded, kind, width = decode_gyro_batch(raws, tp.gyro_type), _KIND_GYRO, 3
            if decoded.undecodable:
                self.undecodable[topic] = self.undecodable.get(topic, 0) + decoded.undecodable
            if not self.frame_id and decoded.frame_id:
                self.frame_id = decoded.frame_id
            k = decoded.rows.shape[0]
            kinds[n : n + k] = kind
            stamps[n : n + k] = decoded.t_ns
            values[n : n + k, :width] = decoded.values
            order[n : n + k] = np.asarray(rows, dtype=np.int64)[decoded.rows]
            n += k
        position[order[:n]] = np.arange(n)
        log_order = position[position >= 0]
        return kinds[log_order], stamps[log_order], values[log_order], np.sort(order[:n])

    def take_pressure(self, chunk: RawBatch) -> None:
        """Decode the chunk's pressure messages (when the speed chain corrects with a barometer); they
        are pushed in log order among the IMU messages (:meth:`_run_once`, :meth:`finish_chunk`)."""
        if self.pressure_topic is None or self.speed is None:
            return
        rows = chunk.rows_of(self.pressure_topic)
        if rows.shape[0] == 0:
            return
        decoded = decode_pressure_batch(chunk.raws(rows))
        if decoded.undecodable:
            topic = self.pressure_topic
            self.undecodable[topic] = self.undecodable.get(topic, 0) + decoded.undecodable
        self.pressure_rows = np.asarray(rows, dtype=np.int64)[decoded.rows]
        self.pressure_t_ns = decoded.t_ns
        self.pressure_pa = decoded.values[:, 0]

    def _push_pressure_before(self, position: int) -> None:
        """Push the chunk's pressure messages logged before chunk position ``position``."""
        k = int(np.searchsorted(self.pressure_rows, position))
        if k == 0 or self.speed is None:
            return
        for t, p in zip(self.pressure_t_ns[:k].tolist(), self.pressure_pa[:k].tolist(), strict=True):
            self.speed.push_pressure(t, p)
        self.pressure_rows = self.pressure_rows[k:]
        self.pressure_t_ns = self.pressure_t_ns[k:]
        self.pressure_pa = self.pressure_pa[k:]

    def finish_chunk(self) -> None:
        """Push the pressure logged after the chunk's last IMU message (before the next chunk's IMU)."""
        self._push_pressure_before(2**62)

    def measure_truth(self, chunk: RawBatch, topic: str, truth: PathLength) -> None:
        """Add the chunk's ground-truth positions (``nav_msgs/Odometry`` on ``topic``) to ``truth``;
        undecodable messages are counted per topic, as the IMU's are."""
        rows = chunk.rows_of(topic)
        if rows.shape[0] == 0:
            return
        raws = chunk.raws(rows)
        t_ns, position_m, _ = decode_odometry_batch(raws)
        if t_ns.shape[0] < len(raws):
            self.undecodable[topic] = self.undecodable.get(topic, 0) + len(raws) - int(t_ns.shape[0])
        truth.add(t_ns, position_m)

    def segments(self, stamps: IntArray) -> list[tuple[int, int, int]]:
        """Index ranges ``(a, b, log_offset_ns)`` of the chunk's IMU messages without a backward clock
        jump inside (:func:`~deep_speed_ins.imu.epochs.epoch_breaks`). Tracks the data duration (the
        advance of the newest stamp, summed over epochs) and the output log-time offset: output log
        time = data time + offset, where each clock reset adds the jump (plus one grid period), so that
        the output's log times keep increasing over a looped bag and readers see the epochs in order."""
        m = stamps.shape[0]
        if m == 0:
            return []
        if self.newest_ns < 0:
            self.epoch_start_ns = int(stamps[0])
        breaks, newest = epoch_breaks(stamps, self.newest_ns, self.reset_ns)
        bounds = [0]
        offsets = [self.log_offset_ns]
        period = self.options.stream.period_ns
        for brk in breaks:
            t = int(stamps[brk.first_index])
            self.duration_ns += max(0, brk.previous_newest_ns - self.epoch_start_ns)
            self.log_offset_ns += brk.previous_newest_ns - t + period
            self.epoch_start_ns = t
            if brk.first_index > 0:
                bounds.append(brk.first_index)
                offsets.append(self.log_offset_ns)
            else:
                offsets[0] = self.log_offset_ns
        self.newest_ns = newest
        bounds.append(m)
        return [(a, b, off) for (a, b), off in zip(itertools.pairwise(bounds), offsets, strict=True)]

    def _push(self, kinds: IntArray, stamps: IntArray, values: FloatArray) -> None:
        pipelines: list[SpeedPipeline | OdometryPipeline] = [self.odometry]
        if self.speed is not None:
            pipelines.append(self.speed)
        if not self.topics.split:
            for p in pipelines:
                p.push_imu_batch(stamps, values[:, 0:3], values[:, 3:6])
            return
        accel = kinds == _KIND_ACCEL
        gyro = kinds == _KIND_GYRO
        for p in pipelines:
            p.push_gyro_batch(stamps[gyro], values[gyro, 0:3])
            p.push_accel_batch(stamps[accel], values[accel, 0:3])

    def run_segment(
        self, kinds: IntArray, stamps: IntArray, values: FloatArray, rows: IntArray, out: _Collector
    ) -> None:
        """Push one epoch-consistent run of IMU messages, then process both chains, in slices of at most
        ``slice_ns`` of stamps (split topics: so that neither stream lags the other) or
        ``hold_slice_ns`` (one topic: so that the speeds held for the slice fit the hold queue)."""
        limit_ns = self.slice_ns if self.topics.split else self.hold_slice_ns
        m = stamps.shape[0]
        if not self.topics.split and (m == 0 or int(stamps[-1]) - int(stamps[0]) < limit_ns):
            self._run_once(kinds, stamps, values, rows, out)
            return
        start = 0
        while start < m:
            base = int(stamps[start])
            stop = start + 1
            while stop < m and 0 <= int(stamps[stop]) - base < limit_ns:
                stop += 1
            self._run_once(kinds[start:stop], stamps[start:stop], values[start:stop], rows[start:stop], out)
            start = stop

    def _given_until(self, newest_ns: int) -> list[SpeedMeasurement]:
        """The given speeds not yet pushed whose window ends at or before ``newest_ns``."""
        assert self.given is not None
        stop = bisect.bisect_right(self.given_ends, newest_ns, lo=self.given_next)
        taken = self.given[self.given_next : stop]
        self.given_next = stop
        return taken

    def _run_once(
        self, kinds: IntArray, stamps: IntArray, values: FloatArray, rows: IntArray, out: _Collector
    ) -> None:
        if rows.shape[0] and self.pressure_rows.shape[0]:
            self._push_pressure_before(int(rows[-1]))
        self._push(kinds, stamps, values)
        speeds: list[SpeedMeasurement] = []
        if self.speed is not None:
            speeds = self.speed.process()
        elif self.given is not None and stamps.shape[0]:
            speeds = self._given_until(int(stamps.max()))
        for m in speeds:
            self.odometry.push_speed(m)
        out.speeds.extend(speeds)
        out.speed_log_offsets.extend([out.log_offset_ns] * len(speeds))
        out.add_odometry(self.odometry.process())

    def finish_duration_s(self) -> float:
        total = self.duration_ns
        if self.newest_ns >= 0:
            total += max(0, self.newest_ns - self.epoch_start_ns)
        return total / NS_PER_S


def _progress_bar(total: int, enabled: bool) -> Any:
    if not enabled or not sys.stderr.isatty():
        return None
    from tqdm import tqdm  # noqa: PLC0415  (only for an interactive terminal)

    return tqdm(total=total or None, unit="msg", unit_scale=True, file=sys.stderr, desc="replay", leave=False)


def replay_bag(
    input_path: str | Path,
    output_path: str | Path,
    options: ReplayOptions | None = None,
    *,
    predictor: SpeedPredictor | None = None,
    speeds: Sequence[SpeedMeasurement] | None = None,
    progress: bool = False,
) -> ReplaySummary:
    """Replay ``input_path`` through the pipelines into the new bag ``output_path`` (module docstring).

    ``predictor`` replaces the model file (``speed_mode`` cnn); ``speeds`` replace the speed chain
    altogether (``speed_mode`` cnn, no model; module docstring). ``progress`` shows a tqdm bar on stderr
    when it is a terminal. Raises BagError / ConfigError / ModelFileError for what cannot be started
    (unreadable bag, missing topic, bad model); damage found while reading and Ctrl-C end the replay
    early with a complete, closed output bag (see :class:`ReplaySummary`).
    """
    opts = options if options is not None else ReplayOptions()
    velocity = opts.speed_mode == SpeedMode.VELOCITY.value
    cnn = opts.speed_mode == SpeedMode.CNN.value or velocity  # the speed chain runs
    if speeds is not None and (not cnn or predictor is not None):
        raise ConfigError("given speeds need speed_mode cnn or velocity and no predictor")
    inp, outp = Path(input_path), Path(output_path)
    if outp.exists():
        raise BagError(f"{outp} already exists; not overwriting")
    wall_start = time.perf_counter()
    warnings: list[str] = []
    with BagStream(inp) as probe:
        types = {t.name: t.msgtype for t in probe.topics}
        if probe.salvaged:
            warnings.append(
                f"the bag's metadata or index is unreadable: read its {probe.storage} data file directly"
            )
        unconverted = dict(probe.unconverted)
    bag_files(outp, opts.storage)  # an output name that does not fit the storage fails before the replay
    topics = find_imu_topics(
        types, imu_topic=opts.imu_topic, accel_topic=opts.accel_topic, gyro_topic=opts.gyro_topic
    )
    for name in topics.names:
        if name in unconverted:
            raise BagError(
                f"ROS 1 topic {name} of {inp} holds {unconverted[name]} with a non-standard message "
                "definition (md5sum); it cannot be converted to ROS 2"
            )
    copied: list[str] = []
    if opts.include_inputs:
        known = typestore().types
        for name, kind in sorted(types.items()):
            if name in (opts.speed_topic, opts.velocity_topic, opts.odom_topic):
                warnings.append(f"input topic {name} not copied: the replay writes its own {name}")
            elif kind not in known:
                warnings.append(f"input topic {name} not copied: type {kind} is not a ROS 2 Jazzy type")
            elif name in unconverted:
                warnings.append(f"input topic {name} not copied: its ROS 1 messages do not convert")
            else:
                copied.append(name)
    truth_topic = _ground_truth_topic(opts.ground_truth_topic, types, unconverted, warnings)
    if cnn and predictor is None and speeds is None:
        from deep_speed_ins.speed.inference import SpeedEstimator  # noqa: PLC0415  (the model only when needed)
        from deep_speed_ins.speed.model_file import (  # noqa: PLC0415
            default_model_path,
            default_velocity_model_path,
        )

        default = default_velocity_model_path if velocity else default_model_path
        predictor = SpeedEstimator.load(
            opts.model_path if opts.model_path is not None else default(),
            num_threads=opts.num_threads,
            expected_window_s=opts.stream.window_s,
            expected_rate_hz=opts.stream.rate_hz,
        )
    if velocity and predictor is not None and not bool(getattr(predictor, "provides_velocity", False)):
        raise ConfigError(
            "speed_mode velocity needs a model with the velocity head "
            "(models/velocity_cnn_default.safetensors); this one predicts speeds only"
        )
    pressure_topic = _pressure_topic(opts, types, unconverted, predictor if cnn else None, warnings)
    replayer = _Replayer(opts, topics, predictor if cnn else None, speeds, pressure_topic)
    messages_in: dict[str, int] = {}
    messages_out: dict[str, int] = {}
    final_p: FloatArray | None = None
    out = _Collector()
    truth = PathLength()
    interrupted = False
    reading = set(topics.names) | set(copied) | ({truth_topic} if truth_topic else set())
    reading |= {pressure_topic} if pressure_topic else set()
    with BagStream(inp, topics=reading) as bag, BagWriter(outp, opts.storage) as writer:
        bar = _progress_bar(bag.message_count, progress)
        # The loop makes short-lived objects per message (byte views, index entries) and no reference
        # cycles of its own; left on, the cyclic collector keeps rescanning everything the process
        # holds (numba, the modules): about 13 % of a replay. It runs young generations once per chunk
        # instead (so a stray cycle is still freed) and is restored afterwards.
        gc_was_enabled = gc.isenabled()
        gc.disable()
        try:
            for chunk in bag.batches(opts.chunk_messages):
                gc.collect(1)
                for topic, count in chunk.counts().items():
                    messages_in[topic] = messages_in.get(topic, 0) + count
                kinds, stamps, values, rows = replayer.decode(chunk)
                replayer.take_pressure(chunk)
                if truth_topic is not None:
                    replayer.measure_truth(chunk, truth_topic, truth)
                out.speeds, out.odometry = [], []
                out.speed_log_offsets, out.odometry_log_offsets = [], []
                for a, b, log_offset in replayer.segments(stamps):
                    out.log_offset_ns = log_offset
                    replayer.run_segment(kinds[a:b], stamps[a:b], values[a:b], rows[a:b], out)
                replayer.finish_chunk()
                batches = _output_batches(opts, replayer.frame_id or "imu_link", out)
                for topic, _, t, _ in batches:
                    messages_out[topic] = messages_out.get(topic, 0) + int(np.asarray(t).shape[0])
                for name in copied:
                    rows = chunk.rows_of(name)
                    if rows.shape[0]:
                        kind = chunk.msgtypes[int(chunk.topic_code[rows[0]])]
                        batches.append((name, kind, chunk.log_ns[rows], chunk.raws(rows)))
                        messages_out[name] = messages_out.get(name, 0) + int(rows.shape[0])
                writer.write_raw(batches)
                if out.last_p is not None:
                    final_p = out.last_p
                if bar is not None:
                    bar.update(len(chunk))
        except KeyboardInterrupt:
            interrupted = True
        finally:
            if gc_was_enabled:
                gc.enable()
            if bar is not None:
                bar.close()
        damage = bag.damage
    wall_s = time.perf_counter() - wall_start
    return _summary(
        opts=opts,
        inp=inp,
        outp=outp,
        topics=topics,
        replayer=replayer,
        out=out,
        messages_in=messages_in,
        messages_out=messages_out,
        warnings=warnings,
        final_p=final_p,
        wall_s=wall_s,
        damage=damage,
        interrupted=interrupted,
        truth_topic=truth_topic,
        truth=truth,
    )


def _pressure_topic(
    opts: ReplayOptions,
    types: dict[str, str],
    unconverted: dict[str, str],
    predictor: SpeedPredictor | None,
    warnings: list[str],
) -> str | None:
    """The ``sensor_msgs/FluidPressure`` topic the speed chain reads: only with ``use_barometer`` and a
    model that carries a barometer correction; ``opts.pressure_topic`` (which must then exist and hold
    FluidPressure) or the bag's only FluidPressure topic. A named topic the bag lacks raises BagError."""
    named = opts.pressure_topic
    if named is not None and named not in types:
        raise BagError(f"pressure topic {named} is not in the bag")
    if named is not None and types[named] != MSGTYPE_FLUID_PRESSURE:
        raise BagError(f"pressure topic {named} holds {types[named]}, not {MSGTYPE_FLUID_PRESSURE}")
    if not opts.use_barometer or getattr(predictor, "barometer_correction", None) is None:
        return None
    found = [name for name, kind in sorted(types.items()) if kind == MSGTYPE_FLUID_PRESSURE]
    if named is None and len(found) > 1:
        warnings.append(f"pressure not used: several FluidPressure topics ({', '.join(found)}); name one")
        return None
    topic = named if named is not None else (found[0] if found else None)
    if topic is not None and topic in unconverted:
        warnings.append(f"pressure topic {topic}: its ROS 1 messages do not convert; not used")
        return None
    return topic


def _ground_truth_topic(
    name: str | None, types: dict[str, str], unconverted: dict[str, str], warnings: list[str]
) -> str | None:
    """``name`` when the bag has it as a ``nav_msgs/Odometry`` topic that converts; a warning when it
    holds something else."""
    if name is None or name not in types:
        return None
    if types[name] != MSGTYPE_ODOMETRY:
        warnings.append(
            f"ground-truth topic {name} holds {types[name]}, not {MSGTYPE_ODOMETRY}: not measured"
        )
        return None
    if name in unconverted:
        warnings.append(f"ground-truth topic {name}: its ROS 1 messages do not convert; not measured")
        return None
    return name


def _output_batches(
    opts: ReplayOptions, frame_id: str, out: _Collector
) -> list[tuple[str, str, IntArray, Sequence[bytes | memoryview]]]:
    batches: list[tuple[str, str, IntArray, Sequence[bytes | memoryview]]] = []
    if out.speeds:
        arr = _speed_arrays(out.speeds)
        raws = encode_speed_batch(
            arr["t_ns"],
            arr["speed_mps"],
            arr["variance_mps2"],
            frame_id=frame_id,
            horizontal=arr["horizontal"],
            vertical=arr["vertical"],
        )
        log_ns = arr["t_ns"] + np.asarray(out.speed_log_offsets, dtype=np.int64)
        batches.append((opts.speed_topic, MSGTYPE_SPEED, log_ns, raws))
        carried = [i for i, m in enumerate(out.speeds) if m.velocity is not None]
        if carried:
            vels = [out.speeds[i].velocity for i in carried]
            raws = encode_velocity_batch(
                arr["t_ns"][carried],
                np.stack([v.velocity_body_mps for v in vels if v is not None]),
                np.stack([v.covariance_mps2 for v in vels if v is not None]),
                frame_id=frame_id,
            )
            batches.append((opts.velocity_topic, MSGTYPE_SPEED, log_ns[carried], raws))
    if out.odometry:
        odo = _concat_odometry(out.odometry)
        raws = encode_odometry_batch(
            odo.t_ns,
            odo.position_m,
            odo.orientation_wxyz,
            odo.velocity_body_mps,
            odo.angular_rate_body_rad_s,
            pose_covariance=odo.pose_covariance,
            twist_covariance=odo.twist_covariance,
            frame_id=opts.odom_frame_id,
            child_frame_id=opts.base_frame_id,
        )
        offsets = np.concatenate(
            [
                np.full(len(b), off, dtype=np.int64)
                for b, off in zip(out.odometry, out.odometry_log_offsets, strict=True)
            ]
        )
        batches.append((opts.odom_topic, MSGTYPE_ODOMETRY, odo.t_ns + offsets, raws))
    return batches


_STREAM_REJECTIONS = (
    "rejected_non_finite",
    "rejected_saturated",
    "rejected_malformed",
    "rejected_out_of_order",
    "rejected_duplicate",
)
_EKF_REJECTIONS = (
    "rejected_non_finite",
    "rejected_dt_nonpositive",
    "zupt_rejected_gate",
    "constant_speed_rejected_gate",
    "speed_zupt_rejected_gate",
    "fix_rejected_gate",
    "update_ill_conditioned",
)


def _summary(
    *,
    opts: ReplayOptions,
    inp: Path,
    outp: Path,
    topics: ImuTopics,
    replayer: _Replayer,
    out: _Collector,
    messages_in: dict[str, int],
    messages_out: dict[str, int],
    warnings: list[str],
    final_p: FloatArray | None,
    wall_s: float,
    damage: str | None,
    interrupted: bool,
    truth_topic: str | None,
    truth: PathLength,
) -> ReplaySummary:
    odo = replayer.odometry
    counters = odo.counters
    if replayer.speed is not None:
        counters.update({f"speed_pipeline_{k}": v for k, v in replayer.speed.counters.items()})
    rejected: dict[str, int] = {}
    for topic, n in sorted(replayer.undecodable.items()):
        rejected[f"undecodable {topic}"] = n
    for key in _STREAM_REJECTIONS:
        rejected[f"imu {key.removeprefix('rejected_').replace('_', ' ')}"] = counters[f"stream_{key}"]
    for key in _EKF_REJECTIONS:
        rejected[f"filter {key.replace('_', ' ')}"] = counters.get(f"ekf_{key}", 0)
    for key, value in counters.items():
        if (
            key.startswith("speed_")
            and not key.startswith("speed_pipeline_")
            and key
            not in (
                "speed_applied",
                "speed_held_until_imu_reaches_it",
            )
        ):
            reason = key.removeprefix("speed_").replace("_", " ")
            rejected[f"speed {reason}"] = value
    rejected["speed dropped stale"] = counters["speeds_dropped_stale"]
    rejected["speed dropped overflow"] = counters["speeds_dropped_overflow"]
    rejected["pressure refused"] = counters.get("speed_pipeline_pressure_rejected", 0)
    rejected = {k: v for k, v in rejected.items() if v}
    units = odo.stream.units.problems()
    warnings.extend(f.message for f in units)
    if replayer.imu_messages == 0:
        warnings.append(f"{NO_IMU} {', '.join(topics.names)}")
    elif counters["ekf_initializations"] == 0:
        cause = (
            units[0].message
            if units
            else f"it needs the device still for {opts.ekf_config.init_still_window_s:g} s"
        )
        warnings.append(f"{NEVER_INITIALISED}, no odometry: {cause}")
    refused = counters.get("speed_pipeline_windows_refused_gravity", 0)
    if refused:
        warnings.append(
            f"{refused} window(s) got no speed: their mean accelerometer magnitude is more than "
            f"{WINDOW_GRAVITY_FRACTION:.0%} off gravity (check the accelerometer units)"
        )
    if counters["stream_gaps"]:
        warnings.append(
            f"{counters['stream_gaps']} gap(s) in the IMU longer than {opts.stream.max_gap_s:g} s "
            f"({counters['stream_grid_lost']} grid samples lost)"
        )
    if counters["time_resets"]:
        warnings.append(f"{counters['time_resets']} clock reset(s) (stamps jumped back): filter restarted")
    if counters["fallback_activations"]:
        warnings.append(
            f"speeds stopped {counters['fallback_activations']} time(s) for more than "
            f"{opts.speed_timeout_s:g} s: constant pseudo-speed used "
            f"({counters['fallback_speeds_applied']} updates)"
        )
    if counters["non_finite_resets"]:
        warnings.append(f"the filter state became non-finite {counters['non_finite_resets']} time(s): reset")
    if interrupted:
        warnings.append("interrupted: the output holds what was processed until then")
    if truth.non_finite:
        warnings.append(
            f"{truth.non_finite} ground-truth message(s) on {truth_topic} with a non-finite position: "
            "left out of its path length"
        )
    events = tuple(f"{e.t_ns / NS_PER_S:.3f} s {e.kind}: {e.detail}" for e in odo.pop_events())
    return ReplaySummary(
        input_path=str(inp),
        output_path=str(outp),
        storage=opts.storage,
        speed_mode=opts.speed_mode,
        imu_topics=topics.names,
        duration_s=replayer.finish_duration_s(),
        wall_s=wall_s,
        estimated_path_length_m=out.path.length_m,
        ground_truth_topic=truth_topic,
        ground_truth_path_length_m=truth.length_m if truth_topic is not None else None,
        final_position_m=None
        if final_p is None
        else (float(final_p[0]), float(final_p[1]), float(final_p[2])),
        messages_in=messages_in,
        messages_out=messages_out,
        rejected=rejected,
        warnings=tuple(warnings),
        counters=counters,
        damage=damage,
        interrupted=interrupted,
        events=events,
    )
