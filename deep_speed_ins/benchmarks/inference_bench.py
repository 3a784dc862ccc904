"""Speed-CNN inference latency and throughput on the CPU (one BLAS thread, as the node runs it).

``run()`` loads the shipped default model (or, where it is missing, saves a freshly initialised default
network to a temporary model file: the timing depends on the architecture, not on the weight values)
and times :meth:`SpeedEstimator.predict` end to end (input checks, the numpy forward pass, output
conversion) on batch-1 calls and on batches of ``BATCH`` windows. The shipped velocity model (both heads:
speeds and the window velocity, its in-window de-rotation included) is timed the same way when it is
there (``velocity_*`` keys).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from deep_speed_ins.benchmarks.bench_model import bench_model_path
from deep_speed_ins.errors import ModelFileError
from deep_speed_ins.speed.inference import SpeedEstimator
from deep_speed_ins.speed.model_file import default_velocity_model_path

__all__ = ["BATCH", "run"]

BATCH = 64
_WARMUP = 20


def _estimator(tmp: Path) -> tuple[SpeedEstimator, float]:
    path, shipped = bench_model_path(tmp)
    return SpeedEstimator.load(path, num_threads=1), 1.0 if shipped else 0.0


def _time_per_call_s(fn: object, x: np.ndarray, min_calls: int, min_time_s: float) -> float:
    predict = getattr(fn, "predict")  # noqa: B009
    for _ in range(_WARMUP):
        predict(x)
    calls = 0
    start = time.perf_counter()
    while calls < min_calls or time.perf_counter() - start < min_time_s:
        predict(x)
        calls += 1
    return (time.perf_counter() - start) / calls


def run(min_time_s: float = 1.0) -> dict[str, float]:
    """``inference_ms_per_window_b1`` (median of 5 rounds), ``inference_windows_per_s_b64``,
    ``inference_shipped_model`` (1.0 when the shipped model was timed)."""
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        est, shipped = _estimator(Path(tmp))
        n = est.window_samples
        x1 = rng.normal(0.0, 1.0, (1, n, 6)).astype(np.float32)
        xb = rng.normal(0.0, 1.0, (BATCH, n, 6)).astype(np.float32)
        b1 = [_time_per_call_s(est, x1, 50, min_time_s / 5) for _ in range(5)]
        tb = _time_per_call_s(est, xb, 10, min_time_s)
    out = {
        "inference_ms_per_window_b1": float(np.median(b1)) * 1e3,
        f"inference_windows_per_s_b{BATCH}": BATCH / tb,
        "inference_shipped_model": shipped,
    }
    try:
        vel = SpeedEstimator.load(default_velocity_model_path(), num_threads=1)
    except ModelFileError:
        return out
    x1 = rng.normal(0.0, 1.0, (1, vel.window_samples, 6)).astype(np.float32)
    x1[..., 4] += 9.81  # gravity: the velocity head's tilt frame needs a specific force to point at
    xb = np.repeat(x1, BATCH, axis=0) + rng.normal(0.0, 0.1, (BATCH, vel.window_samples, 6)).astype(
        np.float32
    )
    v1 = [_time_per_call_s(vel, x1, 50, min_time_s / 5) for _ in range(5)]
    vb = _time_per_call_s(vel, xb, 10, min_time_s)
    out["velocity_inference_ms_per_window_b1"] = float(np.median(v1)) * 1e3
    out[f"velocity_inference_windows_per_s_b{BATCH}"] = BATCH / vb
    return out


if __name__ == "__main__":
    for key, value in run().items():
        print(f"{key}: {value:.4g}")
