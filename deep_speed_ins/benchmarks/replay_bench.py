"""Offline replay throughput and memory: a generated one-hour 100 Hz bag, the CNN every 0.5 s.

``run()`` simulates a "mixed" walk (standing, walking, turns, stairs) of 60 and of 10 minutes, writes
each to an mcap bag of ``/imu`` only, and replays each bag in a fresh Python process with
``speed_mode`` cnn (the shipped model, or where it is missing a freshly initialised default network:
the timing depends on the architecture, not on the weights), default node settings (odometry at every
100 Hz grid sample). In the child, a 10 s replay warms up numba and the model first; then the replay is
timed with ``time.perf_counter``, best of :data:`REPEATS` runs (each into a fresh output bag, the
previous one deleted; a shared machine's other load only ever slows a run down), and the peak
resident memory is the process's ``VmHWM``. The two lengths show whether memory stays flat in the
bag's length. Not a test: numbers only.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path
from typing import Any

import numpy as np

from deep_speed_ins.bags.codec import encode_imu_batch
from deep_speed_ins.bags.messages import MSGTYPE_IMU, TOPIC_IMU
from deep_speed_ins.bags.writer import BagWriter
from deep_speed_ins.benchmarks.bench_model import save_untrained_model
from deep_speed_ins.sim.simulator import simulate

__all__ = ["LONG_S", "REPEATS", "SHORT_S", "replay_child", "run", "write_imu_bag"]

LONG_S = 3600.0
SHORT_S = 600.0
REPEATS = 3
_WARMUP_S = 10.0
_WRITE_CHUNK = 20_000

_CHILD = textwrap.dedent(
    """
    import json, sys, time
    from pathlib import Path
    from deep_speed_ins.benchmarks.replay_bench import replay_child
    bag, warmup, work, model = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3]), sys.argv[4] or None
    print(json.dumps(replay_child(bag, warmup, work, model, int(sys.argv[5]))))
    """
)


def write_imu_bag(path: Path, duration_s: float, seed: int = 0) -> int:
    """Simulate ``duration_s`` of the mixed scenario into a bag of ``/imu`` only; returns its size."""
    rec = simulate("mixed", duration_s, seed=seed)
    n = rec.imu_t_ns.shape[0]
    with BagWriter(path, "mcap") as writer:
        for start in range(0, n, _WRITE_CHUNK):
            sel = slice(start, min(n, start + _WRITE_CHUNK))
            raws = encode_imu_batch(rec.imu_t_ns[sel], rec.gyro_rad_s[sel], rec.accel_mps2[sel])
            writer.write_raw([(TOPIC_IMU, MSGTYPE_IMU, rec.imu_t_ns[sel], raws)])
    return int(n)


def _peak_rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return float(line.split()[1]) / 1024.0
    import resource  # noqa: PLC0415  (no /proc: the getrusage maximum, KiB on Linux)

    return float(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) / 1024.0


def replay_child(
    bag: Path, warmup_bag: Path, out_dir: Path, model: str | None, repeats: int = 1
) -> dict[str, float]:
    """In the benchmark's child process: warm up, replay ``bag`` ``repeats`` times, report the best
    time, every time and the peak memory."""
    from deep_speed_ins.replay.bag_replay import replay_bag  # noqa: PLC0415
    from deep_speed_ins.replay.options import ReplayOptions  # noqa: PLC0415
    from deep_speed_ins.speed.inference import SpeedEstimator  # noqa: PLC0415

    estimator = SpeedEstimator.load(model, num_threads=1) if model else _untrained_estimator(out_dir)
    options = ReplayOptions(speed_mode="cnn")
    replay_bag(warmup_bag, out_dir / "warmup_out", options, predictor=estimator)
    rss_before = _peak_rss_mb()
    walls: list[float] = []
    for k in range(max(1, repeats)):
        out = out_dir / f"out_{k}"
        summary = replay_bag(bag, out, options, predictor=estimator)
        walls.append(summary.wall_s)
        if k + 1 < repeats:
            shutil.rmtree(out)
    return {
        "wall_s": min(walls),
        "wall_s_worst": max(walls),
        "runs": float(len(walls)),
        "duration_s": summary.duration_s,
        "odometry_out": float(summary.messages_out.get("/odom", 0)),
        "speeds_out": float(summary.messages_out.get("/speed", 0)),
        "peak_rss_mb": _peak_rss_mb(),
        "peak_rss_after_warmup_mb": rss_before,
    }


def _untrained_estimator(tmp: Path) -> Any:
    from deep_speed_ins.speed.inference import SpeedEstimator  # noqa: PLC0415

    return SpeedEstimator.load(save_untrained_model(tmp), num_threads=1)


def _shipped_model() -> str | None:
    from deep_speed_ins.errors import ModelFileError  # noqa: PLC0415
    from deep_speed_ins.speed.model_file import default_model_path  # noqa: PLC0415

    try:
        return str(default_model_path())
    except ModelFileError:
        return None


def _replay_in_child(bag: Path, warmup: Path, work: Path, model: str | None) -> dict[str, float]:
    work.mkdir()
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, str(bag), str(warmup), str(work), model or "", str(REPEATS)],
        capture_output=True,
        text=True,
        check=False,
        timeout=1800,
    )
    if proc.returncode != 0:
        tail = " ".join(proc.stderr.strip().splitlines()[-3:])
        raise RuntimeError(f"replay child failed ({proc.returncode}): {tail}")
    result: dict[str, float] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result


def run() -> dict[str, float]:
    """``replay_realtime_factor`` (best of ``replay_runs``; ``_worst_run`` the slowest) and
    ``replay_peak_rss_mb`` of the one-hour bag, the same for 10 min, and the message counts (see the
    module docstring)."""
    model = _shipped_model()
    with tempfile.TemporaryDirectory(prefix="replay_bench_") as tmp_name:
        tmp = Path(tmp_name)
        warmup = tmp / "warmup"
        write_imu_bag(warmup, _WARMUP_S, seed=1)
        results: dict[str, dict[str, float]] = {}
        for label, duration_s in (("10min", SHORT_S), ("60min", LONG_S)):
            bag = tmp / f"bag_{label}"
            messages = write_imu_bag(bag, duration_s)
            results[label] = _replay_in_child(bag, warmup, tmp / f"work_{label}", model)
            results[label]["messages_in"] = float(messages)
            results[label]["bag_mb"] = sum(f.stat().st_size for f in bag.iterdir()) / 1e6
    long_, short = results["60min"], results["10min"]
    return {
        "replay_realtime_factor": long_["duration_s"] / long_["wall_s"],
        "replay_realtime_factor_worst_run": long_["duration_s"] / long_["wall_s_worst"],
        "replay_runs": long_["runs"],
        "replay_peak_rss_mb": long_["peak_rss_mb"],
        "replay_wall_s_60min": long_["wall_s"],
        "replay_odometry_out_60min": long_["odometry_out"],
        "replay_speeds_out_60min": long_["speeds_out"],
        "replay_bag_mb_60min": long_["bag_mb"],
        "replay_realtime_factor_10min": short["duration_s"] / short["wall_s"],
        "replay_peak_rss_mb_10min": short["peak_rss_mb"],
        "replay_peak_rss_after_warmup_mb_10min": short["peak_rss_after_warmup_mb"],
        "replay_peak_rss_after_warmup_mb_60min": long_["peak_rss_after_warmup_mb"],
        "replay_shipped_model": 1.0 if model else 0.0,
        "replay_us_per_imu_message": 1e6 * long_["wall_s"] / max(long_["messages_in"], 1.0),
    }


if __name__ == "__main__":
    for key, value in run().items():
        print(f"{key}: {value:.4g}" if isinstance(value, float) and np.isfinite(value) else f"{key}: {value}")
