"""``deep-speed-ins train DATA... --out MODEL``: cross-validate and train the speed CNN.

DATA are ADVIO/Aalto sequence folders or folders holding them (e.g. ``../shared/data``), or rosbag2 /
ROS 1 bags (with ``--imu-topic`` and ``--pose-topic``). Writes the model file, ``metrics.json``,
``loss_curve.png`` and ``scatter_<protocol>.png`` (into ``--report-dir``, default: next to MODEL).
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from deep_speed_ins.commands import positive_float
from deep_speed_ins.errors import ConfigError, DataError

if TYPE_CHECKING:
    from deep_speed_ins.commands import Subparsers

__all__ = ["register", "run"]

_GT_FILES = {"pose": "ground-truth/pose.csv", "arkit": "iphone/arkit.csv"}


def register(subparsers: Subparsers) -> None:
    """Add the ``train`` subcommand to an ``argparse`` subparsers object."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "train",
        help="cross-validate and train the speed CNN, write a model file and reports",
        description=__doc__,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("data", nargs="+", type=Path, help="sequence folders, data roots or bags")
    p.add_argument("--out", type=Path, required=True, help="model file to write (.safetensors)")
    p.add_argument("--report-dir", type=Path, default=None, help="reports folder (default: MODEL's folder)")
    p.add_argument(
        "--arch",
        "--architecture",
        dest="arch",
        choices=("default", "paper", "velocity"),
        default="default",
        help="network architecture (velocity: speed plus the device-frame mean velocity with covariance)",
    )
    p.add_argument("--width", type=int, default=48, help="default net: conv channels")
    p.add_argument("--depth", type=int, default=4, help="default net: stride-2 conv blocks")
    p.add_argument("--hidden", type=int, default=64, help="default net: hidden units")
    p.add_argument(
        "--velocity-weight", type=float, default=1.0, help="velocity net: weight of the velocity NLL"
    )
    p.add_argument(
        "--cv",
        default="lso,random",
        help="protocols to run: comma list of lso, venue (leave-one-venue-out), random, or none",
    )
    p.add_argument("--lso-folds", type=int, default=5, help="leave-sequences-out folds")
    p.add_argument("--random-folds", type=int, default=10, help="random-window folds")
    p.add_argument(
        "--paper-baseline", default="lso", help="protocols for the paper baseline (comma list or none)"
    )
    p.add_argument("--paper-epochs", type=int, default=12, help="epochs for the paper baseline")
    p.add_argument(
        "--paper-lr", type=positive_float, default=1e-3, help="peak learning rate of the paper baseline"
    )
    p.add_argument(
        "--paper-max-windows", type=int, default=None, help="subsample the paper baseline's training set"
    )
    p.add_argument("--epochs", type=int, default=30, help="maximum epochs (early stopping on validation)")
    p.add_argument("--patience", type=int, default=6, help="early-stopping patience (epochs)")
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--lr", type=positive_float, default=2e-3, help="peak learning rate (one-cycle)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-augment", action="store_true", help="disable rotation/bias/scale augmentation")
    p.add_argument("--hop-s", type=positive_float, default=0.2, help="window hop for training windows (s)")
    p.add_argument("--ground-truth", choices=("pose", "arkit"), default="pose", help="ADVIO label source")
    p.add_argument("--imu-topic", default="/imu", help="bags: sensor_msgs/Imu topic")
    p.add_argument("--pose-topic", default="/odom", help="bags: Odometry/PoseStamped topic")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--no-progress", action="store_true", help="no tqdm progress bars")
    p.add_argument(
        "--oversample",
        type=_oversample,
        default={},
        metavar="MODE=K,...",
        help="repeat the training windows of these motion modes K times per epoch, e.g. stairs=4,escalator=2",
    )
    p.add_argument(
        "--cache", type=Path, default=None, help="npz cache of the loaded windows (outside the repo)"
    )
    p.set_defaults(func=run)


def _protocols(text: str) -> list[str]:
    items = [t.strip() for t in text.split(",") if t.strip() and t.strip() != "none"]
    for item in items:
        if item not in ("lso", "venue", "random"):
            raise ConfigError(f"unknown protocol {item!r} (use lso, venue, random or none)")
    return items


def _oversample(text: str) -> dict[str, int]:
    """``stairs=4,escalator=2`` -> ``{"stairs": 4, "escalator": 2}`` (argparse type)."""
    out: dict[str, int] = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        mode, sep, times = item.partition("=")
        if not sep or not mode.strip() or not times.strip().isdigit() or int(times) < 1:
            raise argparse.ArgumentTypeError(f"expected MODE=K with K a whole number >= 1, got {item!r}")
        out[mode.strip()] = int(times)
    return out


def _load(args: argparse.Namespace, windowing: Any) -> Any:
    from deep_speed_ins.data.datasets import WindowSet, concat_window_sets  # noqa: PLC0415
    from deep_speed_ins.data.loaders import discover_sequences, load_bag, load_sequence  # noqa: PLC0415

    if args.cache is not None and args.cache.is_file():
        z = np.load(args.cache, allow_pickle=False)
        return WindowSet(
            windows=z["windows"],
            speed_mps=z["speed_mps"],
            horizontal_mps=z["horizontal_mps"],
            vertical_mps=z["vertical_mps"],
            t_end_ns=z["t_end_ns"],
            sequence=z["sequence"],
            mode=z["mode"],
            window_s=float(z["window_s"]),
            rate_hz=float(z["rate_hz"]),
            velocity_mps=z["velocity_mps"] if "velocity_mps" in z.files else None,
            barometer_vertical_mps=(
                z["barometer_vertical_mps"] if "barometer_vertical_mps" in z.files else None
            ),
        )
    sets = []
    for item in args.data:
        if item.is_file() or (item.is_dir() and (item / "metadata.yaml").is_file()):
            sets.append(
                load_bag(item, imu_topic=args.imu_topic, pose_topic=args.pose_topic, config=windowing)
            )
            continue
        for seq in discover_sequences(item):
            sets.append(load_sequence(seq, config=windowing, ground_truth=args.ground_truth))
    if not sets:
        raise DataError("no sequences or bags found in " + " ".join(map(str, args.data)))
    data = concat_window_sets(sets)
    if args.cache is not None:
        args.cache.parent.mkdir(parents=True, exist_ok=True)
        arrays: dict[str, Any] = {
            "windows": data.windows,
            "speed_mps": data.speed_mps,
            "horizontal_mps": data.horizontal_mps,
            "vertical_mps": data.vertical_mps,
            "t_end_ns": data.t_end_ns,
            "sequence": data.sequence,
            "mode": data.mode,
            "window_s": data.window_s,
            "rate_hz": data.rate_hz,
        }
        if data.velocity_mps is not None:
            arrays["velocity_mps"] = data.velocity_mps
        if data.barometer_vertical_mps is not None:
            arrays["barometer_vertical_mps"] = data.barometer_vertical_mps
        np.savez(args.cache, **arrays)
    return data


def _command_line() -> str:
    argv = sys.argv[1:]
    rest = argv[argv.index("train") + 1 :] if "train" in argv else argv
    return "deep-speed-ins train " + shlex.join(rest)


def run(args: argparse.Namespace) -> int:
    """Run ``train``; returns the process exit status."""
    from deep_speed_ins.data.datasets import WindowingConfig  # noqa: PLC0415
    from deep_speed_ins.speed.training import TrainConfig  # noqa: PLC0415
    from deep_speed_ins.speed.training_report import run_training  # noqa: PLC0415

    start = time.perf_counter()

    def log(message: str) -> None:
        print(f"[{time.perf_counter() - start:7.1f} s] {message}", file=sys.stderr, flush=True)

    windowing = WindowingConfig(hop_s=args.hop_s)
    hyper = {"width": args.width, "depth": args.depth, "hidden": args.hidden} if args.arch != "paper" else {}
    config = TrainConfig(
        architecture=args.arch,
        hyperparameters=hyper,
        epochs=args.epochs,
        batch_size=args.batch_size,
        learning_rate=args.lr,
        patience=args.patience,
        seed=args.seed,
        augment=not args.no_augment,
        velocity_weight=args.velocity_weight,
        mode_oversample=args.oversample,
        num_threads=args.threads,
        progress=not args.no_progress,
    )
    paper = replace(
        config,
        architecture="paper",
        hyperparameters={},
        epochs=args.paper_epochs,
        learning_rate=args.paper_lr,
        max_train_windows=args.paper_max_windows,
    )
    data = _load(args, windowing)
    log(f"{len(data)} windows from {len(data.sequence_names())} sequences")
    unknown = sorted(set(args.oversample) - set(data.mode.tolist()))
    if unknown:
        known = ", ".join(sorted(set(data.mode.tolist())))
        missing = ", ".join(unknown)
        raise ConfigError(f"--oversample: no training windows of mode {missing} (the data has: {known})")
    modes, counts = np.unique(data.mode, return_counts=True)
    description = {
        "sequences": data.sequence_names(),
        "n_windows": len(data),
        "windows_per_mode": {str(m): int(c) for m, c in zip(modes, counts, strict=True)},
        "ground_truth": {
            "advio": f"{args.ground_truth} ({_GT_FILES[args.ground_truth]})",
            "aalto": "ARKit (imu-gyro.csv kind 7)",
        },
        "sources": [str(p) for p in args.data],
        "reports": [r.as_dict() for r in data.reports],
        **(
            {}
            if data.velocity_mps is None
            else {
                "velocity_labels": (
                    "v_dev = R_nd(t_end)^T (p(t_end) - p(t_start)) / window_s from ARKit positions and "
                    "orientations; camera->IMU rotation and time offset fitted per sequence from gyro vs "
                    "ARKit rates, attitude-world->position-world rotation from accelerations "
                    "(deep_speed_ins.data.velocity_labels; per-sequence fits in reports[].velocity_label)"
                ),
                "n_velocity_labels": int(np.sum(~np.isnan(data.velocity_mps[:, 0]))),
            }
        ),
        "license": (
            "ADVIO and Aalto recordings: CC BY-NC 4.0; these weights inherit the non-commercial condition"
        ),
    }
    report_dir = args.report_dir or args.out.parent
    results = run_training(
        data,
        args.out,
        config,
        windowing=windowing,
        report_dir=report_dir,
        protocols=_protocols(args.cv),
        lso_folds=args.lso_folds,
        random_folds=args.random_folds,
        paper_baseline=_protocols(args.paper_baseline),
        paper_config=paper,
        data_description=description,
        command=_command_line(),
        log=log,
    )
    for protocol, summary in results["cross_validation"].items():
        pooled = summary["pooled"]
        speed = pooled["speed"]
        log(
            f"{protocol}: RMSE {speed['rmse']:.3f} m/s (constant {pooled['baseline_constant_rmse']:.3f}, "
            f"mean {pooled['baseline_mean_rmse']:.3f}), within 1/2 sigma "
            f"{speed.get('coverage_1sigma', math.nan):.3f}/{speed.get('coverage_2sigma', math.nan):.3f}"
        )
    for protocol, summary in results["paper_baseline"].items():
        log(f"paper {protocol}: RMSE {summary['pooled']['speed']['rmse']:.3f} m/s")
    log(f"wrote {args.out} and reports in {report_dir} (config {asdict(config)['architecture']})")
    return 0
