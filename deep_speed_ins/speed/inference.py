"""``SpeedEstimator``: batched IMU windows in, speed and variance out (torch, CPU, no rclpy).

The estimator loads a verified model file (:mod:`deep_speed_ins.speed.model_file`) and runs it under
``torch.inference_mode()`` on the CPU with a fixed number of intra-op threads.

Batch invariance: the CPU kernels round differently for different batch sizes (a window predicted
alone and inside a batch of 40 differed in the last bits), and a filter amplifies such differences, so
the live node (a window or two per call) and offline replay (a chunk's worth per call) drifted apart.
:meth:`SpeedEstimator.predict` therefore always runs the network on blocks of exactly
:data:`BATCH_WINDOWS` windows, zero-padding the last block: a window's prediction is then the same bit
for bit however the windows are grouped into calls (pinned by a test). Padding costs little: at most
``BATCH_WINDOWS - 1`` extra windows per call.

Variances: the default network predicts a log-variance per output; it is multiplied by the
``variance_scale`` stored in the metadata (calibrated on held-out data at training time, 1.0 when
absent). The ``paper`` network has no variance head: its variance is the cross-validation RMSE^2
stored in the metadata (``metrics.variance_rmse_mps``), the same for every window, and
:attr:`SpeedEstimator.variance_source` says so; its (linear, unclamped) output is clipped at 0 m/s.

Velocity: a ``velocity`` model (:attr:`SpeedEstimator.provides_velocity`) also fills
``velocity_mps`` ``(B, 3)`` and ``velocity_covariance_mps2`` ``(B, 3, 3)``: the window's mean velocity
and its covariance in the device frame at the window end (``C = R_dev_G diag(h, h, v) R_dev_G^T``, the
variances times ``velocity_variance_scale``). Its windows are canonicalised
(:mod:`deep_speed_ins.speed.canonical`, per window, so still batch-invariant) before the padding.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from deep_speed_ins.errors import ModelFileError
from deep_speed_ins.speed.canonical import canonicalize
from deep_speed_ins.speed.model_file import load_model
from deep_speed_ins.speed.network import NUM_CHANNELS, SpeedOutput, VelocityNet

__all__ = ["BATCH_WINDOWS", "SpeedEstimator", "SpeedPrediction"]

BATCH_WINDOWS = 16
"""Windows per network call (module docstring: batch invariance)."""

F32 = NDArray[np.float32]


@dataclass(frozen=True)
class SpeedPrediction:
    """Predictions for ``B`` windows; speed arrays are ``(B,)`` float32 (components None if absent).

    ``velocity_mps`` ``(B, 3)`` and ``velocity_covariance_mps2`` ``(B, 3, 3)`` (symmetric positive
    definite, calibrated): the window's mean velocity in the device frame at the window end, m/s and
    m^2/s^2; None unless the model has the velocity head.
    """

    speed_mps: F32
    variance_mps2: F32
    horizontal_mps: F32 | None = None
    horizontal_variance_mps2: F32 | None = None
    vertical_mps: F32 | None = None
    vertical_variance_mps2: F32 | None = None
    velocity_mps: F32 | None = None
    velocity_covariance_mps2: F32 | None = None


def _to_np(t: torch.Tensor) -> F32:
    return t.detach().cpu().numpy().astype(np.float32, copy=False)


class SpeedEstimator:
    """A loaded speed model; construct with :meth:`load`."""

    def __init__(self, model: torch.nn.Module, metadata: dict[str, Any], num_threads: int = 1) -> None:
        if not isinstance(num_threads, int) or num_threads < 1:
            raise ValueError(f"num_threads must be an int >= 1, got {num_threads!r}")
        self._model = model.eval()
        self._metadata = metadata
        self._num_threads = num_threads
        self._architecture = str(metadata["architecture"]["name"])
        self._window_samples = int(metadata["window_samples"])
        self._window_s = float(metadata["window_s"])
        self._rate_hz = float(metadata["rate_hz"])
        scale = float(metadata.get("variance_scale", 1.0))
        if not (math.isfinite(scale) and scale > 0.0):
            raise ModelFileError(f"model variance_scale must be finite and > 0, got {scale}")
        self._variance_scale = scale
        self._velocity_scales: tuple[float, float] | None = None
        if isinstance(model, VelocityNet):
            vs = metadata.get("velocity_variance_scale", [1.0, 1.0])
            if not (
                isinstance(vs, list)
                and len(vs) == 2
                and all(isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in vs)
            ):
                raise ModelFileError(f"model velocity_variance_scale must be two numbers > 0, got {vs!r}")
            self._velocity_scales = (float(vs[0]), float(vs[1]))
        self._constant_variance: float | None = None
        if self._architecture == "paper":
            rmse = (metadata.get("metrics") or {}).get("variance_rmse_mps")
            if not isinstance(rmse, (int, float)) or not (math.isfinite(rmse) and rmse > 0.0):
                raise ModelFileError(
                    "paper model file lacks metrics.variance_rmse_mps (needed as its variance)"
                )
            self._constant_variance = float(rmse) ** 2
        torch.set_num_threads(num_threads)

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str],
        *,
        num_threads: int = 1,
        expected_window_s: float | None = None,
        expected_rate_hz: float | None = None,
    ) -> SpeedEstimator:
        """Load and verify the model file at ``path`` (see
        :func:`deep_speed_ins.speed.model_file.load_model`)."""
        loaded = load_model(path, expected_window_s=expected_window_s, expected_rate_hz=expected_rate_hz)
        return cls(loaded.model, loaded.metadata, num_threads=num_threads)

    @property
    def metadata(self) -> dict[str, Any]:
        """The model file's metadata (architecture, window, rate, metrics, ...)."""
        return self._metadata

    @property
    def architecture(self) -> str:
        return self._architecture

    @property
    def window_samples(self) -> int:
        return self._window_samples

    @property
    def window_s(self) -> float:
        return self._window_s

    @property
    def rate_hz(self) -> float:
        return self._rate_hz

    @property
    def provides_components(self) -> bool:
        """Whether horizontal and vertical speeds (with variances) are predicted."""
        return self._architecture != "paper"

    @property
    def provides_velocity(self) -> bool:
        """Whether the device-frame mean velocity and its 3x3 covariance are predicted."""
        return self._velocity_scales is not None

    @property
    def variance_source(self) -> str:
        """``"predicted"`` (network head x variance_scale) or ``"cv_rmse"`` (constant, paper model)."""
        return "cv_rmse" if self._constant_variance is not None else "predicted"

    def predict(self, windows: NDArray[Any]) -> SpeedPrediction:
        """Speeds for ``windows`` ``(B, N, 6)`` float32 ``[gx gy gz ax ay az]`` (rad/s, m/s^2)."""
        arr = np.asarray(windows)
        if arr.ndim != 3 or arr.shape[1] != self._window_samples or arr.shape[2] != NUM_CHANNELS:
            raise ValueError(
                f"windows must have shape (B, {self._window_samples}, {NUM_CHANNELS}), got {arr.shape}"
            )
        if arr.shape[0] == 0:
            raise ValueError("windows must hold at least one window")
        if not np.all(np.isfinite(arr)):
            raise ValueError("windows must be finite")
        if torch.get_num_threads() != self._num_threads:
            torch.set_num_threads(self._num_threads)
        n = arr.shape[0]
        blocks = -(-n // BATCH_WINDOWS)
        x_np = np.zeros((blocks * BATCH_WINDOWS, *arr.shape[1:]), dtype=np.float32)
        rot: F32 | None = None
        if self._velocity_scales is not None:
            x_np[:n], rot = canonicalize(arr, float(getattr(self._model, "config").rate_hz))  # noqa: B009
            net = getattr(self._model, "forward_canonical")  # noqa: B009
        else:
            x_np[:n] = arr
            net = self._model
        x = torch.from_numpy(x_np)
        with torch.inference_mode():
            parts = [net(x[i : i + BATCH_WINDOWS]) for i in range(0, x.shape[0], BATCH_WINDOWS)]

        def cat(field: str) -> torch.Tensor | None:
            if getattr(parts[0], field) is None:
                return None
            return torch.cat([getattr(p, field) for p in parts])[:n]

        speed_t = cat("speed_mps")
        assert speed_t is not None
        out = SpeedOutput(
            speed_t,
            cat("speed_logvar"),
            cat("horizontal_mps"),
            cat("horizontal_logvar"),
            cat("vertical_mps"),
            cat("vertical_logvar"),
        )
        speed = _to_np(out.speed_mps)
        if self._constant_variance is not None:
            # The paper network's linear output can dip below zero on still windows; a speed cannot.
            speed = np.maximum(speed, np.float32(0.0))
            return SpeedPrediction(speed, np.full(speed.shape, self._constant_variance, dtype=np.float32))
        if out.speed_logvar is None:
            raise ModelFileError(f"{self._architecture} network returned no variance")
        s = self._variance_scale

        def var(logvar: torch.Tensor | None) -> F32 | None:
            return None if logvar is None else _to_np(torch.exp(logvar) * s)

        variance = var(out.speed_logvar)
        assert variance is not None
        velocity: F32 | None = None
        covariance: F32 | None = None
        if self._velocity_scales is not None and rot is not None:
            v_g = cat("velocity_g_mps")
            lv = cat("velocity_logvar")
            assert v_g is not None
            assert lv is not None
            sh, sv = self._velocity_scales
            var_g = torch.exp(lv).numpy().astype(np.float64) * np.array([sh, sv])  # (B, 2)
            diag = var_g[:, [0, 0, 1]]
            r = rot.astype(np.float64)
            velocity = np.einsum("bij,bj->bi", r, v_g.numpy().astype(np.float64)).astype(np.float32)
            cov = np.einsum("bij,bj,bkj->bik", r, diag, r)
            covariance = (0.5 * (cov + cov.transpose(0, 2, 1))).astype(np.float32)
        return SpeedPrediction(
            speed_mps=speed,
            variance_mps2=variance,
            horizontal_mps=None if out.horizontal_mps is None else _to_np(out.horizontal_mps),
            horizontal_variance_mps2=var(out.horizontal_logvar),
            vertical_mps=None if out.vertical_mps is None else _to_np(out.vertical_mps),
            vertical_variance_mps2=var(out.vertical_logvar),
            velocity_mps=velocity,
            velocity_covariance_mps2=covariance,
        )
