"""The filter's kernels compiled ahead of time (``deep_speed_ins.ekf.compiled``): the build is used only
when it matches its sources, it computes bit for bit what numba's JIT computes, and with it the EKF
node runs without numba (memory: issue #14)."""

from __future__ import annotations

import hashlib
import importlib
import json
import os
import subprocess
import sys
import types
from typing import Any

import pytest
from test_nodes_harness import REPO_ROOT, child_env

from deep_speed_ins.ekf import compiled

_NEEDS_BUILD = (
    "the ahead-of-time build is missing or stale (run make venv, or python -m "
    "deep_speed_ins.ekf.build_kernels)"
)


def _require_build() -> None:
    """Skip without a fresh build; under CI=true (make test always builds it) fail instead."""
    if compiled.BACKEND == "aot":
        return
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"CI=true and {_NEEDS_BUILD}: {compiled.BACKEND_REASON}")
    pytest.skip(f"{_NEEDS_BUILD}: {compiled.BACKEND_REASON}")


_RUN = """
import hashlib, json
import numpy as np
from deep_speed_ins.ekf import compiled
from deep_speed_ins.ekf.config import EkfConfig
from deep_speed_ins.ekf.records import SpeedMeasurement, VelocityMeasurement
from deep_speed_ins.imu.config import ImuStreamConfig
from deep_speed_ins.pipeline.odometry import OdometryPipeline
from deep_speed_ins.sim.simulator import simulate

rec = simulate("mixed", 40.0, seed=5)
digest = hashlib.sha256()
applied = {}
for mode in ("cnn", "velocity", "constant"):
    cfg = EkfConfig(speed_mode=mode, observability_constrained=mode == "cnn")
    pipe = OdometryPipeline(ImuStreamConfig(), cfg)
    t, g, a = rec.imu_t_ns, rec.gyro_rad_s, rec.accel_mps2
    half = t.shape[0] // 2
    hop = 500_000_000

    def window(t_end):
        if mode == "velocity":
            v, cov = np.array([0.9, 0.1, 0.0]), np.diag([0.04, 0.04, 0.01])
            return VelocityMeasurement(t_end - 4 * hop, t_end, v, cov)
        return SpeedMeasurement(t_end - 4 * hop, t_end, 0.9, 0.04, 0.88, 0.04, 0.1, 0.01)

    first = (int(t[0]) // hop + 6) * hop
    for t_end in range(first, int(t[half - 1]), hop):  # held until the batch reaches them
        pipe.push_speed(window(t_end))
    pipe.push_imu_batch(t[:half], g[:half], a[:half])
    rows = [pipe.process()]
    t_fix = int(t[half + 300])
    pipe.push_fix(t_fix, rec.position_m[np.searchsorted(rec.truth_t_ns, t_fix)], np.eye(3) * 0.01)
    for i in range(half, t.shape[0]):  # the per-sample path, each window's value two hops late: rollback
        pipe.push_imu(int(t[i]), g[i], a[i])
        rows.append(pipe.process())
        if int(t[i]) % hop == 0:
            pipe.push_speed(window(int(t[i]) - 2 * hop))
    for b in rows:
        for arr in (b.position_m, b.velocity_body_mps, b.pose_covariance, b.twist_covariance):
            digest.update(np.ascontiguousarray(arr).tobytes())
    counters = pipe.counters
    applied[mode] = {k: v for k, v in counters.items() if k.endswith("_applied") and v}
nodes = np.arange(0, 3001, 100, dtype=np.int64)  # the smoother's propagation between its nodes
states = np.zeros((nodes.shape[0], 16))
states[:, 6] = 1.0
imu = np.concatenate([rec.gyro_rad_s[:3001], rec.accel_mps2[:3001]], axis=1)
pred, end = compiled.propagate_between_nodes(nodes, states, rec.imu_t_ns[:3001].copy(), imu, 9.81)
digest.update(pred[1:100].tobytes() + end.tobytes())
print(json.dumps({"backend": compiled.BACKEND, "digest": digest.hexdigest(), "applied": applied}))
"""


def _run_child(backend: str | None) -> dict[str, object]:
    env = child_env()
    env.pop("DEEP_SPEED_INS_KERNELS", None)
    if backend is not None:
        env["DEEP_SPEED_INS_KERNELS"] = backend
    out = subprocess.run(
        [sys.executable, "-c", _RUN], cwd=REPO_ROOT, env=env, capture_output=True, text=True, check=True
    )
    result: dict[str, object] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def test_the_ahead_of_time_build_computes_bit_for_bit_what_the_jit_kernels_compute() -> None:
    """Every entry point the pipeline calls (batch and per-sample IMU, clones, speed, velocity and fix
    updates with rollback, the observability-constrained option, odometry covariances), both builds."""
    _require_build()
    aot, jit = _run_child(None), _run_child("jit")
    assert (aot["backend"], jit["backend"]) == ("aot", "jit")
    assert aot["digest"] == jit["digest"]
    assert aot["applied"] == jit["applied"]
    applied: Any = aot["applied"]
    # the updates ran (held and rolled back), not only the IMU steps
    assert applied["cnn"]["speed_applied"] >= 20, applied
    assert applied["velocity"]["ekf_velocity_applied"] >= 20, applied
    assert applied["constant"]["ekf_constant_speed_applied"] >= 20, applied


def test_the_ekf_node_runs_without_numba_with_the_kernels_built() -> None:
    """Importing ekf_node and loading its kernels (the node's warm-up) leaves numba and LLVM out: about
    95 MB resident saved per process (issue #14)."""
    _require_build()
    code = (
        "import json, sys; import deep_speed_ins.nodes.ekf_node; "
        "from deep_speed_ins.pipeline.odometry import warm_up; "
        "from deep_speed_ins.imu.config import ImuStreamConfig; "
        "from deep_speed_ins.ekf.config import EkfConfig; "
        "warm_up(ImuStreamConfig(), EkfConfig()); "
        "print(json.dumps([m for m in sys.modules if m.split('.')[0] in ('numba', 'llvmlite')]))"
    )
    env = child_env()
    env.pop("DEEP_SPEED_INS_KERNELS", None)
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO_ROOT, env=env, capture_output=True, text=True, check=True
    )
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []


def test_the_source_digest_follows_every_kernel_source() -> None:
    """A byte changed in any file of KERNEL_SOURCES changes the digest (so a stale build is never used)."""
    here = REPO_ROOT / "deep_speed_ins" / "ekf"
    base = compiled.source_digest()
    assert base == compiled.source_digest()
    assert 0 < base < 2**60
    for name in compiled.KERNEL_SOURCES:
        data = (here / name).read_bytes()
        h = hashlib.sha256()
        for other in compiled.KERNEL_SOURCES:
            h.update(other.encode())
            h.update(data + b" " if other == name else (here / other).read_bytes())
        assert int(h.hexdigest()[:15], 16) != base, name


def test_a_stale_or_missing_build_falls_back_to_the_jit_kernels(monkeypatch: pytest.MonkeyPatch) -> None:
    """The choice itself: a build whose digest differs, no build, and the override."""
    real_import = importlib.import_module

    def fake_module(digest: int) -> object:
        return types.SimpleNamespace(kernels_digest=lambda: digest)

    monkeypatch.delenv("DEEP_SPEED_INS_KERNELS", raising=False)
    monkeypatch.setattr(
        importlib,
        "import_module",
        lambda name: (
            fake_module(compiled.source_digest() + 1) if name == compiled.AOT_MODULE else real_import(name)
        ),
    )
    module, backend, reason = compiled._choose()
    assert (module, backend) == (None, "jit")
    assert "stale" in reason

    def missing(name: str) -> object:
        if name == compiled.AOT_MODULE:
            raise ImportError(name)
        return real_import(name)

    monkeypatch.setattr(importlib, "import_module", missing)
    assert compiled._choose()[1:] == (
        "jit",
        "no ahead-of-time build (python -m deep_speed_ins.ekf.build_kernels)",
    )
    fresh = fake_module(compiled.source_digest())
    monkeypatch.setattr(
        importlib, "import_module", lambda name: fresh if name == compiled.AOT_MODULE else real_import(name)
    )
    assert compiled._choose() == (fresh, "aot", "built from these sources")
    monkeypatch.setenv("DEEP_SPEED_INS_KERNELS", "jit")
    assert compiled._choose()[1:] == ("jit", "DEEP_SPEED_INS_KERNELS=jit")


def test_every_entry_point_is_bound_from_the_chosen_build() -> None:
    """The names callers import are the chosen build's (no mix of the two in one process)."""
    for name in compiled.ENTRY_POINTS:
        fn = getattr(compiled, name)
        if compiled.BACKEND == "aot":
            assert not hasattr(fn, "py_func"), name  # an extension function, not a numba dispatcher
        else:
            assert hasattr(fn, "py_func"), name


def test_the_kernel_sources_hold_every_module_the_build_compiles() -> None:
    """KERNEL_SOURCES (what the digest covers) names every module of ENTRY_POINTS and every
    ``deep_speed_ins.ekf`` module a kernel module imports (numba compiles the jitted functions and the
    globals they read from there), transitively through kernel modules (those that use ``jit``): a
    module left out would let a stale build pass the digest check."""
    import ast

    here = REPO_ROOT / "deep_speed_ins" / "ekf"
    todo = [module for module, _ in compiled.ENTRY_POINTS.values()]
    seen: set[str] = set()
    while todo:
        module = todo.pop()
        if module in seen:
            continue
        seen.add(module)
        tree = ast.parse((here / f"{module}.py").read_text())
        imported = [
            (node.module, {alias.name for alias in node.names})
            for node in tree.body  # top level only: not the TYPE_CHECKING imports
            if isinstance(node, ast.ImportFrom) and node.module
        ]
        if module != "kernel_math" and not any("jit" in names for _, names in imported):
            continue  # not a kernel module: what it imports is not compiled
        todo += [m.rsplit(".", 1)[1] for m, _ in imported if m.startswith("deep_speed_ins.ekf.")]
    assert {"kernels", "update_kernels", "kernel_math", "layout"} <= seen
    assert {f"{m}.py" for m in seen} <= set(compiled.KERNEL_SOURCES)
    assert {"compiled.py", "build_kernels.py"} <= set(compiled.KERNEL_SOURCES)


def test_build_kernels_if_stale_compiles_nothing_when_the_build_is_current() -> None:
    """``make``'s call: with a current build it returns 0 at once and leaves the build untouched."""
    _require_build()
    from deep_speed_ins.ekf import build_kernels

    aot = importlib.import_module(compiled.AOT_MODULE)
    path = aot.__file__
    assert path is not None
    before = os.stat(path).st_mtime_ns
    out = subprocess.run(
        [sys.executable, "-m", "deep_speed_ins.ekf.build_kernels", "--if-stale"],
        cwd=REPO_ROOT,
        env=child_env(),
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert out.returncode == 0, out.stderr
    assert out.stderr.strip() == "build_kernels: the ahead-of-time build is up to date"
    assert os.stat(path).st_mtime_ns == before
    assert build_kernels.up_to_date()


def test_build_kernels_without_a_compiler_says_so_in_one_line_before_compiling(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """No C compiler: exit status 1 and one line naming it, and nothing compiled (build() not called)."""
    import sysconfig

    from deep_speed_ins.ekf import build_kernels

    real = sysconfig.get_config_var
    monkeypatch.setattr(
        sysconfig, "get_config_var", lambda name: "no-such-cc -pthread" if name == "CC" else real(name)
    )

    def must_not_build(out_dir: object = None) -> object:
        raise AssertionError("build() was called without a compiler")

    monkeypatch.setattr(build_kernels, "build", must_not_build)
    assert build_kernels.missing_compiler() == "no-such-cc"
    assert build_kernels.main([]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "no C compiler: 'no-such-cc' is not on PATH" in err[0]
