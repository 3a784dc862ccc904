"""Scalar helpers of the EKF's numba kernels: quaternions, (3, 3) products, Cholesky solves.

Scalar re-implementations of :mod:`deep_speed_ins.geometry` (numba cannot call the numpy versions);
the tests check them against geometry.py. :func:`jit` is ``numba.njit(cache=True)`` for every kernel
module. numba's cache is keyed on the source file of each kernel only: after changing this module or
:mod:`deep_speed_ins.ekf.layout`, delete the ``__pycache__`` ``*.nbi``/``*.nbc`` files of the kernel
modules (or touch them) so that the kernels that inline these helpers recompile.
"""

# numba kernels take positional parameters only (no keyword-only arguments in nopython mode)
# ruff: noqa: PLR0917

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, TypeVar, cast

import numpy as np
from numba import njit, types
from numpy.typing import NDArray

from deep_speed_ins.ekf.layout import (
    IPARAM_MAX_DIM,
    IPARAM_OFF_COV,
)

__all__ = [
    "chol_apply",
    "cholesky_solve",
    "cov_view",
    "jit",
    "mm3_into",
    "qexp",
    "qmul",
    "qnormalize",
    "right_jacobian_into",
    "rotmat",
    "scaled_into",
    "skew_into",
    "skew_mul",
    "unliteraled",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
_Fn = TypeVar("_Fn", bound=Callable[..., Any])

_SMALL_ANGLE_RAD = 1e-8
_unliteral: Callable[[Any], Any] = types.unliteral
_JR_SERIES_RAD = 1e-3


def jit(fn: _Fn) -> _Fn:
    """``numba.njit(cache=True)`` keeping the Python signature for mypy, with :func:`unliteraled`."""
    return cast(_Fn, unliteraled(njit(cache=True)(fn)))


def unliteraled(dispatcher: Any) -> Any:
    """``dispatcher`` (a numba ``CPUDispatcher``), its calls from other kernels typed with their
    arguments unliteraled: a constant argument such as ``KIND_CONSTANT`` would otherwise make numba
    compile a second copy of the callee (for ``Literal[int]`` beside the ``int64`` a Python caller
    passes). Without fast-math the machine code of both copies computes the same; the copies cost 20
    of the 56 s of a fresh install's first compile."""
    typed_call = dispatcher.get_call_template

    def get_call_template(args: tuple[Any, ...], kws: dict[str, Any]) -> Any:
        plain = tuple(_unliteral(a) for a in args)
        return typed_call(plain, {k: _unliteral(v) for k, v in kws.items()})

    setattr(dispatcher, "get_call_template", get_call_template)  # noqa: B010 (an instance override)
    return dispatcher


@jit
def cov_view(fstate: FloatArray, iparams: IntArray) -> FloatArray:
    """The covariance storage ``(nmax, nmax)`` (a view into ``fstate``)."""
    nmax = iparams[IPARAM_MAX_DIM]
    off = iparams[IPARAM_OFF_COV]
    return fstate[off : off + nmax * nmax].reshape((nmax, nmax))


@jit
def qmul(
    aw: float, ax: float, ay: float, az: float, bw: float, bx: float, by: float, bz: float
) -> tuple[float, float, float, float]:
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


@jit
def qexp(px: float, py: float, pz: float) -> tuple[float, float, float, float]:
    angle = math.sqrt(px * px + py * py + pz * pz)
    half = 0.5 * angle
    k = 0.5 - angle * angle / 48.0 if angle < _SMALL_ANGLE_RAD else math.sin(half) / angle
    return math.cos(half), k * px, k * py, k * pz


@jit
def qnormalize(w: float, x: float, y: float, z: float) -> tuple[float, float, float, float]:
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    s = 1.0 / norm
    if w < 0.0:
        s = -s
    return w * s, x * s, y * s, z * s


@jit
def rotmat(w: float, x: float, y: float, z: float, out: FloatArray) -> None:
    out[0, 0] = 1 - 2 * (y * y + z * z)
    out[0, 1] = 2 * (x * y - w * z)
    out[0, 2] = 2 * (x * z + w * y)
    out[1, 0] = 2 * (x * y + w * z)
    out[1, 1] = 1 - 2 * (x * x + z * z)
    out[1, 2] = 2 * (y * z - w * x)
    out[2, 0] = 2 * (x * z - w * y)
    out[2, 1] = 2 * (y * z + w * x)
    out[2, 2] = 1 - 2 * (x * x + y * y)


@jit
def right_jacobian_into(px: float, py: float, pz: float, out: FloatArray, k: FloatArray) -> None:
    """Right Jacobian of SO(3) into ``out``: ``exp(phi + d) ~ exp(phi) exp(Jr(phi) d)``; ``k`` (3, 3)
    is scratch."""
    t2 = px * px + py * py + pz * pz
    t = math.sqrt(t2)
    if t < _JR_SERIES_RAD:
        a = 0.5 - t2 / 24.0
        b = 1.0 / 6.0 - t2 / 120.0
    else:
        a = (1.0 - math.cos(t)) / t2
        b = (t - math.sin(t)) / (t2 * t)
    # K = [phi]x, K^2 = phi phi^T - t2 I
    k[0, 0] = 0.0
    k[0, 1] = -pz
    k[0, 2] = py
    k[1, 0] = pz
    k[1, 1] = 0.0
    k[1, 2] = -px
    k[2, 0] = -py
    k[2, 1] = px
    k[2, 2] = 0.0
    p = (px, py, pz)
    for i in range(3):
        for j in range(3):
            k2 = p[i] * p[j] - (t2 if i == j else 0.0)
            out[i, j] = (1.0 if i == j else 0.0) - a * k[i, j] + b * k2


@jit
def mm3_into(a: FloatArray, b: FloatArray, out: FloatArray) -> None:
    """``out = a @ b`` for (3, 3) matrices (``out`` must not alias ``a`` or ``b``)."""
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]


@jit
def scaled_into(m: FloatArray, c: float, out: FloatArray) -> None:
    """``out = c * m`` for a (3, 3) matrix."""
    for i in range(3):
        for j in range(3):
            out[i, j] = c * m[i, j]


@jit
def skew_into(v: FloatArray, out: FloatArray) -> None:
    """``out = [v]x`` (3, 3)."""
    out[0, 0] = 0.0
    out[0, 1] = -v[2]
    out[0, 2] = v[1]
    out[1, 0] = v[2]
    out[1, 1] = 0.0
    out[1, 2] = -v[0]
    out[2, 0] = -v[1]
    out[2, 1] = v[0]
    out[2, 2] = 0.0


@jit
def skew_mul(v: FloatArray, m: FloatArray, out: FloatArray) -> None:
    """``out = [v]x @ m`` for ``m`` (3, 3)."""
    for j in range(3):
        out[0, j] = -v[2] * m[1, j] + v[1] * m[2, j]
        out[1, j] = v[2] * m[0, j] - v[0] * m[2, j]
        out[2, j] = -v[1] * m[0, j] + v[0] * m[1, j]


@jit
def cholesky_solve(S: FloatArray, m: int, b: FloatArray, L: FloatArray) -> bool:
    """Factor ``S`` (m, m) into ``L`` and overwrite ``b`` (m,) with ``S^-1 b``; False if not SPD."""
    for i in range(m):
        for j in range(i + 1):
            s = S[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if not s > 0.0:
                    return False
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    chol_apply(L, m, b)
    return True


@jit
def chol_apply(L: FloatArray, m: int, b: FloatArray) -> None:
    """Overwrite ``b`` with ``(L L^T)^-1 b``."""
    for i in range(m):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * b[k]
        b[i] = s / L[i, i]
    for i in range(m - 1, -1, -1):
        s = b[i]
        for k in range(i + 1, m):
            s -= L[k, i] * b[k]
        b[i] = s / L[i, i]
