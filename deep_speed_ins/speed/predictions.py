"""What a speed network says about windows: :class:`Predictions` and :func:`predict` (raw, batched).

Velocity networks add the window velocity in the gravity-aligned frame ``G`` of
:func:`deep_speed_ins.speed.canonical.canonicalize`; :func:`labels_in_g` rotates device-frame labels
into it, :func:`velocity_rmse` and :func:`velocity_variance_scales` score and calibrate that head.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from deep_speed_ins.metrics import fit_variance_scale
from deep_speed_ins.speed.canonical import canonicalize
from deep_speed_ins.speed.network import VelocityNet

__all__ = ["Predictions", "labels_in_g", "predict", "velocity_rmse", "velocity_variance_scales"]

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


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


def velocity_rmse(p: Predictions, v_g: F64) -> float:
    """Per-axis RMSE of the velocity in ``G`` over the labelled rows of ``v_g`` ``(B, 3)``."""
    assert p.velocity_g_mps is not None
    ok = ~np.isnan(v_g[:, 0])
    return float(np.sqrt(np.mean((p.velocity_g_mps[ok] - v_g[ok]) ** 2))) if ok.any() else 0.0


def velocity_variance_scales(p: Predictions, v_g: F64) -> tuple[float, float]:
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


def labels_in_g(velocity_dev: F32 | None, rot_dev_g: F32 | F64) -> F64:
    """``v_G = R_dev_G^T v_dev`` ``(B, 3)`` (NaN rows stay NaN; all NaN without labels)."""
    if velocity_dev is None:
        return np.full((rot_dev_g.shape[0], 3), np.nan)
    out: F64 = np.einsum("bji,bj->bi", rot_dev_g.astype(np.float64), velocity_dev.astype(np.float64))
    return out
