"""Quaternion and rotation helpers: identities every other module relies on."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from deep_speed_ins.geometry import (
    quat_conj,
    quat_exp,
    quat_from_euler_rpy,
    quat_from_rotmat,
    quat_log,
    quat_mul,
    quat_normalize,
    quat_rotate,
    quat_to_euler_rpy,
    quat_to_rotmat,
    roll_pitch_from_accel,
    rotmat_exp,
    skew,
)

RNG = np.random.default_rng(7)
PHIS = RNG.normal(size=(50, 3))


@pytest.mark.parametrize("phi", PHIS)
def test_exp_log_and_matrix_round_trips(phi: np.ndarray) -> None:
    q = quat_exp(phi)
    r = quat_to_rotmat(q)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(quat_from_rotmat(r), quat_normalize(q), atol=1e-12)
    angle = np.linalg.norm(phi)
    expected = phi if angle < np.pi else phi * (1.0 - 2.0 * np.pi / angle)
    np.testing.assert_allclose(quat_log(q), expected, atol=1e-9)


def test_hamilton_product_composes_rotations() -> None:
    for p_phi, q_phi in itertools.pairwise(PHIS):
        p, q = quat_exp(p_phi), quat_exp(q_phi)
        np.testing.assert_allclose(
            quat_to_rotmat(quat_mul(p, q)), quat_to_rotmat(p) @ quat_to_rotmat(q), atol=1e-12
        )
        np.testing.assert_allclose(quat_mul(p, quat_conj(p)), [1, 0, 0, 0], atol=1e-12)


def test_rotation_about_z_by_90_degrees() -> None:
    q = quat_exp([0.0, 0.0, np.pi / 2])
    np.testing.assert_allclose(quat_rotate(q, [1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(
        rotmat_exp([0.0, 0.0, np.pi / 2]) @ [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], atol=1e-15
    )


def test_small_angles_are_exact_to_first_order() -> None:
    phi = np.array([1e-10, -2e-10, 3e-10])
    np.testing.assert_allclose(quat_log(quat_exp(phi)), phi, rtol=1e-9)
    np.testing.assert_allclose(quat_exp(np.zeros((2, 3))), [[1, 0, 0, 0], [1, 0, 0, 0]])


def test_euler_round_trip_and_gravity_tilt() -> None:
    g_n = np.array([0.0, 0.0, 9.81])
    for roll, pitch, yaw in RNG.uniform(-1.2, 1.2, size=(30, 3)):
        q = quat_from_euler_rpy(roll, pitch, yaw)
        np.testing.assert_allclose(quat_to_euler_rpy(q), [roll, pitch, yaw], atol=1e-12)
        specific_force_b = quat_to_rotmat(q).T @ g_n  # still device: f_b = R^T (0 - g_n), g_n = -z g
        np.testing.assert_allclose(roll_pitch_from_accel(specific_force_b), [roll, pitch], atol=1e-12)


def test_skew_is_cross_product() -> None:
    a, b = RNG.normal(size=(2, 3))
    np.testing.assert_allclose(skew(a) @ b, np.cross(a, b), atol=1e-15)


def test_zero_quaternion_is_refused() -> None:
    with pytest.raises(ValueError, match="zero or non-finite"):
        quat_normalize([0.0, 0.0, 0.0, 0.0])
