"""What a replay did (:class:`ReplaySummary`): counts, rejections, warnings, events; text and JSON."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

__all__ = ["ReplaySummary"]


@dataclass(frozen=True)
class ReplaySummary:
    """What a replay did. Times are data time (IMU stamps) unless named ``wall``.

    ``estimated_path_length_m``: the length of the path the filter estimated (``/odom``), which a noisy
    estimate makes longer than the walk. ``ground_truth_path_length_m``: the length of the path on the
    input's ground-truth topic ``ground_truth_topic`` (``nav_msgs/Odometry``), None when it has none.
    """

    input_path: str
    output_path: str
    storage: str
    speed_mode: str
    imu_topics: tuple[str, ...]
    duration_s: float
    wall_s: float
    estimated_path_length_m: float
    ground_truth_topic: str | None
    ground_truth_path_length_m: float | None
    final_position_m: tuple[float, float, float] | None
    messages_in: dict[str, int]
    messages_out: dict[str, int]
    rejected: dict[str, int]
    warnings: tuple[str, ...]
    counters: dict[str, int]
    damage: str | None = None
    interrupted: bool = False
    events: tuple[str, ...] = field(default=())

    @property
    def realtime_factor(self) -> float:
        """Data time per wall time."""
        return self.duration_s / self.wall_s if self.wall_s > 0 else math.inf

    @property
    def complete(self) -> bool:
        """The whole bag was read and processed."""
        return self.damage is None and not self.interrupted

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (the ``--summary-json`` content)."""
        return {
            "input": self.input_path,
            "output": self.output_path,
            "storage": self.storage,
            "speed_mode": self.speed_mode,
            "imu_topics": list(self.imu_topics),
            "duration_s": round(self.duration_s, 6),
            "wall_s": round(self.wall_s, 3),
            "realtime_factor": round(self.realtime_factor, 1)
            if math.isfinite(self.realtime_factor)
            else None,
            "estimated_path_length_m": round(self.estimated_path_length_m, 6),
            "ground_truth_topic": self.ground_truth_topic,
            "ground_truth_path_length_m": None
            if self.ground_truth_path_length_m is None
            else round(self.ground_truth_path_length_m, 6),
            "final_position_m": None
            if self.final_position_m is None
            else [round(v, 6) for v in self.final_position_m],
            "messages_in": dict(sorted(self.messages_in.items())),
            "messages_out": dict(sorted(self.messages_out.items())),
            "rejected": dict(sorted(self.rejected.items())),
            "warnings": list(self.warnings),
            "events": list(self.events),
            "damage": self.damage,
            "interrupted": self.interrupted,
            "complete": self.complete,
            "counters": dict(sorted(self.counters.items())),
        }

    def to_json(self) -> str:
        """:meth:`as_dict` as indented JSON."""
        return json.dumps(self.as_dict(), indent=2, sort_keys=False) + "\n"

    def format(self) -> str:
        """A few human-readable lines."""
        ins = ", ".join(f"{t} {n}" for t, n in sorted(self.messages_in.items())) or "none"
        outs = ", ".join(f"{t} {n}" for t, n in sorted(self.messages_out.items())) or "none"
        rejected = ", ".join(f"{k} {v}" for k, v in sorted(self.rejected.items()) if v) or "none"
        final = (
            "n/a"
            if self.final_position_m is None
            else "[" + ", ".join(f"{v:.2f}" for v in self.final_position_m) + "] m"
        )
        path = f"estimated path length {self.estimated_path_length_m:.2f} m"
        if self.ground_truth_path_length_m is not None:
            path += f" (ground truth {self.ground_truth_path_length_m:.2f} m)"
        status = (
            "complete"
            if self.complete
            else ("INTERRUPTED" if self.interrupted else "INCOMPLETE (damaged bag)")
        )
        lines = [
            (
                f"Replayed {self.input_path} -> {self.output_path} ({self.storage}), "
                f"speed mode {self.speed_mode}, IMU {', '.join(self.imu_topics)}: {status}."
            ),
            (
                f"Data {self.duration_s:.2f} s in {self.wall_s:.2f} s wall "
                f"({self.realtime_factor:.0f}x real time); {path}, final position {final}."
            ),
            f"Messages in: {ins}. Out: {outs}.",
            f"Rejected: {rejected}.",
        ]
        if self.counters.get("speed_pipeline_pressure_in"):
            lines.append(
                f"Barometer: {self.counters['speed_pipeline_pressure_in']} pressure readings; "
                f"{self.counters.get('speed_pipeline_speeds_barometer_corrected', 0)} speeds corrected."
            )
        lines.extend(f"Warning: {w}" for w in self.warnings)
        if self.damage:
            lines.append(f"Stopped: {self.damage}")
        return "\n".join(lines)
