"""``spin_nodes`` (the spin of both node executables) at a signal: a shutdown is a shutdown, a bug is not.

A CI run saw ekf_node exit with status 1 after Ctrl-C: the signal landed inside rclpy's
``take_message`` while it built the Python message, pybind11 raised ``RuntimeError`` ("Unable to
convert call argument '0' to Python object"), and rclpy's signal thread had not yet shut the context
down when ``spin_nodes`` looked. These tests make the executor raise in the same way, in-process.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator

import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import try_shutdown
from test_nodes_harness import require_dds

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
