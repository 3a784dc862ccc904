"""Training and cross-validation of the speed networks (CPU, deterministic by seed).

Protocols (both reported by :func:`run_training`):

* ``lso`` (leave-sequences-out, the honest one and the default for every number quoted): the
  sequences are sorted by name and dealt round-robin into ``k`` folds, so each fold mixes venues
  (ADVIO's names are grouped by venue); every fold's test sequences are never seen in training.
  Early stopping and the variance calibration use held-out *sequences* of the training fold.
* ``random`` (random-window k-fold, the MLSP 2018 protocol): windows are shuffled into folds; it is
  optimistic because overlapping neighbouring windows land in train and test alike.

Baselines in every report: the constant 0.75 m/s, the training-fold mean speed, and (optionally) the
``paper`` network trained the same way.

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
"""

from __future__ import annotations

import copy
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from deep_speed_ins import __version__
from deep_speed_ins.data.datasets import WindowingConfig, WindowSet
from deep_speed_ins.errors import ConfigError, DataError
from deep_speed_ins.geometry import quat_normalize, quat_to_rotmat
from deep_speed_ins.metrics import fit_variance_scale, regression_summary
from deep_speed_ins.speed.canonical import canonicalize
from deep_speed_ins.speed.model_file import save_model
from deep_speed_ins.speed.network import (
    ARCHITECTURES,
    DefaultSpeedNetConfig,
    Normalization,
    VelocityNet,
    VelocityNetConfig,
    build_model,
)

__all__ = [
    "CONSTANT_BASELINE_MPS",
    "CvResult",
    "Predictions",
    "TrainConfig",
    "TrainResult",
    "augment_windows",
    "compute_normalization",
    "cross_validate",
    "predict",
    "random_rotations",
    "random_window_folds",
    "run_training",
    "sequence_folds",
    "summarize",
    "train_model",
    "velocity_summary",
]

CONSTANT_BASELINE_MPS = 0.75
_BETA_NLL = 0.5
F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


@dataclass(frozen=True)
class TrainConfig:
    """Training hyperparameters (see the module docstring for the protocol)."""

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


@dataclass
class Predictions:
    """Network outputs for ``B`` windows (``(B,)`` float64; variances None for ``paper``).

    Velocity networks add ``velocity_g_mps`` ``(B, 3)`` and its diagonal variance
    ``velocity_g_variance_mps2`` ``(B, 3)`` in ``G``, and ``rot_dev_g`` ``(B, 3, 3)`` (``R_dev_G``).
    """

    speed_mps: F64
    variance_mps2: F64 | None
    horizontal_mps: F64 | None
    horizontal_variance_mps2: F64 | None
    vertical_mps: F64 | None
    vertical_variance_mps2: F64 | None
    velocity_g_mps: F64 | None = None
    velocity_g_variance_mps2: F64 | None = None
    rot_dev_g: F64 | None = None

    def subset(self, index: NDArray[Any]) -> Predictions:
        def pick(a: F64 | None) -> F64 | None:
            return None if a is None else a[index]

        return Predictions(
            self.speed_mps[index],
            pick(self.variance_mps2),
            pick(self.horizontal_mps),
            pick(self.horizontal_variance_mps2),
            pick(self.vertical_mps),
            pick(self.vertical_variance_mps2),
            pick(self.velocity_g_mps),
            pick(self.velocity_g_variance_mps2),
            pick(self.rot_dev_g),
        )

    def scaled(
        self, variance_scale: float, velocity_scales: tuple[float, float] | None = None
    ) -> Predictions:
        def sc(a: F64 | None) -> F64 | None:
            return None if a is None else a * variance_scale

        vv = self.velocity_g_variance_mps2
        if vv is not None and velocity_scales is not None:
            vv = vv * np.array([velocity_scales[0], velocity_scales[0], velocity_scales[1]])
        return Predictions(
            self.speed_mps,
            sc(self.variance_mps2),
            self.horizontal_mps,
            sc(self.horizontal_variance_mps2),
            self.vertical_mps,
            sc(self.vertical_variance_mps2),
            self.velocity_g_mps,
            vv,
            self.rot_dev_g,
        )


@dataclass
class CvResult:
    """Out-of-fold predictions of one protocol: every window predicted by the fold that held it out.

    ``predictions`` have calibrated variances (each fold's scale fitted on its own validation data);
    ``fold`` ``(B,)`` int; ``mean_baseline_mps`` ``(B,)``: the training-fold mean speed per window.
    """

    protocol: str
    architecture: str
    predictions: Predictions
    fold: NDArray[np.int64]
    mean_baseline_mps: F64
    best_epochs: list[int]
    variance_scales: list[float]
    wall_s: float
    fold_sequences: list[list[str]] = field(default_factory=list)
    val_curves: list[list[float]] = field(default_factory=list)
    velocity_variance_scales: list[list[float]] = field(default_factory=list)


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


# ------------------------------------------------------------------------------------- splitting


def sequence_folds(names: Sequence[str], k: int) -> list[list[str]]:
    """Sequence names dealt round-robin (sorted by name) into ``k`` folds; venues mix for ADVIO."""
    uniq = sorted(set(names))
    if not 2 <= k <= len(uniq):
        raise ConfigError(f"need 2 <= folds <= number of sequences ({len(uniq)}), got {k}")
    return [uniq[i::k] for i in range(k)]


def random_window_folds(n: int, k: int, seed: int) -> NDArray[np.int64]:
    """Fold id ``(n,)`` in ``[0, k)`` for every window, balanced and shuffled by ``seed``."""
    if not 2 <= k <= n:
        raise ConfigError(f"need 2 <= folds <= number of windows ({n}), got {k}")
    rng = np.random.default_rng(seed)
    ids = np.arange(n, dtype=np.int64) % k
    rng.shuffle(ids)
    return ids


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


def _predict_velocity(model: VelocityNet, windows: F32, batch_size: int, canonical: Any) -> Predictions:
    b = windows.shape[0]
    cols = np.full((6, b), np.nan)
    vel = np.full((b, 3), np.nan)
    vvar = np.full((b, 3), np.nan)
    if canonical is None:
        canonical = canonicalize(windows, model.config.rate_hz)
    x_g, rot = canonical
    with torch.inference_mode():
        for i in range(0, b, batch_size):
            sl = slice(i, i + batch_size)
            out = model.forward_canonical(torch.from_numpy(np.ascontiguousarray(x_g[sl])))
            for k, t in enumerate(
                (
                    out.speed_mps,
                    out.speed_logvar,
                    out.horizontal_mps,
                    out.horizontal_logvar,
                    out.vertical_mps,
                    out.vertical_logvar,
                )
            ):
                assert t is not None
                cols[k, sl] = torch.exp(t).numpy() if k % 2 else t.numpy()
            assert out.velocity_g_mps is not None
            assert out.velocity_logvar is not None
            vel[sl] = out.velocity_g_mps.numpy()
            lv = torch.exp(out.velocity_logvar).numpy()
            vvar[sl] = lv[:, [0, 0, 1]]
    return Predictions(
        cols[0], cols[1], cols[2], cols[3], cols[4], cols[5], vel, vvar, np.asarray(rot, dtype=np.float64)
    )


def predict(model: nn.Module, windows: F32, batch_size: int = 1024, *, canonical: Any = None) -> Predictions:
    """Raw (uncalibrated) predictions of ``model`` for ``windows`` ``(B, N, 6)``.

    ``canonical``: for a velocity network, the ``(windows_G, R_dev_G)`` of ``windows`` if already
    computed (:func:`deep_speed_ins.speed.canonical.canonicalize`).
    """
    model.eval()
    if isinstance(model, VelocityNet):
        return _predict_velocity(model, windows, batch_size, canonical)
    b = windows.shape[0]
    cols = np.full((6, b), np.nan)
    has_var = True
    with torch.inference_mode():
        for i in range(0, b, batch_size):
            out = model(torch.from_numpy(np.ascontiguousarray(windows[i : i + batch_size])))
            cols[0, i : i + batch_size] = out.speed_mps.numpy()
            if out.speed_logvar is None:
                has_var = False
                continue
            cols[1, i : i + batch_size] = torch.exp(out.speed_logvar).numpy()
            cols[2, i : i + batch_size] = out.horizontal_mps.numpy()
            cols[3, i : i + batch_size] = torch.exp(out.horizontal_logvar).numpy()
            cols[4, i : i + batch_size] = out.vertical_mps.numpy()
            cols[5, i : i + batch_size] = torch.exp(out.vertical_logvar).numpy()
    if not has_var:
        return Predictions(np.maximum(cols[0], 0.0), None, None, None, None, None)
    return Predictions(cols[0], cols[1], cols[2], cols[3], cols[4], cols[5])


def _velocity_rmse(p: Predictions, v_g: F64) -> float:
    """Per-axis RMSE of the velocity in ``G`` over the labelled rows of ``v_g`` ``(B, 3)``."""
    assert p.velocity_g_mps is not None
    ok = ~np.isnan(v_g[:, 0])
    return float(np.sqrt(np.mean((p.velocity_g_mps[ok] - v_g[ok]) ** 2))) if ok.any() else 0.0


def _velocity_scales(p: Predictions, v_g: F64) -> tuple[float, float]:
    """Calibrated variance scales (horizontal, vertical) of raw predictions ``p`` for labels ``v_g``."""
    assert p.velocity_g_mps is not None
    assert p.velocity_g_variance_mps2 is not None
    ok = ~np.isnan(v_g[:, 0])
    if not ok.any():
        return 1.0, 1.0
    e, var = p.velocity_g_mps[ok], p.velocity_g_variance_mps2[ok]
    t = v_g[ok]
    h = fit_variance_scale(e[:, 0:2].reshape(-1), t[:, 0:2].reshape(-1), var[:, 0:2].reshape(-1))
    v = fit_variance_scale(e[:, 2], t[:, 2], var[:, 2])
    return h, v


def _labels_in_g(velocity_dev: F32 | None, rot_dev_g: F32 | F64) -> F64:
    """``v_G = R_dev_G^T v_dev`` ``(B, 3)`` (NaN rows stay NaN; all NaN without labels)."""
    if velocity_dev is None:
        return np.full((rot_dev_g.shape[0], 3), np.nan)
    out: F64 = np.einsum("bji,bj->bi", rot_dev_g.astype(np.float64), velocity_dev.astype(np.float64))
    return out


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
    from tqdm import tqdm  # noqa: PLC0415  (only the training path needs it)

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
    if config.max_train_windows is not None and len(train) > config.max_train_windows:
        keep = np.sort(rng.choice(len(train), config.max_train_windows, replace=False))
        x_all, y_all = x_all[keep], y_all[keep]
    normalization = compute_normalization(x_all) if config.architecture == "default" else None
    hyper = dict(config.hyperparameters)
    hyper.setdefault("window_samples", int(train.windows.shape[1]))
    model = build_model(config.architecture, hyper, normalization)
    config_of = getattr(model, "config", None)
    if isinstance(config_of, DefaultSpeedNetConfig):
        hyper = config_of.hyperparameters()  # complete, defaults included, for the model file
    optimizer = torch.optim.AdamW(
        model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
    )
    steps_per_epoch = math.ceil(x_all.shape[0] / config.batch_size)
    scheduler = torch.optim.lr_scheduler.OneCycleLR(
        optimizer, max_lr=config.learning_rate, total_steps=max(n_epochs * steps_per_epoch, 1), pct_start=0.15
    )
    train_loss: list[float] = []
    val_rmse: list[float] = []
    best_state = copy.deepcopy(model.state_dict())
    best_rmse = math.inf
    best_epoch = 0
    bar = tqdm(range(n_epochs), desc=desc, disable=not config.progress, file=sys.stderr, leave=False)
    for epoch in bar:
        model.train()
        order = rng.permutation(x_all.shape[0])
        total = 0.0
        for i in range(0, order.size, config.batch_size):
            idx = order[i : i + config.batch_size]
            xb = x_all[idx]
            if config.augment:
                xb = augment_windows(
                    xb,
                    rng,
                    rotate=True,
                    gyro_bias_std_rad_s=config.gyro_bias_std_rad_s,
                    accel_bias_std_mps2=config.accel_bias_std_mps2,
                    scale_std=config.scale_std,
                )
            out = model(torch.from_numpy(xb))
            loss = _loss(config.architecture, out, torch.from_numpy(y_all[idx]), config.component_weight)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()  # type: ignore[no-untyped-call]
            nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            optimizer.step()
            scheduler.step()
            total += float(loss.detach()) * idx.size
        train_loss.append(total / order.size)
        msg = f"{desc} epoch {epoch + 1}/{n_epochs} train_loss {train_loss[-1]:.4f}"
        if val is not None and len(val) > 0:
            p = predict(model, val.windows)
            rmse = float(np.sqrt(np.mean((p.speed_mps - val.speed_mps) ** 2)))
            val_rmse.append(rmse)
            msg += f" val_rmse {rmse:.4f}"
            if rmse < best_rmse - 1e-5:
                best_rmse, best_epoch = rmse, epoch + 1
                best_state = copy.deepcopy(model.state_dict())
            elif epoch + 1 - best_epoch >= config.patience:
                if log:
                    log(msg + " (early stop)")
                break
        else:
            best_epoch = epoch + 1
            best_state = copy.deepcopy(model.state_dict())
        bar.set_postfix_str(msg.split(" ", 3)[-1])
        if log:
            log(msg)
    bar.close()
    model.load_state_dict(best_state)
    model.eval()
    scale = 1.0
    if val is not None and len(val) > 0 and config.architecture == "default":
        p = predict(model, val.windows)
        assert p.variance_mps2 is not None
        scale = fit_variance_scale(p.speed_mps, val.speed_mps, p.variance_mps2)
    return TrainResult(
        model=model,
        normalization=normalization,
        hyperparameters=hyper,
        train_loss=train_loss,
        val_rmse_mps=val_rmse,
        best_epoch=best_epoch,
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
    from tqdm import tqdm  # noqa: PLC0415

    if train.velocity_mps is None or bool(np.all(np.isnan(train.velocity_mps[:, 0]))):
        raise DataError("the velocity network needs velocity labels (WindowSet.velocity_mps)")
    torch.set_num_threads(config.num_threads)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    keep = np.arange(len(train))
    if config.max_train_windows is not None and len(train) > config.max_train_windows:
        keep = np.sort(rng.choice(len(train), config.max_train_windows, replace=False))
    hyper = dict(config.hyperparameters)
    hyper.setdefault("window_samples", int(train.windows.shape[1]))
    hyper.setdefault("rate_hz", float(train.rate_hz))
    rate = float(hyper["rate_hz"])
    x_g, rot = canonicalize(train.windows[keep], rate)
    v_g = _labels_in_g(train.velocity_mps[keep], rot).astype(np.float32)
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
        val_g = _labels_in_g(val.velocity_mps, val_can[1])
    optimizer = torch.optim.AdamW(
        model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
    )
    steps_per_epoch = math.ceil(x_g.shape[0] / config.batch_size)
    scheduler = torch.optim.lr_scheduler.OneCycleLR(
        optimizer, max_lr=config.learning_rate, total_steps=max(n_epochs * steps_per_epoch, 1), pct_start=0.15
    )
    train_loss: list[float] = []
    val_metric: list[float] = []
    best_state = copy.deepcopy(model.state_dict())
    best_metric = math.inf
    best_epoch = 0
    bar = tqdm(range(n_epochs), desc=desc, disable=not config.progress, file=sys.stderr, leave=False)
    for epoch in bar:
        model.train()
        order = rng.permutation(x_g.shape[0])
        total = 0.0
        for i in range(0, order.size, config.batch_size):
            idx = order[i : i + config.batch_size]
            xb, vb = x_g[idx], v_g[idx]
            if config.augment:
                xb, vb = _yaw_augment(xb, vb, rng)
                xb = augment_windows(
                    xb,
                    rng,
                    rotate=False,
                    gyro_bias_std_rad_s=config.gyro_bias_std_rad_s,
                    accel_bias_std_mps2=config.accel_bias_std_mps2,
                    scale_std=config.scale_std,
                )
            out = model.forward_canonical(torch.from_numpy(xb))
            loss = _loss("default", out, torch.from_numpy(y_all[idx]), config.component_weight)
            if config.velocity_weight > 0:
                loss = loss + config.velocity_weight * _velocity_nll(out, torch.from_numpy(vb))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()  # type: ignore[no-untyped-call]
            nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            optimizer.step()
            scheduler.step()
            total += float(loss.detach()) * idx.size
        train_loss.append(total / order.size)
        msg = f"{desc} epoch {epoch + 1}/{n_epochs} train_loss {train_loss[-1]:.4f}"
        if val is not None and val_can is not None:
            p = predict(model, val.windows, canonical=val_can)
            s_rmse = float(np.sqrt(np.mean((p.speed_mps - val.speed_mps) ** 2)))
            v_rmse = _velocity_rmse(p, val_g)
            metric = 0.5 * (s_rmse + v_rmse)
            val_metric.append(metric)
            msg += f" val speed_rmse {s_rmse:.4f} velocity_rmse {v_rmse:.4f}"
            if metric < best_metric - 1e-5:
                best_metric, best_epoch = metric, epoch + 1
                best_state = copy.deepcopy(model.state_dict())
            elif epoch + 1 - best_epoch >= config.patience:
                if log:
                    log(msg + " (early stop)")
                break
        else:
            best_epoch = epoch + 1
            best_state = copy.deepcopy(model.state_dict())
        bar.set_postfix_str(msg.split(" ", 3)[-1])
        if log:
            log(msg)
    bar.close()
    model.load_state_dict(best_state)
    model.eval()
    scale, vscales = 1.0, (1.0, 1.0)
    if val is not None and val_can is not None:
        p = predict(model, val.windows, canonical=val_can)
        assert p.variance_mps2 is not None
        scale = fit_variance_scale(p.speed_mps, val.speed_mps, p.variance_mps2)
        vscales = _velocity_scales(p, val_g)
    return TrainResult(
        model=model,
        normalization=normalization,
        hyperparameters=hyper,
        train_loss=train_loss,
        val_rmse_mps=val_metric,
        best_epoch=best_epoch,
        variance_scale=scale,
        wall_s=time.perf_counter() - start,
        velocity_variance_scales=vscales,
    )


def _inner_split(train: WindowSet, protocol: str, seed: int) -> tuple[WindowSet, WindowSet]:
    """Validation carved out of a training fold: held-out sequences (lso) or 10 % of windows."""
    names = train.sequence_names()
    if protocol == "lso" and len(names) >= 3:
        val_names = sequence_folds(names, min(5, len(names)))[seed % min(5, len(names))]
        is_val = np.isin(train.sequence, val_names)
    else:
        is_val = random_window_folds(len(train), 10, seed + 7919) == 0
    return train.subset(~is_val), train.subset(is_val)


def cross_validate(
    data: WindowSet,
    protocol: str,
    folds: int,
    config: TrainConfig,
    *,
    log: Callable[[str], None] | None = None,
) -> CvResult:
    """Out-of-fold predictions for every window of ``data`` under ``protocol`` (``lso``/``random``)."""
    start = time.perf_counter()
    n = len(data)
    if protocol == "lso":
        groups = sequence_folds(data.sequence_names(), folds)
        fold = np.full(n, -1, dtype=np.int64)
        for k, names in enumerate(groups):
            fold[np.isin(data.sequence, names)] = k
    elif protocol == "random":
        groups = []
        fold = random_window_folds(n, folds, config.seed)
    else:
        raise ConfigError(f"protocol must be 'lso' or 'random', got {protocol!r}")
    cols = {k: np.full(n, np.nan) for k in ("s", "sv", "h", "hv", "v", "vv")}
    mean_base = np.full(n, np.nan)
    best_epochs: list[int] = []
    scales: list[float] = []
    curves: list[list[float]] = []
    has_var = config.architecture != "paper"
    has_vel = config.architecture == "velocity"
    vel = np.full((n, 3), np.nan)
    vel_var = np.full((n, 3), np.nan)
    rot = np.full((n, 3, 3), np.nan)
    vel_scales: list[list[float]] = []
    for k in range(folds):
        test_mask = fold == k
        train_all = data.subset(~test_mask)
        tr, va = _inner_split(train_all, protocol, config.seed + k)
        cfg_k = replace(config, seed=config.seed + 1000 * k)
        res = train_model(
            tr, va, cfg_k, desc=f"{config.architecture} {protocol} fold {k + 1}/{folds}", log=log
        )
        best_epochs.append(res.best_epoch)
        scales.append(res.variance_scale)
        curves.append(res.val_rmse_mps)
        p = predict(res.model, data.windows[test_mask]).scaled(
            res.variance_scale, res.velocity_variance_scales
        )
        cols["s"][test_mask] = p.speed_mps
        if has_vel:
            assert p.velocity_g_mps is not None
            assert p.velocity_g_variance_mps2 is not None
            assert p.rot_dev_g is not None
            assert res.velocity_variance_scales is not None
            vel[test_mask], vel_var[test_mask], rot[test_mask] = (
                p.velocity_g_mps,
                p.velocity_g_variance_mps2,
                p.rot_dev_g,
            )
            vel_scales.append(list(res.velocity_variance_scales))
        if has_var:
            for key, arr in (
                ("sv", p.variance_mps2),
                ("h", p.horizontal_mps),
                ("hv", p.horizontal_variance_mps2),
                ("v", p.vertical_mps),
                ("vv", p.vertical_variance_mps2),
            ):
                assert arr is not None
                cols[key][test_mask] = arr
        mean_base[test_mask] = float(np.mean(train_all.speed_mps))
        if log:
            r = float(np.sqrt(np.mean((p.speed_mps - data.speed_mps[test_mask]) ** 2)))
            log(
                f"{config.architecture} {protocol} fold {k + 1}/{folds}: test rmse {r:.4f} m/s, best epoch "
                f"{res.best_epoch}, variance scale {res.variance_scale:.3f}, {res.wall_s:.0f} s"
            )
    preds = Predictions(
        cols["s"],
        cols["sv"] if has_var else None,
        cols["h"] if has_var else None,
        cols["hv"] if has_var else None,
        cols["v"] if has_var else None,
        cols["vv"] if has_var else None,
        vel if has_vel else None,
        vel_var if has_vel else None,
        rot if has_vel else None,
    )
    return CvResult(
        protocol=protocol,
        architecture=config.architecture,
        predictions=preds,
        fold=fold,
        mean_baseline_mps=mean_base,
        best_epochs=best_epochs,
        variance_scales=scales,
        wall_s=time.perf_counter() - start,
        fold_sequences=groups,
        val_curves=curves,
        velocity_variance_scales=vel_scales,
    )


# ---------------------------------------------------------------------------------------- reports


def _summary_block(data: WindowSet, p: Predictions, mask: NDArray[np.bool_]) -> dict[str, Any]:
    out: dict[str, Any] = {
        "speed": regression_summary(
            p.speed_mps[mask],
            data.speed_mps[mask],
            None if p.variance_mps2 is None else p.variance_mps2[mask],
        )
    }
    if p.horizontal_mps is not None and p.horizontal_variance_mps2 is not None:
        out["horizontal"] = regression_summary(
            p.horizontal_mps[mask], data.horizontal_mps[mask], p.horizontal_variance_mps2[mask]
        )
    if p.vertical_mps is not None and p.vertical_variance_mps2 is not None:
        out["vertical"] = regression_summary(
            p.vertical_mps[mask], data.vertical_mps[mask], p.vertical_variance_mps2[mask]
        )
    return out


CHI2_3DOF_1SIGMA = 3.5267
"""Squared Mahalanobis distance below which 68.27 % of a 3-D Gaussian lies (chi-square, 3 dof)."""
CHI2_3DOF_2SIGMA = 8.0249
"""... and 95.45 %."""
MIN_DIRECTION_SPEED_MPS = 0.3
"""Horizontal direction errors are reported on windows whose labelled horizontal speed exceeds this."""


def rmse_of_norms(a: F64, b: F64) -> float:
    """RMSE between the row norms of ``a`` and ``b`` ``(n, 3)``."""
    return float(np.sqrt(np.mean((np.linalg.norm(a, axis=1) - np.linalg.norm(b, axis=1)) ** 2)))


def velocity_summary(p: Predictions, velocity_dev: F32 | None, mask: NDArray[np.bool_]) -> dict[str, Any]:
    """Velocity metrics of ``p`` against device-frame labels on the labelled windows of ``mask``.

    Errors are taken in ``G`` (labels rotated by the predicted ``R_dev_G``): per-axis RMSE
    (``x``, ``y``, horizontal = both pooled, vertical), the RMSE of the 3-D error norm, the angle between
    predicted and labelled horizontal velocity (median, 90th percentile) on windows with labelled
    horizontal speed > 0.3 m/s, Mahalanobis coverage (3 dof) at the 1/2-sigma probabilities, and the
    speed RMSE of ``|v|`` (the velocity head's own speed).
    """
    if p.velocity_g_mps is None or p.velocity_g_variance_mps2 is None or p.rot_dev_g is None:
        return {}
    v_g = _labels_in_g(velocity_dev, np.nan_to_num(p.rot_dev_g))
    ok = mask & ~np.isnan(v_g[:, 0]) & ~np.isnan(p.velocity_g_mps[:, 0])
    if not ok.any():
        return {"n": 0}
    e = p.velocity_g_mps[ok] - v_g[ok]
    var = p.velocity_g_variance_mps2[ok]
    d2 = np.sum(e**2 / var, axis=1)
    t_h = v_g[ok, 0:2]
    moving = np.linalg.norm(t_h, axis=1) > MIN_DIRECTION_SPEED_MPS
    pr = p.velocity_g_mps[ok, 0:2]
    ang = np.degrees(
        np.abs(np.arctan2(pr[:, 0] * t_h[:, 1] - pr[:, 1] * t_h[:, 0], np.sum(pr * t_h, axis=1)))
    )[moving]
    out: dict[str, Any] = {
        "n": int(ok.sum()),
        "rmse_x": float(np.sqrt(np.mean(e[:, 0] ** 2))),
        "rmse_y": float(np.sqrt(np.mean(e[:, 1] ** 2))),
        "rmse_horizontal_per_axis": float(np.sqrt(np.mean(e[:, 0:2] ** 2))),
        "rmse_vertical": float(np.sqrt(np.mean(e[:, 2] ** 2))),
        "rmse_3d": float(np.sqrt(np.mean(np.sum(e**2, axis=1)))),
        "coverage_1sigma_3dof": float(np.mean(d2 <= CHI2_3DOF_1SIGMA)),
        "coverage_2sigma_3dof": float(np.mean(d2 <= CHI2_3DOF_2SIGMA)),
        "direction_n": int(moving.sum()),
        "direction_error_median_deg": float(np.median(ang)) if ang.size else math.nan,
        "direction_error_p90_deg": float(np.percentile(ang, 90)) if ang.size else math.nan,
        "speed_from_velocity_rmse": float(
            np.sqrt(
                np.mean((np.linalg.norm(p.velocity_g_mps[ok], axis=1) - np.linalg.norm(v_g[ok], axis=1)) ** 2)
            )
        ),
    }
    return out


def summarize(data: WindowSet, cv: CvResult) -> dict[str, Any]:
    """Pooled, per-mode and per-sequence metrics of ``cv``, with the constant and mean baselines."""
    everything = np.ones(len(data), dtype=bool)
    p = cv.predictions
    const = np.full(len(data), CONSTANT_BASELINE_MPS)

    def block(mask: NDArray[np.bool_]) -> dict[str, Any]:
        b = _summary_block(data, p, mask)
        if p.velocity_g_mps is not None:
            b["velocity"] = velocity_summary(p, data.velocity_mps, mask)
        b["baseline_constant_rmse"] = regression_summary(const[mask], data.speed_mps[mask])["rmse"]
        b["baseline_mean_rmse"] = regression_summary(cv.mean_baseline_mps[mask], data.speed_mps[mask])["rmse"]
        return b

    pooled = block(everything)
    rmse = pooled["speed"]["rmse"]
    pooled["improvement_vs_constant"] = 1.0 - rmse / pooled["baseline_constant_rmse"]
    pooled["improvement_vs_mean"] = 1.0 - rmse / pooled["baseline_mean_rmse"]
    return {
        "protocol": cv.protocol,
        "architecture": cv.architecture,
        "folds": int(cv.fold.max()) + 1,
        "fold_sequences": cv.fold_sequences,
        "best_epochs": cv.best_epochs,
        "variance_scales": cv.variance_scales,
        "velocity_variance_scales": cv.velocity_variance_scales,
        "wall_s": round(cv.wall_s, 1),
        "pooled": pooled,
        "by_mode": {str(m): block(data.mode == m) for m in sorted(set(data.mode.tolist()))},
        "by_sequence": {s: block(data.sequence == s) for s in data.sequence_names()},
    }


def _plot_loss(path: Path, curves: dict[str, list[float]], ylabel: str) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, ax = plt.subplots(figsize=(7, 4))
    for label, values in curves.items():
        ax.plot(np.arange(1, len(values) + 1), values, label=label)
    ax.set_xlabel("epoch")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_scatter(path: Path, data: WindowSet, cv: CvResult, title: str) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    for m in sorted(set(data.mode.tolist())):
        sel = data.mode == m
        ax.scatter(
            data.speed_mps[sel], cv.predictions.speed_mps[sel], s=2, alpha=0.35, label=f"{m} ({sel.sum()})"
        )
    top = float(max(data.speed_mps.max(), cv.predictions.speed_mps.max(), 0.5))
    ax.plot([0, top], [0, top], "k--", lw=0.8)
    ax.set_xlabel("true speed [m/s]")
    ax.set_ylabel("predicted speed [m/s]")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, markerscale=4)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _save_oof(path: Path, data: WindowSet, cv: CvResult) -> None:
    """Out-of-fold predictions with window end times and sequence names (for later re-evaluation)."""
    p = cv.predictions
    variance = p.variance_mps2 if p.variance_mps2 is not None else np.full(len(data), np.nan)
    extra: dict[str, Any] = {}
    if p.velocity_g_mps is not None:
        extra = {
            "velocity_g_mps": p.velocity_g_mps,
            "velocity_g_variance_mps2": p.velocity_g_variance_mps2,
            "rot_dev_g": p.rot_dev_g,
            "label_velocity_mps": data.velocity_mps,
        }
    np.savez_compressed(
        path,
        **extra,
        t_end_ns=data.t_end_ns,
        sequence=data.sequence,
        mode=data.mode,
        fold=cv.fold,
        speed_mps=p.speed_mps,
        variance_mps2=variance,
        label_speed_mps=data.speed_mps,
    )


def run_training(
    data: WindowSet,
    out_model: Path,
    config: TrainConfig,
    *,
    windowing: WindowingConfig,
    report_dir: Path,
    protocols: Sequence[str] = ("lso", "random"),
    lso_folds: int = 5,
    random_folds: int = 10,
    paper_baseline: Sequence[str] = ("lso",),
    paper_config: TrainConfig | None = None,
    data_description: dict[str, Any] | None = None,
    command: str = "",
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Cross-validate, train the final model on all of ``data``, write the model file and the reports.

    The final model trains for the median best epoch of the leave-sequences-out folds (or
    ``config.epochs`` without LSO); its variance scale is fitted on the LSO out-of-fold predictions
    of the fold models (raw variances), i.e. on sequences those models never saw. Writes
    ``out_model``, ``report_dir/metrics.json``, ``loss_curve.png`` and ``scatter_<protocol>.png``.
    ``oof_<protocol>.npz`` keeps the out-of-fold predictions. Returns the metrics dict.
    """
    report_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results: dict[str, Any] = {"cross_validation": {}, "paper_baseline": {}}
    cvs: dict[str, CvResult] = {}
    for protocol in protocols:
        folds = lso_folds if protocol == "lso" else random_folds
        cv = cross_validate(data, protocol, folds, config, log=log)
        cvs[protocol] = cv
        _save_oof(report_dir / f"oof_{protocol}.npz", data, cv)
        results["cross_validation"][protocol] = summarize(data, cv)
        _plot_scatter(
            report_dir / f"scatter_{protocol}.png",
            data,
            cv,
            f"{config.architecture}, {protocol} CV, RMSE "
            f"{results['cross_validation'][protocol]['pooled']['speed']['rmse']:.3f} m/s",
        )
        (report_dir / "metrics.json").write_text(json.dumps(results, indent=1))
    pcfg = paper_config or replace(config, architecture="paper", hyperparameters={})
    for protocol in paper_baseline:
        folds = lso_folds if protocol == "lso" else random_folds
        cv = cross_validate(data, protocol, folds, pcfg, log=log)
        _save_oof(report_dir / f"oof_paper_{protocol}.npz", data, cv)
        results["paper_baseline"][protocol] = summarize(data, cv)
        (report_dir / "metrics.json").write_text(json.dumps(results, indent=1))

    if "lso" in cvs:
        final_epochs = int(np.median(cvs["lso"].best_epochs))
        raw = cvs["lso"].predictions
        assert raw.variance_mps2 is not None or config.architecture == "paper"
    else:
        final_epochs = config.epochs
    final_epochs = max(final_epochs, 1)
    res = train_model(data, None, config, epochs=final_epochs, desc="final", log=log)
    variance_scale = 1.0
    velocity_scales: tuple[float, float] | None = None
    if "lso" in cvs and config.architecture == "velocity":
        cv = cvs["lso"]
        pv = cv.predictions
        assert pv.velocity_g_variance_mps2 is not None
        assert pv.rot_dev_g is not None
        raw_vv = np.empty_like(pv.velocity_g_variance_mps2)
        for k, (sh, sv) in enumerate(cv.velocity_variance_scales):
            sel = cv.fold == k
            raw_vv[sel] = pv.velocity_g_variance_mps2[sel] / np.array([sh, sh, sv])
        raw_p = replace(pv, velocity_g_variance_mps2=raw_vv)
        velocity_scales = _velocity_scales(raw_p, _labels_in_g(data.velocity_mps, pv.rot_dev_g))
    elif config.architecture == "velocity":
        velocity_scales = (1.0, 1.0)
    if "lso" in cvs and config.architecture != "paper":
        cv = cvs["lso"]
        raw_var = np.empty(len(data))
        for k, s in enumerate(cv.variance_scales):
            sel = cv.fold == k
            assert cv.predictions.variance_mps2 is not None
            raw_var[sel] = cv.predictions.variance_mps2[sel] / s
        variance_scale = fit_variance_scale(cv.predictions.speed_mps, data.speed_mps, raw_var)
    lso_pooled = results["cross_validation"].get("lso", {}).get("pooled", {})
    metrics_meta = {
        "lso_speed_rmse_mps": lso_pooled.get("speed", {}).get("rmse"),
        "random_speed_rmse_mps": results["cross_validation"]
        .get("random", {})
        .get("pooled", {})
        .get("speed", {})
        .get("rmse"),
        "lso_coverage_1sigma": lso_pooled.get("speed", {}).get("coverage_1sigma"),
        "lso_coverage_2sigma": lso_pooled.get("speed", {}).get("coverage_2sigma"),
        "baseline_constant_rmse_mps": lso_pooled.get("baseline_constant_rmse"),
        "baseline_mean_rmse_mps": lso_pooled.get("baseline_mean_rmse"),
        "paper_lso_speed_rmse_mps": results["paper_baseline"]
        .get("lso", {})
        .get("pooled", {})
        .get("speed", {})
        .get("rmse"),
        "variance_rmse_mps": lso_pooled.get("speed", {}).get("rmse"),
        **({"lso_velocity": lso_pooled["velocity"]} if "velocity" in lso_pooled else {}),
        "protocol_note": "lso = leave-sequences-out (honest); random = random-window k-fold (optimistic)",
    }
    total_wall = time.perf_counter() - t0
    meta = save_model(
        out_model,
        res.model,
        architecture=config.architecture,
        hyperparameters=res.hyperparameters,
        window_s=windowing.window_s,
        rate_hz=windowing.rate_hz,
        normalization=res.normalization,
        storage_dtype="float16",
        extra_metadata={
            "variance_scale": variance_scale,
            **({} if velocity_scales is None else {"velocity_variance_scale": list(velocity_scales)}),
            "training": {
                "data": data_description or {},
                "config": {k: v for k, v in asdict(config).items() if k != "progress"},
                "windowing": asdict(windowing),
                "final_epochs": final_epochs,
                "final_train_wall_s": round(res.wall_s, 1),
                "total_wall_s": round(total_wall, 1),
                "command": command,
            },
            "metrics": metrics_meta,
        },
    )
    results["final"] = {
        "epochs": final_epochs,
        "train_loss": res.train_loss,
        "wall_s": round(res.wall_s, 1),
        "variance_scale": variance_scale,
        "velocity_variance_scale": None if velocity_scales is None else list(velocity_scales),
        "model": str(out_model),
        "weights_sha256": meta["weights_sha256"],
        "package_version": __version__,
        "total_wall_s": round(total_wall, 1),
    }
    curves = {"final: train loss (beta-NLL / MSE)": res.train_loss}
    for protocol, cv in cvs.items():
        for k, curve in enumerate(cv.val_curves):
            curves[f"{protocol} fold {k + 1}: val RMSE [m/s]"] = curve
    _plot_loss(report_dir / "loss_curve.png", curves, "loss / validation RMSE")
    (report_dir / "metrics.json").write_text(json.dumps(results, indent=1))
    return results
