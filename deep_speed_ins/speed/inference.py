"""``SpeedEstimator``: batched IMU windows in, speed and variance out (numpy, CPU, no torch, no rclpy).

The estimator loads a verified model file (:func:`deep_speed_ins.speed.model_file.load_weights`) and
runs its numpy forward pass (:mod:`deep_speed_ins.speed.forward`) with a fixed number of BLAS threads
(``num_threads``, set for the whole process through threadpoolctl, as torch's intra-op threads were).

Batch invariance: a window's prediction is the same bit for bit however the windows are grouped into
calls (the forward pass works per window; pinned by a test), so the live node (a window or two per
call) and offline replay (a chunk's worth per call) feed the filter identical speeds.

Variances: the default network predicts a log-variance per output; it is multiplied by the
``variance_scale`` stored in the metadata (calibrated on held-out data at training time, 1.0 when
absent). The ``paper`` network has no variance head: its variance is the cross-validation RMSE^2
stored in the metadata (``metrics.variance_rmse_mps``), the same for every window, and
:attr:`SpeedEstimator.variance_source` says so; its (linear, unclamped) output is clipped at 0 m/s.

Velocity: a ``velocity`` model (:attr:`SpeedEstimator.provides_velocity`) also fills
``velocity_mps`` ``(B, 3)`` and ``velocity_covariance_mps2`` ``(B, 3, 3)``: the window's mean velocity
and its covariance in the device frame at the window end (``C = R_dev_G diag(h, h, v) R_dev_G^T``, the
variances times ``velocity_variance_scale``). Its windows are canonicalised first
(:mod:`deep_speed_ins.speed.canonical`, per window, so still batch-invariant).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from deep_speed_ins.errors import ConfigError, ModelFileError
from deep_speed_ins.speed.architecture import NUM_CHANNELS, VelocityNetConfig
from deep_speed_ins.speed.barometer_correction import BarometerCorrection
from deep_speed_ins.speed.canonical import canonicalize
from deep_speed_ins.speed.forward import NetworkForward, build_forward
from deep_speed_ins.speed.model_file import load_weights

__all__ = ["SpeedEstimator", "SpeedPrediction"]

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


class SpeedEstimator:
    """A loaded speed model; construct with :meth:`load`."""

    def __init__(self, network: NetworkForward, metadata: dict[str, Any], num_threads: int = 1) -> None:
        if not isinstance(num_threads, int) or num_threads < 1:
            raise ValueError(f"num_threads must be an int >= 1, got {num_threads!r}")
        self._network = network
        self._metadata = metadata
        self._architecture = str(metadata["architecture"]["name"])
        self._window_samples = int(metadata["window_samples"])
        self._window_s = float(metadata["window_s"])
        self._rate_hz = float(metadata["rate_hz"])
        scale = float(metadata.get("variance_scale", 1.0))
        if not (math.isfinite(scale) and scale > 0.0):
            raise ModelFileError(f"model variance_scale must be finite and > 0, got {scale}")
        self._variance_scale = scale
        self._velocity_scales: tuple[float, float] | None = None
        self._canonical_rate_hz: float | None = None
        if isinstance(network.config, VelocityNetConfig):
            self._canonical_rate_hz = float(network.config.rate_hz)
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
        self._barometer: BarometerCorrection | None = None
        if "barometer_correction" in metadata:
            try:
                self._barometer = BarometerCorrection.from_dict(metadata["barometer_correction"])
            except ConfigError as err:
                raise ModelFileError(f"model file: {err}") from None
        threadpool_limits(limits=num_threads, user_api="blas")

    @property
    def barometer_correction(self) -> BarometerCorrection | None:
        """The barometer correction the model file carries (``train`` fits it where the data has a
        barometer), or None."""
        return self._barometer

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
        :func:`deep_speed_ins.speed.model_file.load_weights`)."""
        weights = load_weights(path, expected_window_s=expected_window_s, expected_rate_hz=expected_rate_hz)
        return cls(build_forward(weights), weights.metadata, num_threads=num_threads)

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
        rot: F32 | None = None
        if self._canonical_rate_hz is not None:
            x, rot = canonicalize(arr, self._canonical_rate_hz)
        else:
            x = np.ascontiguousarray(arr, dtype=np.float32)
        out = self._network(x)
        speed = out.speed_mps
        if self._constant_variance is not None:
            # The paper network's linear output can dip below zero on still windows; a speed cannot.
            speed = np.maximum(speed, np.float32(0.0))
            return SpeedPrediction(speed, np.full(speed.shape, self._constant_variance, dtype=np.float32))
        if out.speed_logvar is None:
            raise ModelFileError(f"{self._architecture} network returned no variance")
        s = np.float32(self._variance_scale)

        def var(logvar: F32 | None) -> F32 | None:
            return None if logvar is None else np.exp(logvar) * s

        variance = var(out.speed_logvar)
        assert variance is not None
        velocity: F32 | None = None
        covariance: F32 | None = None
        if self._velocity_scales is not None and rot is not None:
            v_g, lv = out.velocity_g_mps, out.velocity_logvar
            if v_g is None or lv is None:
                raise ModelFileError(f"{self._architecture} network returned no velocity")
            sh, sv = self._velocity_scales
            var_g = np.exp(lv).astype(np.float64) * np.array([sh, sv])  # (B, 2)
            diag = var_g[:, [0, 0, 1]]
            r = rot.astype(np.float64)
            velocity = np.einsum("bij,bj->bi", r, v_g.astype(np.float64)).astype(np.float32)
            cov = np.einsum("bij,bj,bkj->bik", r, diag, r)
            covariance = (0.5 * (cov + cov.transpose(0, 2, 1))).astype(np.float32)
        return SpeedPrediction(
            speed_mps=speed,
            variance_mps2=variance,
            horizontal_mps=out.horizontal_mps,
            horizontal_variance_mps2=var(out.horizontal_logvar),
            vertical_mps=out.vertical_mps,
            vertical_variance_mps2=var(out.vertical_logvar),
            velocity_mps=velocity,
            velocity_covariance_mps2=covariance,
        )
