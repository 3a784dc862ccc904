"""Evaluation harness on real recordings (../shared/data or $DEEP_SPEED_INS_DATA; skipped without it).

The data is CC BY-NC: nothing read here is written into the repository (reports go to ``tmp_path``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import shared_data_dir

from deep_speed_ins.data.datasets import resolve_data_dir
from deep_speed_ins.data.loaders import load_sequence
from deep_speed_ins.evaluation.config import EvalConfig
from deep_speed_ins.evaluation.recordings import load_recording
from deep_speed_ins.evaluation.run import run_evaluation

pytestmark = pytest.mark.shared_data


def _data() -> Path:
    return resolve_data_dir(shared_data_dir())


def test_one_advio_sequence_gives_sane_finite_numbers() -> None:
    cfg = EvalConfig(ground_truth="arkit", max_path_s=120.0)  # path experiments on the first 2 min
    report = run_evaluation([_data() / "advio" / "advio-02"], config=cfg)
    json.dumps(report, allow_nan=False)
    (seq,) = report["sequences"]
    assert seq["in_sample"] is True  # the shipped model trained on every shared sequence
    s = seq["speed"]
    assert s["n_windows"] > 300  # ~200 s at hop 0.5 s
    assert 0.02 < s["rmse_mps"] < 0.3
    assert s["rmse_mps"] < 0.6 * s["rmse_const_mps"]
    assert 0.4 < s["coverage_1sigma"] <= s["coverage_2sigma"] <= 1.0
    assert 60.0 < seq["distance_m"] < 300.0  # walking ~1.2 m/s for most of 120 s
    paths = seq["path_rmse_m"]
    assert all(math.isfinite(paths[m]) and paths[m] > 0.0 for m in ("none", "constant", "cnn", "oracle"))
    # ground-truth speeds at nearly every window (a few ARKit tracking losses have none)
    assert 0.9 * seq["n_speed_measurements"] < seq["n_oracle_speeds"] <= seq["n_speed_measurements"]
    assert math.isfinite(seq["dead_reckoning_oracle"]["final_error_pct"])
    # ground-truth window velocities (the velocity labels) at nearly every labelled window; over these
    # 120 s they hold the dead reckoning within 10 % of the distance (measured 3.1 %), where the oracle
    # speeds, which carry no direction of travel, end 50 % off
    assert seq["n_oracle_velocities"] > 0.9 * s["n_windows"]
    dov = seq["dead_reckoning_oracle_velocity"]
    print(
        "dead reckoning: oracle velocity",
        dov["final_error_pct"],
        "oracle speeds",
        seq["dead_reckoning_oracle"]["final_error_pct"],
    )
    assert dov["final_error_pct"] < 10.0
    assert dov["final_error_pct"] < seq["dead_reckoning_oracle"]["final_error_pct"]
    assert paths["oracle_velocity"] < paths["none"]
    assert paths["cnn"] < 5.0
    assert paths["ins_only"] > paths["cnn"]  # without ZUPTs or speeds the INS drifts between fixes
    dr = seq["dead_reckoning"]
    assert 0.0 < dr["final_error_pct"] < 60.0
    assert 0.0 < dr["ate_m"] < 100.0
    assert seq["path"]["init_still"] is True
    assert seq["path"]["n_fixes"] == 8  # 0, 17, ..., 119 s
    assert seq["path"]["duration_s"] == pytest.approx(120.0, abs=0.02)


def test_aalto_recording_is_z_up_and_windows_match_training() -> None:
    rec = load_recording(_data() / "aalto" / "swing-01", EvalConfig(hop_s=0.2))
    assert len(rec.labelled) == 791  # the model card's count for swing-01 at hop 0.2 s
    step = np.diff(rec.truth_position_m[:, 2])
    # ENU z up: walking on one floor keeps the height within a metre or so
    assert float(np.ptp(rec.truth_position_m[:, 2])) < 2.0
    assert float(np.max(np.ptp(rec.truth_position_m[:, :2], axis=0))) > 10.0
    assert np.all(np.isfinite(step))
    assert np.all(np.diff(rec.imu_t_ns) > 0)
    assert np.all(rec.imu_t_ns % 10_000_000 == 0)


def test_evaluation_windows_carry_the_training_velocity_labels() -> None:
    """Fold models of the velocity architecture train on the evaluation's labelled windows, so they carry
    the training's velocity labels; their norm is the speed label up to the ARKit time offset the velocity
    labels correct (measured RMS difference: advio-05 0.026 m/s, swing-01 0.0006 m/s)."""
    for name, bound in (("advio/advio-05", 0.06), ("aalto/swing-01", 0.01)):
        folder = _data() / name
        rec = load_recording(folder, EvalConfig(hop_s=0.2))
        v = rec.labelled.velocity_mps
        assert v is not None, name
        assert np.all(np.isfinite(v)), name
        d = np.linalg.norm(v, axis=1) - rec.labelled.speed_mps
        assert float(np.sqrt(np.mean(d**2))) < bound, name
        trained = load_sequence(folder, ground_truth="arkit", config=EvalConfig(hop_s=0.2).windowing())
        assert trained.velocity_mps is not None
        np.testing.assert_array_equal(rec.labelled.t_end_ns, trained.t_end_ns)
        np.testing.assert_allclose(v, trained.velocity_mps, atol=1e-6)
