#!/usr/bin/env python3
"""Run the filter consistency study (deep_speed_ins.evaluation.consistency) and write its JSON and Markdown
tables.

    scripts/filter_study.py [--seeds 10] [--duration-s 120] [--speeds exact cnn] [--scenarios ...]
                            [--ekf '{"field": value}'] --json OUT.json [--markdown OUT.md]

``--ekf`` overrides EkfConfig fields (JSON object), for comparing filter variants.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from deep_speed_ins.ekf.config import EkfConfig
from deep_speed_ins.evaluation.consistency import (
    DEFAULT_SPEED_SOURCES,
    SPEED_SOURCES,
    StudyConfig,
    render_markdown,
    run_study,
    summarize,
)
from deep_speed_ins.sim.schedule import SCENARIOS


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1 per scenario")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--duration-s", type=float, default=120.0)
    ap.add_argument("--speeds", nargs="+", choices=SPEED_SOURCES, default=list(DEFAULT_SPEED_SOURCES))
    ap.add_argument("--scenarios", nargs="+", choices=SCENARIOS, default=list(SCENARIOS))
    ap.add_argument("--ekf", default="{}", help="EkfConfig overrides as a JSON object")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--no-barometer", action="store_true", help="cnn speeds without the simulated barometer")
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--markdown", type=Path, default=None)
    args = ap.parse_args()
    ekf = dataclasses.replace(EkfConfig(), **json.loads(args.ekf))
    cfg = StudyConfig(
        scenarios=tuple(args.scenarios),
        seeds=tuple(range(args.first_seed, args.first_seed + args.seeds)),
        speeds=tuple(args.speeds),
        duration_s=args.duration_s,
        ekf=ekf,
        barometer=not args.no_barometer,
        workers=args.workers,
    )
    start = time.perf_counter()
    results = run_study(cfg)
    summary = summarize(results)
    report = {
        "config": {
            "scenarios": list(cfg.scenarios),
            "seeds": list(cfg.seeds),
            "speeds": list(cfg.speeds),
            "duration_s": cfg.duration_s,
            "exact_sigma_mps": cfg.exact_sigma_mps,
            "barometer": cfg.barometer,
            "ekf_overrides": json.loads(args.ekf),
        },
        "summary": summary,
        "runs": [r.as_dict() for r in results],
        "wall_s": time.perf_counter() - start,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(report, indent=1))
    table = render_markdown(summary)
    if args.markdown:
        args.markdown.write_text(table)
    print(table)
    print(f"{len(results)} runs in {report['wall_s']:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
