"""Speed networks: the published ``paper`` CNN and the default NLL network with a variance head.

Both read a window of ``N`` IMU samples in the model channel order ``[gx, gy, gz, ax, ay, az]``
(rad/s, m/s^2), given as a tensor ``(B, N, 6)`` (time first, as the IMU stream emits it; the networks
transpose to channels-first for ``Conv1d``), and return a :class:`SpeedOutput`.

* ``paper``: Cortés, Solin, Kannala, "Deep learning based speed estimation for constraining
  strapdown inertial navigation on smartphones", MLSP 2018, exactly as published: Conv1d 6->60
  (kernel 3, groups 6), 60->120 (kernel 3, groups 6), 120->240 (kernel 3), ReLU after each,
  MaxPool1d(10, stride 6), flatten (7440 for N = 200), Linear 400, ReLU, Linear 100, ReLU, Linear 1.
  It regresses the speed only (no variance, no components). Its raw output is returned unclamped,
  as in the paper (trained with a squared loss, a linear output can go below zero on a still window).
* ``default``: the same family made lean and probabilistic. The input is scaled by fixed
  normalisation constants (one scale for the three gyro channels, one for the three accelerometer
  channels, so a rotation of the device frame stays a rotation), the norms ``|w|`` and ``|f|`` are
  appended as two rotation-invariant channels, then ``depth`` strided Conv1d + ReLU blocks, global
  mean and max pooling over time, one hidden Linear + ReLU, and six outputs: softplus speeds
  (total, horizontal, vertical; non-negative) and their log-variances (trained with the Gaussian
  negative log-likelihood).
* ``velocity``: the ``default`` trunk on a canonicalised window (:mod:`deep_speed_ins.speed.canonical`:
  every sample rotated into the device frame at the window end with the window's own gyro, then into
  the gravity-aligned frame ``G`` of the mean specific force). Beside the six speed outputs it predicts
  the window's mean velocity in ``G`` and two log-variances (horizontal, shared by ``x`` and ``y``, and
  vertical: a diagonal covariance that is invariant to a rotation about ``+z``). ``R_dev_G`` maps both
  back to the device frame at the window end: ``v_dev = R v_G``, ``C_dev = R C_G R^T``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, NamedTuple

import torch
from torch import nn
from torch.nn import functional as nnf

from deep_speed_ins.errors import ConfigError
from deep_speed_ins.speed.canonical import canonicalize

__all__ = [
    "ARCHITECTURES",
    "DefaultSpeedNet",
    "DefaultSpeedNetConfig",
    "Normalization",
    "PaperSpeedNet",
    "PaperSpeedNetConfig",
    "SpeedOutput",
    "VelocityNet",
    "VelocityNetConfig",
    "build_model",
    "gaussian_nll",
]

ARCHITECTURES = ("default", "paper", "velocity")
NUM_CHANNELS = 6
LOGVAR_MIN = -12.0
LOGVAR_MAX = 4.0


class SpeedOutput(NamedTuple):
    """Network outputs for a batch of ``B`` windows (all tensors ``(B,)``, float32).

    ``*_logvar`` and the component fields are None when the architecture lacks them. The velocity
    network adds ``velocity_g_mps`` ``(B, 3)`` (mean velocity in the gravity-aligned frame ``G``),
    ``velocity_logvar`` ``(B, 2)`` (log-variance of each horizontal axis, of the vertical axis) and
    ``rot_dev_g`` ``(B, 3, 3)`` (``R_dev_G``; None from :meth:`VelocityNet.forward_canonical`).
    """

    speed_mps: torch.Tensor
    speed_logvar: torch.Tensor | None
    horizontal_mps: torch.Tensor | None
    horizontal_logvar: torch.Tensor | None
    vertical_mps: torch.Tensor | None
    vertical_logvar: torch.Tensor | None
    velocity_g_mps: torch.Tensor | None = None
    velocity_logvar: torch.Tensor | None = None
    rot_dev_g: torch.Tensor | None = None


@dataclass(frozen=True)
class Normalization:
    """Fixed input normalisation of the default network (stored in the model file).

    ``gyro_scale_rad_s`` and ``accel_scale_mps2`` divide the vector channels (no offset, so the
    scaling commutes with rotations of the device frame); the appended norm channels are standardised
    with ``*_norm_mean`` / ``*_norm_std``.
    """

    gyro_scale_rad_s: float = 1.0
    accel_scale_mps2: float = 9.81
    gyro_norm_mean_rad_s: float = 0.5
    gyro_norm_std_rad_s: float = 0.5
    accel_norm_mean_mps2: float = 9.81
    accel_norm_std_mps2: float = 2.0

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConfigError(f"Normalization.{name} must be a finite number, got {value!r}")
            if ("scale" in name or "std" in name) and value <= 0.0:
                raise ConfigError(f"Normalization.{name} must be > 0, got {value}")

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class PaperSpeedNetConfig:
    """Hyperparameters of the published network (only the window length is free)."""

    window_samples: int = 200

    def __post_init__(self) -> None:
        if not isinstance(self.window_samples, int) or self.window_samples < 16:
            raise ConfigError(f"window_samples must be an int >= 16, got {self.window_samples!r}")


@dataclass(frozen=True)
class DefaultSpeedNetConfig:
    """Hyperparameters of the default network.

    ``width``: channels of every conv block; ``depth``: number of stride-2 conv blocks;
    ``kernel``: odd conv kernel size; ``hidden``: width of the hidden Linear layer.
    """

    window_samples: int = 200
    width: int = 48
    depth: int = 4
    kernel: int = 5
    hidden: int = 64
    normalization: Normalization = Normalization()

    def __post_init__(self) -> None:
        if not isinstance(self.window_samples, int) or self.window_samples < 16:
            raise ConfigError(f"window_samples must be an int >= 16, got {self.window_samples!r}")
        if not 4 <= self.width <= 512:
            raise ConfigError(f"width must be in [4, 512], got {self.width}")
        if not 1 <= self.depth <= 6 or self.window_samples // 2**self.depth < 2:
            raise ConfigError(f"depth must be in [1, 6] and leave >= 2 samples, got {self.depth}")
        if self.kernel < 1 or self.kernel % 2 == 0:
            raise ConfigError(f"kernel must be a positive odd int, got {self.kernel}")
        if not 4 <= self.hidden <= 1024:
            raise ConfigError(f"hidden must be in [4, 1024], got {self.hidden}")
        if not isinstance(self.normalization, Normalization):
            raise ConfigError("normalization must be a Normalization")

    def hyperparameters(self) -> dict[str, Any]:
        """JSON-ready hyperparameters (normalisation is stored separately in the model file)."""
        return {
            "window_samples": self.window_samples,
            "width": self.width,
            "depth": self.depth,
            "kernel": self.kernel,
            "hidden": self.hidden,
        }


def _check_input(x: torch.Tensor, window_samples: int) -> None:
    if x.dim() != 3 or x.shape[1] != window_samples or x.shape[2] != NUM_CHANNELS:
        raise ValueError(
            f"expected windows of shape (B, {window_samples}, {NUM_CHANNELS}), got {tuple(x.shape)}"
        )


class PaperSpeedNet(nn.Module):
    """The MLSP 2018 network; input ``(B, N, 6)``, output speed ``(B,)`` (no variance)."""

    def __init__(self, config: PaperSpeedNetConfig | None = None) -> None:
        super().__init__()
        self.config = config or PaperSpeedNetConfig()
        n = self.config.window_samples
        self.conv1 = nn.Conv1d(6, 60, kernel_size=3, groups=6)
        self.conv2 = nn.Conv1d(60, 120, kernel_size=3, groups=6)
        self.conv3 = nn.Conv1d(120, 240, kernel_size=3)
        self.pool = nn.MaxPool1d(10, stride=6)
        pooled = (n - 6 - 10) // 6 + 1
        self.flat_features = 240 * pooled
        self.fc1 = nn.Linear(self.flat_features, 400)
        self.fc2 = nn.Linear(400, 100)
        self.fc3 = nn.Linear(100, 1)

    def forward(self, x: torch.Tensor) -> SpeedOutput:
        _check_input(x, self.config.window_samples)
        h = x.transpose(1, 2)
        h = nnf.relu(self.conv1(h))
        h = nnf.relu(self.conv2(h))
        h = nnf.relu(self.conv3(h))
        h = self.pool(h).flatten(1)
        h = nnf.relu(self.fc1(h))
        h = nnf.relu(self.fc2(h))
        speed = self.fc3(h).squeeze(1)
        return SpeedOutput(speed, None, None, None, None, None)


class _ConvTrunk(nn.Module):
    """The trunk of ``default`` and ``velocity`` (module docstring): fixed input scaling plus the two
    norm channels, ``depth`` strided Conv1d + ReLU blocks, mean and max pooling over time, one hidden
    Linear + ReLU. :meth:`hidden_features` maps windows ``(B, N, 6)`` to ``(B, hidden)``."""

    input_scale: torch.Tensor  # (1, 6, 1) buffers, saved with the weights
    norm_mean: torch.Tensor  # (1, 2, 1)
    norm_std: torch.Tensor  # (1, 2, 1)

    def __init__(self, width: int, depth: int, kernel: int, hidden: int, norm: Normalization) -> None:
        super().__init__()
        scale = torch.tensor([norm.gyro_scale_rad_s] * 3 + [norm.accel_scale_mps2] * 3)
        self.register_buffer("input_scale", scale.reshape(1, 6, 1).float())
        self.register_buffer(
            "norm_mean",
            torch.tensor([norm.gyro_norm_mean_rad_s, norm.accel_norm_mean_mps2]).reshape(1, 2, 1).float(),
        )
        self.register_buffer(
            "norm_std",
            torch.tensor([norm.gyro_norm_std_rad_s, norm.accel_norm_std_mps2]).reshape(1, 2, 1).float(),
        )
        layers: list[nn.Module] = []
        in_ch = NUM_CHANNELS + 2
        for _ in range(depth):
            layers.append(nn.Conv1d(in_ch, width, kernel_size=kernel, stride=2, padding=kernel // 2))
            layers.append(nn.ReLU())
            in_ch = width
        self.features = nn.Sequential(*layers)
        self.fc1 = nn.Linear(2 * width, hidden)

    def hidden_features(self, x: torch.Tensor) -> torch.Tensor:
        raw = x.transpose(1, 2)  # (B, 6, N)
        norms = torch.stack([raw[:, 0:3].norm(dim=1), raw[:, 3:6].norm(dim=1)], dim=1)  # (B, 2, N)
        h = torch.cat([raw / self.input_scale, (norms - self.norm_mean) / self.norm_std], dim=1)
        h = self.features(h)
        h = torch.cat([h.mean(dim=2), h.amax(dim=2)], dim=1)
        return nnf.relu(self.fc1(h))


class DefaultSpeedNet(_ConvTrunk):
    """Lean probabilistic speed CNN; input ``(B, N, 6)``, six outputs (see module docstring)."""

    def __init__(self, config: DefaultSpeedNetConfig | None = None) -> None:
        c = config or DefaultSpeedNetConfig()
        super().__init__(c.width, c.depth, c.kernel, c.hidden, c.normalization)
        self.config = c
        self.head = nn.Linear(c.hidden, 6)
        # Start the log-variances near a plausible (0.2 m/s)^2 so early NLL gradients are sane.
        with torch.no_grad():
            self.head.bias[1::2].fill_(math.log(0.04))

    def forward(self, x: torch.Tensor) -> SpeedOutput:
        _check_input(x, self.config.window_samples)
        out = self.head(self.hidden_features(x))
        means = nnf.softplus(out[:, 0::2])
        logvars = out[:, 1::2].clamp(LOGVAR_MIN, LOGVAR_MAX)
        return SpeedOutput(means[:, 0], logvars[:, 0], means[:, 1], logvars[:, 1], means[:, 2], logvars[:, 2])


@dataclass(frozen=True)
class VelocityNetConfig:
    """Hyperparameters of the velocity network (the ``default`` trunk; ``rate_hz`` is the sample rate
    the in-window de-rotation integrates the gyro with)."""

    window_samples: int = 200
    rate_hz: float = 100.0
    width: int = 48
    depth: int = 4
    kernel: int = 5
    hidden: int = 64
    normalization: Normalization = Normalization()

    def __post_init__(self) -> None:
        DefaultSpeedNetConfig(
            self.window_samples, self.width, self.depth, self.kernel, self.hidden, self.normalization
        )
        if not (isinstance(self.rate_hz, (int, float)) and math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ConfigError(f"rate_hz must be a finite number > 0, got {self.rate_hz!r}")

    def hyperparameters(self) -> dict[str, Any]:
        """JSON-ready hyperparameters (normalisation is stored separately in the model file)."""
        return {
            "window_samples": self.window_samples,
            "rate_hz": float(self.rate_hz),
            "width": self.width,
            "depth": self.depth,
            "kernel": self.kernel,
            "hidden": self.hidden,
        }


VELOCITY_OUTPUTS = 11
"""Six speed outputs (as ``default``), the velocity in G (3) and its two log-variances."""


class VelocityNet(_ConvTrunk):
    """Speed and mean-velocity CNN on canonicalised windows (see the module docstring).

    :meth:`forward` takes raw windows ``(B, N, 6)`` and canonicalises them
    (:func:`deep_speed_ins.speed.canonical.canonicalize`, numpy, no gradient);
    :meth:`forward_canonical` takes windows already in ``G`` (training canonicalises once per set).
    """

    def __init__(self, config: VelocityNetConfig | None = None) -> None:
        c = config or VelocityNetConfig()
        super().__init__(c.width, c.depth, c.kernel, c.hidden, c.normalization)
        self.config = c
        self.head = nn.Linear(c.hidden, VELOCITY_OUTPUTS)
        with torch.no_grad():
            self.head.bias[1:6:2].fill_(math.log(0.04))
            self.head.bias[6:9].zero_()
            self.head.bias[9:11].fill_(math.log(0.04))

    def forward_canonical(self, x_g: torch.Tensor) -> SpeedOutput:
        """Outputs for windows ``(B, N, 6)`` already in ``G`` (``rot_dev_g`` None)."""
        _check_input(x_g, self.config.window_samples)
        out = self.head(self.hidden_features(x_g))
        means = nnf.softplus(out[:, 0:6:2])
        logvars = out[:, 1:6:2].clamp(LOGVAR_MIN, LOGVAR_MAX)
        return SpeedOutput(
            means[:, 0],
            logvars[:, 0],
            means[:, 1],
            logvars[:, 1],
            means[:, 2],
            logvars[:, 2],
            velocity_g_mps=out[:, 6:9],
            velocity_logvar=out[:, 9:11].clamp(LOGVAR_MIN, LOGVAR_MAX),
        )

    def forward(self, x: torch.Tensor) -> SpeedOutput:
        """Outputs for raw windows ``(B, N, 6)``, ``rot_dev_g`` included."""
        _check_input(x, self.config.window_samples)
        x_g, rot = canonicalize(x.detach().cpu().numpy(), self.config.rate_hz)
        out = self.forward_canonical(torch.from_numpy(x_g).to(x.device))
        return out._replace(rot_dev_g=torch.from_numpy(rot).to(x.device))


def build_model(
    architecture: str, hyperparameters: dict[str, Any], normalization: Normalization | None = None
) -> nn.Module:
    """Network of ``architecture`` (``"default"``, ``"paper"`` or ``"velocity"``) with JSON
    ``hyperparameters``.

    Raises :class:`ConfigError` for an unknown architecture or invalid/unknown hyperparameters.
    """
    try:
        if architecture == "paper":
            return PaperSpeedNet(PaperSpeedNetConfig(**hyperparameters))
        if architecture == "default":
            cfg = DefaultSpeedNetConfig(**hyperparameters, normalization=normalization or Normalization())
            return DefaultSpeedNet(cfg)
        if architecture == "velocity":
            vcfg = VelocityNetConfig(**hyperparameters, normalization=normalization or Normalization())
            return VelocityNet(vcfg)
    except TypeError as err:
        raise ConfigError(f"invalid hyperparameters for {architecture!r}: {err}") from err
    raise ConfigError(f"unknown architecture {architecture!r}; expected one of {ARCHITECTURES}")


def gaussian_nll(mean: torch.Tensor, logvar: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean Gaussian negative log-likelihood (without the constant), all inputs ``(B,)``."""
    return 0.5 * (logvar + (target - mean) ** 2 * torch.exp(-logvar)).mean()
