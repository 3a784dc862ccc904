"""Training of the speed networks (CPU, deterministic by seed): :func:`train_model`.

Augmentation (training batches only): a uniformly random 3-D rotation of the device frame per window,
applied to gyro and accelerometer together (the speed labels are invariant to it), plus small per-window
bias and scale perturbations.

The default network is trained with the beta-NLL (Seitzer et al., ICLR 2022, beta = 0.5) form of the
Gaussian negative log-likelihood on speed, horizontal and vertical speed; the ``paper`` network with
the squared error. Its predicted variances are then calibrated: one scale, fitted on validation data
so that 68 % / 95 % of errors fall within 1 / 2 sigma, is stored in the model file.

The ``velocity`` network is trained on windows canonicalised once
(:func:`deep_speed_ins.speed.canonical.canonicalize`, into the gravity-aligned frame ``G``), its
velocity labels rotated alike (``v_G = R_dev_G^T v_dev``). Augmentation: a uniformly random rotation
about ``+z`` of ``G`` per window, applied to the window and its velocity label together (this is what
makes the network yaw-equivariant; a rotation of the raw device frame only changes the yaw of ``G``),
plus the same bias and scale perturbations. Loss: the speed losses of ``default`` plus
``velocity_weight`` times the beta-NLL of the three velocity components in ``G`` (diagonal covariance,
one variance for both horizontal axes); windows without a velocity label (NaN) count for speed only.
Early stopping on the mean of the validation speed RMSE and per-axis velocity RMSE; two velocity
variance scales (horizontal, vertical) are calibrated like the speed scale.

Every architecture runs the same epoch loop (:func:`_fit`: AdamW, one-cycle schedule, gradient
clipping, early stopping on a validation metric); what differs is the mini-batch loss and the metric.
Cross-validation is in :mod:`deep_speed_ins.speed.cross_validation`, the whole ``train`` job in
:mod:`deep_speed_ins.speed.training_report`.
"""

from __future__ import annotations

import copy
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from deep_speed_ins.data.datasets import WindowSet
from deep_speed_ins.errors import ConfigError, DataError
from deep_speed_ins.geometry import quat_normalize, quat_to_rotmat
from deep_speed_ins.metrics import fit_variance_scale
from deep_speed_ins.speed.architecture import (
    ARCHITECTURES,
    DefaultSpeedNetConfig,
    Normalization,
    VelocityNetConfig,
)
from deep_speed_ins.speed.canonical import canonicalize
from deep_speed_ins.speed.network import VelocityNet, build_model
from deep_speed_ins.speed.predictions import labels_in_g, predict, velocity_rmse, velocity_variance_scales

__all__ = [
    "TrainConfig",
    "TrainResult",
    "augment_windows",
    "compute_normalization",
    "random_rotations",
    "train_model",
]

_BETA_NLL = 0.5
F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


@dataclass(frozen=True)
class TrainConfig:
    """Training hyperparameters (see the module docstring for the protocol).

    ``mode_oversample``: motion modes whose training windows each epoch repeats that many times (e.g.
    ``{"stairs": 4}``), for the modes the data holds few of; empty: every window once.
    """

    architecture: str = "default"
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    epochs: int = 30
    batch_size: int = 128
    learning_rate: float = 2e-3
    weight_decay: float = 1e-4
    patience: int = 6
    seed: int = 0
    augment: bool = True
    gyro_bias_std_rad_s: float = 0.02
    accel_bias_std_mps2: float = 0.1
    scale_std: float = 0.02
    component_weight: float = 0.5
    velocity_weight: float = 1.0
    mode_oversample: dict[str, int] = field(default_factory=dict)
    num_threads: int = 1
    max_train_windows: int | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        if self.architecture not in ARCHITECTURES:
            raise ConfigError(f"architecture must be one of {ARCHITECTURES}, got {self.architecture!r}")
        for name in ("epochs", "batch_size", "patience", "num_threads"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ConfigError(f"TrainConfig.{name} must be an int >= 1, got {value!r}")
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ConfigError(f"learning_rate must be > 0, got {self.learning_rate}")
        for name in (
            "weight_decay",
            "gyro_bias_std_rad_s",
            "accel_bias_std_mps2",
            "scale_std",
            "component_weight",
            "velocity_weight",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"TrainConfig.{name} must be finite and >= 0, got {value}")
        for mode, times in self.mode_oversample.items():
            if (
                not isinstance(mode, str)
                or isinstance(times, bool)
                or not isinstance(times, int)
                or times < 1
            ):
                raise ConfigError(
                    f"mode_oversample needs mode names and whole numbers >= 1, got {mode!r}: {times!r}"
                )
        if self.max_train_windows is not None and self.max_train_windows < 1:
            raise ConfigError(f"max_train_windows must be >= 1 or None, got {self.max_train_windows}")


@dataclass
class TrainResult:
    """A trained network, its normalisation, loss history and the epoch kept."""

    model: nn.Module
    normalization: Normalization | None
    hyperparameters: dict[str, Any]
    train_loss: list[float]
    val_rmse_mps: list[float]
    best_epoch: int
    variance_scale: float
    wall_s: float
    velocity_variance_scales: tuple[float, float] | None = None

    def calibration_metadata(self) -> dict[str, Any]:
        """The model-file metadata of the calibrated variance scales."""
        out: dict[str, Any] = {"variance_scale": self.variance_scale}
        if self.velocity_variance_scales is not None:
            out["velocity_variance_scale"] = list(self.velocity_variance_scales)
        return out


# --------------------------------------------------------------------------------- augmentation


def random_rotations(n: int, rng: np.random.Generator) -> F64:
    """``n`` uniformly distributed rotation matrices ``(n, 3, 3)`` (normalised Gaussian quaternions)."""
    q = quat_normalize(rng.standard_normal((n, 4)))
    return quat_to_rotmat(q)


def augment_windows(
    windows: F32,
    rng: np.random.Generator,
    *,
    rotate: bool = True,
    gyro_bias_std_rad_s: float = 0.0,
    accel_bias_std_mps2: float = 0.0,
    scale_std: float = 0.0,
) -> F32:
    """Augmented copy of ``windows`` ``(B, N, 6)``: one rotation per window applied to gyro and accel
    alike (``v' = R v``), then per-window, per-axis scale ``1 + N(0, scale_std)`` and bias."""
    b = windows.shape[0]
    out = windows.astype(np.float32, copy=True)
    if rotate:
        r = random_rotations(b, rng).astype(np.float32)  # (B, 3, 3)
        out[:, :, 0:3] = np.einsum("bij,bnj->bni", r, out[:, :, 0:3])
        out[:, :, 3:6] = np.einsum("bij,bnj->bni", r, out[:, :, 3:6])
    if scale_std > 0:
        out *= (1.0 + scale_std * rng.standard_normal((b, 1, 6))).astype(np.float32)
    if gyro_bias_std_rad_s > 0:
        out[:, :, 0:3] += (gyro_bias_std_rad_s * rng.standard_normal((b, 1, 3))).astype(np.float32)
    if accel_bias_std_mps2 > 0:
        out[:, :, 3:6] += (accel_bias_std_mps2 * rng.standard_normal((b, 1, 3))).astype(np.float32)
    return out


def compute_normalization(windows: F32) -> Normalization:
    """Normalisation constants of the default network from training windows ``(B, N, 6)``."""
    if windows.shape[0] == 0:
        raise DataError("cannot compute normalisation from zero windows")
    g = np.linalg.norm(windows[:, :, 0:3].astype(np.float64), axis=2)
    a = np.linalg.norm(windows[:, :, 3:6].astype(np.float64), axis=2)
    return Normalization(
        gyro_scale_rad_s=float(max(np.sqrt(np.mean(g**2) / 3.0), 1e-3)),
        accel_scale_mps2=float(max(np.sqrt(np.mean(a**2) / 3.0), 1e-3)),
        gyro_norm_mean_rad_s=float(g.mean()),
        gyro_norm_std_rad_s=float(max(g.std(), 1e-3)),
        accel_norm_mean_mps2=float(a.mean()),
        accel_norm_std_mps2=float(max(a.std(), 1e-3)),
    )


# -------------------------------------------------------------------------------------- training


def _loss(arch: str, out: Any, y: torch.Tensor, component_weight: float) -> torch.Tensor:
    if arch == "paper":
        return torch.mean((out.speed_mps - y[:, 0]) ** 2)
    total = torch.zeros(())
    pairs = [
        (out.speed_mps, out.speed_logvar, 1.0),
        (out.horizontal_mps, out.horizontal_logvar, component_weight),
        (out.vertical_mps, out.vertical_logvar, component_weight),
    ]
    for k, (mean, logvar, weight) in enumerate(pairs):
        if weight == 0.0:
            continue
        nll = 0.5 * (logvar + (y[:, k] - mean) ** 2 * torch.exp(-logvar))
        total = total + weight * torch.mean(nll * torch.exp(logvar.detach()) ** _BETA_NLL)
    return total


def _velocity_nll(out: Any, v_g: torch.Tensor) -> torch.Tensor:
    """Beta-NLL of the velocity in ``G`` (``v_g`` ``(B, 3)``, NaN rows = unlabelled, left out)."""
    labelled = ~torch.isnan(v_g[:, 0])
    if not bool(labelled.any()):
        return torch.zeros(())
    mean = out.velocity_g_mps[labelled]
    lv = out.velocity_logvar[labelled]
    logvar = torch.stack([lv[:, 0], lv[:, 0], lv[:, 1]], dim=1)
    nll = 0.5 * (logvar + (v_g[labelled] - mean) ** 2 * torch.exp(-logvar))
    return torch.mean(torch.sum(nll * torch.exp(logvar.detach()) ** _BETA_NLL, dim=1))


def _yaw_augment(x_g: F32, v_g: F32, rng: np.random.Generator) -> tuple[F32, F32]:
    """Rotate windows in ``G`` ``(B, N, 6)`` and their labels ``(B, 3)`` about ``+z`` by a uniformly
    random angle per window (copies)."""
    yaw = rng.uniform(-math.pi, math.pi, x_g.shape[0])
    c, s = np.cos(yaw).astype(np.float32), np.sin(yaw).astype(np.float32)
    x = x_g.copy()
    v = v_g.copy()
    for k in (0, 3):
        a, b = x_g[:, :, k], x_g[:, :, k + 1]
        x[:, :, k] = c[:, None] * a - s[:, None] * b
        x[:, :, k + 1] = s[:, None] * a + c[:, None] * b
    v[:, 0] = c * v_g[:, 0] - s * v_g[:, 1]
    v[:, 1] = s * v_g[:, 0] + c * v_g[:, 1]
    return x, v


def _targets(ws: WindowSet) -> F32:
    return np.stack([ws.speed_mps, ws.horizontal_mps, ws.vertical_mps], axis=1).astype(np.float32)


def _noise(config: TrainConfig) -> dict[str, float]:
    """The bias and scale perturbations of :func:`augment_windows` that ``config`` asks for."""
    return {
        "gyro_bias_std_rad_s": config.gyro_bias_std_rad_s,
        "accel_bias_std_mps2": config.accel_bias_std_mps2,
        "scale_std": config.scale_std,
    }


def _subsample(n: int, config: TrainConfig, rng: np.random.Generator) -> NDArray[np.int64] | None:
    """Sorted indices of ``config.max_train_windows`` of ``n`` windows, or None to keep all."""
    if config.max_train_windows is not None and n > config.max_train_windows:
        return np.sort(rng.choice(n, config.max_train_windows, replace=False))
    return None


def _epoch_index(modes: NDArray[Any], config: TrainConfig) -> NDArray[np.int64] | None:
    """The windows of one epoch with those of the modes in ``config.mode_oversample`` repeated that
    many times (``modes`` (n,): each training window's motion mode); None when nothing is repeated."""
    times = np.ones(modes.shape[0], dtype=np.int64)
    for mode, k in config.mode_oversample.items():
        times[modes == mode] = k
    if bool(np.all(times == 1)):
        return None
    return np.repeat(np.arange(modes.shape[0], dtype=np.int64), times)


@dataclass
class _Fit:
    """What the epoch loop of :func:`_fit` needs of one architecture.

    ``batch_loss(idx)``: the loss of the training windows ``idx`` (augmented here); ``validate()``:
    the validation metric to minimise and its log text, None without validation data; ``epoch_index``:
    the windows of one epoch, some repeated (:attr:`TrainConfig.mode_oversample`), or None: each once.
    """

    model: nn.Module
    n_train: int
    batch_loss: Callable[[NDArray[np.int64]], torch.Tensor]
    validate: Callable[[], tuple[float, str]] | None
    epoch_index: NDArray[np.int64] | None = None


@dataclass
class _Fitted:
    train_loss: list[float] = field(default_factory=list)
    val_metric: list[float] = field(default_factory=list)
    best_epoch: int = 0


def _fit(
    fit: _Fit,
    config: TrainConfig,
    rng: np.random.Generator,
    *,
    n_epochs: int,
    desc: str,
    log: Callable[[str], None] | None,
) -> _Fitted:
    """Train ``fit.model`` in place (AdamW, one-cycle learning rate, gradient norm clipped at 5) for
    ``n_epochs``, or until ``config.patience`` epochs bring no better validation metric; it ends with
    the weights of the best epoch (the last one without validation), in eval mode."""
    from tqdm import tqdm  # noqa: PLC0415  (only the training path needs it)

    model = fit.model
    optimizer = torch.optim.AdamW(
        model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
    )
    per_epoch = fit.n_train if fit.epoch_index is None else int(fit.epoch_index.shape[0])
    steps_per_epoch = math.ceil(per_epoch / config.batch_size)
    scheduler = torch.optim.lr_scheduler.OneCycleLR(
        optimizer, max_lr=config.learning_rate, total_steps=max(n_epochs * steps_per_epoch, 1), pct_start=0.15
    )
    out = _Fitted()
    best_state = copy.deepcopy(model.state_dict())
    best_metric = math.inf
    bar = tqdm(range(n_epochs), desc=desc, disable=not config.progress, file=sys.stderr, leave=False)
    for epoch in bar:
        model.train()
        if fit.epoch_index is None:
            order = rng.permutation(fit.n_train)
        else:
            order = fit.epoch_index[rng.permutation(per_epoch)]
        total = 0.0
        for i in range(0, order.size, config.batch_size):
            idx = order[i : i + config.batch_size]
            loss = fit.batch_loss(idx)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()  # type: ignore[no-untyped-call]
            nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            optimizer.step()
            scheduler.step()
            total += float(loss.detach()) * idx.size
        out.train_loss.append(total / order.size)
        msg = f"{desc} epoch {epoch + 1}/{n_epochs} train_loss {out.train_loss[-1]:.4f}"
        if fit.validate is not None:
            metric, text = fit.validate()
            out.val_metric.append(metric)
            msg += text
            if metric < best_metric - 1e-5:
                best_metric, out.best_epoch = metric, epoch + 1
                best_state = copy.deepcopy(model.state_dict())
            elif epoch + 1 - out.best_epoch >= config.patience:
                if log:
                    log(msg + " (early stop)")
                break
        else:
            out.best_epoch = epoch + 1
            best_state = copy.deepcopy(model.state_dict())
        bar.set_postfix_str(msg.split(" ", 3)[-1])
        if log:
            log(msg)
    bar.close()
    model.load_state_dict(best_state)
    model.eval()
    return out


def train_model(
    train: WindowSet,
    val: WindowSet | None,
    config: TrainConfig,
    *,
    epochs: int | None = None,
    desc: str = "train",
    log: Callable[[str], None] | None = None,
) -> TrainResult:
    """Train one network on ``train``; with ``val``, keep the epoch of lowest validation speed RMSE
    (early stopping after ``patience`` epochs without improvement) and fit the variance scale on it.
    Without ``val`` it trains exactly ``epochs`` (default ``config.epochs``) and the scale is 1."""
    start = time.perf_counter()
    n_epochs = epochs if epochs is not None else config.epochs
    if len(train) == 0:
        raise DataError("no training windows")
    if config.architecture == "velocity":
        return _train_velocity(train, val, config, n_epochs=n_epochs, desc=desc, log=log, start=start)
    torch.set_num_threads(config.num_threads)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    x_all = train.windows
    y_all = _targets(train)
    keep = _subsample(len(train), config, rng)
    if keep is not None:
        x_all, y_all = x_all[keep], y_all[keep]
    normalization = compute_normalization(x_all) if config.architecture == "default" else None
    hyper = dict(config.hyperparameters)
    hyper.setdefault("window_samples", int(train.windows.shape[1]))
    model = build_model(config.architecture, hyper, normalization)
    config_of = getattr(model, "config", None)
    if isinstance(config_of, DefaultSpeedNetConfig):
        hyper = config_of.hyperparameters()  # complete, defaults included, for the model file

    def batch_loss(idx: NDArray[np.int64]) -> torch.Tensor:
        xb = x_all[idx]
        if config.augment:
            xb = augment_windows(xb, rng, rotate=True, **_noise(config))
        out = model(torch.from_numpy(xb))
        return _loss(config.architecture, out, torch.from_numpy(y_all[idx]), config.component_weight)

    def validate() -> tuple[float, str]:
        assert val is not None
        p = predict(model, val.windows)
        rmse = float(np.sqrt(np.mean((p.speed_mps - val.speed_mps) ** 2)))
        return rmse, f" val_rmse {rmse:.4f}"

    has_val = val is not None and len(val) > 0
    modes = train.mode if keep is None else train.mode[keep]
    fit = _Fit(
        model, int(x_all.shape[0]), batch_loss, validate if has_val else None, _epoch_index(modes, config)
    )
    fitted = _fit(fit, config, rng, n_epochs=n_epochs, desc=desc, log=log)
    scale = 1.0
    if val is not None and has_val and config.architecture == "default":
        p = predict(model, val.windows)
        assert p.variance_mps2 is not None
        scale = fit_variance_scale(p.speed_mps, val.speed_mps, p.variance_mps2)
    return TrainResult(
        model=model,
        normalization=normalization,
        hyperparameters=hyper,
        train_loss=fitted.train_loss,
        val_rmse_mps=fitted.val_metric,
        best_epoch=fitted.best_epoch,
        variance_scale=scale,
        wall_s=time.perf_counter() - start,
    )


def _train_velocity(
    train: WindowSet,
    val: WindowSet | None,
    config: TrainConfig,
    *,
    n_epochs: int,
    desc: str,
    log: Callable[[str], None] | None,
    start: float,
) -> TrainResult:
    """:func:`train_model` for the ``velocity`` architecture (module docstring)."""
    if train.velocity_mps is None or bool(np.all(np.isnan(train.velocity_mps[:, 0]))):
        raise DataError("the velocity network needs velocity labels (WindowSet.velocity_mps)")
    torch.set_num_threads(config.num_threads)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    keep = _subsample(len(train), config, rng)
    if keep is None:
        keep = np.arange(len(train))
    hyper = dict(config.hyperparameters)
    hyper.setdefault("window_samples", int(train.windows.shape[1]))
    hyper.setdefault("rate_hz", float(train.rate_hz))
    rate = float(hyper["rate_hz"])
    x_g, rot = canonicalize(train.windows[keep], rate)
    v_g = labels_in_g(train.velocity_mps[keep], rot).astype(np.float32)
    y_all = _targets(train)[keep]
    normalization = compute_normalization(x_g)
    model = build_model("velocity", hyper, normalization)
    assert isinstance(model, VelocityNet)
    assert isinstance(model.config, VelocityNetConfig)
    hyper = model.config.hyperparameters()
    val_can = None
    val_g = np.zeros((0, 3))
    if val is not None and len(val) > 0:
        val_can = canonicalize(val.windows, rate)
        val_g = labels_in_g(val.velocity_mps, val_can[1])

    def batch_loss(idx: NDArray[np.int64]) -> torch.Tensor:
        xb, vb = x_g[idx], v_g[idx]
        if config.augment:
            xb, vb = _yaw_augment(xb, vb, rng)
            xb = augment_windows(xb, rng, rotate=False, **_noise(config))
        out = model.forward_canonical(torch.from_numpy(xb))
        loss = _loss("default", out, torch.from_numpy(y_all[idx]), config.component_weight)
        if config.velocity_weight > 0:
            loss = loss + config.velocity_weight * _velocity_nll(out, torch.from_numpy(vb))
        return loss

    def validate() -> tuple[float, str]:
        assert val is not None
        p = predict(model, val.windows, canonical=val_can)
        s_rmse = float(np.sqrt(np.mean((p.speed_mps - val.speed_mps) ** 2)))
        v_rmse = velocity_rmse(p, val_g)
        return 0.5 * (s_rmse + v_rmse), f" val speed_rmse {s_rmse:.4f} velocity_rmse {v_rmse:.4f}"

    epoch_index = _epoch_index(train.mode[keep], config)
    fit = _Fit(model, int(x_g.shape[0]), batch_loss, None if val_can is None else validate, epoch_index)
    fitted = _fit(fit, config, rng, n_epochs=n_epochs, desc=desc, log=log)
    scale, vscales = 1.0, (1.0, 1.0)
    if val is not None and val_can is not None:
        p = predict(model, val.windows, canonical=val_can)
        assert p.variance_mps2 is not None
        scale = fit_variance_scale(p.speed_mps, val.speed_mps, p.variance_mps2)
        vscales = velocity_variance_scales(p, val_g)
    return TrainResult(
        model=model,
        normalization=normalization,
        hyperparameters=hyper,
        train_loss=fitted.train_loss,
        val_rmse_mps=fitted.val_metric,
        best_epoch=fitted.best_epoch,
        variance_scale=scale,
        wall_s=time.perf_counter() - start,
        velocity_variance_scales=vscales,
    )
