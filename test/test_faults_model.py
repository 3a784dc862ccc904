"""Fault suite: attacked model files (issue #8).

The corpus (:func:`support.model_corpus.model_corpus`) attacks a copy of the shipped model: pickles
whose unpickling would create a sentinel file, a ``torch.save`` file with the same payload, flipped bytes
in the tensor data and in the header, wrong shapes, extra / missing tensors and non-finite weights (all
with a valid recomputed hash), a wrong rate and window (valid hash), an unsupported format version,
truncated and empty files, and a directory. Every one must be refused with one line by the model loader,
by ``deep-speed-ins replay --model``, and by ``speed_node`` at start-up (exit 2, one line, no traceback),
and the sentinel must never appear. A positive control shows that the pickle payloads are live: plain
``pickle.loads`` / ``torch.load(weights_only=False)`` of them does create the file.
"""

from __future__ import annotations

import contextlib
import io
import pickle
import time
from pathlib import Path

import pytest
from conftest import FaultRecorder
from support.corpus_cases import ModelCase
from support.fault_corpus import write_clean_bag
from support.model_corpus import model_corpus

from deep_speed_ins import cli
from deep_speed_ins.errors import ModelFileError
from deep_speed_ins.speed.inference import SpeedEstimator
from deep_speed_ins.speed.model_file import default_model_path

pytestmark = pytest.mark.faults

GROUP = "model files"
NODE_EXIT_TIMEOUT_S = 90.0
"""Generous on a loaded 2-core machine; a refusing node takes a few seconds (its imports)."""


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[ModelCase], Path]:
    root = tmp_path_factory.mktemp("model_corpus")
    sentinel = root / "sentinel" / "created_by_unpickling"
    sentinel.parent.mkdir()
    return model_corpus(default_model_path(), root / "cases", sentinel), sentinel


def _record(fault_record: FaultRecorder, cases: list[ModelCase], where: str, outcome: str) -> None:
    counts: dict[str, int] = {}
    for case in cases:
        counts[case.fault_class] = counts.get(case.fault_class, 0) + 1
    for fault_class, n in counts.items():
        extra = "; creates nothing" if "pickle" in fault_class else ""
        fault_record(GROUP, f"{fault_class} ({where})", n, outcome + extra)


def _failure(case: ModelCase, err: AssertionError) -> str:
    return f"{case.name}: {' '.join(str(err).split())[:300]}"


def test_the_pickle_payloads_are_live(tmp_path: Path) -> None:
    """Positive control: the attack files do what they claim when loaded unsafely."""
    import torch

    sentinel = tmp_path / "touched"
    cases = {c.name: c for c in model_corpus(default_model_path(), tmp_path / "cases", sentinel)}
    pickle.loads(cases["pickle.pt"].path.read_bytes())  # unsafe on purpose: the control
    assert sentinel.exists()
    sentinel.unlink()
    torch.load(cases["torch_save.pt"].path, weights_only=False)
    assert sentinel.exists()


def test_attacked_model_files_are_refused_by_the_loader_with_one_line(
    corpus: tuple[list[ModelCase], Path], fault_record: FaultRecorder
) -> None:
    cases, sentinel = corpus
    assert len(cases) >= 20
    failures: list[str] = []
    for case in cases:
        try:
            with pytest.raises(ModelFileError) as err:
                SpeedEstimator.load(case.path, expected_window_s=2.0, expected_rate_hz=100.0)
            text = str(err.value)
            assert "\n" not in text, text
            assert len(text) < 600, text
            assert case.message in text, text
            assert str(case.path) in text, text
            assert not sentinel.exists(), "the sentinel was created"
        except AssertionError as exc:  # pytest.raises' own failure is an AssertionError too
            failures.append(_failure(case, exc))
    _record(fault_record, cases, "loader", "ModelFileError, one line naming the file and the fault")
    assert not failures, "\n".join(failures)


def test_replay_refuses_attacked_models_with_one_line(
    tmp_path: Path, corpus: tuple[list[ModelCase], Path], fault_record: FaultRecorder
) -> None:
    cases, sentinel = corpus
    bag = write_clean_bag(tmp_path / "bag", "mcap", duration_s=3.0)
    failures: list[str] = []
    for case in cases:
        out_dir = tmp_path / f"out_{case.name}"
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = cli.main(["replay", str(bag), "--out", str(out_dir), "--model", str(case.path), "--quiet"])
        lines = [line for line in err.getvalue().splitlines() if line.strip()]
        try:
            assert rc == 2, err.getvalue()
            assert len(lines) == 1, lines
            assert lines[0].startswith("deep-speed-ins: error: "), lines
            assert case.message in lines[0], lines[0]
            assert "Traceback" not in err.getvalue()
            assert not out_dir.exists(), "an output bag was left"
            assert not sentinel.exists(), "the sentinel was created"
        except AssertionError as exc:
            failures.append(_failure(case, exc))
    _record(fault_record, cases, "replay --model", "exit 2, one error line, no output bag")
    assert not failures, "\n".join(failures)


@pytest.mark.dds
def test_speed_node_refuses_attacked_models_at_start_up(
    tmp_path: Path, corpus: tuple[list[ModelCase], Path], fault_record: FaultRecorder
) -> None:
    from test_nodes_harness import NodeProcess, node_command

    cases, sentinel = corpus
    parallel = 3  # node processes at once: their imports dominate, and the machine has 2 cores
    elapsed_s: dict[str, float] = {}
    failures: list[str] = []
    for start in range(0, len(cases), parallel):
        batch = cases[start : start + parallel]
        procs = [
            (
                case,
                NodeProcess(
                    node_command("deep_speed_ins.nodes.speed_node", {"model_path": str(case.path)}),
                    tmp_path / f"{case.name}.log",
                ),
                time.monotonic(),
            )
            for case in batch
        ]
        try:
            for case, proc, began in procs:
                try:
                    rc = proc.wait(NODE_EXIT_TIMEOUT_S)
                    elapsed_s[case.name] = time.monotonic() - began
                    log = proc.log()
                    lines = [line for line in log.splitlines() if line.strip()]
                    assert rc == 2, log
                    assert len(lines) == 1, lines
                    assert lines[0].startswith("speed_node: error: "), lines[0]
                    assert case.message in lines[0], lines[0]
                    assert "Traceback" not in log
                    assert not sentinel.exists(), "the sentinel was created"
                except (AssertionError, pytest.fail.Exception) as exc:
                    failures.append(f"{case.name}: {' '.join(str(exc).split())[:300]}")
        finally:
            for _, proc, _ in procs:
                proc.kill()
    _record(fault_record, cases, "speed_node start-up", "exit 2 at start-up, one error line, no traceback")
    assert not failures, "\n".join(failures)
    assert len(elapsed_s) == len(cases)
