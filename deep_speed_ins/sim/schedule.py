"""Scenario schedules for the simulator: each scenario is a prefix, a repeating cycle of segments
(``stand``, ``walk``, ``turn``, stairs, elevator rides) drawn from a random generator, and a suffix;
:func:`plan_segments` lays them out over a duration and :func:`smooth_channel` turns per-segment levels
into a smooth control channel."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from deep_speed_ins.errors import ConfigError
from deep_speed_ins.sim.signals import Steps

SCENARIOS: tuple[str, ...] = (
    "still",
    "walk",
    "walk_turns",
    "walk_stops",
    "stairs",
    "elevator",
    "swing",
    "mixed",
)
"""Scenario names accepted by :func:`simulate`."""


@dataclass(frozen=True)
class PlannedSegment:
    kind: str
    duration_s: float
    turn_rad: float = 0.0


@dataclass(frozen=True)
class Pattern:
    prefix: tuple[PlannedSegment, ...]
    cycle: Callable[[], list[PlannedSegment]]
    suffix: tuple[PlannedSegment, ...] = ()


def scenario_pattern(scenario: str, rng: np.random.Generator, turn_s: float) -> Pattern:
    """The segments of ``scenario``; ``turn_s`` is the duration of a 90 degree turn."""

    def sign() -> float:
        return 1.0 if rng.random() < 0.5 else -1.0

    if scenario == "still":
        return Pattern((), lambda: [PlannedSegment("stand", 60.0)])
    if scenario == "walk":
        return Pattern((PlannedSegment("stand", 2.0),), lambda: [PlannedSegment("walk", 60.0)])
    if scenario == "walk_turns":

        def turns() -> list[PlannedSegment]:
            big = rng.random() < 0.2
            angle = sign() * (math.pi if big else math.pi / 2.0)
            return [
                PlannedSegment("walk", rng.uniform(5.0, 9.0)),
                PlannedSegment("turn", turn_s * (1.75 if big else 1.0), angle),
            ]

        return Pattern((PlannedSegment("stand", 2.0),), turns)
    if scenario == "walk_stops":
        return Pattern(
            (PlannedSegment("stand", 2.0),),
            lambda: [
                PlannedSegment("walk", rng.uniform(6.0, 10.0)),
                PlannedSegment("stand", rng.uniform(3.0, 5.0)),
            ],
        )
    if scenario == "stairs":
        landing = 1.5 * turn_s

        def stairs() -> list[PlannedSegment]:
            turn = sign() * math.pi
            return [
                PlannedSegment("stairs_up", 8.0),
                PlannedSegment("turn", landing, turn),
                PlannedSegment("stairs_up", 8.0),
                PlannedSegment("walk", 4.0),
                PlannedSegment("turn", landing, -turn),
                PlannedSegment("walk", 3.0),
                PlannedSegment("stairs_down", 8.0),
                PlannedSegment("turn", landing, turn),
                PlannedSegment("stairs_down", 8.0),
                PlannedSegment("walk", 4.0),
                PlannedSegment("turn", landing, -turn),
                PlannedSegment("walk", 3.0),
            ]

        return Pattern((PlannedSegment("stand", 2.0), PlannedSegment("walk", 4.0)), stairs)
    if scenario == "elevator":

        def rides() -> list[PlannedSegment]:
            up = rng.uniform(8.0, 14.0)
            return [
                PlannedSegment("walk", 4.0),
                PlannedSegment("stand", 2.0),
                PlannedSegment("elevator_up", up),
                PlannedSegment("stand", 2.0),
                PlannedSegment("walk", 4.0),
                PlannedSegment("turn", 1.75 * turn_s, sign() * math.pi),
                PlannedSegment("walk", 4.0),
                PlannedSegment("stand", 2.0),
                PlannedSegment("elevator_down", up),
                PlannedSegment("stand", 2.0),
            ]

        return Pattern((PlannedSegment("stand", 3.0),), rides)
    if scenario == "swing":
        return Pattern(
            (PlannedSegment("stand", 2.0),),
            lambda: [
                PlannedSegment("walk", rng.uniform(8.0, 12.0)),
                PlannedSegment("turn", turn_s, sign() * math.pi / 2.0),
            ],
        )
    if scenario == "mixed":

        def tour() -> list[PlannedSegment]:
            turn = sign() * math.pi / 2.0
            return [
                PlannedSegment("walk", 8.0),
                PlannedSegment("turn", 1.25 * turn_s, turn),
                PlannedSegment("walk", 6.0),
                PlannedSegment("stairs_up", 9.0),
                PlannedSegment("walk", 4.0),
                PlannedSegment("turn", 1.25 * turn_s, -turn),
                PlannedSegment("walk", 6.0),
                PlannedSegment("turn", 1.25 * turn_s, -turn),
                PlannedSegment("walk", 9.5),
            ]

        return Pattern((PlannedSegment("stand", 5.0),), tour, (PlannedSegment("stand", 5.0),))
    raise ConfigError(f"unknown scenario {scenario!r}; expected one of {', '.join(SCENARIOS)}")


def plan_segments(pattern: Pattern, duration_s: float) -> list[PlannedSegment]:
    """Prefix, whole cycles (the last one cut off at the end, or, with a suffix, only whole segments
    ending in a walk or stand), then the suffix stretched to reach ``duration_s``."""
    segs = list(pattern.prefix)
    total = sum(s.duration_s for s in segs)
    if not pattern.suffix:
        while total < duration_s:
            for s in pattern.cycle():
                segs.append(s)
                total += s.duration_s
        return segs
    rest = sum(s.duration_s for s in pattern.suffix[1:])
    limit = duration_s - pattern.suffix[0].duration_s - rest
    full = True
    while full:
        for s in pattern.cycle():
            if total + s.duration_s > limit:
                full = False
                break
            segs.append(s)
            total += s.duration_s
    while len(segs) > len(pattern.prefix) and segs[-1].kind not in ("walk", "stand"):
        total -= segs.pop().duration_s
    first = pattern.suffix[0]
    stretched = max(first.duration_s, duration_s - total - rest)
    return [*segs, PlannedSegment(first.kind, stretched, first.turn_rad), *pattern.suffix[1:]]


def smooth_channel(boundaries_s: list[float], levels: list[float], ramp_s: float) -> Steps:
    """Smooth piecewise-constant channel: each change sits in the segment with the larger |level|."""
    starts: list[float] = []
    deltas: list[float] = []
    for k in range(1, len(levels)):
        a, b = levels[k - 1], levels[k]
        if a == b:
            continue
        tau = boundaries_s[k]
        starts.append(tau if abs(b) >= abs(a) else tau - ramp_s)
        deltas.append(b - a)
    return Steps(levels[0], tuple(starts), (ramp_s,) * len(starts), tuple(deltas))
