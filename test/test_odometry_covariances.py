"""The odometry covariances' numba kernel equals the readable numpy reference, batch and single row, and
the twist covariance is symmetric positive semi-definite."""

from __future__ import annotations

import numpy as np
import pytest
from support.odometry_reference import odometry_covariances_reference

from deep_speed_ins.ekf.odometry_covariance import odometry_covariances


def _states(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 16))
    q = rng.normal(size=(n, 4))
    x[:, 6:10] = q / np.linalg.norm(q, axis=1, keepdims=True)
    a = rng.normal(size=(n, 15, 15))
    return x, a @ np.transpose(a, (0, 2, 1)) * 1e-2


@pytest.mark.parametrize("n", [1, 7, 500])
def test_the_kernel_equals_the_reference(n: int) -> None:
    x, p = _states(n, n)
    got = odometry_covariances(x, p, 2.5e-6)
    want = odometry_covariances_reference(x, p, 2.5e-6)
    for g, w in zip(got, want, strict=True):
        assert g.shape == w.shape
        np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-14)
    twist = got[2]
    np.testing.assert_array_equal(twist, np.transpose(twist, (0, 2, 1)))
    assert np.linalg.eigvalsh(twist).min() > -1e-12
    # the pose block is a copy of P's position and attitude rows and columns, exactly
    pose_index = [0, 1, 2, 6, 7, 8]
    np.testing.assert_array_equal(got[1], p[:, pose_index][:, :, pose_index])


def test_a_non_contiguous_batch_is_accepted() -> None:
    x, p = _states(10, 3)
    got = odometry_covariances(x[::2], p[::2], 0.0)
    want = odometry_covariances_reference(x[::2], p[::2], 0.0)
    np.testing.assert_allclose(got[2], want[2], rtol=1e-12, atol=1e-14)
