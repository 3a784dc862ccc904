"""``deep-speed-ins import``: a real recording (ADVIO, Aalto) to a bag (``/imu``, ``/ground_truth/odom``).

The conversion is :mod:`deep_speed_ins.data.importers` (how ADVIO's separate accelerometer and gyroscope
streams are aligned, frames, covariances). The module is ``import_cmd`` because ``import`` is a keyword.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from deep_speed_ins.bags.storage import STORAGES
from deep_speed_ins.commands import OUT_BAG_HELP
from deep_speed_ins.data.importers import SOURCES, import_recording

if TYPE_CHECKING:
    from deep_speed_ins.commands import Subparsers

__all__ = ["register", "run"]


def register(subparsers: Subparsers) -> None:
    """Add the ``import`` parser."""
    parser = subparsers.add_parser(
        "import",
        help="convert an ADVIO or Aalto recording folder to a bag (/imu, /ground_truth/odom)",
        description=(
            "Convert a recording folder to a rosbag2 bag: /imu (sensor_msgs/Imu; ADVIO's accelerometer and "
            "gyroscope aligned onto the 100 Hz grid, or kept raw with --split) and /ground_truth/odom "
            "(nav_msgs/Odometry, z up). The recordings are CC BY-NC: keep the bags out of the repository."
        ),
    )
    parser.add_argument("source", choices=SOURCES, help="dataset the folder comes from")
    parser.add_argument("folder", type=Path, metavar="DIR", help="sequence folder (e.g. advio/advio-15)")
    parser.add_argument("--out", required=True, type=Path, metavar="BAG", help=OUT_BAG_HELP)
    parser.add_argument("--storage", choices=STORAGES, default="mcap", help="bag storage (default mcap)")
    parser.add_argument(
        "--split",
        action="store_true",
        help="advio: keep the raw streams as /accel (AccelStamped) and /gyro (TwistStamped), recorded stamps",
    )
    parser.add_argument(
        "--ground-truth",
        choices=("pose", "arkit"),
        default="pose",
        help="advio: ground-truth/pose.csv (default) or iphone/arkit.csv",
    )
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    return run(
        str(args.source),
        Path(args.folder),
        Path(args.out),
        storage=str(args.storage),
        split=bool(args.split),
        ground_truth=str(args.ground_truth),
    )


def run(source: str, folder: Path, out: Path, *, storage: str, split: bool, ground_truth: str) -> int:
    """Import and print what was written; returns 0."""
    options: dict[str, object] = {"storage": storage}
    if source == "advio":
        options.update(split=split, ground_truth=ground_truth)
    elif split or ground_truth != "pose":
        from deep_speed_ins.errors import ConfigError  # noqa: PLC0415

        raise ConfigError("--split and --ground-truth apply to advio only")
    summary = import_recording(source, folder, out, **options)
    print(summary.format())
    return 0
