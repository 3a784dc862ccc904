"""The speed networks' architectures without torch: hyperparameters, constants and weight shapes.

Both implementations of the networks build from this module: :mod:`deep_speed_ins.speed.network`
(torch, for training) and :mod:`deep_speed_ins.speed.forward` (numpy, the inference every consumer of a
model file runs: nodes, replay, evaluation). :func:`parameter_shapes` is the contract between them: the
names and shapes of the tensors a model file of each architecture stores (the torch modules'
``state_dict``; pinned by a test). The architectures themselves are described in
:mod:`deep_speed_ins.speed.network`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from deep_speed_ins.errors import ConfigError

__all__ = [
    "ARCHITECTURES",
    "LOGVAR_MAX",
    "LOGVAR_MIN",
    "NUM_CHANNELS",
    "PAPER_POOL",
    "VELOCITY_OUTPUTS",
    "ArchitectureConfig",
    "DefaultSpeedNetConfig",
    "Normalization",
    "PaperSpeedNetConfig",
    "VelocityNetConfig",
    "architecture_config",
    "parameter_shapes",
]

ARCHITECTURES = ("default", "paper", "velocity")
NUM_CHANNELS = 6
LOGVAR_MIN = -12.0
LOGVAR_MAX = 4.0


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

PAPER_POOL = (10, 6)
"""The paper network's MaxPool1d (kernel, stride)."""

ArchitectureConfig = PaperSpeedNetConfig | DefaultSpeedNetConfig | VelocityNetConfig


def architecture_config(
    architecture: str, hyperparameters: dict[str, Any], normalization: Normalization | None = None
) -> ArchitectureConfig:
    """The configuration of ``architecture`` (``"default"``, ``"paper"`` or ``"velocity"``) with JSON
    ``hyperparameters``.

    Raises :class:`ConfigError` for an unknown architecture or invalid/unknown hyperparameters.
    """
    try:
        if architecture == "paper":
            return PaperSpeedNetConfig(**hyperparameters)
        if architecture == "default":
            return DefaultSpeedNetConfig(**hyperparameters, normalization=normalization or Normalization())
        if architecture == "velocity":
            return VelocityNetConfig(**hyperparameters, normalization=normalization or Normalization())
    except TypeError as err:
        raise ConfigError(f"invalid hyperparameters for {architecture!r}: {err}") from err
    raise ConfigError(f"unknown architecture {architecture!r}; expected one of {ARCHITECTURES}")


def paper_pooled_samples(window_samples: int) -> int:
    """Time steps after the paper network's three kernel-3 convolutions and its pooling."""
    kernel, stride = PAPER_POOL
    return (window_samples - 6 - kernel) // stride + 1


def parameter_shapes(config: ArchitectureConfig) -> dict[str, tuple[int, ...]]:
    """Names and shapes of the tensors a model file of ``config``'s architecture stores."""
    if isinstance(config, PaperSpeedNetConfig):
        flat = 240 * paper_pooled_samples(config.window_samples)
        layers: dict[str, tuple[int, ...]] = {
            "conv1": (60, 1, 3),
            "conv2": (120, 10, 3),
            "conv3": (240, 120, 3),
        }
        layers |= {"fc1": (400, flat), "fc2": (100, 400), "fc3": (1, 100)}
        shapes: dict[str, tuple[int, ...]] = {}
        for name, shape in layers.items():
            shapes[f"{name}.weight"] = shape
            shapes[f"{name}.bias"] = (shape[0],)
        return shapes
    outputs = VELOCITY_OUTPUTS if isinstance(config, VelocityNetConfig) else 6
    shapes = {"input_scale": (1, 6, 1), "norm_mean": (1, 2, 1), "norm_std": (1, 2, 1)}
    in_ch = NUM_CHANNELS + 2
    for i in range(config.depth):
        shapes[f"features.{2 * i}.weight"] = (config.width, in_ch, config.kernel)
        shapes[f"features.{2 * i}.bias"] = (config.width,)
        in_ch = config.width
    shapes |= {"fc1.weight": (config.hidden, 2 * config.width), "fc1.bias": (config.hidden,)}
    shapes |= {"head.weight": (outputs, config.hidden), "head.bias": (outputs,)}
    return shapes
