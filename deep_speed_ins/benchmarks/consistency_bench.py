"""The filter consistency study (:mod:`deep_speed_ins.evaluation.consistency`) at its default size: every
scenario x 10 seeds x 120 s with exact, CNN and constant speeds, and the exact and CNN window velocities
(speed mode ``velocity``; about 4-6 min on 2 cores).

Returns the headline numbers per speed source (``consistency_<source>_<figure>``); the full report, every
run included, goes to ``bench-out/consistency.json`` and its tables to ``bench-out/consistency.md``
(``docs/FILTER.md`` quotes them). Measurements, never pass/fail: ``test/test_consistency.py`` asserts
the properties on a small subset.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from deep_speed_ins.evaluation.consistency import (
    DEFAULT_SPEED_SOURCES,
    StudyConfig,
    render_markdown,
    run_study,
    summarize,
)

__all__ = ["run"]

OUT_DIR = Path("bench-out")


def run() -> dict[str, float]:
    """Run the default study; write its report and tables under ``bench-out/``."""
    start = time.perf_counter()
    results = run_study(StudyConfig(speeds=(*DEFAULT_SPEED_SOURCES, "exact_velocity", "cnn_velocity")))
    summary = summarize(results)
    wall_s = time.perf_counter() - start
    OUT_DIR.mkdir(parents=True, exist_ok=True)
    (OUT_DIR / "consistency.json").write_text(
        json.dumps({"summary": summary, "runs": [r.as_dict() for r in results], "wall_s": wall_s}, indent=1)
    )
    (OUT_DIR / "consistency.md").write_text(render_markdown(summary))
    out: dict[str, float] = {"consistency_wall_s": wall_s}
    for source, block in summary.items():
        b = block["all"]
        out[f"consistency_{source}_runs"] = float(b["runs"])
        out[f"consistency_{source}_diverged"] = float(b["diverged"])
        out[f"consistency_{source}_final_error_pct_median"] = float(b["final_error_pct_median"])
        out[f"consistency_{source}_nees_position_mean"] = float(b["nees_position_mean"])
        out[f"consistency_{source}_nees_velocity_mean"] = float(b["nees_velocity_mean"])
        out[f"consistency_{source}_nees_attitude_mean"] = float(b["nees_attitude_mean"])
        out[f"consistency_{source}_nees_yaw_mean"] = float(b["nees_yaw_mean"])
    return out
