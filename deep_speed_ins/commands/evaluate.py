"""``deep-speed-ins evaluate PATH... --json REPORT``: the seed paper's experiments on real recordings.

PATH are ADVIO / Aalto sequence folders, folders holding them (e.g. ``../shared/data``), or bags with a
``nav_msgs/Odometry`` ground-truth topic. Per sequence and pooled: speed RMSE of the model and of the
baselines (per motion mode, sigma calibration), path RMSE of the fix-point smoother (fixes from the
ground truth every ``--fix-interval-s``) for the speed modes none / constant / cnn / oracle (the
ground-truth window speeds with sigma ``--oracle-sigma``: the bound any speed model can give the
filter), and dead reckoning with the CNN and the oracle speeds.
``--cross-validate`` trains one model per leave-sequences-out fold (cached in ``--fold-cache``) so no
sequence is evaluated by a model that trained on it; without it the model file is used and sequences
of its training pool are flagged ``in_sample``. The report's keys are documented in
:mod:`deep_speed_ins.evaluation.report`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from deep_speed_ins.bags.messages import TOPIC_GROUND_TRUTH
from deep_speed_ins.commands import positive_float

if TYPE_CHECKING:
    from deep_speed_ins.commands import Subparsers

__all__ = ["register", "run"]


def register(subparsers: Subparsers) -> None:
    """Add the ``evaluate`` subcommand to an ``argparse`` subparsers object."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "evaluate",
        help="speed, fix-point path and dead-reckoning evaluation on real recordings (JSON report)",
        description=__doc__,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("paths", nargs="+", type=Path, help="sequence folders, data roots or bags")
    p.add_argument("--json", type=Path, required=True, dest="json_out", help="report file to write")
    p.add_argument("--model", type=Path, default=None, help="model file (default: the shipped model)")
    p.add_argument("--fix-interval-s", type=positive_float, default=17.0, help="fixes every N s")
    p.add_argument("--plots", type=Path, default=None, help="folder for the figures")
    p.add_argument(
        "--plot-sequences",
        default=None,
        help="comma list of sequences with per-sequence figures (default: first 2)",
    )
    p.add_argument("--ground-truth", choices=("arkit", "pose"), default="arkit", help="ADVIO ground truth")
    p.add_argument("--cross-validate", action="store_true", help="one model per leave-sequences-out fold")
    p.add_argument("--folds", type=int, default=5, help="leave-sequences-out folds")
    p.add_argument("--fold-cache", type=Path, default=Path("eval-out/folds"), help="fold model cache")
    p.add_argument(
        "--train-epochs", type=int, default=None, help="fold training epochs (default: the shipped model's)"
    )
    p.add_argument("--max-path-s", type=positive_float, default=None, help="cut the path experiments (s)")
    p.add_argument(
        "--oracle-sigma",
        type=positive_float,
        default=0.1,
        metavar="MPS",
        help="sigma (m/s) given to the filter with each ground-truth window speed (mode oracle)",
    )
    p.add_argument(
        "--cnn-variance-scale",
        type=positive_float,
        default=1.0,
        metavar="S",
        help="multiply the CNN speeds' variances (and a velocity model's window-velocity covariances) by S "
        "where they enter the filter and the smoother (the path and dead-reckoning experiments; the speed "
        "metrics keep the model's): a study of how much the filter should trust them",
    )
    p.add_argument(
        "--no-barometer",
        action="store_true",
        help="leave the CNN speeds uncorrected where a recording has pressure (default: corrected with "
        "the model's barometer correction; with --cross-validate, one fitted per fold)",
    )
    p.add_argument("--imu-topic", default=None, help="bags: sensor_msgs/Imu topic (default: the only one)")
    p.add_argument("--pose-topic", default=TOPIC_GROUND_TRUTH, help="bags: ground-truth Odometry topic")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run ``evaluate``; returns the process exit status."""
    from deep_speed_ins.errors import ConfigError  # noqa: PLC0415
    from deep_speed_ins.evaluation.config import EvalConfig  # noqa: PLC0415
    from deep_speed_ins.evaluation.run import run_evaluation  # noqa: PLC0415

    start = time.perf_counter()

    def log(message: str) -> None:
        if not args.quiet:
            print(f"[{time.perf_counter() - start:7.1f} s] {message}", file=sys.stderr, flush=True)

    config = EvalConfig(
        fix_interval_s=args.fix_interval_s,
        ground_truth=args.ground_truth,
        max_path_s=args.max_path_s,
        oracle_sigma_mps=args.oracle_sigma,
        cnn_variance_scale=args.cnn_variance_scale,
        use_barometer=not args.no_barometer,
    )
    if args.folds < 2:
        raise ConfigError(f"--folds must be >= 2, got {args.folds}")
    train_config: Any = None
    if args.cross_validate and args.train_epochs is not None:
        from deep_speed_ins.speed.model_file import default_model_path, read_metadata  # noqa: PLC0415
        from deep_speed_ins.speed.training import TrainConfig  # noqa: PLC0415

        stored = dict(
            read_metadata(args.model or default_model_path()).get("training", {}).get("config") or {}
        )
        train_config = replace(TrainConfig(**{**stored, "progress": False}), epochs=args.train_epochs)
    plot_sequences = (
        [s.strip() for s in args.plot_sequences.split(",") if s.strip()] if args.plot_sequences else None
    )
    report = run_evaluation(
        args.paths,
        config=config,
        model_path=args.model,
        cross_validate=args.cross_validate,
        folds=args.folds,
        train_config=train_config,
        fold_cache_dir=args.fold_cache,
        plots_dir=args.plots,
        plot_sequences=plot_sequences,
        imu_topic=args.imu_topic,
        pose_topic=args.pose_topic,
        log=log,
    )
    args.json_out.parent.mkdir(parents=True, exist_ok=True)
    args.json_out.write_text(json.dumps(report, indent=1, allow_nan=False) + "\n")
    pooled = report["pooled"]
    path = pooled["path_rmse_m"]

    def fmt(value: float | None, spec: str) -> str:
        return "n/a" if value is None else format(value, spec)

    log(
        f"wrote {args.json_out}: {pooled['n_sequences']} sequences, speed RMSE "
        f"{fmt(pooled['speed_rmse_mps'], '.3f')} m/s "
        f"(constant {fmt(pooled['speed_rmse_const_mps'], '.3f')}), "
        f"path RMSE none/constant/cnn/oracle {fmt(path['none'], '.2f')}/{fmt(path['constant'], '.2f')}/"
        f"{fmt(path['cnn'], '.2f')}/{fmt(path['oracle'], '.2f')} m, dead reckoning median "
        f"{fmt(pooled['dead_reckoning_final_error_pct_median'], '.1f')} % "
        f"(oracle {fmt(pooled['dead_reckoning_oracle_final_error_pct_median'], '.1f')} %"
        + (
            f", oracle velocity {fmt(pooled[oracle_velocity_key], '.1f')} %"
            if (oracle_velocity_key := "dead_reckoning_oracle_velocity_final_error_pct_median") in pooled
            else ""
        )
        + ")"
    )
    for mode, names in pooled.get("path_failures", {}).items():
        log(f"warning: path {mode} diverged on {len(names)} sequence(s), not pooled: {', '.join(names)}")
    resets = pooled.get("dead_reckoning_non_finite_resets", 0)
    if resets:
        log(f"warning: dead reckoning restarted a non-finite filter {resets} time(s)")
    return 0
