"""``deep-speed-ins simulate``: simulate a handheld recording and write it to a bag."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from deep_speed_ins.bags.messages import TOPIC_GROUND_TRUTH, TOPIC_IMU
from deep_speed_ins.bags.reader import BagSummary
from deep_speed_ins.bags.storage import STORAGES
from deep_speed_ins.bags.writer import bag_files
from deep_speed_ins.commands import OUT_BAG_HELP, non_negative_int, positive_float
from deep_speed_ins.errors import BagError
from deep_speed_ins.sim.recording_bag import write_recording
from deep_speed_ins.sim.schedule import SCENARIOS
from deep_speed_ins.sim.simulator import HOLDING_STYLES, ImuNoiseConfig, SimConfig, SimRecording, simulate

if TYPE_CHECKING:
    from deep_speed_ins.commands import Subparsers

__all__ = ["describe_recording", "register", "run"]


def register(subparsers: Subparsers) -> None:
    """Add the ``simulate`` parser."""
    parser = subparsers.add_parser(
        "simulate",
        help="simulate a handheld IMU recording with ground truth and write it to a bag",
        description=(
            f"Simulate a phone carried by a walker and write {TOPIC_IMU} (sensor_msgs/Imu) and "
            f"{TOPIC_GROUND_TRUTH} (nav_msgs/Odometry) to a new rosbag2 bag."
        ),
    )
    parser.add_argument("--out", required=True, type=Path, metavar="BAG", help=OUT_BAG_HELP)
    parser.add_argument("--duration-s", type=positive_float, default=60.0, help="length (default 60)")
    parser.add_argument("--scenario", choices=SCENARIOS, default="walk", help="what happens (default walk)")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="random seed (default 0)")
    parser.add_argument("--storage", choices=STORAGES, default="mcap", help="bag storage (default mcap)")
    parser.add_argument("--rate-hz", type=positive_float, default=100.0, help="IMU rate (default 100)")
    parser.add_argument("--noiseless", action="store_true", help="an ideal IMU (no noise, bias, jitter)")
    parser.add_argument("--holding", choices=HOLDING_STYLES, default="auto", help="how the phone is held")
    parser.add_argument(
        "--speed-mps", type=positive_float, default=SimConfig.walking_speed_mps, help="walking speed"
    )
    parser.add_argument(
        "--barometer", action="store_true", help="also /pressure (sensor_msgs/FluidPressure, 1 Hz)"
    )
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    return run(
        out=Path(args.out),
        duration_s=float(args.duration_s),
        scenario=str(args.scenario),
        seed=int(args.seed),
        storage=str(args.storage),
        rate_hz=float(args.rate_hz),
        noiseless=bool(args.noiseless),
        holding=str(args.holding),
        speed_mps=float(args.speed_mps),
        barometer=bool(args.barometer),
    )


def run(
    out: Path,
    duration_s: float,
    scenario: str,
    *,
    seed: int = 0,
    storage: str = "mcap",
    rate_hz: float = 100.0,
    noiseless: bool = False,
    holding: str = "auto",
    speed_mps: float = SimConfig.walking_speed_mps,
    barometer: bool = False,
) -> int:
    """Simulate, write the bag to ``out`` (which must not exist; named as
    :func:`~deep_speed_ins.bags.writer.bag_files` says), print a summary; returns 0."""
    if out.exists():
        raise BagError(f"{out} already exists; not overwriting")
    bag_files(out, storage)  # a name that does not fit the storage fails before the simulation
    config = SimConfig(
        imu_rate_hz=rate_hz,
        noise=ImuNoiseConfig.noiseless() if noiseless else ImuNoiseConfig(),
        walking_speed_mps=speed_mps,
        holding=holding,
    )
    recording = simulate(scenario, duration_s, seed=seed, config=config)
    summary = write_recording(out, recording, storage=storage, barometer=barometer)
    print(describe_recording(summary, recording))
    return 0


def describe_recording(summary: BagSummary, recording: SimRecording) -> str:
    """One paragraph: what the bag holds and what the simulated walker did."""
    topics = ", ".join(f"{t.name} {t.count} x {t.msgtype}" for t in summary.topics)
    noise = "noiseless IMU" if recording.config.noise == ImuNoiseConfig.noiseless() else "phone-grade noise"
    modes = ", ".join(f"{name} {s:.1f} s" for name, s in recording.mode_durations_s().items() if s > 0.0)
    climb = float(recording.walker_position_m[-1, 2] - recording.walker_position_m[0, 2])
    holding = recording.config.holding_for(recording.scenario)
    return (
        f"Wrote {summary.path} ({summary.storage}, {summary.message_count} messages, "
        f"{summary.duration_s:.2f} s): scenario '{recording.scenario}' (seed {recording.seed}, "
        f"{recording.imu_rate_hz:g} Hz, {noise}, phone held {holding}). Topics: {topics}. "
        f"Walked {recording.walked_distance_m():.1f} m, net height change {climb:+.1f} m; "
        f"modes: {modes}."
    )
