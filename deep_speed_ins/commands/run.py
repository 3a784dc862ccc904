"""``deep-speed-ins run``: ``speed_node`` and ``ekf_node`` in one process under one MultiThreadedExecutor.

For the pip path, which has no ``ros2 launch``. Parameters come, in this order (later wins), from the
shared ``config/deep_speed_ins.yaml``, ``config/speed_node.yaml``, ``config/ekf_node.yaml``, every
``--params-file``, the ``--model`` / ``--speed-mode`` / ``--use-sim-time`` options, and ``--ros-args ...``
(remappings such as ``-r imu:=/phone/imu`` apply to both nodes). Ctrl-C or SIGTERM stops both nodes
and exits with status 0; a bad parameter or model prints one line and exits with status 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from deep_speed_ins.errors import ConfigError

if TYPE_CHECKING:
    from deep_speed_ins.commands import Subparsers

__all__ = ["CONFIG_FILES", "config_dir", "default_params_files", "register", "run"]

CONFIG_FILES: tuple[str, ...] = ("deep_speed_ins.yaml", "speed_node.yaml", "ekf_node.yaml")
"""The shipped parameter files, in the order they are applied."""

_SPEED_MODES = ("cnn", "constant", "none")


def config_dir() -> Path:
    """The folder of the shipped YAML files: ``config/`` of a source checkout, else the ament share.

    Raises ConfigError when none holds ``deep_speed_ins.yaml``.
    """
    candidates = [Path(__file__).resolve().parent.parent.parent / "config"]
    for candidate in candidates:
        if (candidate / CONFIG_FILES[0]).is_file():
            return candidate
    try:
        from ament_index_python.packages import get_package_share_directory  # noqa: PLC0415  (optional)

        candidates.append(Path(get_package_share_directory("deep_speed_ins")) / "config")
    except (ImportError, LookupError, ValueError, OSError):  # not installed, or no ament environment
        pass
    candidates.append(Path(sys.prefix) / "share" / "deep_speed_ins" / "config")
    for candidate in candidates[1:]:
        if (candidate / CONFIG_FILES[0]).is_file():
            return candidate
    raise ConfigError(f"{CONFIG_FILES[0]} not found (searched {', '.join(str(c) for c in candidates)})")


def default_params_files() -> list[Path]:
    """The shipped parameter files that exist, shared file first."""
    folder = config_dir()
    return [folder / name for name in CONFIG_FILES if (folder / name).is_file()]


def register(subparsers: Subparsers) -> None:
    """Add the ``run`` parser."""
    parser = subparsers.add_parser(
        "run",
        help="run speed_node and ekf_node in one process (no ros2 launch needed)",
        description=(
            "Run speed_node and ekf_node in one process under one MultiThreadedExecutor, with the "
            "shipped parameter files. Topics: imu (or accel/gyro) in; speed, odom, /diagnostics out."
        ),
    )
    parser.add_argument(
        "--params-file",
        action="append",
        type=Path,
        default=[],
        metavar="YAML",
        help="extra ROS parameter file",
    )
    parser.add_argument(
        "--model", type=Path, metavar="FILE", help="speed model file (default: the shipped one)"
    )
    parser.add_argument(
        "--speed-mode", choices=_SPEED_MODES, help="EKF speed constraint (default: from YAML)"
    )
    parser.add_argument("--use-sim-time", action="store_true", help="both nodes use /clock")
    parser.add_argument(
        "--ros-args",
        dest="ros_args",
        nargs=argparse.REMAINDER,
        default=[],
        metavar="ARG",
        help="everything after it goes to ROS (e.g. --ros-args -r imu:=/phone/imu)",
    )
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    return run(
        params_files=[Path(p) for p in args.params_file],
        model=None if args.model is None else Path(args.model),
        speed_mode=None if args.speed_mode is None else str(args.speed_mode),
        use_sim_time=bool(args.use_sim_time),
        ros_args=[str(a) for a in args.ros_args],
    )


def run(
    *,
    params_files: Sequence[Path] = (),
    model: Path | None = None,
    speed_mode: str | None = None,
    use_sim_time: bool = False,
    ros_args: Sequence[str] = (),
    num_threads: int = 4,
) -> int:
    """Start both nodes and spin until Ctrl-C / SIGTERM; returns 0.

    Bad parameters or model files raise ConfigError / ModelFileError (one line, via the CLI).
    """
    import rclpy  # noqa: PLC0415  (the other commands must not need rclpy)
    from rclpy.executors import ExternalShutdownException  # noqa: PLC0415
    from rclpy.parameter import Parameter  # noqa: PLC0415
    from rclpy.utilities import try_shutdown  # noqa: PLC0415

    from deep_speed_ins.nodes.ekf_node import EkfNode  # noqa: PLC0415
    from deep_speed_ins.nodes.node_main import spin_nodes  # noqa: PLC0415
    from deep_speed_ins.nodes.speed_node import SpeedNode  # noqa: PLC0415

    files = [*default_params_files(), *params_files]
    for path in files:
        if not path.is_file():
            raise ConfigError(f"parameter file {path} does not exist")
    argv = ["deep-speed-ins", "--ros-args"]
    for path in files:
        argv += ["--params-file", str(path)]
    argv += [a for a in ros_args if a != "--ros-args"]

    def override(name: str, value: object) -> Parameter:
        return Parameter(name, value=value)  # type: ignore[no-untyped-call]  # rclpy is not annotated

    common = [override("use_sim_time", True)] if use_sim_time else []
    speed_overrides = common + ([override("model_path", str(model))] if model is not None else [])
    ekf_overrides = common + ([override("speed_mode", speed_mode)] if speed_mode is not None else [])

    rclpy.init(args=argv)
    nodes: list[rclpy.node.Node] = []
    try:
        nodes.append(SpeedNode(parameter_overrides=speed_overrides))
        nodes.append(EkfNode(parameter_overrides=ekf_overrides))
    except (KeyboardInterrupt, ExternalShutdownException):
        for node in nodes:
            node.destroy_node()  # type: ignore[no-untyped-call]
        try_shutdown()
        return 0
    except BaseException:
        for node in nodes:
            node.destroy_node()  # type: ignore[no-untyped-call]
        try_shutdown()
        raise
    spin_nodes(nodes, num_threads=num_threads)
    return 0
