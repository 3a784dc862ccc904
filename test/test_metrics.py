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
