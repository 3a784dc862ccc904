"""The package builds with colcon (as on a system Jazzy install) and installs what ros2 run/launch need."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SOURCES = ["package.xml", "setup.py", "setup.cfg", "resource", "deep_speed_ins", "config", "launch", "models"]


@pytest.mark.colcon
def test_colcon_build_installs_nodes_marker_and_share(tmp_path: Path) -> None:
    colcon = Path(sys.executable).parent / "colcon"
    if not colcon.exists():
        pytest.skip("colcon is not installed in this environment (requirements/dev.txt installs it)")
    src = tmp_path / "src" / "deep_speed_ins"
    src.mkdir(parents=True)
    for name in SOURCES:
        path = REPO / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(path, src / name)
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    proc = subprocess.run(
        [str(colcon), "build", "--base-paths", "src", "--build-base", "build", "--install-base", "install"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    prefix = tmp_path / "install" / "deep_speed_ins"
    for exe in ("speed_node", "ekf_node", "deep-speed-ins"):
        path = prefix / "lib" / "deep_speed_ins" / exe
        assert path.is_file(), f"missing {path}"
        assert os.access(path, os.X_OK)
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / "deep_speed_ins").is_file()
    share = prefix / "share" / "deep_speed_ins"
    assert (share / "package.xml").read_text() == (REPO / "package.xml").read_text()
    assert (share / "config" / "deep_speed_ins.yaml").is_file()
    assert sorted(p.name for p in (share / "launch").glob("*_launch.py")) == sorted(
        p.name for p in (REPO / "launch").glob("*_launch.py")
    )
    assert any((share / "launch").glob("*_launch.py")), "no launch file installed"
    shipped = sorted(p.name for p in (REPO / "models").iterdir() if p.is_file())
    assert shipped, "models/ is empty"
    assert sorted(p.name for p in (share / "models").iterdir()) == shipped
