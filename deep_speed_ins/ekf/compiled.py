"""The filter's kernels as Python calls them: compiled ahead of time when that build is fresh, numba's
JIT otherwise. Every caller (filter, odometry covariances, smoother, benchmarks) imports the kernels
from here, so one process runs one build of them and live, offline and evaluation runs stay the same.

The kernels are one implementation, the numba source in :mod:`deep_speed_ins.ekf.kernels`,
:mod:`~deep_speed_ins.ekf.update_kernels` and :mod:`~deep_speed_ins.ekf.odometry_covariance_kernel`.
``python -m deep_speed_ins.ekf.build_kernels`` (``make`` runs it) compiles the entry points of
:data:`ENTRY_POINTS` with numba's ahead-of-time compiler into the extension module
``deep_speed_ins.ekf._kernels_aot``, which carries the digest of the sources it was built from
(:func:`source_digest`). A process that finds that module with the digest of the sources beside it
calls it and never imports numba (about 95 MB less memory per process: numba's import and its LLVM;
no compile at the first sample); otherwise it takes the JIT kernels (compiled at the first call and
cached by numba). The two give bit-identical results (tested: no fast-math, so LLVM does not
reassociate either build). ``DEEP_SPEED_INS_KERNELS=jit`` forces the JIT kernels.

:data:`BACKEND` says which build this process runs (``"aot"`` or ``"jit"``) and :data:`BACKEND_REASON`
why (``ekf_node`` logs both at start-up).
"""

from __future__ import annotations

import hashlib
import importlib
import os
from pathlib import Path
from typing import TYPE_CHECKING, Final

__all__ = [
    "AOT_MODULE",
    "BACKEND",
    "BACKEND_REASON",
    "ENTRY_POINTS",
    "KERNEL_SOURCES",
    "add_clone",
    "current_build",
    "fix_update",
    "imu_one",
    "imu_run",
    "nullspace_init",
    "odometry_covariances_into",
    "propagate_between_nodes",
    "source_digest",
    "speed_update",
    "velocity_update",
    "zupt_update",
]

AOT_MODULE: Final = "deep_speed_ins.ekf._kernels_aot"
"""The extension module ``build_kernels`` writes beside this file."""

_F1, _I1, _F2, _F3 = "f8[::1]", "i8[::1]", "f8[:,::1]", "f8[:,:,::1]"
_BUF = f"{_F1}, {_I1}, {_F1}, {_I1}"  # fstate, istate, fparams, iparams

ENTRY_POINTS: Final[dict[str, tuple[str, str]]] = {
    "imu_one": (
        "kernels",
        f"i8({_F1}, {_I1}, {_I1}, {_F1}, {_I1}, i8, f8, f8, f8, f8, f8, f8, {_I1}, {_F2})",
    ),
    "imu_run": (
        "kernels",
        f"i8({_F1}, {_I1}, {_I1}, {_F1}, {_I1}, {_I1}, {_F2}, i8, i8, {_I1}, {_I1}, {_F2}, b1, {_F2}, {_F3})",
    ),
    "add_clone": ("kernels", f"none({_F1}, {_I1}, {_I1}, i8)"),
    "propagate_between_nodes": ("kernels", f"Tuple(({_F2}, {_F2}))({_I1}, {_F2}, {_I1}, {_F2}, f8)"),
    "nullspace_init": ("update_kernels", f"none({_F1}, {_I1}, {_I1})"),
    "speed_update": ("update_kernels", f"i8({_BUF}, i8, i8, {_F1}, {_F1}, {_I1}, i8, {_F1})"),
    "velocity_update": ("update_kernels", f"i8({_BUF}, i8, i8, {_F1}, {_F2}, {_F1})"),
    "fix_update": ("update_kernels", f"i8({_BUF}, {_F1}, {_F2}, {_F1})"),
    "zupt_update": ("update_kernels", f"i8({_BUF}, f8, i8, b1)"),
    "odometry_covariances_into": (
        "odometry_covariance_kernel",
        f"none({_F2}, {_F3}, f8, {_F2}, {_F3}, {_F3})",
    ),
}
"""Each kernel Python calls: ``name: (module under deep_speed_ins.ekf, numba signature)``. The
signatures are the argument types the callers pass (C-contiguous float64 / int64 arrays); the
ahead-of-time build accepts exactly these, the JIT build any it can compile."""

KERNEL_SOURCES: Final = (
    "kernel_math.py",
    "layout.py",
    "kernels.py",
    "update_kernels.py",
    "odometry_covariance_kernel.py",
    "compiled.py",
    "build_kernels.py",
)
"""The files the kernels are compiled from (``layout``'s constants are compiled in; this file holds the
signatures; ``build_kernels`` the compiler's settings). ``make`` runs ``build_kernels --if-stale`` after
any change in the package's ``ekf/``; it compiles only when the digest of these files changed."""


def source_digest() -> int:
    """The first 60 bits of the SHA-256 of :data:`KERNEL_SOURCES`, as the ahead-of-time build stores it."""
    here = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for name in KERNEL_SOURCES:
        h.update(name.encode())
        h.update((here / name).read_bytes())
    return int(h.hexdigest()[:15], 16)


def current_build() -> tuple[object | None, str]:
    """The ahead-of-time build when it was made from the current sources, else None; and why
    (whatever ``DEEP_SPEED_INS_KERNELS`` says; ``build_kernels --if-stale`` asks this too)."""
    try:
        aot = importlib.import_module(AOT_MODULE)
    except ImportError:
        return None, "no ahead-of-time build (python -m deep_speed_ins.ekf.build_kernels)"
    if int(aot.kernels_digest()) == source_digest():
        return aot, "built from these sources"
    return None, "the ahead-of-time build is stale: its sources changed since (rebuild with make)"


def _choose() -> tuple[object, str, str]:
    """The module to take the kernels from, its backend name and why."""
    if os.environ.get("DEEP_SPEED_INS_KERNELS", "").strip().lower() == "jit":
        return None, "jit", "DEEP_SPEED_INS_KERNELS=jit"
    aot, reason = current_build()
    return (aot, "aot", reason) if aot is not None else (None, "jit", reason)


_AOT, BACKEND, BACKEND_REASON = _choose()

if TYPE_CHECKING or _AOT is None:
    from deep_speed_ins.ekf.kernels import add_clone, imu_one, imu_run, propagate_between_nodes
    from deep_speed_ins.ekf.odometry_covariance_kernel import odometry_covariances_into
    from deep_speed_ins.ekf.update_kernels import (
        fix_update,
        nullspace_init,
        speed_update,
        velocity_update,
        zupt_update,
    )
else:
    imu_one = _AOT.imu_one
    imu_run = _AOT.imu_run
    add_clone = _AOT.add_clone
    propagate_between_nodes = _AOT.propagate_between_nodes
    nullspace_init = _AOT.nullspace_init
    speed_update = _AOT.speed_update
    velocity_update = _AOT.velocity_update
    fix_update = _AOT.fix_update
    zupt_update = _AOT.zupt_update
    odometry_covariances_into = _AOT.odometry_covariances_into
