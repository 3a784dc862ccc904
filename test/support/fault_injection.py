"""Seeded fault injection for the fault-tolerance suite (numpy only, no rclpy).

:func:`inject_faults` takes a clean simulated recording (:func:`deep_speed_ins.sim.simulator.simulate`) and
returns the IMU message stream and the speed message stream a faulty phone and a faulty speed source
would deliver, in delivery order, each message tagged with the fault it carries, together with the
**exact** final value of every counter the pipeline keeps for those faults. The expectation is derived
from the injected faults and the counting rules documented in :mod:`deep_speed_ins.imu.stream` and
:meth:`deep_speed_ins.pipeline.odometry.OdometryPipeline.push_speed`, never by running the pipeline.

IMU fault classes (each message carries at most one stamp/value fault; faults are at least
``separation`` messages apart and from a gap, so each has one unambiguous effect):

* ``non_finite``: one gyro or accel component NaN, +Inf or -Inf -> ``rejected_non_finite``.
* ``saturated``: one component exactly at the sensor's clip level (``+-accel_clip_mps2`` or
  ``+-gyro_clip_rad_s``, at or beyond the stream's saturation limits) -> ``rejected_saturated``.
* ``duplicate``: a message delivered twice in a row (same stamp, same values) -> the second copy is
  ``rejected_duplicate``.
* ``out_of_order``: two neighbouring messages delivered swapped -> the later-delivered, earlier-stamped
  one is ``rejected_out_of_order`` (25 ms behind at 40 Hz, far below ``backward_jump_reset_s``).
* gaps: every sample in ``gap_count`` intervals of ``gap_min_s`` .. ``gap_max_s`` (both ends included,
  the rest log-uniform) removed, a forward jump of the stamps -> ``gaps``, ``grid_lost`` (and a filter
  gap each).
* orientation (independent of the above, any message): the orientation quaternion and covariance all
  zero, or garbage (huge, NaN, Inf). The filter never reads them, so they change nothing and no counter.

Rejected samples are dropped like missing ones; the generator keeps them apart (``separation`` >= 2),
so no removal makes two accepted samples more than ``max_gap_s`` apart and the grid and windows follow
from the gaps alone. Grid counters (``samples_out``, ``grid_lost``, ``gaps``, ``windows_out``) are
computed from the accepted stamps with the stream's documented rules.

Speed fault classes (messages for the windows the speed node would produce, values from the truth):

* ``non_finite``: one of the six numbers (total, horizontal, vertical speed or variance; round robin,
  the components' variances first) NaN/+-Inf -> ``speed_non_finite`` (never held, never applied).
* ``duplicate``: delivered twice in a row -> ``speeds_rejected_duplicate``.
* ``out_of_order``: two neighbours delivered swapped: tolerated, the late one is applied by the
  filter's rollback (no counter; the final state equals in-order delivery).

Each speed is delivered after the first IMU message (in delivery order) stamped at or after its window
end plus ``speed_latency_s`` (:attr:`SpeedMessages.deliver_after`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.errors import ConfigError
from deep_speed_ins.imu.config import ImuStreamConfig
from deep_speed_ins.sim.simulator import SimRecording
from deep_speed_ins.units import NS_PER_S

__all__ = [
    "FAULT_CLEAN",
    "FAULT_DUPLICATE",
    "FAULT_NAMES",
    "FAULT_NON_FINITE",
    "FAULT_OUT_OF_ORDER",
    "FAULT_SATURATED",
    "ORIENTATION_GARBAGE",
    "ORIENTATION_NONE",
    "ORIENTATION_ZERO",
    "ExpectedCounters",
    "FaultConfig",
    "FaultedStreams",
    "ImuMessages",
    "SpeedMessages",
    "expected_grid",
    "inject_faults",
]

IntArray = NDArray[np.int64]
FloatArray = NDArray[np.float64]
TagArray = NDArray[np.int8]

FAULT_CLEAN: Final = 0
FAULT_NON_FINITE: Final = 1
FAULT_SATURATED: Final = 2
FAULT_DUPLICATE: Final = 3
FAULT_OUT_OF_ORDER: Final = 4
FAULT_NAMES: Final[tuple[str, ...]] = ("clean", "non_finite", "saturated", "duplicate", "out_of_order")
"""Names of the fault tags, by tag value."""

ORIENTATION_NONE: Final = 0  # identity, orientation_covariance[0] = -1 (REP-145: no orientation)
ORIENTATION_ZERO: Final = 1  # quaternion and covariance all zero
ORIENTATION_GARBAGE: Final = 2  # huge, NaN and Inf numbers

_STANDARD_G: Final = 9.80665


def _rate(name: str, value: float) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 0.2:
        raise ConfigError(f"FaultConfig.{name} must be a fraction in [0, 0.2], got {value!r}")


@dataclass(frozen=True)
class FaultConfig:
    """The fault mix (defaults: the rates of issue #8). Rates are fractions of the clean messages."""

    seed: int = 0
    imu_non_finite_rate: float = 0.01
    imu_duplicate_rate: float = 0.0025
    imu_out_of_order_rate: float = 0.0025
    imu_saturated_rate: float = 0.001
    orientation_zero_rate: float = 0.01
    orientation_garbage_rate: float = 0.01
    gap_count: int = 5
    gap_min_s: float = 0.2
    gap_max_s: float = 10.0
    gap_spacing_s: float = 8.0
    clean_start_s: float = 4.0
    separation: int = 3
    accel_clip_mps2: float = 16.0 * _STANDARD_G
    gyro_clip_rad_s: float = math.radians(2000.0)
    speed_non_finite_rate: float = 0.01
    speed_duplicate_rate: float = 0.0025
    speed_out_of_order_rate: float = 0.0025
    speed_latency_s: float = 0.15
    speed_sigma_mps: float = 0.1

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"FaultConfig.seed must be an int >= 0, got {self.seed!r}")
        for name in (
            "imu_non_finite_rate",
            "imu_duplicate_rate",
            "imu_out_of_order_rate",
            "imu_saturated_rate",
            "orientation_zero_rate",
            "orientation_garbage_rate",
            "speed_non_finite_rate",
            "speed_duplicate_rate",
            "speed_out_of_order_rate",
        ):
            _rate(name, getattr(self, name))
        if isinstance(self.gap_count, bool) or not isinstance(self.gap_count, int) or self.gap_count < 0:
            raise ConfigError(f"FaultConfig.gap_count must be an int >= 0, got {self.gap_count!r}")
        if not 0.0 < self.gap_min_s <= self.gap_max_s <= 3600.0:
            raise ConfigError(
                "FaultConfig needs 0 < gap_min_s <= gap_max_s <= 3600, "
                f"got {self.gap_min_s}, {self.gap_max_s}"
            )
        for name in (
            "gap_spacing_s",
            "clean_start_s",
            "accel_clip_mps2",
            "gyro_clip_rad_s",
            "speed_latency_s",
            "speed_sigma_mps",
        ):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                raise ConfigError(f"FaultConfig.{name} must be positive and finite, got {value!r}")
        if isinstance(self.separation, bool) or not isinstance(self.separation, int) or self.separation < 2:
            raise ConfigError(f"FaultConfig.separation must be an int >= 2, got {self.separation!r}")


@dataclass(frozen=True, eq=False)
class ImuMessages:
    """``sensor_msgs/Imu`` messages in delivery order, ``n`` of them.

    t_ns (n,) header stamps, gyro_rad_s (n, 3), accel_mps2 (n, 3), orientation_wxyz (n, 4),
    orientation_covariance (n, 9), fault (n,) tags (``FAULT_*``), orientation_fault (n,)
    (``ORIENTATION_*``), source (n,) index of the recording sample each message carries.
    """

    t_ns: IntArray
    gyro_rad_s: FloatArray
    accel_mps2: FloatArray
    orientation_wxyz: FloatArray
    orientation_covariance: FloatArray
    fault: TagArray
    orientation_fault: TagArray
    source: IntArray

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    def count(self, tag: int) -> int:
        """Messages carrying fault ``tag``."""
        return int(np.count_nonzero(self.fault == tag))


@dataclass(frozen=True, eq=False)
class SpeedMessages:
    """Speed messages (``TwistWithCovarianceStamped`` layout) in delivery order, ``m`` of them.

    t_end_ns (m,), speed_mps (m, 3) ``[total, horizontal, vertical]`` (``linear.x/y/z``), variance_mps2
    (m, 3) (``covariance[0]``, ``[7]``, ``[14]``), fault (m,) tags, deliver_after (m,) non-decreasing
    index into the IMU messages after which each is delivered.
    """

    t_end_ns: IntArray
    speed_mps: FloatArray
    variance_mps2: FloatArray
    fault: TagArray
    deliver_after: IntArray

    def __len__(self) -> int:
        return int(self.t_end_ns.shape[0])

    def count(self, tag: int) -> int:
        """Messages carrying fault ``tag``."""
        return int(np.count_nonzero(self.fault == tag))


@dataclass(frozen=True)
class ExpectedCounters:
    """Final counter values the faults imply (names as the pipelines report them).

    ``stream``: every :data:`deep_speed_ins.imu.stream.COUNTER_NAMES` counter of a stream fed the IMU
    messages with ``push_imu`` (both pipelines' streams). ``speed``: the odometry pipeline's speed
    counters (``speeds_in``, ``speed_non_finite``, ``speeds_rejected_duplicate``,
    ``speeds_dropped_stale``, ``speeds_dropped_overflow``). ``filter_gaps``: gaps the filter sees after
    initialisation (every stream gap after ``clean_start_s``). ``window_ends_ns``: the windows the
    speed pipeline takes from its stream. ``gap_intervals_ns``: ``(last sample before, first after)``
    of each gap.
    """

    stream: dict[str, int]
    speed: dict[str, int]
    filter_gaps: int
    window_ends_ns: tuple[int, ...]
    gap_intervals_ns: tuple[tuple[int, int], ...]


@dataclass(frozen=True, eq=False)
class FaultedStreams:
    """What :func:`inject_faults` returns."""

    imu: ImuMessages
    speed: SpeedMessages
    expected: ExpectedCounters
    config: FaultConfig


def expected_grid(accepted_ns: IntArray, config: ImuStreamConfig) -> tuple[IntArray, int, int]:
    """Produced grid instants ``(k,)``, ``grid_lost`` and ``gaps`` of one epoch's accepted stamps (strictly
    increasing, one combined stream), by the rules of :mod:`deep_speed_ins.imu.stream`: instants from the
    first to the last accepted stamp; one is produced when a sample lies on it or its bracketing pair
    spans at most ``max_gap_ns``; each maximal run of lost instants is one gap."""
    a = np.asarray(accepted_ns, dtype=np.int64)
    if a.shape[0] == 0:
        return np.zeros(0, np.int64), 0, 0
    period = config.period_ns
    first = -(-int(a[0]) // period)
    last = int(a[-1]) // period
    instants = np.arange(first, last + 1, dtype=np.int64) * period
    left = np.searchsorted(a, instants, side="right") - 1
    exact = a[left] == instants
    right = np.minimum(left + 1, a.shape[0] - 1)
    inside = (right > left) & (a[right] - a[left] <= config.max_gap_ns)
    ok = exact | inside
    lost = ~ok
    starts = lost & np.concatenate(([True], ~lost[:-1]))
    return instants[ok], int(np.count_nonzero(lost)), int(np.count_nonzero(starts))


def _window_ends(produced_ns: IntArray, config: ImuStreamConfig) -> IntArray:
    """Window ends of the stream rules: hop multiples ending a contiguous run of >= window_samples."""
    if produced_ns.shape[0] == 0:
        return np.zeros(0, np.int64)
    period = config.period_ns
    pos = np.arange(produced_ns.shape[0])
    breaks = np.concatenate(([True], np.diff(produced_ns) != period))
    run_start = np.maximum.accumulate(np.where(breaks, pos, 0))
    run = pos - run_start + 1
    ends: IntArray = produced_ns[(produced_ns % config.hop_ns == 0) & (run >= config.window_samples)]
    return ends


def _pick(
    rng: np.random.Generator, candidates: IntArray, count: int, blocked: NDArray[np.bool_], sep: int
) -> list[int]:
    """``count`` indices from ``candidates`` whose ``sep`` neighbourhood is free; marks them blocked."""
    chosen: list[int] = []
    for i in rng.permutation(candidates).tolist():
        if len(chosen) == count:
            break
        lo, hi = max(0, i - sep), min(blocked.shape[0], i + sep + 1)
        if blocked[lo:hi].any():
            continue
        blocked[lo:hi] = True
        chosen.append(i)
    if len(chosen) < count:
        raise ConfigError(f"fault_injection: room for only {len(chosen)} of {count} faults; lower the rates")
    return sorted(chosen)


def _gap_lengths_s(rng: np.random.Generator, cfg: FaultConfig) -> list[float]:
    n = cfg.gap_count
    if n == 0:
        return []
    if n == 1:
        return [cfg.gap_min_s]
    inner = np.exp(rng.uniform(math.log(cfg.gap_min_s), math.log(cfg.gap_max_s), n - 2)).tolist()
    lengths = [cfg.gap_min_s, cfg.gap_max_s, *inner]
    order = rng.permutation(n).tolist()
    return [lengths[k] for k in order]


def inject_faults(
    recording: SimRecording, stream: ImuStreamConfig | None = None, config: FaultConfig | None = None
) -> FaultedStreams:
    """The faulted IMU and speed streams of ``recording`` and the counters they must produce.

    ``stream`` is the configuration the pipelines run (its grid, gap and saturation rules define the
    expectation); raises ConfigError when the recording is too short for the fault mix or the clip
    levels are below the stream's saturation limits (a "saturated" reading would then be accepted).
    """
    cfg = FaultConfig() if config is None else config
    scfg = ImuStreamConfig() if stream is None else stream
    if not isinstance(cfg, FaultConfig) or not isinstance(scfg, ImuStreamConfig):
        raise ConfigError("inject_faults needs a FaultConfig and an ImuStreamConfig")
    if cfg.accel_clip_mps2 < scfg.accel_saturation_mps2 or cfg.gyro_clip_rad_s < scfg.gyro_saturation_rad_s:
        raise ConfigError("FaultConfig clip levels must be at or beyond the stream's saturation limits")
    rng = np.random.default_rng([cfg.seed, 8])
    t_all = np.asarray(recording.imu_t_ns, dtype=np.int64)
    if t_all.shape[0] < 2 or bool(np.any(np.diff(t_all) <= 0)):
        raise ConfigError("fault_injection: the recording's IMU stamps must be strictly increasing")
    spacing_ns = int(np.max(np.diff(t_all)))
    if 3 * spacing_ns > scfg.max_gap_ns:
        raise ConfigError(
            "fault_injection: the recording's IMU spacing must be below max_gap_s / 3, so that a rejected "
            "sample never makes a gap"
        )
    t0 = int(t_all[0])
    start_ns = t0 + round(cfg.clean_start_s * NS_PER_S)

    # Gaps: remove whole intervals, spaced gap_spacing_s apart, after the clean start.
    keep = np.ones(t_all.shape[0], dtype=bool)
    gap_lengths = _gap_lengths_s(rng, cfg)
    cursor = start_ns + round(cfg.gap_spacing_s * NS_PER_S)
    for length_s in gap_lengths:
        length_ns = round(length_s * NS_PER_S)
        begin = cursor + int(rng.integers(0, round(cfg.gap_spacing_s * NS_PER_S)))
        keep &= ~((t_all >= begin) & (t_all < begin + length_ns))
        cursor = begin + length_ns + round(cfg.gap_spacing_s * NS_PER_S)
    if gap_lengths and cursor > int(t_all[-1]):
        raise ConfigError("fault_injection: the recording is too short for the gaps; simulate longer")
    src = np.flatnonzero(keep)
    t_src = t_all[src]
    n = src.shape[0]
    near_gap = np.zeros(n, dtype=bool)
    jumps = np.flatnonzero(np.diff(t_src) > scfg.max_gap_ns)
    for j in jumps.tolist():
        near_gap[max(0, j - cfg.separation) : j + cfg.separation + 2] = True
    gap_intervals = tuple((int(t_src[j]), int(t_src[j + 1])) for j in jumps.tolist())

    # Per-sample faults on distinct, separated clean samples after the clean start.
    blocked = near_gap | (t_src < start_ns)
    blocked[-cfg.separation - 1 :] = True
    candidates = np.flatnonzero(~blocked)

    def count(rate: float) -> int:
        return round(rate * n)

    sep = cfg.separation
    non_finite = _pick(rng, candidates, count(cfg.imu_non_finite_rate), blocked, sep)
    saturated = _pick(rng, candidates, count(cfg.imu_saturated_rate), blocked, sep)
    duplicate = _pick(rng, candidates, count(cfg.imu_duplicate_rate), blocked, sep)
    swapped = _pick(rng, candidates, count(cfg.imu_out_of_order_rate), blocked, sep)

    gyro = np.array(recording.gyro_rad_s[src], dtype=np.float64)
    accel = np.array(recording.accel_mps2[src], dtype=np.float64)
    tag = np.zeros(n, dtype=np.int8)
    bad_values = (math.nan, math.inf, -math.inf)
    for i in non_finite:
        target = gyro if rng.integers(0, 2) == 0 else accel
        target[i, int(rng.integers(0, 3))] = bad_values[int(rng.integers(0, 3))]
        tag[i] = FAULT_NON_FINITE
    for i in saturated:
        sign = 1.0 if rng.integers(0, 2) == 0 else -1.0
        if rng.integers(0, 2) == 0:
            gyro[i, int(rng.integers(0, 3))] = sign * cfg.gyro_clip_rad_s
        else:
            accel[i, int(rng.integers(0, 3))] = sign * cfg.accel_clip_mps2
        tag[i] = FAULT_SATURATED

    # Delivery order: duplicates inserted after their original, swapped pairs exchanged.
    order = np.arange(n, dtype=np.int64)
    for i in swapped:
        order[i], order[i + 1] = i + 1, i
    dup_set = set(duplicate)
    late_set = set(swapped)  # of each swapped pair, the earlier-stamped message is delivered second
    rows: list[int] = []
    tags: list[int] = []
    for k in order.tolist():
        rows.append(k)
        tags.append(FAULT_OUT_OF_ORDER if k in late_set else int(tag[k]))
        if k in dup_set:
            rows.append(k)
            tags.append(FAULT_DUPLICATE)
    idx = np.asarray(rows, dtype=np.int64)
    fault = np.asarray(tags, dtype=np.int8)

    m_total = idx.shape[0]
    orientation = np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (m_total, 1))
    orientation_cov = np.zeros((m_total, 9))
    orientation_cov[:, 0] = -1.0
    o_fault = np.zeros(m_total, dtype=np.int8)
    draw = rng.random(m_total)
    zero = draw < cfg.orientation_zero_rate
    garbage = (draw >= cfg.orientation_zero_rate) & (
        draw < cfg.orientation_zero_rate + cfg.orientation_garbage_rate
    )
    orientation[zero] = 0.0
    orientation_cov[zero] = 0.0
    o_fault[zero] = ORIENTATION_ZERO
    pool = np.array([math.nan, math.inf, -math.inf, 1e300, -1e300, 0.0, 7.0])
    g = int(np.count_nonzero(garbage))
    orientation[garbage] = pool[rng.integers(0, pool.shape[0], (g, 4))]
    orientation_cov[garbage] = pool[rng.integers(0, pool.shape[0], (g, 9))]
    o_fault[garbage] = ORIENTATION_GARBAGE

    imu = ImuMessages(
        t_ns=t_src[idx],
        gyro_rad_s=gyro[idx],
        accel_mps2=accel[idx],
        orientation_wxyz=orientation,
        orientation_covariance=orientation_cov,
        fault=fault,
        orientation_fault=o_fault,
        source=src[idx],
    )

    # Expected stream counters from the accepted stamps (clean tags; rejected ones leave no trace).
    accepted_mask = fault == FAULT_CLEAN
    accepted = imu.t_ns[accepted_mask]
    if bool(np.any(np.diff(accepted) <= 0)):
        raise ConfigError("fault_injection: internal error, accepted stamps not increasing")
    produced, grid_lost, gaps = expected_grid(accepted, scfg)
    ends = _window_ends(produced, scfg)
    stream_expected = {
        "gyro_in": m_total,
        "accel_in": m_total,
        "accepted_gyro": int(accepted.shape[0]),
        "accepted_accel": int(accepted.shape[0]),
        "rejected_non_finite": imu.count(FAULT_NON_FINITE),
        "rejected_saturated": imu.count(FAULT_SATURATED),
        "rejected_malformed": 0,
        "rejected_out_of_order": imu.count(FAULT_OUT_OF_ORDER),
        "rejected_duplicate": imu.count(FAULT_DUPLICATE),
        "gaps": gaps,
        "grid_lost": grid_lost,
        "grid_lost_to_lag": 0,
        "time_resets": 0,
        "samples_out": int(produced.shape[0]),
        "windows_out": int(ends.shape[0]),
    }

    speed = _speeds(recording, scfg=scfg, cfg=cfg, rng=rng, ends=ends, imu_t_ns=imu.t_ns)
    speed_expected = {
        "speeds_in": len(speed),
        "speed_non_finite": speed.count(FAULT_NON_FINITE),
        "speeds_rejected_duplicate": speed.count(FAULT_DUPLICATE),
        "speeds_dropped_stale": 0,
        "speeds_dropped_overflow": 0,
    }
    expected = ExpectedCounters(
        stream=stream_expected,
        speed=speed_expected,
        filter_gaps=sum(1 for a, _ in gap_intervals if a >= start_ns),
        window_ends_ns=tuple(int(t) for t in ends.tolist()),
        gap_intervals_ns=gap_intervals,
    )
    return FaultedStreams(imu=imu, speed=speed, expected=expected, config=cfg)


def _speeds(
    recording: SimRecording,
    *,
    scfg: ImuStreamConfig,
    cfg: FaultConfig,
    rng: np.random.Generator,
    ends: IntArray,
    imu_t_ns: IntArray,
) -> SpeedMessages:
    """One truth speed per window end, faulted, with delivery slots."""
    m = int(ends.shape[0])
    disp = recording.window_displacement_m(ends, float(scfg.window_s)) if m else np.zeros((0, 3))
    w = float(scfg.window_s)
    values = (
        np.stack(
            [
                np.linalg.norm(disp, axis=1) / w,
                np.linalg.norm(disp[:, :2], axis=1) / w,
                np.abs(disp[:, 2]) / w,
            ],
            axis=1,
        )
        if m
        else np.zeros((0, 3))
    )
    variances = np.full((m, 3), cfg.speed_sigma_mps**2)
    tag = np.zeros(m, dtype=np.int8)
    blocked = np.zeros(m, dtype=bool)
    blocked[-2:] = True
    candidates = np.arange(m, dtype=np.int64)

    def count(rate: float) -> int:
        return round(rate * m)

    non_finite = _pick(rng, candidates, count(cfg.speed_non_finite_rate), blocked, 1)
    duplicate = _pick(rng, candidates, count(cfg.speed_duplicate_rate), blocked, 1)
    swapped = _pick(rng, candidates, count(cfg.speed_out_of_order_rate), blocked, 1)
    bad_values = (math.nan, math.inf, -math.inf)
    # Round robin over the six numbers, the components' variances first (a NaN there must not pass
    # for the "not provided" marker, which is a NaN value with variance -1).
    fields = ((variances, 1), (variances, 2), (values, 0), (variances, 0), (values, 1), (values, 2))
    for k, i in enumerate(non_finite):
        target, column = fields[k % len(fields)]
        target[i, column] = bad_values[int(rng.integers(0, 3))]
        tag[i] = FAULT_NON_FINITE
    latency_ns = round(cfg.speed_latency_s * NS_PER_S)
    # Delivery order is the window order, so the IMU stamps searched must be non-decreasing: use the
    # running maximum (an out-of-order IMU message does not move a speed earlier).
    running = np.maximum.accumulate(imu_t_ns)
    slot = np.minimum(np.searchsorted(running, ends + latency_ns, side="left"), imu_t_ns.shape[0] - 1)
    order = np.arange(m, dtype=np.int64)
    swapped_set = set(swapped)
    for i in swapped:
        order[i], order[i + 1] = i + 1, i
    dup_set = set(duplicate)
    rows: list[int] = []
    tags: list[int] = []
    slots: list[int] = []
    for pos, k in enumerate(order.tolist()):
        rows.append(k)
        tags.append(FAULT_OUT_OF_ORDER if k in swapped_set else int(tag[k]))
        slots.append(int(slot[pos]))
        if k in dup_set:
            rows.append(k)
            tags.append(FAULT_DUPLICATE)
            slots.append(int(slot[pos]))
    idx = np.asarray(rows, dtype=np.int64)
    return SpeedMessages(
        t_end_ns=ends[idx].astype(np.int64),
        speed_mps=values[idx],
        variance_mps2=variances[idx],
        fault=np.asarray(tags, dtype=np.int8),
        deliver_after=np.asarray(slots, dtype=np.int64),
    )
