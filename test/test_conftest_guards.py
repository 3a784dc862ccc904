"""The suite's guards on what CI must run: under ``CI=true`` missing shared recordings stop the session
with a failure (CI always has them), while a developer without them gets a skip with the reason."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from conftest import REPO_ROOT

PROBE = """
import pytest

@pytest.mark.shared_data
def test_needs_the_recordings():
    pass
"""


def _run_probe(tmp_path: Path, ci: str) -> subprocess.CompletedProcess[str]:
    probe = tmp_path / "test_probe_shared.py"
    probe.write_text(PROBE)
    env = {
        **os.environ,
        "CI": ci,
        "DEEP_SPEED_INS_DATA": str(tmp_path / "no-such-data"),
        "PYTHONPATH": os.pathsep.join([str(REPO_ROOT / "test"), os.environ.get("PYTHONPATH", "")]),
    }
    # The suite's conftest loaded as a plugin applies its collection hook to the probe outside test/.
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "conftest"]
    cmd += ["-c", str(REPO_ROOT / "pyproject.toml"), str(probe)]
    return subprocess.run(
        cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120, check=False
    )


def test_missing_shared_data_fails_under_ci(tmp_path: Path) -> None:
    proc = _run_probe(tmp_path, "true")
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "CI=true and the shared recordings are missing" in proc.stdout + proc.stderr


def test_missing_shared_data_skips_outside_ci(tmp_path: Path) -> None:
    proc = _run_probe(tmp_path, "")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "1 skipped" in proc.stdout, proc.stdout
