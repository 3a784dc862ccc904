"""Speed networks: shapes, the published layer sizes, determinism, non-negative speeds, NLL."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deep_speed_ins.errors import ConfigError
from deep_speed_ins.speed.architecture import DefaultSpeedNetConfig
from deep_speed_ins.speed.network import (
    DefaultSpeedNet,
    PaperSpeedNet,
    build_model,
    gaussian_nll,
)


def _windows(b: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, 200, 6, generator=g)
    x[:, :, 4] += 9.81
    return x


def test_paper_architecture_matches_publication() -> None:
    net = PaperSpeedNet()
    assert net.flat_features == 7440
    assert (net.conv1.in_channels, net.conv1.out_channels, net.conv1.groups) == (6, 60, 6)
    assert (net.conv2.in_channels, net.conv2.out_channels, net.conv2.groups) == (60, 120, 6)
    assert (net.conv3.in_channels, net.conv3.out_channels, net.conv3.groups) == (120, 240, 1)
    assert net.conv1.kernel_size == net.conv2.kernel_size == net.conv3.kernel_size == (3,)
    assert (net.fc1.in_features, net.fc1.out_features) == (7440, 400)
    assert (net.fc2.out_features, net.fc3.out_features) == (100, 1)
    n_params = sum(p.numel() for p in net.parameters())
    # 6*10*3+60 + 60*20*3+120 + 120*240*3+240 + 7440*400+400 + 400*100+100 + 100+1
    assert n_params == 240 + 3720 + 86640 + 2976400 + 40100 + 101
    out = net(_windows(3))
    assert out.speed_mps.shape == (3,)
    assert out.speed_logvar is None
    assert out.horizontal_mps is None


def test_default_shapes_nonnegative_and_lean() -> None:
    net = DefaultSpeedNet()
    assert sum(p.numel() for p in net.parameters()) < 100_000
    out = net(_windows(5) * 3.0)
    for t in out[:6]:  # the speed fields; the velocity fields are the velocity network's
        assert t is not None
        assert t.shape == (5,)
    for t in (out.speed_mps, out.horizontal_mps, out.vertical_mps):
        assert t is not None
        assert bool(torch.all(t >= 0.0))


def test_deterministic_given_seed() -> None:
    torch.manual_seed(3)
    a = DefaultSpeedNet()
    torch.manual_seed(3)
    b = DefaultSpeedNet()
    x = _windows(4)
    a.eval()
    b.eval()
    assert torch.equal(a(x).speed_mps, b(x).speed_mps)
    assert torch.equal(a(x).speed_mps, a(x).speed_mps)


def test_input_shape_is_checked() -> None:
    net = DefaultSpeedNet()
    with pytest.raises(ValueError, match=r"\(B, 200, 6\)"):
        net(torch.zeros(2, 6, 200))
    with pytest.raises(ValueError, match=r"\(B, 200, 6\)"):
        PaperSpeedNet()(torch.zeros(2, 199, 6))


def test_build_model_validates() -> None:
    assert isinstance(build_model("default", {"width": 16, "depth": 3}), DefaultSpeedNet)
    assert isinstance(build_model("paper", {}), PaperSpeedNet)
    with pytest.raises(ConfigError, match="unknown architecture"):
        build_model("resnet", {})
    with pytest.raises(ConfigError):
        build_model("default", {"no_such_option": 1})
    with pytest.raises(ConfigError):
        DefaultSpeedNetConfig(kernel=4)


def test_gaussian_nll_is_minimised_at_the_true_variance() -> None:
    rng = np.random.default_rng(0)
    target = torch.from_numpy(rng.normal(0.0, 0.3, 20000))
    mean = torch.zeros_like(target)
    losses = {
        s: float(gaussian_nll(mean, torch.full_like(target, np.log(s**2)), target)) for s in (0.15, 0.3, 0.6)
    }
    assert losses[0.3] < losses[0.15]
    assert losses[0.3] < losses[0.6]
