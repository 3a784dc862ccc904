"""The speed networks' forward pass in numpy: the inference every consumer of a model file runs.

Nodes, replay and evaluation run a stored network through :func:`build_forward`; torch
(:mod:`deep_speed_ins.speed.network`) only trains. Two reasons:

* Memory: ``import torch`` alone costs about 220 MB of resident memory, which is most of what
  ``speed_node`` held; this module needs numpy only.
* Batch invariance by construction: every matrix product runs per window (a stacked ``np.matmul``
  calls one BLAS product of the same shape for each window), and every other operation is
  elementwise or a reduction within a window. A window's outputs are therefore the same bits whether
  it is predicted alone (the live node) or inside a batch of any size (offline replay), which
  torch's CPU kernels do not guarantee (they needed fixed zero-padded blocks of 16 windows).

Layout: activations are channels-last ``(B, time, channels)``, the order the IMU windows come in.
A convolution gathers its receptive fields (``im2col``) into ``(B, groups, time_out, kernel *
channels_per_group)`` and multiplies by the weights rearranged once at construction. The weights'
names and shapes are those of :func:`deep_speed_ins.speed.architecture.parameter_shapes` (the torch
modules' ``state_dict``), so the torch networks are this module's reference, in the tests.

The number of BLAS threads is the caller's choice (:class:`~deep_speed_ins.speed.inference.
SpeedEstimator` sets it); it does not change the bits, since the products split over rows and columns,
never along the summed dimension.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import numpy as np
from numpy.lib.stride_tricks import as_strided
from numpy.typing import NDArray

from deep_speed_ins.speed.architecture import (
    LOGVAR_MAX,
    LOGVAR_MIN,
    PAPER_POOL,
    ArchitectureConfig,
    PaperSpeedNetConfig,
    VelocityNetConfig,
)
from deep_speed_ins.speed.model_file import ModelWeights

__all__ = ["NetworkForward", "NetworkOutputs", "PaperForward", "TrunkForward", "build_forward"]

F32 = NDArray[np.float32]
_SOFTPLUS_THRESHOLD = np.float32(20.0)  # torch.nn.functional.softplus's default


class NetworkOutputs(NamedTuple):
    """Raw network outputs for ``B`` windows, float32: speeds and log-variances ``(B,)`` (None where
    the architecture lacks them); a velocity network adds ``velocity_g_mps`` ``(B, 3)`` (mean velocity
    in the window's gravity-aligned frame) and ``velocity_logvar`` ``(B, 2)`` (horizontal, vertical)."""

    speed_mps: F32
    speed_logvar: F32 | None = None
    horizontal_mps: F32 | None = None
    horizontal_logvar: F32 | None = None
    vertical_mps: F32 | None = None
    vertical_logvar: F32 | None = None
    velocity_g_mps: F32 | None = None
    velocity_logvar: F32 | None = None


class NetworkForward(Protocol):
    """A network's forward pass: windows ``(B, N, 6)`` float32 in, :class:`NetworkOutputs` out (a
    velocity network reads windows already canonicalised, :mod:`deep_speed_ins.speed.canonical`)."""

    @property
    def config(self) -> ArchitectureConfig: ...

    def __call__(self, windows: F32) -> NetworkOutputs: ...


class _Conv:
    """Conv1d (torch semantics: cross-correlation, zero padding) + ReLU on channels-last input."""

    def __init__(self, weight: F32, bias: F32, *, stride: int, padding: int, groups: int) -> None:
        out_ch, per_group, kernel = weight.shape
        og = out_ch // groups
        # (O, Cg, K) -> (G, Og, Cg, K) -> (G, K, Cg, Og) -> (G, K*Cg, Og): rows in im2col order.
        w = weight.reshape(groups, og, per_group, kernel).transpose(0, 3, 2, 1)
        self._w = np.ascontiguousarray(w.reshape(groups, kernel * per_group, og), dtype=np.float32)
        self._b = np.ascontiguousarray(bias, dtype=np.float32)
        self._kernel, self._stride, self._pad, self._groups = kernel, stride, padding, groups
        self._per_group = per_group

    def __call__(self, x: F32) -> F32:
        b, n, c = x.shape
        k, s, g, cg = self._kernel, self._stride, self._groups, self._per_group
        if self._pad:
            xp = np.zeros((b, n + 2 * self._pad, c), dtype=np.float32)
            xp[:, self._pad : self._pad + n] = x
        else:
            xp = np.ascontiguousarray(x)
        n_out = (xp.shape[1] - k) // s + 1
        sb, sn, sc = xp.strides
        fields = as_strided(xp, (b, g, n_out, k, cg), (sb, cg * sc, s * sn, sn, sc), writeable=False)
        out = np.matmul(fields.reshape(b, g, n_out, k * cg), self._w)  # (B, G, n_out, Og)
        # (B, n_out, O), output channel o = group * Og + j as in torch.
        y: F32 = (
            out[:, 0] if g == 1 else np.ascontiguousarray(out.transpose(0, 2, 1, 3)).reshape(b, n_out, -1)
        )
        y += self._b
        np.maximum(y, np.float32(0.0), out=y)
        return y


class _Linear:
    """Linear layer (torch semantics, ``y = x W^T + b``), one BLAS product per window."""

    def __init__(self, weight: F32, bias: F32) -> None:
        self._wt = np.ascontiguousarray(weight.T, dtype=np.float32)
        self._b = np.ascontiguousarray(bias, dtype=np.float32)

    def __call__(self, x: F32) -> F32:
        y: F32 = np.matmul(x[:, None, :], self._wt)[:, 0, :]
        y += self._b
        return y


def _relu(x: F32) -> F32:
    np.maximum(x, np.float32(0.0), out=x)
    return x


def _softplus(x: F32) -> F32:
    out: F32 = np.where(x > _SOFTPLUS_THRESHOLD, x, np.log1p(np.exp(np.minimum(x, _SOFTPLUS_THRESHOLD))))
    return out


def _logvar(x: F32) -> F32:
    out: F32 = np.clip(x, np.float32(LOGVAR_MIN), np.float32(LOGVAR_MAX))
    return out


class PaperForward:
    """The MLSP 2018 network (:class:`~deep_speed_ins.speed.network.PaperSpeedNet`) in numpy."""

    def __init__(self, config: PaperSpeedNetConfig, arrays: dict[str, F32]) -> None:
        self._config = config
        self._convs = [
            _Conv(arrays["conv1.weight"], arrays["conv1.bias"], stride=1, padding=0, groups=6),
            _Conv(arrays["conv2.weight"], arrays["conv2.bias"], stride=1, padding=0, groups=6),
            _Conv(arrays["conv3.weight"], arrays["conv3.bias"], stride=1, padding=0, groups=1),
        ]
        self._fcs = [_Linear(arrays[f"fc{i}.weight"], arrays[f"fc{i}.bias"]) for i in (1, 2, 3)]

    @property
    def config(self) -> PaperSpeedNetConfig:
        return self._config

    def __call__(self, windows: F32) -> NetworkOutputs:
        h = np.ascontiguousarray(windows, dtype=np.float32)
        for conv in self._convs:
            h = conv(h)
        b, n, c = h.shape
        kernel, stride = PAPER_POOL
        pooled = (n - kernel) // stride + 1
        sb, sn, sc = h.strides
        pool = as_strided(h, (b, pooled, kernel, c), (sb, stride * sn, sn, sc), writeable=False).max(axis=2)
        f = np.ascontiguousarray(pool.transpose(0, 2, 1)).reshape(b, c * pooled)  # torch's flatten order
        f = _relu(self._fcs[0](f))
        f = _relu(self._fcs[1](f))
        return NetworkOutputs(self._fcs[2](f)[:, 0])


class TrunkForward:
    """The ``default`` and ``velocity`` networks (:class:`~deep_speed_ins.speed.network.DefaultSpeedNet`,
    :class:`~deep_speed_ins.speed.network.VelocityNet`'s ``forward_canonical``) in numpy."""

    def __init__(self, config: ArchitectureConfig, arrays: dict[str, F32]) -> None:
        if isinstance(config, PaperSpeedNetConfig):
            raise TypeError("TrunkForward takes a default or velocity configuration")
        self._config = config
        self._velocity = isinstance(config, VelocityNetConfig)
        self._input_scale = arrays["input_scale"].reshape(6)
        self._norm_mean = arrays["norm_mean"].reshape(2)
        self._norm_std = arrays["norm_std"].reshape(2)
        pad = config.kernel // 2
        self._convs = [
            _Conv(
                arrays[f"features.{2 * i}.weight"],
                arrays[f"features.{2 * i}.bias"],
                stride=2,
                padding=pad,
                groups=1,
            )
            for i in range(config.depth)
        ]
        self._fc1 = _Linear(arrays["fc1.weight"], arrays["fc1.bias"])
        self._head = _Linear(arrays["head.weight"], arrays["head.bias"])

    @property
    def config(self) -> ArchitectureConfig:
        return self._config

    def __call__(self, windows: F32) -> NetworkOutputs:
        x = np.asarray(windows, dtype=np.float32)
        b, n, _ = x.shape
        h = np.empty((b, n, 8), dtype=np.float32)
        h[..., 0:6] = x / self._input_scale
        for j, sl in enumerate((slice(0, 3), slice(3, 6))):
            v = x[..., sl]
            norm = np.sqrt(np.einsum("bni,bni->bn", v, v))
            h[..., 6 + j] = (norm - self._norm_mean[j]) / self._norm_std[j]
        for conv in self._convs:
            h = conv(h)
        pooled = np.concatenate([h.mean(axis=1, dtype=np.float32), h.max(axis=1)], axis=1)
        out = self._head(_relu(self._fc1(pooled)))
        means = _softplus(out[:, 0:6:2])
        logvars = _logvar(out[:, 1:6:2])
        speeds = NetworkOutputs(
            means[:, 0], logvars[:, 0], means[:, 1], logvars[:, 1], means[:, 2], logvars[:, 2]
        )
        if not self._velocity:
            return speeds
        return speeds._replace(
            velocity_g_mps=np.ascontiguousarray(out[:, 6:9]), velocity_logvar=_logvar(out[:, 9:11])
        )


def build_forward(weights: ModelWeights) -> NetworkForward:
    """The forward pass of the verified model ``weights``
    (:func:`~deep_speed_ins.speed.model_file.load_weights`)."""
    if isinstance(weights.config, PaperSpeedNetConfig):
        return PaperForward(weights.config, weights.arrays)
    return TrunkForward(weights.config, weights.arrays)
