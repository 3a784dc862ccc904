"""The evaluation driver: every sequence or bag under the inputs, with one model or one per fold, into
one report (:mod:`deep_speed_ins.evaluation.report`); the experiments:
:mod:`deep_speed_ins.evaluation.experiments`."""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from deep_speed_ins import __version__
from deep_speed_ins.bags.messages import TOPIC_GROUND_TRUTH
from deep_speed_ins.data.datasets import WindowingConfig, WindowSet, concat_window_sets
from deep_speed_ins.errors import DataError
from deep_speed_ins.evaluation.config import EvalConfig
from deep_speed_ins.evaluation.cross_validation import FoldModel, prepare_fold_models
from deep_speed_ins.evaluation.experiments import evaluate_recording
from deep_speed_ins.evaluation.recordings import Recording, discover_inputs, load_recording
from deep_speed_ins.evaluation.report import REPORT_VERSION, jsonable, pool_results
from deep_speed_ins.speed.barometer_correction import BarometerCorrection
from deep_speed_ins.units import CONSTANT_PSEUDO_SPEED_MPS

__all__ = ["fold_barometer_corrections", "run_evaluation"]

Log = Callable[[str], None]


@dataclass
class _RunState:
    entries: list[dict[str, Any]] = field(default_factory=list)
    arrays: list[dict[str, Any]] = field(default_factory=list)


def fold_barometer_corrections(
    data: WindowSet, fold_models: Sequence[FoldModel], *, log: Log | None = None
) -> dict[int, BarometerCorrection | None]:
    """The barometer correction of each fold, fitted on the out-of-fold predictions of the other folds
    (each window predicted by the fold model that never saw its sequence), as ``train`` fits the shipped
    one; None for a fold without enough climbing windows, and for every fold when ``data`` has no
    barometer or the models give no horizontal/vertical parts."""
    from deep_speed_ins.speed.inference import SpeedEstimator  # noqa: PLC0415

    out: dict[int, BarometerCorrection | None] = {fm.index: None for fm in fold_models}
    vz = data.barometer_vertical_mps
    if vz is None or not np.isfinite(vz).any():
        return out
    pred = np.full((len(data), 3), np.nan)
    fold = np.full(len(data), -1, dtype=np.int64)
    for fm in fold_models:
        test = np.flatnonzero(np.isin(data.sequence, fm.test_sequences))
        if test.size == 0:
            continue
        p = SpeedEstimator.load(fm.path).predict(data.windows[test])
        if p.horizontal_mps is None or p.vertical_mps is None:
            return out
        pred[test] = np.stack([p.speed_mps, p.horizontal_mps, p.vertical_mps], axis=1)
        fold[test] = fm.index
    truth = np.stack([data.speed_mps, data.horizontal_mps, data.vertical_mps], axis=1).astype(np.float64)
    for fm in fold_models:
        others = (fold >= 0) & (fold != fm.index)
        try:
            correction = BarometerCorrection.fit(pred[others], vz[others].astype(np.float64), truth[others])
        except DataError as why:
            if log:
                log(f"fold {fm.index + 1}: no barometer correction ({why})")
            continue
        out[fm.index] = correction
        if log:
            log(f"fold {fm.index + 1}: barometer correction fitted on {correction.n_fitted} climbing windows")
    return out


def run_evaluation(
    inputs: Sequence[str | os.PathLike[str]],
    *,
    config: EvalConfig,
    model_path: Path | None = None,
    cross_validate: bool = False,
    folds: int = 5,
    train_config: Any = None,
    fold_cache_dir: Path = Path("eval-out/folds"),
    plots_dir: Path | None = None,
    plot_sequences: Sequence[str] | None = None,
    imu_topic: str | None = None,
    pose_topic: str = TOPIC_GROUND_TRUTH,
    log: Log | None = None,
) -> dict[str, Any]:
    """Evaluate every sequence/bag under ``inputs``; returns the report (module docstring).

    ``model_path``: the model file (default: the shipped model); with ``cross_validate`` one model per
    fold is trained with ``train_config`` (default: the shipped model's training configuration) on
    windows at hop 0.2 s and cached in ``fold_cache_dir``. ``plot_sequences``: names whose per-sequence
    figures go to ``plots_dir`` (default: the first two); pooled figures always go there when given.
    """
    from deep_speed_ins.speed.inference import SpeedEstimator  # noqa: PLC0415
    from deep_speed_ins.speed.model_file import default_model_path, read_metadata  # noqa: PLC0415

    started = time.perf_counter()
    paths = discover_inputs(inputs)
    file_path = Path(model_path) if model_path is not None else default_model_path()
    shipped_meta = read_metadata(file_path)
    model_block: dict[str, Any] = {
        "source": "cross_validated" if cross_validate else "file",
        "path": str(file_path),
        "weights_sha256": shipped_meta.get("weights_sha256"),
        "training_sequences": list(shipped_meta.get("training", {}).get("data", {}).get("sequences") or []),
        "folds": [],
        "barometer_corrections": {},
    }
    fold_of: dict[str, FoldModel] = {}
    fold_barometer: dict[int, BarometerCorrection | None] = {}
    if cross_validate:
        from deep_speed_ins.speed.training import TrainConfig  # noqa: PLC0415

        if train_config is None:
            stored = dict(shipped_meta.get("training", {}).get("config") or {})
            train_config = TrainConfig(**{**stored, "progress": False})
        windowing = WindowingConfig(
            hop_s=0.2, max_truth_gap_s=config.max_truth_gap_s, max_step_speed_mps=config.max_step_speed_mps
        )
        sets = []
        for p in paths:
            rec_cfg = replace(config, hop_s=0.2)
            sets.append(load_recording(p, rec_cfg, imu_topic=imu_topic, pose_topic=pose_topic).labelled)
            if log:
                log(f"training windows of {p.name}: {len(sets[-1])}")
        data = concat_window_sets(sets)
        del sets
        fold_models = prepare_fold_models(
            data, folds, train_config, windowing, fold_cache_dir, ground_truth=config.ground_truth, log=log
        )
        if config.use_barometer:
            fold_barometer = fold_barometer_corrections(data, fold_models, log=log)
        del data
        for fm in fold_models:
            for name in fm.test_sequences:
                fold_of[name] = fm
        model_block["folds"] = [fm.as_dict() for fm in fold_models]
        model_block["barometer_corrections"] = {
            str(k): None if c is None else c.as_dict() for k, c in fold_barometer.items()
        }
        model_block["train_config"] = {k: v for k, v in asdict(train_config).items() if k != "progress"}
    wanted = list(plot_sequences) if plot_sequences is not None else [p.name for p in paths[:2]]
    plotter: Callable[[Recording, dict[str, Any]], None] | None = None
    if plots_dir is not None:
        from deep_speed_ins.evaluation import plots  # noqa: PLC0415

        plots_dir.mkdir(parents=True, exist_ok=True)
        out_dir = plots_dir

        def plot_one(rec: Recording, data: dict[str, Any]) -> None:
            if rec.name in wanted:
                plots.plot_sequence(out_dir, rec, data)

        plotter = plot_one

    state = _RunState()
    cache: dict[Path, Any] = {}
    for p in paths:
        rec = load_recording(p, config, imu_topic=imu_topic, pose_topic=pose_topic)
        fold_correction: BarometerCorrection | None = None
        if cross_validate:
            fm = fold_of[rec.name]
            mpath = fm.path
            trained_on = list(fm.train_sequences)
            mean_speed = fm.training_mean_speed_mps
            fold_correction = fold_barometer.get(fm.index)
        else:
            mpath = file_path
            trained_on = model_block["training_sequences"]
            mean_speed = math.nan
        if mpath not in cache:
            cache = {mpath: SpeedEstimator.load(mpath)}
        model = cache[mpath]
        barometer: BarometerCorrection | None = None
        if config.use_barometer:
            barometer = fold_correction if cross_validate else model.barometer_correction
        if not math.isfinite(mean_speed):
            meta_mean = model.metadata.get("training", {}).get("training_mean_speed_mps")
            mean_speed = float(meta_mean) if isinstance(meta_mean, (int, float)) else math.nan
        mean_source = "training"
        if not math.isfinite(mean_speed):
            # No training mean known (a model file that does not store one): the sequence's own mean,
            # which favours the baseline.
            mean_source = "own_sequence"
            mean_speed = (
                float(np.mean(rec.labelled.speed_mps)) if len(rec.labelled) else CONSTANT_PSEUDO_SPEED_MPS
            )
        entry, arrays = evaluate_recording(
            rec, model, config, mean_baseline_mps=mean_speed, plot=plotter, log=log, barometer=barometer
        )
        entry["speed"]["mean_baseline_source"] = mean_source
        entry["model_path"] = str(mpath)
        entry["model_training_sequences"] = trained_on
        entry["in_sample"] = (rec.name in trained_on) if (trained_on or cross_validate) else None
        state.entries.append(entry)
        state.arrays.append(arrays)
        if log:
            s = entry["speed"]
            log(
                f"{rec.name}: speed RMSE {s['rmse_mps']:.3f} m/s (const {s['rmse_const_mps']:.3f}), path "
                f"none/const/cnn {entry['path_rmse_m']['none']:.2f}/{entry['path_rmse_m']['constant']:.2f}/"
                f"{entry['path_rmse_m']['cnn']:.2f} m (oracle {entry['path_rmse_m']['oracle']:.2f}), "
                f"DR {entry['dead_reckoning']['final_error_pct']:.1f} % "
                f"(oracle {entry['dead_reckoning_oracle']['final_error_pct']:.1f}"
                + (
                    f", velocity {entry['dead_reckoning_velocity']['final_error_pct']:.1f}"
                    if "dead_reckoning_velocity" in entry
                    else ""
                )
                + (
                    f", oracle velocity {entry['dead_reckoning_oracle_velocity']['final_error_pct']:.1f}"
                    if "dead_reckoning_oracle_velocity" in entry
                    else ""
                )
                + f"), {entry['wall_s']:.0f} s"
            )
        del rec
    pooled = pool_results(state.entries, state.arrays)
    if plots_dir is not None:
        from deep_speed_ins.evaluation import plots  # noqa: PLC0415

        plots.plot_pooled(plots_dir, state.arrays, pooled.get("calibration"))
    report = {
        "report_version": REPORT_VERSION,
        "package_version": __version__,
        "ground_truth": config.ground_truth,
        "config": asdict(config),
        "model": model_block,
        "sequences": state.entries,
        "pooled": pooled,
        "wall_s": time.perf_counter() - started,
    }
    out: dict[str, Any] = jsonable(report)
    return out
