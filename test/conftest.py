"""Test-suite wiring: the loopback-only DDS guard and the shared-data guard.

* Tests marked ``dds`` start rclpy. They run only when ``scripts/loopback_ns.sh`` put the test
  process in a private network namespace holding nothing but ``lo`` (``DEEP_SPEED_INS_NETNS=1``,
  checked again here against ``/sys/class/net``). Without one they are skipped loudly, and under
  ``CI=true`` that is a failure instead.
* Tests marked ``shared_data`` read the real recordings in ``../shared/data`` (or
  ``$DEEP_SPEED_INS_DATA``) and are skipped with a reason when the folder is absent; under ``CI=true``
  (CI always has them) a missing folder stops the session with a failure instead.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent


def shared_data_dir() -> Path:
    """Where the real recordings live (``$DEEP_SPEED_INS_DATA`` or ``../shared/data``)."""
    env = os.environ.get("DEEP_SPEED_INS_DATA")
    return Path(env) if env else REPO_ROOT.parent / "shared" / "data"


def network_interfaces() -> list[str]:
    """Interfaces of this process's network namespace (``/proc/net/dev``; ``/sys`` may show the host's)."""
    lines = Path("/proc/net/dev").read_text().splitlines()[2:]
    return sorted(line.split(":", 1)[0].strip() for line in lines if ":" in line)


def _only_loopback() -> bool:
    return network_interfaces() == ["lo"]


def dds_unavailable_reason() -> str | None:
    """None when DDS may run here, else why not."""
    if os.environ.get("DEEP_SPEED_INS_NETNS") != "1":
        return (
            "NOT IN A LOOPBACK-ONLY NETWORK NAMESPACE: run the suite through scripts/loopback_ns.sh "
            "(make test does); DDS tests never run on a shared network"
        )
    if not _only_loopback():
        return "network namespace has interfaces other than lo; refusing to start DDS"
    if os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE") != "LOCALHOST":
        return "ROS_AUTOMATIC_DISCOVERY_RANGE is not LOCALHOST"
    return None


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Decide at collection time, before any fixture (of any scope) can start rclpy.

    Without isolation a ``dds`` test gets a skip marker, so none of its fixtures run; under ``CI=true``
    the whole session stops with a failure instead, since CI must run the DDS tests.
    """
    reason = dds_unavailable_reason()
    if reason is not None and any("dds" in item.keywords for item in items):
        if os.environ.get("CI", "").lower() == "true":
            pytest.exit(f"CI=true and DDS cannot be isolated: {reason}", returncode=1)
        skip_dds = pytest.mark.skip(reason=f"DDS test skipped: {reason}")
        for item in items:
            if "dds" in item.keywords:
                item.add_marker(skip_dds)
    if not shared_data_dir().is_dir() and any("shared_data" in item.keywords for item in items):
        if os.environ.get("CI", "").lower() == "true":
            pytest.exit(
                f"CI=true and the shared recordings are missing at {shared_data_dir()}: CI must run the "
                "shared_data tests (set DEEP_SPEED_INS_DATA or provide ../shared/data)",
                returncode=1,
            )
        skip_data = pytest.mark.skip(
            reason=f"shared recordings not found at {shared_data_dir()} (CC BY-NC, not shipped)"
        )
        for item in items:
            if "shared_data" in item.keywords:
                item.add_marker(skip_data)


@pytest.fixture(scope="session", autouse=True)
def _warm_filter_kernels(request: pytest.FixtureRequest) -> None:
    """Compile (or load) the EKF's numba kernels once, here, before any test starts node processes.

    The nodes load the kernels from numba's on-disk cache at start-up. On a fresh clone that cache is
    empty, and two node processes compiling at once on two cores take longer than the DDS tests wait
    for their subscribers; one compile here fills the cache for every later process.
    """
    if dds_unavailable_reason() is not None:
        return
    if not any("dds" in item.keywords for item in request.session.items):
        return
    from deep_speed_ins.ekf.config import EkfConfig
    from deep_speed_ins.imu.config import ImuStreamConfig
    from deep_speed_ins.pipeline.odometry import warm_up

    warm_up(ImuStreamConfig(), EkfConfig())


# --- the fault-tolerance suite's record (docs/FAULTS.md) -------------------------------------------

FAULT_REPORT_ENV = "DEEP_SPEED_INS_FAULT_REPORT"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Any:
    """Keep each phase's report on the item, so a fixture's teardown knows whether its test passed."""
    outcome = yield
    report = outcome.get_result()
    setattr(item, f"_report_{report.when}", report)


class FaultRecorder:
    """What one fault-suite test tried: rows of (group, fault class, cases, expected outcome).

    Rows are written to ``$DEEP_SPEED_INS_FAULT_REPORT`` (JSON lines) when the test ends, with the
    test's id and whether it passed, so the table in ``docs/FAULTS.md`` (``make faults``) shows what
    the suite actually checked, never a claim that was not run. Without the variable nothing is written.
    """

    def __init__(self) -> None:
        self.rows: list[dict[str, Any]] = []

    def __call__(self, group: str, fault_class: str, cases: int, outcome: str) -> None:
        if not group or not fault_class or not outcome:
            raise ValueError("fault_record needs a group, a fault class and an outcome")
        if isinstance(cases, bool) or not isinstance(cases, int) or cases < 1:
            raise ValueError(f"fault_record cases must be a positive int, got {cases!r}")
        self.rows.append({"group": group, "fault_class": fault_class, "cases": cases, "outcome": outcome})


@pytest.fixture
def fault_record(request: pytest.FixtureRequest) -> Iterator[FaultRecorder]:
    """Record the fault classes a test exercises: ``fault_record(group, fault_class, cases, outcome)``."""
    recorder = FaultRecorder()
    yield recorder
    path = os.environ.get(FAULT_REPORT_ENV)
    if not path or not recorder.rows:
        return
    report = getattr(request.node, "_report_call", None)
    status = "passed" if report is not None and report.passed else "failed"
    with open(path, "a", encoding="utf-8") as out:
        for row in recorder.rows:
            out.write(json.dumps({**row, "test": request.node.nodeid, "status": status}) + "\n")
