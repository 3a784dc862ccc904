"""Fault suite: damaged bags through ``deep-speed-ins replay`` (issue #8).

The corpus (:mod:`support.fault_corpus`; the ROS 1 cases in :mod:`support.ros1_corpus`) damages a clean
simulated bag of each format (rosbag2 mcap and sqlite3, ROS 1 ``.bag``) in well over 50 ways. Every case
goes through the real command line, in-process (``cli.main``, stdout and stderr captured, on a worker
thread with a timeout so that a hang fails instead of blocking), and a representative handful through a
subprocess (``python -m deep_speed_ins.cli``). Each case must end in one
of the outcomes its generator allows (:class:`~support.corpus_cases.Outcome`):

* refused: exit 2, exactly one ``deep-speed-ins: error: ...`` line, no traceback, no output bag;
* partial: exit 2, one line saying the bag is damaged and where reading stopped, a finished output bag
  with finite contents, and a summary that says ``Stopped: ...``;
* replayed: exit 0, nothing on stderr, an output bag that opens with finite odometry and speeds, and
  (for cut payloads) exactly the damaged messages counted as undecodable.

Exit codes of ``replay`` (``deep_speed_ins/commands/replay.py``): 0 the whole bag was replayed; 2 a
one-line error (unreadable bag or argument, or damage part-way, in which case the output holds what
could be read); 130 Ctrl-C, output closed properly.

The existing corrupt-bag tests in ``test_replay.py`` / ``test_bags_reader_writer.py`` cover argument errors, a
garbage file and one overwritten sqlite3 region; this corpus adds the classes they lack.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import subprocess
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO_ROOT, FaultRecorder
from support.corpus_cases import BagCase, Outcome
from support.fault_corpus import bag_corpus, write_clean_bag

from deep_speed_ins import cli
from deep_speed_ins.bags.messages import TOPIC_ODOM, TOPIC_SPEED
from deep_speed_ins.bags.reader import read_odometry, read_speed
from deep_speed_ins.bags.storage import STORAGE_ROS1, STORAGES
from deep_speed_ins.bags.stream import BagStream
from deep_speed_ins.errors import ConfigError

pytestmark = pytest.mark.faults

CALL_TIMEOUT_S = 60.0
"""Longest one in-process replay may take before it counts as a hang (each takes ~0.05 s)."""
GROUP = "bags ({storage}) through deep-speed-ins replay"
FORMATS = (*STORAGES, STORAGE_ROS1)
"""The input formats: rosbag2 storages and ROS 1 bags."""
_OUTCOME_TEXT = {
    Outcome.REFUSED: "exit 2, one error line, no traceback, no output bag",
    Outcome.PARTIAL: "exit 2, one line saying where reading stopped; output holds what could be read",
    Outcome.REPLAYED: "exit 0, finite outputs, output bag opens; bad messages counted",
}


@dataclass(frozen=True)
class Run:
    """One replay: exit status, stdout, stderr, the output bag and the summary JSON (when written)."""

    rc: int
    out: str
    err: str
    output: Path
    summary: dict[str, object] | None


def _clean_name(name: str, storage: str) -> str:
    """A clean bag's path name: a folder for rosbag2, a ``.bag`` file for ROS 1."""
    return f"{name}.bag" if storage == STORAGE_ROS1 else name


@pytest.fixture(scope="module")
def corpora(tmp_path_factory: pytest.TempPathFactory) -> dict[str, list[BagCase]]:
    root = tmp_path_factory.mktemp("bag_corpus")
    return {
        storage: bag_corpus(
            write_clean_bag(root / _clean_name(f"clean_{storage}", storage), storage), root / storage, seed=8
        )
        for storage in FORMATS
    }


def _argv(case: BagCase, output: Path, summary: Path) -> list[str]:
    return ["replay", str(case.path), "--out", str(output), "--quiet", "--summary-json", str(summary)]


def _replay_in_process(case: BagCase, work: Path) -> Run:
    output, summary = work / f"out_{case.name}", work / f"summary_{case.name}.json"
    out, err = io.StringIO(), io.StringIO()
    result: dict[str, int | BaseException] = {}

    def target() -> None:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                result["rc"] = cli.main(_argv(case, output, summary))
            except BaseException as exc:  # a traceback would escape here: record it, fail below
                result["exc"] = exc

    worker = threading.Thread(target=target, daemon=True)
    worker.start()
    worker.join(CALL_TIMEOUT_S)
    assert not worker.is_alive(), f"{case.name}: replay did not finish within {CALL_TIMEOUT_S} s"
    assert "exc" not in result, f"{case.name}: cli.main raised {result.get('exc')!r}"
    rc = result["rc"]
    assert isinstance(rc, int)
    report = json.loads(summary.read_text()) if summary.exists() else None
    return Run(rc, out.getvalue(), err.getvalue(), output, report)


def _outcome(run: Run) -> Outcome:
    if run.rc == 0:
        return Outcome.REPLAYED
    assert run.rc == 2, f"exit status {run.rc}"
    return Outcome.PARTIAL if run.output.exists() else Outcome.REFUSED


def _one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("deep-speed-ins: error: "), lines[0]
    assert "Traceback" not in err
    return lines[0]


def _assert_finite_output(path: Path) -> tuple[int, int]:
    """The output bag opens and everything in it is finite; returns (odometry rows, speeds)."""
    with BagStream(path) as bag:
        assert bag.damage is None
        assert not bag.salvaged
        counts = {t.name: t.count for t in bag.topics}
    rows = speeds = 0
    if counts.get(TOPIC_ODOM):
        odo = read_odometry(path)
        for arr in (odo.position_m, odo.orientation_wxyz, odo.velocity_body_mps, odo.pose_covariance):
            assert np.all(np.isfinite(arr))
        assert np.all(np.diff(odo.t_ns) > 0)
        rows = int(odo.t_ns.shape[0])
    if counts.get(TOPIC_SPEED):
        sp = read_speed(path)
        assert np.all(np.isfinite(sp.speed_mps))
        assert np.all(sp.variance_mps2 > 0)
        speeds = int(sp.t_ns.shape[0])
    return rows, speeds


def _messages_in(summary: dict[str, object] | None) -> int:
    assert summary is not None
    counts = summary["messages_in"]
    assert isinstance(counts, dict)
    return sum(int(v) for v in counts.values())


def _check(case: BagCase, run: Run) -> Outcome:
    got = _outcome(run)
    assert got in case.expected, f"{case.name} ({case.detail}): {got.value}, stderr {run.err!r}"
    if got is Outcome.REFUSED:
        line = _one_line(run.err)
        assert len(line) < 600
        assert not run.output.exists()
    elif got is Outcome.PARTIAL:
        line = _one_line(run.err)
        assert "is damaged: reading stopped after" in line, line
        assert "holds what could be read" in line, line
        assert "Stopped:" in run.out
        assert "INCOMPLETE" in run.out
        _assert_finite_output(run.output)
        assert run.summary is not None
        assert run.summary["damage"]
    else:
        assert run.err.strip() == "", run.err
        rows, speeds = _assert_finite_output(run.output)
        assert rows > 0, f"{case.name}: no odometry"
        assert speeds > 0, f"{case.name}: no speeds"
        assert run.summary is not None
        assert run.summary["damage"] is None
        if case.undecodable is not None:
            rejected = run.summary["rejected"]
            assert isinstance(rejected, dict)
            assert rejected.get("undecodable /imu") == case.undecodable, rejected
    return got


@pytest.mark.parametrize("storage", FORMATS)
def test_every_damaged_bag_is_refused_read_up_to_the_damage_or_replayed(
    tmp_path: Path, corpora: dict[str, list[BagCase]], storage: str, fault_record: FaultRecorder
) -> None:
    cases = corpora[storage]
    assert len(cases) >= 50
    clean = _replay_in_process(
        BagCase(
            "clean",
            "none",
            storage,
            cases[0].path.parent.parent / _clean_name(f"clean_{storage}", storage),
            frozenset(Outcome),
            "",
        ),
        tmp_path,
    )
    assert clean.rc == 0
    assert clean.summary is not None
    full_messages = _messages_in(clean.summary)
    outcomes: dict[str, set[Outcome]] = {}
    counts: dict[str, int] = {}
    failures: list[str] = []
    partial_reads: list[tuple[int, int]] = []  # (cut offset, messages read) of truncated sqlite3 files
    for case in cases:
        counts[case.fault_class] = counts.get(case.fault_class, 0) + 1
        try:
            run = _replay_in_process(case, tmp_path)
            got = _check(case, run)
        except AssertionError as err:  # check every case; the rows are recorded, the test fails below
            failures.append(f"{case.name}: {' '.join(str(err).split())[:300]}")
            continue
        outcomes.setdefault(case.fault_class, set()).add(got)
        if storage == "sqlite3" and case.name.startswith("truncated_") and got is Outcome.PARTIAL:
            read = _messages_in(run.summary)
            match = re.search(r"cut at byte (\d+)", case.detail)
            assert match is not None
            partial_reads.append((int(match.group(1)), read))
            if not 0 < read < full_messages:
                failures.append(f"{case.name}: read {read} of {full_messages} messages")
    for fault_class, n in counts.items():
        seen = outcomes.get(fault_class, set())
        text = "; or ".join(_OUTCOME_TEXT[o] for o in Outcome if o in seen) or "no case passed its check"
        fault_record(GROUP.format(storage=storage), fault_class, n, text)
    assert not failures, "\n".join(failures)
    if storage == "sqlite3":
        # A truncated sqlite3 bag yields what precedes the cut: more file, more messages, never all.
        assert len(partial_reads) >= 10
        reads = [n for _, n in sorted(partial_reads)]
        assert reads == sorted(reads)


@pytest.mark.parametrize("storage", FORMATS)
def test_the_corpus_is_deterministic(tmp_path: Path, storage: str) -> None:
    clean = write_clean_bag(tmp_path / _clean_name("clean", storage), storage, duration_s=6.0, seed=1)
    a = bag_corpus(clean, tmp_path / "a", seed=3)
    b = bag_corpus(clean, tmp_path / "b", seed=3)
    assert [c.name for c in a] == [c.name for c in b]
    assert len({c.name for c in a}) == len(a)
    for ca, cb in zip(a, b, strict=True):
        assert ca.expected == cb.expected
        assert ca.fault_class == cb.fault_class
        files_a = sorted(p.relative_to(ca.path) for p in ca.path.rglob("*")) if ca.path.is_dir() else []
        files_b = sorted(p.relative_to(cb.path) for p in cb.path.rglob("*")) if cb.path.is_dir() else []
        assert files_a == files_b
        for rel in files_a:
            fa, fb = ca.path / rel, cb.path / rel
            if fa.is_file() and fa.suffix in (".mcap", ".db3", ".bag"):
                assert fa.read_bytes() == fb.read_bytes(), (ca.name, rel)
        if ca.path.is_file():
            assert ca.path.read_bytes() == cb.path.read_bytes(), ca.name
    short = write_clean_bag(tmp_path / _clean_name("short", storage), storage, duration_s=3.0, seed=1)
    with pytest.raises(ConfigError, match="at least 500 /imu messages"):
        bag_corpus(short, tmp_path / "c")


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT), *filter(None, [env.get("PYTHONPATH")])])
    return env


def test_representative_damaged_bags_through_a_subprocess(
    tmp_path: Path, corpora: dict[str, list[BagCase]], fault_record: FaultRecorder
) -> None:
    picks = {
        "mcap": ("truncated_mid_last_chunk", "cut_payloads"),
        "sqlite3": ("truncated_at_50pct", "ros1_unindexed.bag"),
        STORAGE_ROS1: ("bitflip_message_time.bag",),
    }
    checked = 0
    failures: list[str] = []
    for storage, names in picks.items():
        by_name = {c.name: c for c in corpora[storage]}
        for name in names:
            case = by_name[name]
            output, summary = tmp_path / f"out_{storage}_{name}", tmp_path / f"s_{storage}_{name}.json"
            checked += 1
            try:
                proc = subprocess.run(
                    [sys.executable, "-m", "deep_speed_ins.cli", *_argv(case, output, summary)],
                    cwd=REPO_ROOT,
                    env=_child_env(),
                    capture_output=True,
                    text=True,
                    timeout=120,
                    check=False,
                )
                report = json.loads(summary.read_text()) if summary.exists() else None
                _check(case, Run(proc.returncode, proc.stdout, proc.stderr, output, report))
            except (AssertionError, subprocess.TimeoutExpired) as err:
                failures.append(f"{storage} {name}: {' '.join(str(err).split())[:300]}")
    fault_record(
        "bags through deep-speed-ins replay (subprocess)",
        "representative damaged bags (truncation, cut payload, foreign format, ROS 1 damage)",
        checked,
        "same outcome as in-process; stderr one line, no traceback, process exits within 120 s",
    )
    assert not failures, "\n".join(failures)
