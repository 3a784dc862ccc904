"""The model file a benchmark runs: the shipped one, or where it is missing a fresh untrained default
network (timings depend on the architecture, not on the weights)."""

from __future__ import annotations

from pathlib import Path

from deep_speed_ins.errors import ModelFileError
from deep_speed_ins.speed.model_file import default_model_path, save_model

__all__ = ["bench_model_path", "save_untrained_model"]


def save_untrained_model(tmp: Path) -> Path:
    """Save a freshly initialised default network (2 s windows at 100 Hz) in ``tmp``; its path (torch is
    imported here only, so a benchmark that finds the shipped model measures a process without it)."""
    from deep_speed_ins.speed.network import DefaultSpeedNet  # noqa: PLC0415

    net = DefaultSpeedNet()
    path = tmp / "untrained.safetensors"
    save_model(
        path,
        net,
        architecture="default",
        hyperparameters=net.config.hyperparameters(),
        window_s=2.0,
        rate_hz=100.0,
        normalization=net.config.normalization,
    )
    return path


def bench_model_path(tmp: Path) -> tuple[Path, bool]:
    """The shipped model and True, or an untrained one saved in ``tmp`` and False."""
    try:
        return default_model_path(), True
    except ModelFileError:
        return save_untrained_model(tmp), False
