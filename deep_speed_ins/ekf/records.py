"""The EKF's records: measurements in, results and estimates out, the forward-pass record and what the
smoothers take (:class:`ForwardPass`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.ekf.layout import CORE_DIM, NOMINAL_DIM

__all__ = [
    "ForwardPass",
    "ForwardRecord",
    "MeasurementResult",
    "OdometryEstimate",
    "SpeedMeasurement",
    "VelocityMeasurement",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True, eq=False)
class VelocityMeasurement:
    """A window's mean velocity in the body (IMU) frame at the window end, with its covariance.

    ``velocity_body_mps`` (3,) is ``R_nb(t_end)^T (p(t_end) - p(t_start)) / (t_end - t_start)``, the
    learned direction of motion (issue "Beyond the paper"); ``covariance_mps2`` (3, 3) is symmetric
    positive definite, in the same frame. Timing and alignment rules are those of
    :class:`SpeedMeasurement`.
    """

    t_start_ns: int
    t_end_ns: int
    velocity_body_mps: FloatArray
    covariance_mps2: FloatArray

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_start_ns", int(self.t_start_ns))
        object.__setattr__(self, "t_end_ns", int(self.t_end_ns))
        v = np.array(self.velocity_body_mps, dtype=np.float64).reshape(-1)
        c = np.array(self.covariance_mps2, dtype=np.float64)
        object.__setattr__(self, "velocity_body_mps", v)
        object.__setattr__(self, "covariance_mps2", c)

    @property
    def speed_mps(self) -> float:
        """``|velocity_body_mps|``: the window speed this velocity implies."""
        return float(np.linalg.norm(self.velocity_body_mps))

    def invalid_reason(self) -> str | None:
        """``non_finite``, ``invalid`` (wrong shapes, an asymmetric or not positive-definite covariance),
        or None if valid."""
        v, c = self.velocity_body_mps, self.covariance_mps2
        if v.shape != (3,) or c.shape != (3, 3):
            return "invalid"
        vals = v.tolist() + c.ravel().tolist()  # plain floats: a few microseconds, not numpy's overheads
        if not all(math.isfinite(x) for x in vals):
            return "non_finite"
        a, b, d, b2, e, f, d2, f2, g = vals[3:]
        tol = 1e-9 * max(abs(x) for x in (a, e, g)) + 1e-15
        if abs(b - b2) > tol or abs(d - d2) > tol or abs(f - f2) > tol:
            return "invalid"
        # positive definite: the leading principal minors (Sylvester's criterion)
        m2 = a * e - b * b
        det = a * (e * g - f * f) - b * (b * g - f * d) + d * (b * f - e * d)
        if not (a > 0.0 and m2 > 0.0 and det > 0.0):
            return "invalid"
        return None


@dataclass(frozen=True)
class SpeedMeasurement:
    """A window speed: ``|p(t_end) - p(t_start)| / (t_end - t_start)``, its variance, optional parts.

    ``t_end_ns - t_start_ns`` must equal the filter's window and both ends must be clone instants
    (multiples of the hop); the filter rejects and counts anything else rather than raising here.
    Horizontal is ``|dp_xy| / W``, vertical ``|dp_z| / W``. ``velocity``: the same window's mean
    velocity when the model also predicts it (speed mode ``velocity`` applies that instead of the speed;
    not compared by ``==``).
    """

    t_start_ns: int
    t_end_ns: int
    speed_mps: float
    variance_mps2: float
    horizontal_mps: float | None = None
    horizontal_variance_mps2: float | None = None
    vertical_mps: float | None = None
    vertical_variance_mps2: float | None = None
    velocity: VelocityMeasurement | None = field(default=None, compare=False)
    _invalid: str | None = field(init=False, repr=False, compare=False, default=None)

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_start_ns", int(self.t_start_ns))
        object.__setattr__(self, "t_end_ns", int(self.t_end_ns))
        object.__setattr__(self, "speed_mps", float(self.speed_mps))
        object.__setattr__(self, "variance_mps2", float(self.variance_mps2))
        for name in ("horizontal_mps", "horizontal_variance_mps2", "vertical_mps", "vertical_variance_mps2"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, float(value))
        object.__setattr__(self, "_invalid", self._check())  # the fields are immutable floats

    def invalid_reason(self) -> str | None:
        """``non_finite``, ``invalid`` (a negative value or a variance not above 0), or None if valid
        (decided once, at construction: the chain asks up to four times per speed)."""
        return self._invalid

    def _check(self) -> str | None:
        values = [self.speed_mps, self.variance_mps2]
        parts = (
            self.horizontal_mps,
            self.horizontal_variance_mps2,
            self.vertical_mps,
            self.vertical_variance_mps2,
        )
        values += [v for v in parts if v is not None]
        if not all(math.isfinite(v) for v in values):
            return "non_finite"
        if min(values) < 0.0 or self.variance_mps2 <= 0.0:
            return "invalid"
        return None

    def components(self, variance_min_mps2: float) -> tuple[FloatArray, FloatArray, IntArray]:
        """The speed kernel's ``z``, ``var`` (3,) (total, horizontal, vertical; variances floored) and
        ``use`` (3,): with both parts the total is implied by them and left out."""
        z = np.zeros(3)
        var = np.ones(3)
        use = np.zeros(3, dtype=np.int64)
        z[0], var[0] = self.speed_mps, max(self.variance_mps2, variance_min_mps2)
        has_h = self.horizontal_mps is not None and self.horizontal_variance_mps2 is not None
        has_v = self.vertical_mps is not None and self.vertical_variance_mps2 is not None
        if has_h:
            z[1], var[1] = self.horizontal_mps, max(float(self.horizontal_variance_mps2), variance_min_mps2)  # type: ignore[arg-type]
        if has_v:
            z[2], var[2] = self.vertical_mps, max(float(self.vertical_variance_mps2), variance_min_mps2)  # type: ignore[arg-type]
        use[0] = 0 if (has_h and has_v) else 1
        use[1] = int(has_h)
        use[2] = int(has_v)
        return z, var, use


@dataclass(frozen=True, eq=False)
class OdometryEstimate:
    """The filter output at ``t_ns``, ready for ``nav_msgs/Odometry``.

    position_m (3,), orientation_wxyz (4,) ``q_nb``, velocity_nav_mps (3,), velocity_body_mps (3,),
    angular_rate_body_rad_s (3,) (bias-corrected last gyro sample), pose_covariance (6, 6) in REP-103
    order x y z roll pitch yaw (orientation error as rotation about the navigation axes),
    twist_covariance (6, 6) vx vy vz wx wy wz in the body frame (gyro white noise included).
    """

    t_ns: int
    position_m: FloatArray
    orientation_wxyz: FloatArray
    velocity_nav_mps: FloatArray
    velocity_body_mps: FloatArray
    angular_rate_body_rad_s: FloatArray
    pose_covariance: FloatArray
    twist_covariance: FloatArray


@dataclass(frozen=True)
class MeasurementResult:
    """What happened to one measurement.

    ``accepted``: it changed the state; ``pending``: held until the IMU reaches its time (applied then);
    ``reason``: ``applied`` or why not; ``nis``: normalised innovation squared (nan if not computed);
    ``innovation``: ``z - h(x)``; ``dof``: its dimension; ``t_applied_ns``: the filter time it was applied
    at; ``replayed_samples``: IMU samples replayed after a rollback (0 when on time).
    """

    accepted: bool
    reason: str
    nis: float = math.nan
    innovation: tuple[float, ...] = ()
    dof: int = 0
    t_applied_ns: int = 0
    pending: bool = False
    replayed_samples: int = 0


_TRIU = np.triu_indices(CORE_DIM)
_F_ROWS = 9  # rows 9..14 of F (the biases) are identity


def _pack_cov(P: FloatArray) -> FloatArray:
    return np.asarray(P[_TRIU], dtype=np.float64)


def _unpack_cov(packed: FloatArray) -> FloatArray:
    P = np.zeros((CORE_DIM, CORE_DIM))
    P[_TRIU] = packed
    return P + P.T - np.diag(np.diag(P))


class ForwardRecord:
    """Per-step record of a forward pass (``InsEkf(record=True)``), for the RTS smoother.

    Step ``k`` (0 = initialisation, then one per used IMU sample): time ``t_ns[k]``, nominal core
    prior/posterior (16,), core covariance prior (after propagation, before any update) and posterior
    (after every update at that sample) (15, 15), the transition ``F[k]`` (15, 15) from step
    ``k - 1`` to ``k`` (identity for a gap), and the still detector's decision at that sample
    (``still[k]``; False at the initialisation). Covariances are stored packed (upper triangle) and
    ``F`` without its constant bias rows: about 3.3 kB per step (20 MB per minute at 100 Hz).
    """

    def __init__(self) -> None:
        self._n = 0
        self._cap = 0
        self._t = np.zeros(0, dtype=np.int64)
        self._x_prior = np.zeros((0, NOMINAL_DIM))
        self._x_post = np.zeros((0, NOMINAL_DIM))
        self._p_prior = np.zeros((0, _TRIU[0].shape[0]))
        self._p_post = np.zeros((0, _TRIU[0].shape[0]))
        self._f = np.zeros((0, _F_ROWS, CORE_DIM))
        self._still = np.zeros(0, dtype=np.bool_)

    def __len__(self) -> int:
        return self._n

    def _grow(self) -> None:
        cap = max(1024, 2 * self._cap)
        for name in ("_t", "_x_prior", "_x_post", "_p_prior", "_p_post", "_f", "_still"):
            old = getattr(self, name)
            new = np.zeros((cap, *old.shape[1:]), dtype=old.dtype)
            new[: self._n] = old[: self._n]
            setattr(self, name, new)
        self._cap = cap

    def append_step(
        self, t_ns: int, x_prior: FloatArray, p_prior: FloatArray, f: FloatArray, *, still: bool = False
    ) -> None:
        """Append a step: its prior (16,), (15, 15) (also its posterior until :meth:`set_posterior`),
        its transition ``F`` (15, 15) and the still decision at its sample."""
        if self._n == self._cap:
            self._grow()
        k = self._n
        self._t[k] = t_ns
        self._x_prior[k] = x_prior
        self._p_prior[k] = _pack_cov(p_prior)
        self._f[k] = f[:_F_ROWS]
        self._still[k] = still
        self._x_post[k] = x_prior
        self._p_post[k] = self._p_prior[k]
        self._n += 1

    def set_posterior(self, k: int, x_post: FloatArray, p_post: FloatArray) -> None:
        """Set step ``k``'s posterior: nominal core (16,), core covariance (15, 15)."""
        self._x_post[k] = x_post
        self._p_post[k] = _pack_cov(p_post)

    def truncate(self, n: int) -> None:
        """Keep the first ``n`` steps (a rollback re-records the rest)."""
        self._n = min(self._n, n)

    @property
    def t_ns(self) -> IntArray:
        """Step times (n,)."""
        return self._t[: self._n].copy()

    @property
    def still(self) -> NDArray[np.bool_]:
        """The still detector's decision at each step (n,)."""
        return self._still[: self._n].copy()

    @property
    def x_prior(self) -> FloatArray:
        """Nominal core priors (n, 16)."""
        return self._x_prior[: self._n].copy()

    @property
    def x_post(self) -> FloatArray:
        """Nominal core posteriors (n, 16)."""
        return self._x_post[: self._n].copy()

    def prior_covariance(self, k: int) -> FloatArray:
        """Core covariance (15, 15) after propagation to step ``k``."""
        return _unpack_cov(self._p_prior[k])

    def posterior_covariance(self, k: int) -> FloatArray:
        """Core covariance (15, 15) after the updates at step ``k``."""
        return _unpack_cov(self._p_post[k])

    def transition(self, k: int) -> FloatArray:
        """``F`` (15, 15) from step ``k - 1`` to ``k``."""
        F = np.eye(CORE_DIM)
        F[:_F_ROWS] = self._f[k]
        return F


@dataclass(frozen=True, eq=False)
class ForwardPass:
    """What the smoothers need from a forward filter run (``InsEkf(record=True)``), one row per record
    step (n rows); made by :func:`deep_speed_ins.evaluation.forward.forward_pass`.

    record: the filter's record; imu (n, 6) the raw ``[gyro, accel]`` sample of each step (step 0:
    the sample the filter started at); still (n,) the still detector's decision at each step
    (``record.still``); fixes: (step, position (3,), covariance (3, 3)) of every fix the filter
    applied; speeds: the speeds handed to the filter (mode ``cnn``).
    """

    record: ForwardRecord
    imu: FloatArray
    still: NDArray[np.bool_]
    fixes: list[tuple[int, FloatArray, FloatArray]]
    speeds: list[SpeedMeasurement]
