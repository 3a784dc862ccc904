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
import os
from typing import Any, NamedTuple

import torch
from torch import nn
from torch.nn import functional as nnf

from deep_speed_ins.speed.architecture import (
    LOGVAR_MAX,
    LOGVAR_MIN,
    NUM_CHANNELS,
    PAPER_POOL,
    VELOCITY_OUTPUTS,
    ArchitectureConfig,
    DefaultSpeedNetConfig,
    Normalization,
    PaperSpeedNetConfig,
    VelocityNetConfig,
    architecture_config,
    paper_pooled_samples,
)
from deep_speed_ins.speed.canonical import canonicalize
from deep_speed_ins.speed.model_file import load_weights

__all__ = [
    "DefaultSpeedNet",
    "PaperSpeedNet",
    "SpeedOutput",
    "VelocityNet",
    "build_model",
    "gaussian_nll",
    "load_network",
    "network_for",
]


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
        self.pool = nn.MaxPool1d(PAPER_POOL[0], stride=PAPER_POOL[1])
        self.flat_features = 240 * paper_pooled_samples(n)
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
    return network_for(architecture_config(architecture, hyperparameters, normalization))


def network_for(config: ArchitectureConfig) -> nn.Module:
    """A freshly initialised torch network of ``config``'s architecture."""
    if isinstance(config, PaperSpeedNetConfig):
        return PaperSpeedNet(config)
    if isinstance(config, VelocityNetConfig):
        return VelocityNet(config)
    return DefaultSpeedNet(config)


def load_network(path: str | os.PathLike[str]) -> tuple[nn.Module, dict[str, Any]]:
    """The torch network stored at ``path`` (verified by :func:`~deep_speed_ins.speed.model_file.
    load_weights`; eval mode, float32) and its metadata: for training on from a model file and for
    checking the numpy forward pass against torch. Inference runs :mod:`deep_speed_ins.speed.forward`."""
    weights = load_weights(path)
    model = network_for(weights.config)
    model.load_state_dict({k: torch.from_numpy(v) for k, v in weights.arrays.items()}, strict=True)
    return model.eval(), weights.metadata


def gaussian_nll(mean: torch.Tensor, logvar: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean Gaussian negative log-likelihood (without the constant), all inputs ``(B,)``."""
    return 0.5 * (logvar + (target - mean) ** 2 * torch.exp(-logvar)).mean()
