"""``deep-speed-ins demo``: the built-in demonstration (``make demo``).

For now it simulates a 60 s "mixed" walk (standing, walking, turns, stairs, standing) into
``OUT/walk.mcap`` (a rosbag2 directory, mcap storage), replacing an old demo bag, and reports what it
wrote.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

from deep_speed_ins.bag_io import write_recording
from deep_speed_ins.commands import non_negative_int
from deep_speed_ins.commands.simulate import describe_recording
from deep_speed_ins.errors import BagError
from deep_speed_ins.simulator import simulate

if TYPE_CHECKING:
    from deep_speed_ins.commands import Subparsers

__all__ = ["DEMO_BAG_NAME", "DEMO_DURATION_S", "DEMO_SCENARIO", "register", "run"]

DEMO_BAG_NAME = "walk.mcap"
DEMO_DURATION_S = 60.0
DEMO_SCENARIO = "mixed"


def register(subparsers: Subparsers) -> None:
    """Add the ``demo`` parser."""
    parser = subparsers.add_parser(
        "demo",
        help="simulate the demo walk into OUT/walk.mcap and report it",
        description=f"Simulate a {DEMO_DURATION_S:g} s '{DEMO_SCENARIO}' walk into OUT/{DEMO_BAG_NAME}.",
    )
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="random seed (default 0)")
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    return run(Path(args.out), seed=int(args.seed))


def _remove_old_bag(bag: Path) -> None:
    """Remove a previous demo bag; refuse to remove anything that is not a rosbag2 directory."""
    if not bag.exists() and not bag.is_symlink():
        return
    if bag.is_dir() and not bag.is_symlink() and (bag / "metadata.yaml").is_file():
        shutil.rmtree(bag)
        return
    raise BagError(f"{bag} exists and is not a rosbag2 bag directory; not removing it")


def run(out: Path, seed: int = 0) -> int:
    """Write the demo bag under ``out`` and print what it holds; returns 0."""
    out.mkdir(parents=True, exist_ok=True)
    bag = out / DEMO_BAG_NAME
    _remove_old_bag(bag)
    recording = simulate(DEMO_SCENARIO, DEMO_DURATION_S, seed=seed)
    summary = write_recording(bag, recording, storage="mcap")
    print(describe_recording(summary, recording))
    segments = "; ".join(
        f"{s.kind} {s.duration_s:.1f} s" for s in recording.segments if s.end_ns > s.start_ns
    )
    print(f"Schedule: {segments}.")
    return 0
