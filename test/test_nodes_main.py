"""``spin_nodes`` (the spin of both node executables) at a signal: a shutdown is a shutdown, a bug is not.

A CI run saw ekf_node exit with status 1 after Ctrl-C: the signal landed inside rclpy's
``take_message`` while it built the Python message, pybind11 raised ``RuntimeError`` ("Unable to
convert call argument '0' to Python object"), and rclpy's signal thread had not yet shut the context
down when ``spin_nodes`` looked. These tests make the executor raise in the same way, in-process.
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import try_shutdown
from test_nodes_harness import NodeProcess, require_dds, wait_until

from deep_speed_ins.nodes import node_main

pytestmark = pytest.mark.dds

_MESSAGE = "Unable to convert call argument '0' to Python object"


def _raising_spin(_executor: SingleThreadedExecutor) -> None:
    raise RuntimeError(_MESSAGE)


@pytest.fixture
def node() -> Iterator[rclpy.node.Node]:
    require_dds()
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    try:
        yield rclpy.create_node("spin_nodes_tester")
    finally:
        try_shutdown()


def test_an_executor_error_followed_by_the_signals_shutdown_is_a_clean_stop(
    node: rclpy.node.Node, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The context goes down 0.2 s after the executor raised: spin_nodes returns normally."""
    monkeypatch.setattr(SingleThreadedExecutor, "spin", _raising_spin)
    timer = threading.Timer(0.2, try_shutdown)
    timer.start()
    try:
        node_main.spin_nodes([node], num_threads=1)
    finally:
        timer.cancel()
    assert not node.context.ok()


def test_an_executor_error_without_a_shutdown_is_raised(
    node: rclpy.node.Node, monkeypatch: pytest.MonkeyPatch
) -> None:
    """No shutdown follows within the wait: the error is a real one and reaches the caller."""
    monkeypatch.setattr(SingleThreadedExecutor, "spin", _raising_spin)
    monkeypatch.setattr(node_main, "SIGNAL_SHUTDOWN_WAIT_S", 0.1)
    with pytest.raises(RuntimeError, match="Unable to convert"):
        node_main.spin_nodes([node], num_threads=1)


_STUCK_TEARDOWN = """
import sys, time
import rclpy
from rclpy.node import Node
from deep_speed_ins.nodes import node_main

class Stuck(Node):
    def destroy_node(self):
        print("destroying", file=sys.stderr, flush=True)
        time.sleep(60.0)  # as Fast DDS's participant deletion deadlock holds the teardown

rclpy.init()
node = Stuck("stuck_teardown")
node.create_timer(0.05, lambda: None)
print("spinning", flush=True)
node_main.spin_nodes([node], num_threads=1)
print("returned", flush=True)
"""


def test_a_teardown_that_hangs_ends_after_its_timeout_with_the_stacks(tmp_path: Path) -> None:
    """A node whose teardown never ends (Fast DDS 2.14 can deadlock deleting its participant) exits
    after ``TEARDOWN_TIMEOUT_S`` with status 1 and every thread's stack on stderr, instead of staying
    behind (a CI run left such an ekf_node spinning for minutes after ``run`` gave up on it)."""
    log = tmp_path / "stuck.log"
    proc = NodeProcess([sys.executable, "-c", _STUCK_TEARDOWN], log)
    try:
        assert wait_until(lambda: "spinning" in log.read_text() or not proc.running, 30.0), proc.log()
        assert proc.running, proc.log()
        rc, seconds = proc.stop(signal.SIGINT, timeout_s=node_main.TEARDOWN_TIMEOUT_S + 20.0)
    finally:
        proc.kill()
    text = proc.log()
    assert rc == 1, text
    assert node_main.TEARDOWN_TIMEOUT_S - 0.5 < seconds < node_main.TEARDOWN_TIMEOUT_S + 15.0, text
    assert "destroying" in text, text
    assert "Timeout" in text, text  # faulthandler's dump: where it hung
    assert "destroy_node" in text, text
    assert "returned" not in text
