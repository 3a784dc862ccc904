"""The filter consistency study (deep_speed_ins.evaluation.consistency) on a subset: what the filter must do
with
good speeds, asserted against the simulator's exact truth.

The subset is the first four seeds of three scenarios (120 s each, the product's still
initialisation). Measured with the default filter (docs/FILTER.md has the full study, 10 seeds x 8
scenarios): exact speeds give final errors of 4.5-8.0 % median here against 40-249 % with the constant
pseudo-speed, and RMS errors over the whole track (not only the end point) of 2.7-3.7 m against 31-103 m.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from deep_speed_ins.errors import ConfigError
from deep_speed_ins.evaluation.consistency import (
    RunResult,
    StudyConfig,
    exact_speeds,
    render_markdown,
    run_study,
    summarize,
)
from deep_speed_ins.sim.simulator import simulate

SCENARIOS = ("mixed", "stairs", "elevator")
SEEDS = (0, 1, 2, 3)


@pytest.fixture(scope="module")
def study() -> list[RunResult]:
    return run_study(StudyConfig(scenarios=SCENARIOS, seeds=SEEDS, speeds=("exact", "constant"), workers=2))


def _rows(results: list[RunResult], speeds: str, scenario: str | None = None) -> list[RunResult]:
    return [r for r in results if r.speeds == speeds and (scenario is None or r.scenario == scenario)]


def test_exact_speeds_make_a_much_better_track_than_the_constant(study: list[RunResult]) -> None:
    for scenario in SCENARIOS:
        exact = _rows(study, "exact", scenario)
        const = _rows(study, "constant", scenario)
        rms_exact = float(np.median([r.rms_error_m for r in exact]))
        rms_const = float(np.median([r.rms_error_m for r in const]))
        final_exact = float(np.median([r.final_error_pct for r in exact]))
        print(
            f"{scenario}: RMS exact {rms_exact:.1f} m, constant {rms_const:.1f} m; final {final_exact:.1f} %"
        )
        assert rms_exact < 0.35 * rms_const, scenario
        assert final_exact < 10.0, scenario


def test_exact_speeds_keep_the_filter_on_track(study: list[RunResult]) -> None:
    """At most two of the twelve runs lose the track (measured: two stairs runs; the filter before this
    work lost three), none goes non-finite, and the gate almost never rejects the speeds it is given."""
    exact = _rows(study, "exact")
    assert sum(r.diverged for r in exact) <= 2
    assert all(math.isfinite(r.final_error_m) for r in exact)
    gated = sum(r.speeds_rejected_gate for r in exact)
    applied = sum(r.speeds_applied for r in exact)
    assert gated <= 0.05 * (gated + applied)


def test_attitude_and_yaw_covariance_bounded_with_exact_speeds(study: list[RunResult]) -> None:
    """Mean NEES (3 dof attitude, 1 dof yaw) over the runs that kept the track (3 and 1 are consistent):
    measured 6.9 and 3.5 with the default filter."""
    kept = [r for r in _rows(study, "exact") if not r.diverged]
    print("attitude", [round(r.nees_attitude, 1) for r in kept], "yaw", [round(r.nees_yaw, 1) for r in kept])
    assert float(np.mean([r.nees_attitude for r in kept])) < 12.0
    assert float(np.mean([r.nees_yaw for r in kept])) < 7.0


@pytest.mark.xfail(
    strict=True,
    raises=AssertionError,
    reason="targets not met (docs/FILTER.md): position and velocity NEES far above their bands, and on "
    "straight walks a scalar speed cannot observe the cross-track velocity",
)
def test_targets_of_the_filter_issue(study: list[RunResult]) -> None:
    """The issue's targets on this subset: no divergence, NEES inside the 95 % band, final error
    <= 3 % median and <= 8 % in every run."""
    summary = summarize(_rows(study, "exact"))["exact"]["all"]
    lo, hi = summary["nees_band_3dof"]
    assert summary["diverged"] == 0
    for key in ("nees_position_mean", "nees_velocity_mean", "nees_attitude_mean"):
        assert lo <= summary[key] <= hi, key
    assert summary["final_error_pct_median"] <= 3.0
    assert summary["final_error_pct_max"] <= 8.0


def test_summary_and_tables(study: list[RunResult]) -> None:
    summary = summarize(study)
    assert set(summary) == {"exact", "constant"}
    block = summary["exact"]
    assert block["all"]["runs"] == len(SCENARIOS) * len(SEEDS)
    assert set(block) == {"all", *SCENARIOS}
    lo, hi = block["all"]["nees_band_3dof"]
    assert lo < 3.0 < hi
    table = render_markdown(summary)
    assert "### Speeds: exact" in table
    assert "| mixed |" in table


def test_exact_speeds_are_the_labels() -> None:
    rec = simulate("walk_turns", 20.0, seed=3)
    ends = np.arange(rec.truth_t_ns[0] + 2_000_000_000, rec.truth_t_ns[-1], 500_000_000)
    meas = exact_speeds(rec, ends, 2.0, 0.1)
    total, horizontal, vertical = rec.window_speed_parts_mps(ends, 2.0)
    assert [m.speed_mps for m in meas] == total.tolist()
    assert [m.horizontal_mps for m in meas] == horizontal.tolist()
    assert [m.vertical_mps for m in meas] == vertical.tolist()
    assert all(
        m.variance_mps2 == pytest.approx(0.01) and m.t_end_ns - m.t_start_ns == 2_000_000_000 for m in meas
    )


@pytest.mark.parametrize(
    "changes",
    [
        {"scenarios": ("nowhere",)},
        {"speeds": ("magic",)},
        {"seeds": ()},
        {"duration_s": 1.0},
        {"exact_sigma_mps": 0.0},
    ],
)
def test_study_config_is_validated(changes: dict[str, object]) -> None:
    with pytest.raises(ConfigError):
        StudyConfig(**changes)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def velocity_study() -> list[RunResult]:
    return run_study(
        StudyConfig(
            scenarios=("walk", "walk_turns"), seeds=(0, 1, 2), speeds=("exact", "exact_velocity"), workers=2
        )
    )


def test_exact_velocities_hold_the_direction_that_speeds_cannot(velocity_study: list[RunResult]) -> None:
    """The window velocity in the body frame (speed mode ``velocity``, the oracle of a learned direction
    of motion) ties the direction of travel to the body's heading. Measured on these six runs: no run
    diverges (exact scalar speeds: five of six), walk_turns 3.6-5.2 % final error (speeds 16-21 %),
    the straight walk 25-30 % (speeds 130-150 %: what remains is the heading drift of the gyro bias about
    the vertical, which nothing here observes), attitude NEES 1.7-8.4, yaw NEES 0.5-2.5."""
    for scenario, bound_pct in (("walk_turns", 8.0), ("walk", 40.0)):
        vel = _rows(velocity_study, "exact_velocity", scenario)
        spd = _rows(velocity_study, "exact", scenario)
        assert not any(r.diverged for r in vel), scenario
        assert max(r.final_error_pct for r in vel) < bound_pct, scenario
        assert float(np.median([r.rms_error_m for r in vel])) < 0.5 * float(
            np.median([r.rms_error_m for r in spd])
        ), scenario
        assert max(r.nees_attitude for r in vel) < 12.0, scenario
        assert float(np.mean([r.nees_yaw for r in vel])) < 4.0, scenario
        assert sum(r.speeds_rejected_gate for r in vel) <= 5, scenario
