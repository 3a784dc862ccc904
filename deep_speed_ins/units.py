"""Units and physical constants shared by every module (names carry their unit, as everywhere here)."""

from __future__ import annotations

from typing import Final

__all__ = ["CONSTANT_PSEUDO_SPEED_MPS", "GRAVITY_MPS2", "NS_PER_S"]

NS_PER_S: Final = 1_000_000_000
"""Nanoseconds per second: stamps are int64 ns, durations in the filter float seconds."""

GRAVITY_MPS2: Final = 9.81
"""The local gravity the filter, the simulator and the speed network's input scaling assume by default."""

CONSTANT_PSEUDO_SPEED_MPS: Final = 0.75
"""The constant pedestrian pseudo-speed of Solin et al. (FUSION 2018): the filter's ``constant`` speed
mode by default, and the constant baseline of every speed and path report."""
