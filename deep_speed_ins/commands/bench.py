"""``deep-speed-ins bench``: run every benchmark of the project and write one JSON plus a table.

Benchmarks are measurements, never pass/fail on timing. Each module in
:data:`BENCHMARK_MODULES` (``deep_speed_ins.benchmarks.<name>``) exposes ``run() -> dict[str, float]``;
the results are merged into one flat JSON object together with the machine description. A benchmark
that raises is recorded under ``errors`` and makes the command exit non-zero (a broken benchmark is a
bug), but its failure never hides the others' numbers. The node benchmark starts rclpy and is run
only inside the loopback-only network namespace (``make bench`` arranges it).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from deep_speed_ins import __version__

if TYPE_CHECKING:
    from deep_speed_ins.commands import Subparsers

__all__ = ["BENCHMARK_MODULES", "register", "run"]

BENCHMARK_MODULES: tuple[str, ...] = (
    "ekf_bench",
    "inference_bench",
    "replay_bench",
    "node_bench",
    "consistency_bench",
)
_NEEDS_DDS = frozenset({"node_bench"})


def register(subparsers: Subparsers) -> None:
    """Add the ``bench`` parser."""
    parser = subparsers.add_parser(
        "bench",
        help="run every benchmark and write one JSON (not a test; never fails on timing)",
        description="Run the EKF, inference, replay, node and filter-consistency benchmarks; write JSON and "
        "print a table.",
    )
    parser.add_argument("--out", type=Path, default=Path("bench-out/bench.json"), help="JSON file to write")
    parser.add_argument(
        "--only", nargs="+", choices=BENCHMARK_MODULES, default=None, help="run only these benchmarks"
    )
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    names = tuple(args.only) if args.only else BENCHMARK_MODULES
    return run(out=Path(args.out), names=names)


def _machine() -> dict[str, Any]:
    return {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "package_version": __version__,
    }


def run(*, out: Path, names: tuple[str, ...] = BENCHMARK_MODULES) -> int:
    """Run the benchmarks ``names``, write ``out`` (JSON) and print a table; 0 unless one raised."""
    results: dict[str, Any] = {}
    errors: dict[str, str] = {}
    wall_s: dict[str, float] = {}
    for name in names:
        if name in _NEEDS_DDS and os.environ.get("DEEP_SPEED_INS_NETNS") != "1":
            errors[name] = "skipped: not inside the loopback-only network namespace (use make bench)"
            continue
        print(f"[bench] {name} ...", file=sys.stderr, flush=True)
        start = time.perf_counter()
        try:
            module = importlib.import_module(f"deep_speed_ins.benchmarks.{name}")
            numbers = module.run()
        except Exception as err:  # one broken benchmark must not hide the others
            errors[name] = f"{type(err).__name__}: {' '.join(str(err).split())}"
        else:
            results.update({key: float(value) for key, value in numbers.items()})
        wall_s[name] = round(time.perf_counter() - start, 2)
    report = {**results, "machine": _machine(), "bench_wall_s": wall_s, "errors": errors}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
    width = max((len(key) for key in results), default=10)
    for key in sorted(results):
        print(f"{key:<{width}}  {results[key]:12.4g}")
    for name, message in errors.items():
        print(f"{name}: {message}")
    print(f"wrote {out}")
    failed = [name for name, message in errors.items() if not message.startswith("skipped")]
    return 1 if failed else 0
