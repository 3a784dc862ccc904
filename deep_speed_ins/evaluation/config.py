"""Settings of an evaluation (:class:`EvalConfig`) and the names of its experiments and baselines."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from deep_speed_ins.data.datasets import WindowingConfig
from deep_speed_ins.errors import ConfigError
from deep_speed_ins.units import CONSTANT_PSEUDO_SPEED_MPS

__all__ = [
    "EXTRA_PATH_MODES",
    "ORACLE_SIGMA_MPS",
    "ORACLE_VELOCITY_PATH_MODE",
    "PATH_MODES",
    "VELOCITY_PATH_MODE",
    "EvalConfig",
]

ORACLE_SIGMA_MPS = 0.1
PATH_MODES: tuple[str, ...] = ("none", "constant", "cnn")
EXTRA_PATH_MODES: tuple[str, ...] = ("ins_only", "cnn_no_gate", "oracle")
"""``ins_only``: mode ``none`` with the ZUPTs off too (the paper's pure-INS baseline);
``cnn_no_gate``: mode ``cnn`` with the filter's chi-square gate off (an ablation); ``oracle``: the
filter's mode ``cnn`` fed the ground-truth window speeds (:func:`oracle_speeds`), the bound any speed
model can give this filter."""
VELOCITY_PATH_MODE = "velocity"
"""The filter's speed mode ``velocity`` fed the model's window velocities (a learned direction of
motion); run only when the model has the velocity head, so its keys are absent otherwise."""
ORACLE_VELOCITY_PATH_MODE = "oracle_velocity"
"""The filter's speed mode ``velocity`` fed the ground-truth window velocities in the device frame at
the window end (:func:`oracle_velocities`: the velocity model's training labels, sigma
``oracle_sigma_mps`` per axis), the bound any velocity model can give this filter; run only for
recordings with velocity labels (ADVIO and Aalto folders with ARKit ground truth), so its keys are
absent otherwise."""


def _positive(name: str, value: object) -> None:
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not math.isfinite(value)
        or value <= 0
    ):
        raise ConfigError(f"EvalConfig.{name} must be a finite number > 0, got {value!r}")


@dataclass(frozen=True)
class EvalConfig:
    """Settings of one evaluation (see the module docstring for what each experiment does).

    ``hop_s``: window hop of the evaluation windows and the CNN speeds given to the filter (the node's);
    ``fix_interval_s``: ground-truth fixes every this many seconds, ``fix_sigma_m`` their standard
    deviation; ``init_still_s``: accelerometer averaging for the initial roll and pitch, and the start
    counts as standing when the ground truth moves less than ``still_speed_mps`` over it;
    ``align_distance_m``: metres of travel used for the initial yaw; ``max_path_s``: cut the path and
    dead-reckoning experiments after this many seconds (None: whole sequence);
    ``initial_yaw_sigma_rad``: initial yaw standard deviation of the path experiments (loose: the
    start-yaw alignment, a speed-only dead-reckoning pass over the first metres, is 49 deg off the yaw
    the fixes give by median over the shared recordings, so the fixes must be free to correct it);
    ``dead_reckoning_yaw_sigma_rad``: the same for the dead-reckoning runs, which have no fixes;
    ``oracle_sigma_mps``: standard deviation given to the filter with each oracle speed (total,
    horizontal and vertical alike; mode ``oracle``); ``cnn_variance_scale``: the CNN speeds' variances
    (total, horizontal, vertical) and the covariance of a window velocity (speed mode ``velocity``) are
    multiplied by it where they enter the filter and the smoother (dead reckoning, the start alignment
    and the path experiments; the speed metrics keep the model's variances): a study knob, 1
    reproduces the nodes;
    ``use_barometer``: correct the CNN speeds of climbing windows with the recording's pressure, as
    ``speed_node`` does (the model file's correction; with ``--cross-validate`` one fitted per fold on
    the other folds' out-of-fold predictions);
    ``ground_truth``: ``arkit`` or ``pose`` (ADVIO); ground truth within ``jump_margin_s`` of a step
    faster than ``max_step_speed_mps`` (or across a gap > ``max_truth_gap_s``) is not used.
    """

    hop_s: float = 0.5
    fix_interval_s: float = 17.0
    fix_sigma_m: float = 0.1
    init_still_s: float = 1.0
    align_distance_m: float = 10.0
    max_path_s: float | None = None
    initial_yaw_sigma_rad: float = 1.0
    dead_reckoning_yaw_sigma_rad: float = 0.1
    constant_speed_mps: float = CONSTANT_PSEUDO_SPEED_MPS
    oracle_sigma_mps: float = ORACLE_SIGMA_MPS
    cnn_variance_scale: float = 1.0
    ground_truth: str = "arkit"
    max_truth_gap_s: float = 0.2
    max_step_speed_mps: float = 4.0
    jump_margin_s: float = 1.0
    still_speed_mps: float = 0.1
    use_barometer: bool = True

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name in ("ground_truth", "max_path_s", "use_barometer"):
                continue
            _positive(f.name, getattr(self, f.name))
        if self.max_path_s is not None:
            _positive("max_path_s", self.max_path_s)
        if self.ground_truth not in ("arkit", "pose"):
            raise ConfigError(f"EvalConfig.ground_truth must be 'arkit' or 'pose', got {self.ground_truth!r}")
        if abs(self.hop_s * 100.0 - round(self.hop_s * 100.0)) > 1e-9:
            raise ConfigError(f"EvalConfig.hop_s must be a multiple of 0.01 s, got {self.hop_s}")

    def windowing(self) -> WindowingConfig:
        """The windowing of the evaluation windows (labels screened like training)."""
        return WindowingConfig(
            hop_s=self.hop_s, max_truth_gap_s=self.max_truth_gap_s, max_step_speed_mps=self.max_step_speed_mps
        )
