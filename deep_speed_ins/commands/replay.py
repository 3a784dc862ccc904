"""``deep-speed-ins replay``: run the nodes' processing (:mod:`deep_speed_ins.pipeline`) over a bag
offline.

Writes ``/speed`` and ``/odom`` (and, with ``--include-inputs``, the input topics) to a new bag, as fast
as the machine allows and deterministically, reading and writing a chunk at a time
(:mod:`deep_speed_ins.replay.bag_replay`). Prints a summary (duration, the estimated path length and,
when the bag has a ground-truth topic, the ground truth's, messages in and out, rejections by reason,
warnings) and optionally writes it as JSON.

Exit status: 0 when the whole bag was replayed; 2 with one error line when the bag cannot be read
(corrupt, truncated, unknown format, missing topic, wrong message type), also when it was damaged
part-way: the output then holds what could be read and the summary says where reading stopped;
3 with one error line when the filter never initialised (no odometry: no IMU message, no still start,
or an accelerometer in the wrong units, named with the option to set); 130 on Ctrl-C, after closing
the output bag properly.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from deep_speed_ins.bags.messages import TOPIC_GROUND_TRUTH, TOPIC_ODOM, TOPIC_SPEED
from deep_speed_ins.bags.storage import STORAGES
from deep_speed_ins.commands import OUT_BAG_HELP, positive_float
from deep_speed_ins.ekf.config import SpeedMode
from deep_speed_ins.errors import BagError
from deep_speed_ins.replay.bag_replay import NEVER_INITIALISED, NO_IMU, replay_bag
from deep_speed_ins.replay.options import ReplayOptions, load_parameter_files, options_from_parameters

if TYPE_CHECKING:
    from deep_speed_ins.commands import Subparsers

__all__ = ["EXIT_DAMAGED", "EXIT_INTERRUPTED", "EXIT_NOT_INITIALISED", "register", "run"]

EXIT_DAMAGED = 2
EXIT_INTERRUPTED = 130
EXIT_NOT_INITIALISED = 3


def register(subparsers: Subparsers) -> None:
    """Add the ``replay`` parser."""
    parser = subparsers.add_parser(
        "replay",
        help="run the speed and EKF processing over a bag offline and write /speed and /odom",
        description=(
            "Replay a bag (rosbag2 mcap or sqlite3, or ROS 1 .bag) through the same processing as "
            "speed_node and ekf_node, "
            "as fast as possible, and write the speeds and odometry to a new bag. A speed for the window "
            "ending at t_end reaches the filter right after the IMU sample at t_end."
        ),
    )
    parser.add_argument(
        "input", type=Path, metavar="IN", help="input bag (rosbag2 directory, .mcap or .db3, or ROS 1 .bag)"
    )
    parser.add_argument("--out", required=True, type=Path, metavar="OUT", help=OUT_BAG_HELP)
    parser.add_argument("--storage", choices=STORAGES, default="mcap", help="output storage (default mcap)")
    parser.add_argument(
        "--imu-topic", metavar="T", help="sensor_msgs/Imu topic (default: the only Imu topic)"
    )
    parser.add_argument(
        "--pressure-topic",
        metavar="T",
        help="sensor_msgs/FluidPressure topic for the model's barometer correction (default: the only one)",
    )
    parser.add_argument(
        "--no-barometer", action="store_true", help="ignore the bag's pressure (speeds stay uncorrected)"
    )
    parser.add_argument("--accel-topic", metavar="T", help="split input: accelerometer topic")
    parser.add_argument("--gyro-topic", metavar="T", help="split input: gyroscope topic")
    parser.add_argument(
        "--pose-topic",
        default=TOPIC_GROUND_TRUTH,
        metavar="T",
        help=(
            "ground-truth nav_msgs/Odometry topic whose path length the summary reports beside the "
            f"estimate's, when the bag has it (default {TOPIC_GROUND_TRUTH})"
        ),
    )
    parser.add_argument(
        "--speed-mode",
        choices=[m.value for m in SpeedMode],
        default=None,
        help="cnn (speed model, default), constant (pedestrian pseudo-speed) or none (pure INS)",
    )
    parser.add_argument(
        "--model", type=Path, metavar="PATH", help="speed model file (default: the shipped one)"
    )
    parser.add_argument(
        "--params-file",
        type=Path,
        action="append",
        default=[],
        metavar="YAML",
        help="ROS 2 parameters file of the nodes (repeatable; /**, speed_node and ekf_node sections)",
    )
    parser.add_argument(
        "--publish-rate-hz",
        type=float,
        default=None,
        metavar="HZ",
        help="odometry rate; 0 = every IMU grid sample (default: the node's, 0)",
    )
    parser.add_argument(
        "--speed-timeout-s", type=positive_float, default=None, metavar="S", help="cnn fallback timeout"
    )
    parser.add_argument(
        "--accel-units",
        choices=("mps2", "g"),
        default=None,
        help="unit of the bag's accelerometer (default: the parameters', mps2); the summary says which "
        "one the data looks like",
    )
    parser.add_argument(
        "--gyro-units",
        choices=("rad_s", "deg_s"),
        default=None,
        help="unit of the bag's gyroscope (default: the parameters', rad_s as REP 103 says)",
    )
    parser.add_argument("--include-inputs", action="store_true", help="copy the input topics to the output")
    parser.add_argument(
        "--chunk-messages",
        type=int,
        default=4096,
        metavar="N",
        help="messages read and processed at a time; memory grows with it, not with the bag (default 4096)",
    )
    parser.add_argument("--summary-json", type=Path, metavar="F", help="also write the summary as JSON")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    values = load_parameter_files(list(args.params_file)) if args.params_file else {}
    for name in ("accel_units", "gyro_units"):
        if getattr(args, name) is not None:
            values = {**values, name: str(getattr(args, name))}
    overrides: dict[str, object] = {
        "storage": str(args.storage),
        "include_inputs": bool(args.include_inputs),
        "chunk_messages": int(args.chunk_messages),
        "speed_topic": TOPIC_SPEED,
        "odom_topic": TOPIC_ODOM,
        "ground_truth_topic": str(args.pose_topic),
    }
    if args.speed_mode is not None:
        overrides["speed_mode"] = str(args.speed_mode)
    if args.no_barometer:
        overrides["use_barometer"] = False
    for name in ("imu_topic", "accel_topic", "gyro_topic", "pressure_topic"):
        if getattr(args, name) is not None:
            overrides[name] = str(getattr(args, name))
    if args.model is not None:
        overrides["model_path"] = Path(args.model)
    if args.publish_rate_hz is not None:
        overrides["publish_rate_hz"] = float(args.publish_rate_hz)
    if args.speed_timeout_s is not None:
        overrides["speed_timeout_s"] = float(args.speed_timeout_s)
    options = options_from_parameters(values, **overrides)
    return run(
        Path(args.input),
        Path(args.out),
        options,
        summary_json=None if args.summary_json is None else Path(args.summary_json),
        progress=not bool(args.quiet),
    )


def run(
    input_path: Path,
    out: Path,
    options: ReplayOptions,
    *,
    summary_json: Path | None = None,
    progress: bool = True,
) -> int:
    """Replay, print the summary (and write it as JSON); returns the exit status (module docstring)."""
    summary = replay_bag(input_path, out, options, progress=progress)
    print(summary.format())
    if summary_json is not None:
        summary_json.parent.mkdir(parents=True, exist_ok=True)
        summary_json.write_text(summary.to_json())
    if summary.interrupted:
        print(
            f"deep-speed-ins: error: interrupted; {out} holds what was replayed until then", file=sys.stderr
        )
        return EXIT_INTERRUPTED
    if summary.damage is not None:
        raise BagError(f"{summary.damage}; {out} holds what could be read")
    if summary.counters.get("ekf_initializations", 0) == 0:
        reason = next(
            (w for w in summary.warnings if w.startswith((NEVER_INITIALISED, NO_IMU))), NEVER_INITIALISED
        )
        print(f"deep-speed-ins: error: {reason}", file=sys.stderr)
        return EXIT_NOT_INITIALISED
    return 0
