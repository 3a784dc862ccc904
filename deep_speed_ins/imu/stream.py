"""IMU stream core: raw samples in, a uniform absolute-time grid and model windows out (numpy only).

Every consumer (the ROS nodes, offline bag replay, training and evaluation) turns raw IMU samples into
filter input and CNN windows here, so that all of them see bit-identical data.

Time grid
    Grid instants are the integer multiples ``k * period_ns`` of the grid period in *absolute* time
    (``period_ns = 1e9 / rate_hz``, which must be a whole number of nanoseconds: 10 ms at 100 Hz). Two
    processes started at different times therefore agree on every grid instant and window boundary.

Inputs and validation
    One combined stream (``push_imu``) or split gyro / accel streams (``push_gyro``, ``push_accel``) at any
    rate from 20 Hz to 2 kHz, at any instants, possibly at different rates. Stamps are integer
    nanoseconds. Bad data never raises; every rejected offer is counted once in exactly one counter:

    * ``rejected_malformed``: (per-sample pushes only) the vector is not three real numbers. The batch
      pushes raise ``ValueError`` instead when the *arrays* have the wrong shape or type, which is a
      programming error rather than bad data.
    * ``rejected_non_finite``: any NaN/Inf component (after the g-to-m/s^2 conversion), or a stamp that
      is not an integer in ``[0, 2**62]`` (``bool`` is not an integer; a float stamp is accepted only when
      its value is integral and at most ``2**53``, where floats still count single nanoseconds, so a
      float Unix-time stamp in ns is rejected rather than silently rounded).
    * ``rejected_saturated``: every component finite, but one at or beyond the sensor's clip level,
      ``|gyro| >= gyro_saturation_rad_s`` or ``|accel| >= accel_saturation_mps2`` (after the g-to-m/s^2
      conversion). A clipped reading is wrong by an unknown amount, so it is dropped like a missing
      sample: the grid interpolates across it when its neighbours are at most ``max_gap_s`` apart, and
      a longer saturated run is a gap. Non-finite takes precedence (a NaN is never "saturated"); the
      stamp of a saturated sample is not judged (it neither advances the stream nor resets it). The
      defaults sit just below +-16 g and +-2000 deg/s, the widest ranges phone IMUs are set to; set them
      to the clip level of a narrower sensor (a +-8 g accelerometer clips at 78.45 m/s^2).
    * ``rejected_duplicate``: the stamp equals the last accepted stamp of that stream.
    * ``rejected_out_of_order``: the stamp is earlier than the last accepted stamp of that stream, by at
      most ``backward_jump_reset_s``.
    * A stamp *more* than ``backward_jump_reset_s`` behind the last accepted stamp of its stream is a clock
      reset (a looped bag, a restarted publisher): the stream is reset as by :meth:`ImuStream.reset` (both
      streams), ``time_resets`` counts it, and the sample is accepted as the first of a new epoch. Output
      already produced is kept, so one ``pop_samples`` may then contain a backward jump in ``t_ns``.

    ``push_imu`` offers one sample to both streams: ``gyro_in`` and ``accel_in`` both count it, and
    ``accepted_gyro``/``accepted_accel`` both count it when accepted. A bad half rejects both halves and
    counts ONE rejection. Its stamp is judged against the newer of the two streams' last accepted stamps.
    With one kind of push only, ``offers == accepted + sum(rejected_*)`` holds exactly (``push_imu``:
    offers = ``gyro_in`` = ``accel_in``; split: offers = ``gyro_in + accel_in``). ``accel_units="g"``
    multiplies by ``standard_gravity_mps2``, ``gyro_units="deg_s"`` by ``pi / 180``. Magnitudes are not
    judged sample by sample; :attr:`ImuStream.units` judges the units from the first seconds of finite
    offers (:mod:`deep_speed_ins.imu.units_check`) and reports, never changes, the data.

Resampling
    Each stream is linearly interpolated onto the grid: for a grid instant ``t`` the bracket is the last
    accepted sample at or before ``t`` and the first at or after it (a sample exactly at ``t`` is its own
    bracket and is copied exactly). The weight ``(t - t_a) / (t_b - t_a)`` is formed from integer
    nanoseconds, the values in float64, so linear signals are reproduced to rounding error. ``t`` is
    produced once both streams have brackets, neither spanning more than ``max_gap_s``. No anti-alias
    filter is applied to inputs faster than the grid: phone IMUs already low-pass in the sensor's digital
    filter at a bandwidth tied to their output rate, an average over the grid period would smear the
    sharp zero-velocity transitions the ZUPT detector and the CNN rely on, and above all training,
    evaluation and deployment all resample through this same code, so the network sees in deployment the
    data it was trained on. Pre-filter upstream if an input carries vibration above ``rate_hz / 2``.

Gaps
    Consecutive accepted samples of one stream more than ``max_gap_s`` apart (``max_gap_s`` is at least one
    grid period, so at least one grid instant falls strictly inside) are never interpolated across: the
    grid instants strictly inside are not produced ("lost") and the window ring restarts. ``gaps`` counts
    interruptions of the grid: each maximal run of consecutive lost grid instants (after both streams
    have started in the epoch) counts once, when its first instant is decided, i.e. when both streams have
    passed it. Overlapping gaps of the two streams are one interruption. ``grid_lost`` counts lost
    instants. Grid instants before both streams have started are neither produced nor lost.

Stream lag (optional bound)
    Grid instants are decided only once both streams have passed them, so while one stream is silent the
    other's samples are held. With ``max_stream_lag_s=None`` (the default, needed to push one whole
    recording's gyro array and then its accel array) that buffer is unbounded. Live nodes should set it
    (e.g. 1.0): grid instants more than ``max_stream_lag_s`` behind the newer stream are then decided
    without the lagging stream (lost, counted in ``grid_lost_to_lag``), which bounds memory when a topic
    dies.

Windows
    A window ``(t_start_ns, t_end_ns]`` holds the ``window_samples`` grid samples ``t_start + period ...
    t_end`` as float32 ``[gx, gy, gz, ax, ay, az]``. One is emitted for every produced grid sample with
    ``t_end_ns % hop_ns == 0`` that ends a run of at least ``window_samples`` contiguous produced samples of
    the current epoch; it equals the slice of the resampled sequence. The samples are kept in a
    preallocated ring (O(1) per sample); each window is a copy. ``windows_out`` counts complete windows
    and ``samples_out`` produced grid samples, whether or not they are accumulated for popping.

Batch pushes
    ``push_*_batch`` give exactly (bit for bit) the samples, windows and counters of pushing the same data
    one sample at a time, in the same order: the output is a function of the accepted samples only, and
    the batch path evaluates it with whole-array validation, ``searchsorted`` and index arithmetic.

Outputs are accumulated (unless disabled by ``emit_samples`` / ``emit_windows``) until popped. The class
is not thread-safe; call it from one thread (or one single-threaded ROS executor).
"""

from __future__ import annotations

import math
from typing import Final, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from deep_speed_ins.errors import ConfigError
from deep_speed_ins.imu.config import ImuStreamConfig
from deep_speed_ins.imu.units_check import UnitsCheck

__all__ = [
    "COUNTER_NAMES",
    "MAX_STAMP_NS",
    "ImuSamples",
    "ImuStream",
    "ImuWindow",
]

IntArray = NDArray[np.int64]
FloatArray = NDArray[np.float64]
CodeArray = NDArray[np.int8]

MAX_STAMP_NS: Final = 2**62  # larger stamps are rejected (keeps all grid arithmetic inside int64)
_MAX_FLOAT_STAMP: Final = float(2**53)  # a float stamp beyond this cannot hold an exact nanosecond count
_MIN_BUFFER: Final = 256

_OK: Final = 0
_NON_FINITE: Final = 1
_MALFORMED: Final = 2
_SATURATED: Final = 3
_REJECTION_COUNTER: Final = {
    _NON_FINITE: "rejected_non_finite",
    _MALFORMED: "rejected_malformed",
    _SATURATED: "rejected_saturated",
}

COUNTER_NAMES: Final[tuple[str, ...]] = (
    "gyro_in",
    "accel_in",
    "accepted_gyro",
    "accepted_accel",
    "rejected_non_finite",
    "rejected_saturated",
    "rejected_malformed",
    "rejected_out_of_order",
    "rejected_duplicate",
    "gaps",
    "grid_lost",
    "grid_lost_to_lag",
    "time_resets",
    "samples_out",
    "windows_out",
)


class ImuSamples(NamedTuple):
    """Uniform grid samples in time order (within an epoch; see ``time_resets``)."""

    t_ns: IntArray  # (n,)
    gyro_rad_s: FloatArray  # (n, 3)
    accel_mps2: FloatArray  # (n, 3)


class ImuWindow(NamedTuple):
    """One model window covering ``(t_start_ns, t_end_ns]``."""

    t_start_ns: int  # = t_end_ns - window_ns
    t_end_ns: int  # stamp of the last sample, a multiple of hop_ns
    data: NDArray[np.float32]  # (window_samples, 6): [gx..az], samples at t_start+period .. t_end


def _empty_samples() -> ImuSamples:
    return ImuSamples(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)))


class _InputBuffer:
    """Accepted samples of one stream still needed for interpolation, in a growable preallocated array.

    Holds stamps ``(n,)`` int64 and values ``(n, 3)`` float64 from the last sample at or before the decided
    horizon onward. Appends are amortised O(1); pruning advances a start index and compacts lazily.
    """

    __slots__ = ("_end", "_start", "_t", "_v", "first_ns", "last_ns")

    def __init__(self) -> None:
        self._t: IntArray = np.zeros(_MIN_BUFFER, np.int64)
        self._v: FloatArray = np.zeros((_MIN_BUFFER, 3))
        self._start = 0
        self._end = 0
        self.first_ns = -1  # first accepted stamp of the epoch, -1 before any
        self.last_ns = -1  # last accepted stamp, -1 before any

    def __len__(self) -> int:
        return self._end - self._start

    def clear(self) -> None:
        if self._t.shape[0] > 4 * _MIN_BUFFER:
            self._t = np.zeros(_MIN_BUFFER, np.int64)
            self._v = np.zeros((_MIN_BUFFER, 3))
        self._start = 0
        self._end = 0
        self.first_ns = -1
        self.last_ns = -1

    def _reallocate(self, capacity: int) -> None:
        live = len(self)
        t_new = np.zeros(capacity, np.int64)
        v_new = np.zeros((capacity, 3))
        t_new[:live] = self._t[self._start : self._end]
        v_new[:live] = self._v[self._start : self._end]
        self._t, self._v, self._start, self._end = t_new, v_new, 0, live

    def append(self, t_ns: IntArray, values: FloatArray) -> None:
        """Append ``(m,)`` strictly increasing stamps (all after ``last_ns``) and ``(m, 3)`` values."""
        m = t_ns.shape[0]
        if m == 0:
            return
        capacity = self._t.shape[0]
        if self._end + m > capacity:
            needed = len(self) + m
            self._reallocate(max(2 * capacity, needed) if needed > capacity // 2 else capacity)
        self._t[self._end : self._end + m] = t_ns
        self._v[self._end : self._end + m] = values
        self._end += m
        if self.first_ns < 0:
            self.first_ns = int(t_ns[0])
        self.last_ns = int(t_ns[-1])

    def stamps(self) -> IntArray:
        """``(n,)`` view of the held stamps."""
        return self._t[self._start : self._end]

    def values(self) -> FloatArray:
        """``(n, 3)`` view of the held values."""
        return self._v[self._start : self._end]

    def interpolate_one(self, t_ns: int, max_gap_ns: int) -> FloatArray | None:
        """:func:`_interpolate` at one instant: the value ``(3,)``, or None when there is no valid
        bracket (the same operations, so the same bits)."""
        stamps, start = self._t, self._start
        i = self._end - 1
        while i >= start and stamps[i] > t_ns:
            i -= 1
        if i < start:
            return None
        t_left = int(stamps[i])
        values: FloatArray = self._v
        if t_left == t_ns:
            out: FloatArray = values[i].copy()
            return out
        if i + 1 >= self._end:
            return None
        span = int(stamps[i + 1]) - t_left
        if span > max_gap_ns:
            return None
        frac = (t_ns - t_left) / span
        mixed: FloatArray = values[i] * (1.0 - frac) + values[i + 1] * frac
        return mixed

    def prune(self, horizon_ns: int) -> None:
        """Drop samples before the last one at or before ``horizon_ns`` (later instants never use them)."""
        idx = int(np.searchsorted(self.stamps(), horizon_ns, side="right")) - 1
        if idx > 0:
            self._start += idx
        capacity = self._t.shape[0]
        if capacity > 4 * _MIN_BUFFER and 4 * len(self) < capacity:
            self._reallocate(max(_MIN_BUFFER, 2 * len(self)))


def _interpolate(
    stamps: IntArray, values: FloatArray, t_ns: IntArray, max_gap_ns: int
) -> tuple[NDArray[np.bool_], FloatArray]:
    """Linear interpolation of one stream at grid instants.

    ``stamps`` ``(n,)`` strictly increasing, ``values`` ``(n, 3)``, ``t_ns`` ``(m,)``. Returns the validity
    mask ``(m,)`` (a bracket exists and spans at most ``max_gap_ns``, or a sample lies exactly at the
    instant) and the values ``(m, 3)`` (meaningful where valid).
    """
    n = stamps.shape[0]
    if n == 0:
        return np.zeros(t_ns.shape[0], dtype=bool), np.zeros((t_ns.shape[0], 3))
    left = np.searchsorted(stamps, t_ns, side="right") - 1
    has_left = left >= 0
    left = np.maximum(left, 0)
    right = np.minimum(left + 1, n - 1)
    t_left = stamps[left]
    span = stamps[right] - t_left
    exact = has_left & (t_left == t_ns)
    inside = has_left & ~exact & (right > left) & (span <= max_gap_ns)
    frac = np.where(inside, (t_ns - t_left) / np.where(inside, span, 1), 0.0)[:, None]
    v_left = values[left]
    mixed = v_left * (1.0 - frac) + values[right] * frac
    return exact | inside, np.where(exact[:, None], v_left, mixed)


def _scalar_stamp(t_ns: object) -> int | None:
    """A valid stamp as int, or None (non-integer, negative, too large, not a number)."""
    if isinstance(t_ns, (bool, np.bool_)):
        return None
    if isinstance(t_ns, (int, np.integer)):
        value = int(t_ns)
    elif isinstance(t_ns, (float, np.floating)):
        f = float(t_ns)
        if not (math.isfinite(f) and f.is_integer() and f <= _MAX_FLOAT_STAMP):
            return None
        value = int(f)
    else:
        return None
    return value if 0 <= value <= MAX_STAMP_NS else None


def _stamp_array(t_ns: ArrayLike) -> tuple[IntArray, NDArray[np.bool_]]:
    """Vectorised :func:`_scalar_stamp`: ``(n,)`` int64 stamps (0 where invalid) and the validity mask."""
    arr = np.asarray(t_ns)
    if arr.ndim == 0 or (arr.ndim != 1 and arr.size > 0):
        raise ValueError(f"stamps must be a 1-D array, got shape {arr.shape}")
    arr = arr.reshape(-1)
    kind = arr.dtype.kind
    if kind == "u":
        ok = arr <= MAX_STAMP_NS
        return np.where(ok, arr, 0).astype(np.int64), ok
    if kind == "i":
        a64 = arr.astype(np.int64)
        ok = (a64 >= 0) & (a64 <= MAX_STAMP_NS)
        return np.where(ok, a64, 0), ok
    if kind == "f":
        f = arr.astype(np.float64)
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(f) & (f >= 0.0) & (f <= _MAX_FLOAT_STAMP) & (np.floor(f) == f)
        return np.where(ok, f, 0.0).astype(np.int64), ok
    converted = [_scalar_stamp(x) for x in arr.tolist()]
    ok = np.array([c is not None for c in converted], dtype=bool)
    return np.array([0 if c is None else c for c in converted], dtype=np.int64), ok


def _vector_array(values: ArrayLike, n: int, name: str) -> FloatArray:
    """``(n, 3)`` float64 copy of batch values; raises ValueError on a wrong shape or non-real dtype."""
    arr = np.asarray(values)
    if n == 0 and arr.size == 0:
        return np.zeros((0, 3))
    if arr.dtype.kind not in "iuf" or arr.shape != (n, 3):
        raise ValueError(f"{name} must be a real ({n}, 3) array, got {arr.dtype} {arr.shape}")
    return np.array(arr, dtype=np.float64)


def _scalar_vector(value: ArrayLike) -> FloatArray | None:
    """``(3,)`` float64 copy of one sample's vector, or None when it is not three real numbers."""
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError):
        return None
    if arr.dtype.kind not in "iuf" or arr.shape != (3,):
        return None
    return np.array(arr, dtype=np.float64)


class ImuStream:
    """Validates, resamples and windows IMU samples (see the module docstring for the exact semantics).

    ``emit_samples`` / ``emit_windows`` choose which outputs are accumulated for ``pop_samples`` /
    ``pop_windows``; a disabled output costs no memory.
    """

    def __init__(
        self, config: ImuStreamConfig | None = None, *, emit_samples: bool = True, emit_windows: bool = True
    ) -> None:
        self._config = ImuStreamConfig() if config is None else config
        if not isinstance(self._config, ImuStreamConfig):
            raise ConfigError(f"config must be an ImuStreamConfig, got {type(config).__name__}")
        cfg = self._config
        self._emit_samples = bool(emit_samples)
        self._emit_windows = bool(emit_windows)
        self._period_ns = cfg.period_ns
        self._window_samples = cfg.window_samples
        self._window_ns = cfg.window_ns
        self._hop_ns = cfg.hop_ns
        self._max_gap_ns = cfg.max_gap_ns
        self._reset_ns = cfg.backward_jump_reset_ns
        self._lag_ns = cfg.max_stream_lag_ns
        self._accel_scale = float(cfg.standard_gravity_mps2) if cfg.accel_units == "g" else 1.0
        self._gyro_scale = math.pi / 180.0 if cfg.gyro_units == "deg_s" else 1.0
        self._units = UnitsCheck(cfg.rate_hz, cfg.standard_gravity_mps2, cfg.accel_units)
        self._accel_sat = float(cfg.accel_saturation_mps2)
        self._gyro_sat = float(cfg.gyro_saturation_rad_s)
        self._counters = dict.fromkeys(COUNTER_NAMES, 0)
        self._gyro = _InputBuffer()
        self._accel = _InputBuffer()
        # Window ring: the last window_samples produced samples as float32 rows, written modulo its length.
        self._ring = np.zeros((self._window_samples if self._emit_windows else 0, 6), np.float32)
        self._ring_pos = 0
        self._sample_chunks: list[ImuSamples] = []
        self._windows: list[ImuWindow] = []
        self._horizon_ns = -1
        self._last_out_ns = -1
        self._run = 0
        self._last_lost = False

    @property
    def config(self) -> ImuStreamConfig:
        """The configuration this stream was built with."""
        return self._config

    @property
    def counters(self) -> dict[str, int]:
        """A copy of the counters (names in :data:`COUNTER_NAMES`, meanings in the module docstring)."""
        return dict(self._counters)

    @property
    def buffered_inputs(self) -> int:
        """Input samples (both streams) currently held for interpolation; bounded when a lag bound is set."""
        return len(self._gyro) + len(self._accel)

    # ----------------------------------------------------------------------------------------------- input

    def push_imu(self, t_ns: int, gyro_rad_s: ArrayLike, accel: ArrayLike) -> None:
        """Offer one combined sample: gyro ``(3,)`` rad/s, accel ``(3,)`` in ``config.accel_units``."""
        gyro = _scalar_vector(gyro_rad_s)
        acc = _scalar_vector(accel)
        if gyro is None or acc is None:
            self._counters["gyro_in"] += 1
            self._counters["accel_in"] += 1
            self._counters["rejected_malformed"] += 1
            return
        self._push_one("imu", t_ns, self._scaled_gyro(gyro), acc * self._accel_scale)

    def push_gyro(self, t_ns: int, gyro_rad_s: ArrayLike) -> None:
        """Offer one gyro sample ``(3,)`` rad/s of a split stream."""
        gyro = _scalar_vector(gyro_rad_s)
        if gyro is None:
            self._counters["gyro_in"] += 1
            self._counters["rejected_malformed"] += 1
            return
        self._push_one("gyro", t_ns, self._scaled_gyro(gyro), None)

    def push_accel(self, t_ns: int, accel: ArrayLike) -> None:
        """Offer one accelerometer sample ``(3,)`` in ``config.accel_units`` of a split stream."""
        acc = _scalar_vector(accel)
        if acc is None:
            self._counters["accel_in"] += 1
            self._counters["rejected_malformed"] += 1
            return
        self._push_one("accel", t_ns, None, acc * self._accel_scale)

    def push_imu_batch(self, t_ns: ArrayLike, gyro_rad_s: ArrayLike, accel: ArrayLike) -> None:
        """Offer ``(n,)`` stamps, ``(n, 3)`` gyro and accel; same result as ``n`` calls of ``push_imu``."""
        stamps, ok = _stamp_array(t_ns)
        n = stamps.shape[0]
        gyro = self._scaled_gyro(_vector_array(gyro_rad_s, n, "gyro_rad_s"))
        acc = _vector_array(accel, n, "accel") * self._accel_scale
        self._ingest("imu", stamps, gyro, acc, self._codes(ok, gyro, acc))

    def push_gyro_batch(self, t_ns: ArrayLike, gyro_rad_s: ArrayLike) -> None:
        """Offer ``(n,)`` stamps with ``(n, 3)`` gyro; same result as ``n`` calls of ``push_gyro``."""
        stamps, ok = _stamp_array(t_ns)
        gyro = self._scaled_gyro(_vector_array(gyro_rad_s, stamps.shape[0], "gyro_rad_s"))
        self._ingest("gyro", stamps, gyro, None, self._codes(ok, gyro, None))

    def push_accel_batch(self, t_ns: ArrayLike, accel: ArrayLike) -> None:
        """Offer ``(n,)`` stamps with ``(n, 3)`` accel; same result as ``n`` calls of ``push_accel``."""
        stamps, ok = _stamp_array(t_ns)
        acc = _vector_array(accel, stamps.shape[0], "accel") * self._accel_scale
        self._ingest("accel", stamps, None, acc, self._codes(ok, None, acc))

    def _scaled_gyro(self, gyro: FloatArray) -> FloatArray:
        return gyro if self._gyro_scale == 1.0 else gyro * self._gyro_scale

    @property
    def units(self) -> UnitsCheck:
        """Units verdicts from the first seconds of input (:mod:`deep_speed_ins.imu.units_check`)."""
        return self._units

    # ---------------------------------------------------------------------------------------------- output

    def pop_samples(self) -> ImuSamples:
        """Grid samples produced since the last call (empty ``(0,)``/``(0, 3)`` arrays if none)."""
        chunks, self._sample_chunks = self._sample_chunks, []
        if not chunks:
            return _empty_samples()
        if len(chunks) == 1:
            return chunks[0]
        return ImuSamples(
            np.concatenate([c.t_ns for c in chunks]),
            np.concatenate([c.gyro_rad_s for c in chunks]),
            np.concatenate([c.accel_mps2 for c in chunks]),
        )

    def pop_windows(self) -> list[ImuWindow]:
        """Complete windows produced since the last call, oldest first."""
        windows, self._windows = self._windows, []
        return windows

    def reset(self) -> None:
        """Clear input buffers, interpolation and window state; keep counters and unpopped outputs."""
        self._gyro.clear()
        self._accel.clear()
        self._horizon_ns = -1
        self._last_out_ns = -1
        self._run = 0
        self._last_lost = False

    # ------------------------------------------------------------------------------------------- internals

    def _push_one(self, kind: str, t_ns: object, gyro: FloatArray | None, acc: FloatArray | None) -> None:
        stamp = _scalar_stamp(t_ns)
        gyro_rows = None if gyro is None else gyro.reshape(1, 3)
        acc_rows = None if acc is None else acc.reshape(1, 3)
        self._ingest(
            kind,
            np.array([stamp if stamp is not None else 0], dtype=np.int64),
            gyro_rows,
            acc_rows,
            np.array([self._code_one(stamp is not None, gyro, acc)], dtype=np.int8),
        )

    def _code_one(self, stamp_ok: bool, gyro: FloatArray | None, acc: FloatArray | None) -> int:
        """:meth:`_codes` of one offer, in scalar arithmetic."""
        finite = stamp_ok
        saturated = False
        for vec, limit in ((gyro, self._gyro_sat), (acc, self._accel_sat)):
            if vec is None:
                continue
            for value in vec.tolist():
                if not math.isfinite(value):
                    finite = False
                elif abs(value) >= limit:
                    saturated = True
        if not finite:
            return _NON_FINITE
        return _SATURATED if saturated else _OK

    def _codes(
        self, stamp_ok: NDArray[np.bool_], gyro: FloatArray | None, acc: FloatArray | None
    ) -> CodeArray:
        """Per-offer validity ``(n,)``: non-finite (values or stamp) before saturated before OK."""
        finite = stamp_ok.copy()
        saturated = np.zeros(finite.shape[0], dtype=bool)
        for rows, limit in ((gyro, self._gyro_sat), (acc, self._accel_sat)):
            if rows is None:
                continue
            finite &= np.isfinite(rows).all(axis=1)
            with np.errstate(invalid="ignore"):
                saturated |= (np.abs(rows) >= limit).any(axis=1)
        return np.where(finite, np.where(saturated, _SATURATED, _OK), _NON_FINITE).astype(np.int8)

    def _last_accepted_ns(self, kind: str) -> int:
        if kind == "gyro":
            return self._gyro.last_ns
        if kind == "accel":
            return self._accel.last_ns
        return max(self._gyro.last_ns, self._accel.last_ns)

    def _ingest(
        self, kind: str, t_ns: IntArray, gyro: FloatArray | None, acc: FloatArray | None, code: CodeArray
    ) -> None:
        """Classify offers in order (vectorised, split at clock resets), store the accepted, advance the grid.

        ``t_ns`` ``(n,)``, ``gyro``/``acc`` ``(n, 3)`` or None for the stream not offered, ``code`` ``(n,)``.
        """
        c = self._counters
        n = t_ns.shape[0]
        if n == 0:
            return
        if kind != "accel":
            c["gyro_in"] += n
        if kind != "gyro":
            c["accel_in"] += n
        if n == 1:
            first = int(code[0])
            if first != _OK:
                c[_REJECTION_COUNTER[first]] += 1
        else:
            c["rejected_non_finite"] += int(np.count_nonzero(code == _NON_FINITE))
            c["rejected_saturated"] += int(np.count_nonzero(code == _SATURATED))
            c["rejected_malformed"] += int(np.count_nonzero(code == _MALFORMED))
        if not self._units.done:
            self._units.offer(gyro, acc)
        if n == 1:  # the live path: the same rules as below, without the array machinery
            if code[0] != _OK:
                return
            stamp, newest = int(t_ns[0]), self._last_accepted_ns(kind)
            if stamp < newest - self._reset_ns:
                self.reset()
                c["time_resets"] += 1
            elif stamp <= newest:
                c["rejected_duplicate" if stamp == newest else "rejected_out_of_order"] += 1
                return
            if gyro is not None:
                self._gyro.append(t_ns, gyro)
                c["accepted_gyro"] += 1
            if acc is not None:
                self._accel.append(t_ns, acc)
                c["accepted_accel"] += 1
            self._advance()
            return
        idx = np.flatnonzero(code == _OK)
        while idx.shape[0] > 0:
            stamps = t_ns[idx]
            # Accepted stamps are strictly increasing, so the last accepted stamp before offer i is the
            # running maximum of the earlier valid stamps (a rejected stamp never exceeds it).
            prev = np.maximum.accumulate(np.concatenate(([self._last_accepted_ns(kind)], stamps[:-1])))
            jump = stamps < prev - self._reset_ns
            stop = int(np.argmax(jump)) if bool(jump.any()) else stamps.shape[0]
            seg, seg_prev = stamps[:stop], prev[:stop]
            accept = seg > seg_prev
            c["rejected_duplicate"] += int(np.count_nonzero(seg == seg_prev))
            c["rejected_out_of_order"] += int(np.count_nonzero(seg < seg_prev))
            take = idx[:stop][accept]
            if take.shape[0] > 0:
                if gyro is not None:
                    self._gyro.append(t_ns[take], gyro[take])
                    c["accepted_gyro"] += take.shape[0]
                if acc is not None:
                    self._accel.append(t_ns[take], acc[take])
                    c["accepted_accel"] += take.shape[0]
                self._advance()
            if stop == stamps.shape[0]:
                break
            self.reset()
            c["time_resets"] += 1
            idx = idx[stop:]

    def _advance(self) -> None:
        """Decide every grid instant both streams have passed (or the lag bound gives up), then prune."""
        newest_g, newest_a = self._gyro.last_ns, self._accel.last_ns
        both_ns = min(newest_g, newest_a) if newest_g >= 0 and newest_a >= 0 else -1
        horizon = max(self._horizon_ns, both_ns)
        if self._lag_ns is not None and max(newest_g, newest_a) >= 0:
            horizon = max(horizon, max(newest_g, newest_a) - self._lag_ns)
        if horizon <= self._horizon_ns:
            return
        self._decide(self._horizon_ns, horizon, both_ns)
        self._horizon_ns = horizon
        self._gyro.prune(horizon)
        self._accel.prune(horizon)

    def _covered_instants(self, first_ns: int, last_ns: int) -> IntArray:
        """Grid instants in ``[first_ns, last_ns]`` (grid multiples) that one stream can interpolate.

        Enumerated from the stream with fewer held samples there, pair by pair (so a long gap costs
        nothing), plus samples lying exactly on the grid. A superset of the instants valid for both.
        """
        period = self._period_ns
        best: tuple[IntArray, int, int] | None = None
        for buf in (self._gyro, self._accel):
            stamps = buf.stamps()
            lo = max(int(np.searchsorted(stamps, first_ns, side="right")) - 1, 0)
            hi = min(int(np.searchsorted(stamps, last_ns, side="left")), stamps.shape[0] - 1)
            if best is None or hi - lo < best[2] - best[1]:
                best = (stamps, lo, hi)
        assert best is not None
        seg = best[0][best[1] : best[2] + 1]
        left, right = seg[:-1], seg[1:]
        good = right - left <= self._max_gap_ns
        # Instants in the half-open (left, right] of every good pair, so consecutive pairs never repeat one.
        k_lo = -(-np.maximum(left + 1, first_ns) // period)
        k_hi = np.minimum(right, last_ns) // period
        count = np.where(good, np.maximum(k_hi - k_lo + 1, 0), 0)
        offsets = np.cumsum(count) - count
        ks = np.repeat(k_lo - offsets, count) + np.arange(int(count.sum()), dtype=np.int64)
        # Plus samples exactly on the grid that no good pair ends at (the first one, or one after a gap).
        not_covered = np.concatenate(([True], ~good))
        on_grid = (seg % period == 0) & not_covered & (seg >= first_ns) & (seg <= last_ns)
        if not bool(on_grid.any()):
            return ks * period
        # Two sorted, disjoint runs: the stable sort (timsort for int64) merges them in linear time.
        return np.sort(np.concatenate((ks, seg[on_grid] // period)), kind="stable") * period

    def _decide(self, old_horizon_ns: int, horizon_ns: int, both_ns: int) -> None:
        """Produce or lose the grid instants in ``(old_horizon_ns, horizon_ns]``; update gaps and windows.

        ``both_ns`` is the newest stamp both streams have reached (-1 if one has none); instants after it
        are decided only by the lag bound and are lost.
        """
        if self._gyro.first_ns < 0 or self._accel.first_ns < 0:
            return  # before both streams started nothing is produced or lost
        period = self._period_ns
        start = max(old_horizon_ns + 1, self._gyro.first_ns, self._accel.first_ns)
        first = -(-start // period) * period
        last = (horizon_ns // period) * period
        if first > last:
            return
        if first == last:  # one instant (the live path: one sample in, one grid instant out)
            self._decide_one(first, both_ns)
            return
        instants = self._covered_instants(first, last)
        valid_g, gyro = _interpolate(self._gyro.stamps(), self._gyro.values(), instants, self._max_gap_ns)
        valid_a, acc = _interpolate(self._accel.stamps(), self._accel.values(), instants, self._max_gap_ns)
        keep = valid_g & valid_a
        t_out = instants[keep]
        gyro, acc = gyro[keep], acc[keep]
        m = t_out.shape[0]

        c = self._counters
        c["grid_lost"] += (last - first) // period + 1 - m
        first_lag = max(first, (both_ns // period + 1) * period)
        if first_lag <= last:
            c["grid_lost_to_lag"] += (last - first_lag) // period + 1
        if m == 0:
            c["gaps"] += 0 if self._last_lost else 1
            self._last_lost = True
            return
        runs = int(np.count_nonzero(np.diff(t_out) > period))
        if t_out[0] > first and not self._last_lost:
            runs += 1
        self._last_lost = bool(t_out[-1] < last)
        c["gaps"] += runs + int(self._last_lost)
        c["samples_out"] += m
        if self._emit_samples:
            self._sample_chunks.append(ImuSamples(t_out, gyro, acc))
        self._windows_from(t_out, gyro, acc)

    def _decide_one(self, t_ns: int, both_ns: int) -> None:
        """:meth:`_decide` for the single grid instant ``t_ns`` in scalar arithmetic (the same rules and
        floating-point operations as the vectorised path, so the output is bit-identical)."""
        c = self._counters
        if both_ns < t_ns:  # (the vectorised path's first_lag <= last, for one instant)
            c["grid_lost_to_lag"] += 1
        gyro = self._gyro.interpolate_one(t_ns, self._max_gap_ns)
        acc = None if gyro is None else self._accel.interpolate_one(t_ns, self._max_gap_ns)
        if gyro is None or acc is None:
            c["grid_lost"] += 1
            c["gaps"] += 0 if self._last_lost else 1
            self._last_lost = True
            return
        self._last_lost = False
        c["samples_out"] += 1
        t_out = np.array([t_ns], dtype=np.int64)
        gyro_rows, acc_rows = gyro.reshape(1, 3), acc.reshape(1, 3)
        if self._emit_samples:
            self._sample_chunks.append(ImuSamples(t_out, gyro_rows, acc_rows))
        self._window_one(t_ns, gyro, acc)

    def _window_one(self, t_ns: int, gyro: FloatArray, acc: FloatArray) -> None:
        """:meth:`_windows_from` for one new sample."""
        width = self._window_samples
        contiguous = self._last_out_ns >= 0 and t_ns - self._last_out_ns == self._period_ns
        run = self._run + 1 if contiguous else 1
        is_end = t_ns % self._hop_ns == 0 and run >= width
        self._last_out_ns = t_ns
        self._run = min(run, width)
        if is_end:
            self._counters["windows_out"] += 1
        if not self._emit_windows:
            return
        row = np.empty(6, dtype=np.float32)
        row[:3] = gyro
        row[3:] = acc
        if is_end:
            if width == 1:
                data = row.reshape(1, 6).copy()
            else:
                from_ring = (self._ring_pos - (width - 1) + np.arange(width - 1)) % width
                data = np.concatenate((self._ring[from_ring], row.reshape(1, 6)))
            self._windows.append(ImuWindow(t_ns - self._window_ns, t_ns, data))
        self._ring[self._ring_pos % width] = row
        self._ring_pos = (self._ring_pos + 1) % width

    def _windows_from(self, t_out: IntArray, gyro: FloatArray, acc: FloatArray) -> None:
        """Track contiguous runs over the new samples ``(m,)``, emit windows, update the ring."""
        m = t_out.shape[0]
        width = self._window_samples
        pos = np.arange(m, dtype=np.int64)
        contiguous = np.empty(m, dtype=bool)
        contiguous[0] = self._last_out_ns >= 0 and int(t_out[0]) - self._last_out_ns == self._period_ns
        contiguous[1:] = np.diff(t_out) == self._period_ns
        last_break = np.maximum.accumulate(np.where(contiguous, -1, pos))
        run = np.where(last_break >= 0, pos - last_break + 1, self._run + pos + 1)
        ends = np.flatnonzero((t_out % self._hop_ns == 0) & (run >= width))
        self._last_out_ns = int(t_out[-1])
        self._run = min(int(run[-1]), width)
        self._counters["windows_out"] += ends.shape[0]
        if not self._emit_windows:
            return
        rows = np.hstack((gyro, acc)).astype(np.float32)
        for k in ends.tolist():
            if k + 1 >= width:
                data = rows[k + 1 - width : k + 1].copy()
            else:
                from_ring = (self._ring_pos - (width - k - 1) + np.arange(width - k - 1)) % width
                data = np.concatenate((self._ring[from_ring], rows[: k + 1]))
            t_end = int(t_out[k])
            self._windows.append(ImuWindow(t_end - self._window_ns, t_end, data))
        tail = min(m, width)
        self._ring[(self._ring_pos + m - tail + np.arange(tail)) % width] = rows[m - tail :]
        self._ring_pos = (self._ring_pos + m) % width
