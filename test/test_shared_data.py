"""Real recordings (../shared/data or $DEEP_SPEED_INS_DATA): loaders, sign convention, shipped model.

Skipped automatically (test/conftest.py) when the data folder is absent; the data is CC BY-NC and
never copied into the repository.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import shared_data_dir

from deep_speed_ins.data.datasets import WindowingConfig, resolve_data_dir
from deep_speed_ins.data.loaders import load_aalto_sequence, load_advio_sequence
from deep_speed_ins.metrics import rmse
from deep_speed_ins.speed.inference import SpeedEstimator
from deep_speed_ins.speed.model_file import default_model_path

pytestmark = pytest.mark.shared_data
CFG = WindowingConfig(hop_s=0.5)


def _data() -> Path:
    return resolve_data_dir(shared_data_dir())


@pytest.mark.parametrize("ground_truth", ["pose", "arkit"])
def test_advio_sequence_loads_with_sane_labels(ground_truth: str) -> None:
    ws = load_advio_sequence(_data() / "advio" / "advio-01", ground_truth=ground_truth, config=CFG)
    b = len(ws)
    assert b > 400  # about 260 s at 0.5 s hop
    assert ws.windows.shape == (b, 200, 6)
    assert ws.windows.dtype == np.float32
    assert np.all(ws.t_end_ns % 500_000_000 == 0)
    # REP-145: specific force including gravity, |f| about g, +g on the (upright phone's) +y axis.
    check = ws.reports[0].accel_check
    assert check is not None
    assert check.rep145
    assert check.applied_sign == 1
    assert check.norm_mps2 == pytest.approx(9.81, abs=0.3)
    norms = np.linalg.norm(ws.windows[:, :, 3:6], axis=2).mean(axis=1)
    assert np.median(norms) == pytest.approx(9.8, abs=0.3)
    assert np.mean(ws.windows[:, :, 4]) > 5.0
    assert np.all((ws.speed_mps >= 0.0) & (ws.speed_mps <= 3.0))
    assert np.all(ws.horizontal_mps <= ws.speed_mps + 1e-5)
    assert np.all(ws.vertical_mps <= ws.speed_mps + 1e-5)
    walking = ws.speed_mps[ws.mode == "walking"]
    standing = ws.speed_mps[ws.mode == "standing"]
    assert 0.8 < float(np.median(walking)) < 1.7
    assert float(np.median(standing)) < 0.2
    escalator = ws.vertical_mps[ws.mode == "escalator"]
    assert float(np.median(escalator)) > 0.15  # escalators in advio-01 move vertically


def test_aalto_static_recording_is_slow() -> None:
    ws = load_aalto_sequence(_data() / "aalto" / "static-01", config=CFG)
    assert len(ws) > 150
    assert set(ws.mode) == {"standing"}
    check = ws.reports[0].accel_check
    assert check is not None
    assert check.rep145
    assert float(np.median(ws.speed_mps)) < 0.3


def test_shipped_model_beats_the_constant_baseline() -> None:
    est = SpeedEstimator.load(default_model_path(), expected_window_s=2.0, expected_rate_hz=100.0)
    gt = str(est.metadata["training"]["data"]["ground_truth"]["advio"]).split()[0]
    ws = load_advio_sequence(_data() / "advio" / "advio-12", ground_truth=gt, config=CFG)
    pred = est.predict(ws.windows)
    model_rmse = rmse(pred.speed_mps, ws.speed_mps)
    constant_rmse = rmse(np.full(len(ws), 0.75), ws.speed_mps)
    assert model_rmse < 0.6 * constant_rmse
    within_2sigma = np.mean(np.abs(pred.speed_mps - ws.speed_mps) <= 2.0 * np.sqrt(pred.variance_mps2))
    assert within_2sigma > 0.8
