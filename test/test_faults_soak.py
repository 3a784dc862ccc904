"""Fault suite (issue #8): numerical soak of the EKF with property-based (hypothesis) input sequences.

Long random sequences of IMU stretches (ordinary motion, still stretches that fire the ZUPT, and
extreme but finite readings: up to 1e3 rad/s and 1e3 m/s^2 noise, beyond the stream's saturation
limits of 34.8 rad/s and 156 m/s^2, so beyond anything the pipeline lets through), window speeds
(plausible, outliers, near-zero or huge variances) applied on time, late (rolled back) or too late,
and forward time jumps (gaps). After every step the filter must hold: ``P`` symmetric to rounding;
the core covariance positive definite (Cholesky of its correlation matrix, smallest eigenvalue over
the trace > 0); the augmented covariance (clones are copies of positions, so it may be singular)
positive semi-definite to rounding; the quaternion normalised within 1e-9; every number finite.

Found while writing this: at a specific force of 1e6 m/s^2 (a hundred thousand g) the propagation makes
the velocity error a near-exact linear function of the attitude error and the core covariance loses
positive definiteness to rounding (the correlation matrix's smallest eigenvalue reaches -3e-17). No
sensor reads that, and the stream now rejects readings at or beyond its saturation limits, so the
filter never sees it; the bound tested here is 1e3.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from deep_speed_ins.ekf.config import EkfConfig, SpeedMode
from deep_speed_ins.ekf.filter import InsEkf
from deep_speed_ins.ekf.records import SpeedMeasurement
from deep_speed_ins.geometry import quat_from_euler_rpy

CFG = EkfConfig(speed_mode=SpeedMode.CNN)
PERIOD_NS = CFG.period_ns
HOP_NS = CFG.clone_interval_ns
T0_NS = 1_700_000_000 * 1_000_000_000
G = np.array([0.0, 0.0, CFG.gravity_mps2])
SCALES = (0.0, 1e-6, 1e-2, 1.0, 30.0, 150.0, 1e3)

imu_op = st.tuples(
    st.just("imu"),
    st.integers(1, 250),  # samples
    st.sampled_from(SCALES),  # gyro scale (rad/s)
    st.sampled_from(SCALES),  # accel noise scale (m/s^2) around gravity
)
still_op = st.tuples(st.just("still"), st.integers(50, 200), st.just(0.0), st.just(0.0))
speed_op = st.tuples(
    st.just("speed"),
    st.integers(0, 9),  # hops late (beyond max_speed_delay_s = 6 hops: too late)
    st.sampled_from((0.0, 0.01, 0.7, 1.5, 3.0, 15.0, 1e3)),  # value, outliers included
    st.sampled_from((1e-8, 1e-4, 0.01, 0.25, 10.0, 1e4)),  # variance
)
gap_op = st.tuples(st.just("gap"), st.integers(11, 1000), st.just(0.0), st.just(0.0))  # 0.11 s .. 10 s
ops = st.lists(st.one_of(imu_op, imu_op, still_op, speed_op, speed_op, gap_op), min_size=10, max_size=40)


class Tally:
    """Worst values seen over every example (for the report) and what the sequences exercised."""

    def __init__(self) -> None:
        self.asym = 0.0
        self.core_eig_rel = np.inf
        self.full_eig_rel = np.inf
        self.qnorm = 0.0
        self.counters: dict[str, int] = {}
        self.examples = 0


TALLY = Tally()


def check(f: InsEkf) -> None:
    P = f.covariance(full=True)
    core = f.covariance()
    x = f.augmented_state()
    assert bool(np.isfinite(P).all())
    assert bool(np.isfinite(x).all())
    scale = max(1.0, float(np.max(np.abs(P))))
    asym = float(np.max(np.abs(P - P.T))) / scale
    assert asym <= 1e-12
    d = np.sqrt(np.diag(core))
    assert bool(np.all(d > 0.0))
    corr = core / np.outer(d, d)
    np.linalg.cholesky(0.5 * (corr + corr.T))  # raises unless positive definite
    core_rel = float(np.min(np.linalg.eigvalsh(corr))) / float(np.trace(corr))
    assert core_rel > 0.0
    full_rel = float(np.min(np.linalg.eigvalsh(0.5 * (P + P.T)))) / float(np.trace(P))
    assert full_rel >= -1e-12
    qnorm = abs(float(np.linalg.norm(x[6:10])) - 1.0)
    assert qnorm <= 1e-9
    TALLY.asym = max(TALLY.asym, asym)
    TALLY.core_eig_rel = min(TALLY.core_eig_rel, core_rel)
    TALLY.full_eig_rel = min(TALLY.full_eig_rel, full_rel)
    TALLY.qnorm = max(TALLY.qnorm, qnorm)


def run_sequence(seed: int, sequence: list[tuple[str, int, float, float]]) -> InsEkf:
    rng = np.random.default_rng(seed)
    f = InsEkf(CFG)
    f.initialize(T0_NS, np.zeros(3), np.zeros(3), quat_from_euler_rpy(0.1, -0.2, 0.5))
    t = T0_NS
    for kind, a, b, c in sequence:
        if kind in ("imu", "still"):
            stamps = t + PERIOD_NS * np.arange(1, a + 1, dtype=np.int64)
            gyro = rng.normal(size=(a, 3)) * (b if kind == "imu" else 1e-4)
            accel = G + rng.normal(size=(a, 3)) * (c if kind == "imu" else 1e-3)
            if a > 1 and rng.random() < 0.5:
                f.on_imu_batch(stamps, gyro, accel)
            else:
                for i in range(a):
                    f.on_imu(int(stamps[i]), gyro[i], accel[i])
            t = int(stamps[-1])
        elif kind == "gap":
            t += a * PERIOD_NS
            f.on_imu(t, rng.normal(size=3) * 0.1, G + rng.normal(size=3))
        else:
            t_end = (t // HOP_NS - a) * HOP_NS
            f.on_speed(SpeedMeasurement(t_end - CFG.window_ns, t_end, b, c))
        check(f)
    return f


@pytest.mark.faults
@settings(
    max_examples=600,  # about 15 s on one core
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(seed=st.integers(0, 2**31 - 1), sequence=ops)
def test_filter_stays_numerically_sound_over_random_sequences(
    seed: int, sequence: list[tuple[str, int, float, float]]
) -> None:
    f = run_sequence(seed, sequence)
    TALLY.examples += 1
    for key, value in f.counters.items():
        TALLY.counters[key] = TALLY.counters.get(key, 0) + value


@pytest.mark.faults
def test_soak_exercised_every_fault_class(fault_record: Any) -> None:
    """Runs after the property test (file order): the sequences reached every branch they target."""
    if TALLY.examples == 0:
        test_filter_stays_numerically_sound_over_random_sequences()
    c = TALLY.counters
    for key in (
        "steps",
        "gaps",
        "zupts",
        "speed_applied",
        "speed_rejected_gate",
        "speed_too_late",
        "rollbacks",
    ):
        assert c.get(key, 0) > 0, key
    outcome = (
        f"P symmetric (worst {TALLY.asym:.1e} relative), core P positive definite (worst min eigenvalue "
        f"of the correlation matrix over its trace {TALLY.core_eig_rel:.1e}), |q| - 1 <= {TALLY.qnorm:.1e}, "
        "all finite"
    )
    fault_record("filter numerics", "extreme but finite IMU readings (up to 1e3)", c["steps"], outcome)
    fault_record("filter numerics", "speed outliers and extreme variances", c["speed_in"], outcome)
    fault_record(
        "filter numerics",
        "late (rolled back) and too-late speeds",
        c["rollbacks"] + c["speed_too_late"],
        outcome,
    )
    fault_record("filter numerics", "forward time jumps (gaps)", c["gaps"], outcome)
