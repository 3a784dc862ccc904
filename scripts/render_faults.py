#!/usr/bin/env python3
"""Render docs/FAULTS.md, the fault-tolerance suite's table, from what the suite recorded.

Usage: ``python scripts/render_faults.py build/faults/faults.jsonl --junit build/faults/junit.xml
--out docs/FAULTS.md [--command "make faults"]`` (``make faults`` runs the suite, then this).

Input: the JSON lines the ``fault_record`` fixture writes (``test/conftest.py``, ``FaultRecorder``,
``$DEEP_SPEED_INS_FAULT_REPORT``): ``{"group", "fault_class", "cases", "outcome", "test", "status"}``
per fault class a test exercised. Optionally pytest's JUnit XML of the same run, so that a faults test
that failed (or errored) before it recorded a row is still listed: nothing that failed is hidden.

Output: one table per group, one row per fault class with the summed number of cases, the outcome(s),
and the tests with their status (a failed test is **FAILED**); a header with the command, the date, the
git commit and the totals.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import subprocess
import sys
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["FaultRow", "aggregate", "failed_from_junit", "main", "read_records", "render"]

_FIELDS = ("group", "fault_class", "cases", "outcome", "test", "status")
REPO_ROOT = Path(__file__).resolve().parent.parent


@dataclass
class FaultRow:
    """One fault class of one group, summed over the tests that exercised it."""

    group: str
    fault_class: str
    cases: int = 0
    outcomes: list[str] = field(default_factory=list)
    tests: dict[str, str] = field(default_factory=dict)  # test id -> "passed" / "failed"

    @property
    def failed(self) -> bool:
        """Whether any test of this row failed."""
        return any(status != "passed" for status in self.tests.values())


def read_records(path: Path) -> list[dict[str, Any]]:
    """The recorded rows of ``path`` (JSON lines); a malformed line is an error naming the line."""
    records: list[dict[str, Any]] = []
    if not path.exists():
        return records
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError as err:
            raise SystemExit(f"render_faults: error: {path}:{number}: not JSON ({err.msg})") from None
        missing = [k for k in _FIELDS if not isinstance(record, dict) or k not in record]
        if missing:
            raise SystemExit(f"render_faults: error: {path}:{number}: lacks {', '.join(missing)}")
        if isinstance(record["cases"], bool) or not isinstance(record["cases"], int) or record["cases"] < 1:
            raise SystemExit(f"render_faults: error: {path}:{number}: cases must be a positive int")
        records.append(record)
    return records


def aggregate(records: Iterable[dict[str, Any]]) -> dict[str, list[FaultRow]]:
    """Rows by group (groups and fault classes in first-seen order): cases summed, outcomes and tests
    collected; a test that failed anywhere stays failed."""
    groups: dict[str, dict[str, FaultRow]] = {}
    for record in records:
        group, fault_class = str(record["group"]), str(record["fault_class"])
        row = groups.setdefault(group, {}).setdefault(fault_class, FaultRow(group, fault_class))
        row.cases += int(record["cases"])
        outcome = str(record["outcome"])
        if outcome not in row.outcomes:
            row.outcomes.append(outcome)
        test, status = str(record["test"]), "passed" if record["status"] == "passed" else "failed"
        if row.tests.get(test) != "failed":
            row.tests[test] = status
    return {group: list(rows.values()) for group, rows in groups.items()}


def failed_from_junit(path: Path | None) -> dict[str, str]:
    """Test ids (``file::name``) that failed or errored in pytest's JUnit XML, with the first message line."""
    if path is None or not path.exists():
        return {}
    failed: dict[str, str] = {}
    for case in ET.parse(path).getroot().iter("testcase"):
        problem = case.find("failure")
        if problem is None:
            problem = case.find("error")
        if problem is None:
            continue
        classname = case.get("classname", "")
        parts = classname.split(".")
        # pytest writes "test.test_x" (or "test.test_x.TestClass") as classname.
        module = next((i for i, p in enumerate(parts) if p.startswith("test_")), len(parts) - 1)
        file = "/".join(parts[: module + 1]) + ".py"
        rest = "::".join([*parts[module + 1 :], case.get("name", "")])
        message = (problem.get("message") or problem.text or "").strip().splitlines()
        failed[f"{file}::{rest}"] = message[0][:160] if message else ""
    return failed


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _test_cell(tests: dict[str, str]) -> str:
    parts = []
    for test, status in tests.items():
        name = test.split("/")[-1]
        parts.append(f"`{_cell(name)}` **FAILED**" if status != "passed" else f"`{_cell(name)}`")
    return "<br>".join(parts)


def render(
    records: Sequence[dict[str, Any]],
    *,
    command: str,
    date: str,
    commit: str,
    junit_failed: dict[str, str] | None = None,
) -> str:
    """The Markdown page for ``records`` (see the module docstring)."""
    groups = aggregate(records)
    rows = [row for group_rows in groups.values() for row in group_rows]
    for row in rows:  # a test that passed its call but failed in JUnit (e.g. in teardown) is failed
        for test in row.tests:
            if test in (junit_failed or {}):
                row.tests[test] = "failed"
    tests: dict[str, str] = {}
    for row in rows:
        for test, status in row.tests.items():
            if tests.get(test) != "failed":
                tests[test] = status
    failed_tests = {t for t, s in tests.items() if s != "passed"}
    unrecorded = {t: m for t, m in (junit_failed or {}).items() if t not in tests}
    failed_tests |= set(unrecorded)
    total_cases = sum(row.cases for row in rows)
    verdict = f"**{len(failed_tests)} test(s) FAILED**" if failed_tests else "all tests passed"
    lines = [
        "# Fault tolerance: what was tried and what happened",
        "",
        f"Generated by `{command}` on {date} at commit `{commit}`; do not edit by hand.",
        "",
        "Every row is a fault class a test of the fault-tolerance suite (`pytest -m faults`) injected and",
        "checked, with the number of injected cases it actually checked and the outcome it asserts; a row",
        "of a test that failed says **FAILED**.",
        "",
        (
            f"Totals: {len(groups)} groups, {len(rows)} fault classes, {total_cases} cases, "
            f"{len(tests)} tests recording rows; {verdict}."
        ),
        "",
        "Exit codes of `deep-speed-ins replay`: 0 the whole bag was replayed; 2 one error line on stderr",
        "(an unreadable bag, model or argument: no output; or damage part-way: the output bag holds what",
        "could be read and the summary says where reading stopped); 130 Ctrl-C (output closed properly).",
        "The nodes exit 2 with one line when they refuse to start (bad parameter or model file).",
        "",
    ]
    if not rows:
        lines += ["No rows were recorded (was the suite run with `$DEEP_SPEED_INS_FAULT_REPORT` set?).", ""]
    for group, group_rows in groups.items():
        group_cases = sum(r.cases for r in group_rows)
        lines += [f"## {_cell(group)}", "", f"{len(group_rows)} fault classes, {group_cases} cases.", ""]
        lines += ["| fault class | cases | outcome | status | tests |", "|---|---:|---|---|---|"]
        for row in group_rows:
            status = "**FAILED**" if row.failed else "passed"
            outcome = "<br>".join(_cell(o) for o in row.outcomes)
            lines.append(
                f"| {_cell(row.fault_class)} | {row.cases} | {outcome} | {status} | {_test_cell(row.tests)} |"
            )
        lines.append("")
    if unrecorded:
        lines += [
            "## FAILED before recording a row",
            "",
            "These faults tests failed or errored before they recorded what they checked.",
            "",
            "| test | status | first line of the failure |",
            "|---|---|---|",
        ]
        lines += [f"| `{_cell(t)}` | **FAILED** | {_cell(m)} |" for t, m in sorted(unrecorded.items())]
        lines.append("")
    return "\n".join(lines)


def _git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=REPO_ROOT,
            capture_output=True,
            text=True,
            check=True,
            timeout=30,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=REPO_ROOT,
            capture_output=True,
            text=True,
            check=True,
            timeout=30,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"{out} (with uncommitted changes)" if dirty else out


def main(argv: Sequence[str] | None = None) -> int:
    """Command line (module docstring); returns the exit status (0; 1 when a recorded test failed)."""
    parser = argparse.ArgumentParser(description="Render docs/FAULTS.md from the fault suite's record.")
    parser.add_argument("records", type=Path, help="JSON lines written by the fault_record fixture")
    parser.add_argument("--junit", type=Path, help="pytest --junitxml of the same run (optional)")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "docs" / "FAULTS.md")
    parser.add_argument("--command", default="make faults", help="the command to name in the header")
    args = parser.parse_args(argv)
    records = read_records(args.records)
    junit_failed = failed_from_junit(args.junit)
    date = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    page = render(records, command=args.command, date=date, commit=_git_commit(), junit_failed=junit_failed)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(page, encoding="utf-8")
    failed = any(r["status"] != "passed" for r in records) or bool(junit_failed)
    print(f"wrote {args.out} ({len(records)} records{'; some tests FAILED' if failed else ''})")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
