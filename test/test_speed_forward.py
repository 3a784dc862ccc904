"""The numpy forward pass (:mod:`deep_speed_ins.speed.forward`) against the torch networks it mirrors
(:mod:`deep_speed_ins.speed.network`, the training code and this module's reference): same weight
names and shapes, the same outputs to float32 rounding, for every architecture and for grouped,
strided and padded convolutions; a window's outputs do not depend on the batch it is in; and the
inference path never imports torch."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from deep_speed_ins.speed.architecture import (
    ArchitectureConfig,
    DefaultSpeedNetConfig,
    PaperSpeedNetConfig,
    VelocityNetConfig,
    parameter_shapes,
)
from deep_speed_ins.speed.forward import NetworkOutputs, PaperForward, TrunkForward
from deep_speed_ins.speed.network import PaperSpeedNet, VelocityNet, build_model

CONFIGS: dict[str, ArchitectureConfig] = {
    "paper": PaperSpeedNetConfig(window_samples=120),
    "default": DefaultSpeedNetConfig(window_samples=120, width=12, depth=3, kernel=5, hidden=10),
    "default-k3": DefaultSpeedNetConfig(window_samples=100, width=8, depth=2, kernel=3, hidden=6),
    "velocity": VelocityNetConfig(window_samples=120, width=12, depth=3, kernel=7, hidden=10),
}


def _torch_net(name: str) -> torch.nn.Module:
    config = CONFIGS[name]
    torch.manual_seed(3)
    arch = name.split("-", maxsplit=1)[0]
    hyper = (
        config.hyperparameters() if not isinstance(config, PaperSpeedNetConfig) else {"window_samples": 120}
    )
    norm = None if isinstance(config, PaperSpeedNetConfig) else config.normalization
    net = build_model(arch, hyper, norm)
    with torch.no_grad():  # larger weights than the default init, so that ReLUs and clamps are exercised
        for p in net.parameters():
            p.mul_(1.7)
    return net.eval()


def _forward(name: str, net: torch.nn.Module) -> PaperForward | TrunkForward:
    arrays = {k: v.detach().numpy().astype(np.float32) for k, v in net.state_dict().items()}
    config = CONFIGS[name]
    return (
        PaperForward(config, arrays)
        if isinstance(config, PaperSpeedNetConfig)
        else TrunkForward(config, arrays)
    )


def _windows(b: int, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = rng.normal(0.0, 1.0, (b, n, 6)) * np.array([1.0, 1.0, 1.0, 3.0, 3.0, 3.0])
    x[..., 5] += 9.81
    return np.asarray(x, dtype=np.float32)


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_parameter_shapes_are_the_torch_state_dict(name: str) -> None:
    net = _torch_net(name)
    assert parameter_shapes(CONFIGS[name]) == {k: tuple(v.shape) for k, v in net.state_dict().items()}


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_numpy_forward_matches_torch(name: str) -> None:
    net = _torch_net(name)
    fwd = _forward(name, net)
    x = _windows(9, CONFIGS[name].window_samples)
    with torch.inference_mode():
        xt = torch.from_numpy(x)
        ref = net.forward_canonical(xt) if isinstance(net, VelocityNet) else net(xt)
    got = fwd(x)
    assert isinstance(got, NetworkOutputs)
    fields = ["speed_mps"] if isinstance(net, PaperSpeedNet) else list(NetworkOutputs._fields)
    if isinstance(net, PaperSpeedNet):
        assert got.speed_logvar is None
        assert got.velocity_g_mps is None
    for field in fields:
        a, r = getattr(got, field), getattr(ref, field)
        if r is None:
            assert a is None, field
            continue
        r = r.numpy()
        assert a.dtype == np.float32, field
        assert a.shape == r.shape, field
        np.testing.assert_allclose(
            a, r, rtol=2e-5, atol=2e-5 * max(1.0, float(np.abs(r).max())), err_msg=field
        )
    # Not a trivial agreement: the outputs vary across windows.
    assert float(np.std(got.speed_mps)) > 1e-3


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_outputs_do_not_depend_on_the_batch(name: str) -> None:
    fwd = _forward(name, _torch_net(name))
    x = _windows(23, CONFIGS[name].window_samples, seed=4)
    whole = fwd(x)
    rng = np.random.default_rng(2)
    for n in (1, 2, 5, 16, 17):
        idx = rng.permutation(x.shape[0])[:n]
        part = fwd(x[idx])
        for field in NetworkOutputs._fields:
            a, b = getattr(part, field), getattr(whole, field)
            assert (a is None) == (b is None), field
            if a is not None:
                assert np.array_equal(a, b[idx]), (name, n, field)


def test_inference_never_imports_torch() -> None:
    """The speed node's import chain and a shipped model's inference run without torch (its import
    alone is most of the node's memory)."""
    code = (
        "import sys, numpy as np\n"
        "import deep_speed_ins.nodes.speed_node\n"
        "from deep_speed_ins.speed.inference import SpeedEstimator\n"
        "from deep_speed_ins.speed.model_file import default_model_path, default_velocity_model_path\n"
        "for p in (default_model_path(), default_velocity_model_path()):\n"
        "    est = SpeedEstimator.load(p)\n"
        "    x = np.zeros((2, est.window_samples, 6), np.float32); x[..., 5] = 9.81\n"
        "    est.predict(x)\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    root = Path(__file__).resolve().parent.parent
    cmd = [sys.executable, "-c", code]
    done = subprocess.run(cmd, check=False, cwd=root, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
