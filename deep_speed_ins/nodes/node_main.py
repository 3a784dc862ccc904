"""What both node executables share: start-up, spinning, shutdown, and publishing while going down.

:func:`run_node` is the whole ``main()`` of ``speed_node`` and ``ekf_node``: ``rclpy.init``, the node
(a refused start-up prints one line ``<prog>: error: ...`` and exits with :data:`EXIT_CONFIG_ERROR`), a
``SingleThreadedExecutor`` (both nodes; see :func:`spin_nodes`), and on Ctrl-C / SIGTERM (rclpy's
signal handlers shut the context down, which ends the spin with ``ExternalShutdownException``, or with an
``RCLError`` when the shutdown races the executor's wait set) a clean shutdown and exit status 0, as in
the Jazzy examples. A teardown that hangs in DDS ends after :data:`TEARDOWN_TIMEOUT_S` with every
thread's stack on stderr and exit status 1.

:func:`send` publishes unless the context is already going down (a SIGTERM racing a callback), and
:func:`start_diagnostics` publishes a node's ``/diagnostics`` array (its IMU input status and its own)
about once a second.
"""

from __future__ import annotations

import faulthandler
import os
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.clock import Clock
from rclpy.clock_type import ClockType
from rclpy.executors import Executor, ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.utilities import try_shutdown

from deep_speed_ins.errors import PROG_ENV, READY_FILE_ENV, DeepSpeedInsError
from deep_speed_ins.nodes.diagnostics import make_array, make_status
from deep_speed_ins.nodes.imu_input import ImuInput

__all__ = [
    "EXIT_CONFIG_ERROR",
    "PROG_ENV",
    "TEARDOWN_TIMEOUT_S",
    "run_node",
    "send",
    "spin_nodes",
    "start_diagnostics",
    "stop_worker_pool",
]

EXIT_CONFIG_ERROR = 2
"""Exit status of a node that refused to start (bad parameter, bad or mismatching model, missing tf2_ros)."""


def send(node: Node, publish: Callable[[Any], None], msg: Any) -> None:
    """``publish(msg)``, unless ``node``'s context is going down (SIGTERM races a callback): then drop it."""
    try:
        publish(msg)
    except Exception:
        if node.context.ok():
            raise


def start_diagnostics(
    node: Node,
    imu_input: ImuInput,
    name: str,
    status: Callable[[], tuple[int, dict[str, object], str]],
    period_s: float,
) -> None:
    """Publish ``[<node>: IMU input, <node>: <name>]`` on ``/diagnostics`` every ``period_s``.

    The timer runs on the steady clock (diagnostics keep coming when a ``use_sim_time`` clock stops),
    in a callback group of its own; the array is stamped with the node clock. ``status()`` returns
    ``(level, values, message)`` of the node's own part.
    """
    publisher = node.create_publisher(DiagnosticArray, "/diagnostics", 10)

    def publish() -> None:
        base = node.get_fully_qualified_name()
        hardware_id = imu_input.frame_id or "imu"
        level, values, message = status()
        statuses = [
            imu_input.diagnostic(f"{base}: IMU input", hardware_id),
            make_status(f"{base}: {name}", hardware_id, level, message, values),
        ]
        send(node, publisher.publish, make_array(node.get_clock().now().to_msg(), statuses))

    node.create_timer(
        period_s,
        publish,
        callback_group=MutuallyExclusiveCallbackGroup(),  # type: ignore[no-untyped-call]
        clock=Clock(clock_type=ClockType.STEADY_TIME),
    )


def stop_worker_pool(executor: Executor) -> None:
    """Drop the callbacks still queued in the executor's thread pool and wait for the running ones.

    rclpy 7.1 (Jazzy) never shuts that pool down: at interpreter exit its workers first run every
    callback still queued, on a node already destroyed ("cannot use Destroyable because destruction was
    requested"), which under load delayed the exit after SIGTERM by seconds (measured 6.4 s).
    """
    pool = getattr(executor, "_executor", None)
    if isinstance(pool, ThreadPoolExecutor):
        pool.shutdown(wait=True, cancel_futures=True)


def run_node(
    make_node: Callable[[], Node], prog: str, *, num_threads: int, args: Sequence[str] | None = None
) -> None:
    """Init rclpy with ``args``, build the node, spin it on ``num_threads`` threads until shutdown.

    Raises SystemExit(:data:`EXIT_CONFIG_ERROR`) after one line on stderr when ``make_node`` raises a
    :class:`~deep_speed_ins.errors.DeepSpeedInsError` or ``OSError``; returns normally (exit status 0)
    after Ctrl-C or SIGTERM, also during start-up.
    """
    rclpy.init(args=None if args is None else list(args))
    try:
        node = make_node()
    except (DeepSpeedInsError, OSError) as err:
        name = os.environ.get(PROG_ENV) or prog
        print(f"{name}: error: {' '.join(str(err).split())}", file=sys.stderr)
        try_shutdown()
        raise SystemExit(EXIT_CONFIG_ERROR) from None
    except (KeyboardInterrupt, ExternalShutdownException):
        try_shutdown()
        return
    ready_file = os.environ.get(READY_FILE_ENV)
    if ready_file:
        Path(ready_file).touch()
    spin_nodes([node], num_threads=num_threads)


TEARDOWN_TIMEOUT_S = 3.0
"""Longest the teardown after the spin may take before the process exits anyway (status 1).

Fast DDS 2.14 (Jazzy's) can deadlock deleting its participant when a remote writer is removed at the same
moment, for example a second node stopping beside this one: measured, 1 of 15 starts of ``run`` into a
streaming bridge left ``ekf_node`` spinning in ``DomainParticipant::set_listener`` while a discovery
thread waited for a lock that call held (gdb; eProsima/Fast-DDS#6513 describes the spin). The call holds
the GIL, so no Python thread can end it; :mod:`faulthandler`'s watchdog thread, which needs no GIL, prints
every thread's stack and exits. A normal teardown takes about 0.3 s.
"""

SIGNAL_SHUTDOWN_WAIT_S = 2.0
"""How long :func:`spin_nodes` waits, after the executor raised, for a signal's context shutdown."""


def _context_goes_down(nodes: Sequence[Node], wait_s: float) -> bool:
    """True once the context of any of ``nodes`` is shut down, polled for up to ``wait_s``."""
    deadline = time.monotonic() + wait_s
    while all(node.context.ok() for node in nodes):
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)
    return True


def spin_nodes(nodes: Sequence[Node], *, num_threads: int) -> None:
    """Spin ``nodes`` on one executor of ``num_threads`` threads until Ctrl-C, SIGTERM or shutdown,
    then destroy them and shut rclpy down (returns normally in each of those cases)."""
    # One thread: a SingleThreadedExecutor. rclpy 7.1's MultiThreadedExecutor re-yields tasks queued in
    # its pool while the spin thread holds the GIL (fixed upstream in rclpy PR #1547): a node whose
    # callbacks share one exclusive group gains nothing from it and was measured starving, taking in
    # 40 of 100 IMU messages/s and falling seconds behind.
    executor: Executor = (
        SingleThreadedExecutor() if num_threads == 1 else MultiThreadedExecutor(num_threads=num_threads)
    )
    for node in nodes:
        executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        # A signal shuts the context down from rclpy's handler at any moment; when that falls between
        # the executor's ``context.ok()`` check and its next wait set, rclpy raises RCLError ("failed to
        # initialize wait set: the given context is not valid") instead of ExternalShutdownException.
        # Seen under load with SIGTERM (exit status 1 and a traceback); it is a shutdown all the same.
        # The Ctrl-C can also land inside ``take_message`` while it builds the Python message: pybind11
        # then raises RuntimeError ("Unable to convert call argument '0' to Python object") before
        # rclpy's signal thread has shut the context down, so give that shutdown a moment to arrive.
        if not _context_goes_down(nodes, SIGNAL_SHUTDOWN_WAIT_S):
            raise
    finally:
        # The backstop for a DDS teardown that never ends (see TEARDOWN_TIMEOUT_S).
        faulthandler.dump_traceback_later(TEARDOWN_TIMEOUT_S, exit=True)
        try:
            executor.shutdown(timeout_sec=1.0)
            stop_worker_pool(executor)
            for node in nodes:
                node.destroy_node()  # type: ignore[no-untyped-call]
            try_shutdown()
        finally:
            faulthandler.cancel_dump_traceback_later()
