"""metrics.PathLength: the path length of positions fed in batches (replay's summary)."""

from __future__ import annotations

import numpy as np
import pytest

from deep_speed_ins.metrics import PathLength, path_length_m


def _walk(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t_ns = np.arange(1, n + 1, dtype=np.int64) * 10_000_000
    position_m = np.cumsum(rng.normal(size=(n, 3)) * [0.02, 0.02, 0.005], axis=0)
    return t_ns, position_m


def test_batches_add_up_to_the_whole_path() -> None:
    t, p = _walk(1000)
    whole = path_length_m(p)
    for cuts in ([], [1], [7, 8, 500], list(range(0, 1000, 97))):
        acc = PathLength()
        for a, b in zip([0, *cuts], [*cuts, 1000], strict=True):
            acc.add(t[a:b], p[a:b])  # empty batches too
        assert acc.length_m == pytest.approx(whole, rel=1e-12)
        assert acc.non_finite == 0


def test_a_clock_reset_or_a_duplicate_stamp_is_not_travel() -> None:
    t, p = _walk(400, seed=1)
    acc = PathLength()
    acc.add(t, p)
    acc.add(t, p + 100.0)  # a looped bag: stamps restart, 100 m away
    assert acc.length_m == pytest.approx(2 * path_length_m(p), rel=1e-12)
    dup = PathLength()
    dup.add(np.array([1, 2, 2, 3]), np.array([[0, 0, 0], [1, 0, 0], [5, 0, 0], [6, 0, 0]], dtype=float))
    assert dup.length_m == pytest.approx(2.0)  # 0->1, then 5->6; the step at the repeated stamp is not


def test_non_finite_rows_are_left_out_and_counted() -> None:
    acc = PathLength()
    p = np.array([[0, 0, 0], [np.nan, 0, 0], [3, 4, 0], [np.inf, 1, 1]], dtype=float)
    acc.add(np.array([1, 2, 3, 4]), p)
    assert acc.length_m == pytest.approx(5.0)
    assert acc.non_finite == 2
    with pytest.raises(ValueError, match="shape"):
        acc.add(np.array([1, 2]), np.zeros((3, 3)))


def test_the_coverage_curve_gives_the_nominal_level_back_for_calibrated_errors() -> None:
    """Gaussian errors with their true variance: each level comes back within sampling error; variances
    four times too small (too confident) fall below the diagonal, four times too large above it."""
    from deep_speed_ins.metrics import CALIBRATION_LEVELS, coverage, coverage_curve

    rng = np.random.default_rng(3)
    n = 40_000
    sigma = rng.uniform(0.05, 0.5, n)
    target = rng.uniform(0.0, 2.0, n)
    predicted = target + rng.normal(size=n) * sigma
    curve = coverage_curve(predicted, target, sigma**2)
    assert len(curve) == len(CALIBRATION_LEVELS)
    np.testing.assert_allclose(curve, CALIBRATION_LEVELS, atol=0.01)
    assert curve[CALIBRATION_LEVELS.index(0.683)] == pytest.approx(
        coverage(predicted, target, sigma**2, 1.0), abs=1e-3
    )
    assert all(
        c < q - 0.1
        for c, q in zip(coverage_curve(predicted, target, sigma**2 / 4), CALIBRATION_LEVELS, strict=True)
        if 0.3 < q < 0.99
    )
    assert all(
        c > q
        for c, q in zip(coverage_curve(predicted, target, 4 * sigma**2), CALIBRATION_LEVELS, strict=True)
    )
    with pytest.raises(ValueError, match="levels"):
        coverage_curve(predicted, target, sigma**2, levels=(0.5, 1.0))
