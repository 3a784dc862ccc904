"""Smooth signals for the simulator: each a (value, first derivative, second derivative) triple of
``(n,)`` arrays, with the algebra the motion model builds trajectories from (sums, products, sines)
and the C3 smooth steps (degree-7 polynomial) that join piecewise-constant channel levels."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

Signal = tuple[FloatArray, FloatArray, FloatArray]


def constant(n: int, value: float) -> Signal:
    return np.full(n, value), np.zeros(n), np.zeros(n)


def add(*sigs: Signal) -> Signal:
    v = sigs[0][0].copy()
    d1 = sigs[0][1].copy()
    d2 = sigs[0][2].copy()
    for s in sigs[1:]:
        v += s[0]
        d1 += s[1]
        d2 += s[2]
    return v, d1, d2


def scale(a: Signal, c: float) -> Signal:
    return a[0] * c, a[1] * c, a[2] * c


def mul(a: Signal, b: Signal) -> Signal:
    return (
        a[0] * b[0],
        a[1] * b[0] + a[0] * b[1],
        a[2] * b[0] + 2.0 * a[1] * b[1] + a[0] * b[2],
    )


def sin_of(a: Signal) -> Signal:
    s, c = np.sin(a[0]), np.cos(a[0])
    return s, c * a[1], c * a[2] - s * a[1] ** 2


def cos_of(a: Signal) -> Signal:
    s, c = np.sin(a[0]), np.cos(a[0])
    return c, -s * a[1], -s * a[2] - c * a[1] ** 2


def sines(t_s: FloatArray, amp: FloatArray, omega: FloatArray, phase: FloatArray) -> Signal:
    """Sum of ``amp_i sin(omega_i t + phase_i)``; parameters ``(k,)``."""
    arg = np.outer(t_s, omega) + phase
    s, c = np.sin(arg), np.cos(arg)
    return s @ amp, c @ (amp * omega), -(s @ (amp * omega**2))


def smoothstep7(x: FloatArray) -> Signal:
    """C3 smooth step on [0, 1] (all derivatives up to the third vanish at both ends) and derivatives."""
    x2 = x * x
    one = 1.0 - x
    s = x2 * x2 * (35.0 - 84.0 * x + 70.0 * x2 - 20.0 * x2 * x)
    d1 = 140.0 * x2 * x * one**3
    d2 = 420.0 * x2 * one**2 * (1.0 - 2.0 * x)
    return s, d1, d2


def smoothstep7_integral(x: float) -> float:
    """``int_0^x`` of the C3 smooth step for ``x`` in [0, 1] (``x > 1``: ``x - 1/2``)."""
    if x >= 1.0:
        return x - 0.5
    return float(x**5 * (7.0 - 14.0 * x + 10.0 * x * x - 2.5 * x**3))


@dataclass(frozen=True)
class Steps:
    """``base + sum_k delta_k S((t - start_k) / duration_k)`` with the C3 smooth step ``S``."""

    base: float
    starts_s: tuple[float, ...]
    durations_s: tuple[float, ...]
    deltas: tuple[float, ...]

    def __call__(self, t_s: FloatArray) -> Signal:
        order = None
        t = t_s
        if t.size > 1 and np.any(np.diff(t) < 0.0):
            order = np.argsort(t, kind="stable")
            t = t[order]
        n = t.shape[0]
        v = np.full(n, self.base)
        d1 = np.zeros(n)
        d2 = np.zeros(n)
        done = np.zeros(n + 1)
        for start, duration, delta in zip(self.starts_s, self.durations_s, self.deltas, strict=True):
            i0 = int(np.searchsorted(t, start, side="right"))
            i1 = int(np.searchsorted(t, start + duration, side="left"))
            if i1 > i0:
                s, s1, s2 = smoothstep7((t[i0:i1] - start) / duration)
                v[i0:i1] += delta * s
                d1[i0:i1] += delta * s1 / duration
                d2[i0:i1] += delta * s2 / duration**2
            done[i1] += delta
        v += np.cumsum(done)[:n]
        if order is None:
            return v, d1, d2
        out_v, out_d1, out_d2 = np.empty(n), np.empty(n), np.empty(n)
        out_v[order], out_d1[order], out_d2[order] = v, d1, d2
        return out_v, out_d1, out_d2

    def integral(self, t_s: FloatArray) -> Signal:
        """``int_0^t`` of the channel, with the channel and its derivative as the two derivatives."""
        total = self.base * t_s
        for start, duration, delta in zip(self.starts_s, self.durations_s, self.deltas, strict=True):
            x = np.clip((t_s - start) / duration, 0.0, 1.0)
            x4 = (x * x) ** 2
            ramp = x4 * x * (7.0 - 14.0 * x + 10.0 * x * x - 2.5 * x**3)  # int_0^x of the smooth step
            total = total + delta * (duration * ramp + np.maximum(t_s - (start + duration), 0.0))
            if start < 0.0:
                total = total - delta * duration * smoothstep7_integral(-start / duration)
        v, d1, _ = self(t_s)
        return total, v, d1
