"""Leave-sequences-out fold models for the evaluation (``evaluate --cross-validate``).

Models. Without cross-validation one model file is used for every sequence, and each sequence is flagged
``in_sample`` when the model's metadata lists it among its training sequences. With
:func:`prepare_fold_models` (``--cross-validate``), one model per leave-sequences-out fold
(:func:`deep_speed_ins.speed.cross_validation.sequence_folds`) is trained like the shipped model's
cross-validation (the same :class:`~deep_speed_ins.speed.training.TrainConfig`, windows at hop
0.2 s, early stopping on held-out training sequences, per-fold variance scale) and cached under
``fold_cache_dir`` keyed by the fold's sequences and the training configuration; each sequence is
evaluated only with the model of the fold that held it out.

Any architecture of :class:`~deep_speed_ins.speed.training.TrainConfig` can be trained so, the
``velocity`` one included (its data then needs velocity labels, which the ADVIO/Aalto loaders attach
with ``ground_truth="arkit"``); the calibrated velocity variance scales go into the fold files too.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from deep_speed_ins import __version__
from deep_speed_ins.data.datasets import WindowingConfig, WindowSet

__all__ = ["FoldModel", "fold_key", "prepare_fold_models"]

Log = Callable[[str], None]


@dataclass(frozen=True)
class FoldModel:
    """One leave-sequences-out fold: its test, training and validation sequences, model file."""

    index: int
    test_sequences: tuple[str, ...]
    train_sequences: tuple[str, ...]
    val_sequences: tuple[str, ...]
    path: Path
    key: str
    cached: bool
    wall_s: float
    training_mean_speed_mps: float

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["path"] = str(self.path)
        for k in ("test_sequences", "train_sequences", "val_sequences"):
            d[k] = list(d[k])
        return d


def fold_key(
    train_sequences: Sequence[str],
    val_sequences: Sequence[str],
    train_config: Any,
    windowing: WindowingConfig,
    ground_truth: str,
) -> str:
    """Cache key (16 hex digits) of a fold model: its sequences and the training settings."""
    cfg = {k: v for k, v in asdict(train_config).items() if k != "progress"}
    if not cfg.get("mode_oversample"):
        cfg.pop("mode_oversample", None)  # a setting added later: its default keeps the earlier keys
    blob = json.dumps(
        {
            "train": sorted(train_sequences),
            "val": sorted(val_sequences),
            "config": cfg,
            "windowing": asdict(windowing),
            "ground_truth": ground_truth,
            "package_version": __version__,
        },
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _val_sequences(names: Sequence[str], seed: int) -> list[str]:
    """Held-out training sequences for early stopping, as :func:`training.cross_validate` picks them."""
    from deep_speed_ins.speed.cross_validation import sequence_folds  # noqa: PLC0415

    if len(names) < 3:
        return []
    k = min(5, len(names))
    return sequence_folds(names, k)[seed % k]


def prepare_fold_models(
    data: WindowSet,
    folds: int,
    train_config: Any,
    windowing: WindowingConfig,
    cache_dir: Path,
    *,
    ground_truth: str,
    log: Log | None = None,
) -> list[FoldModel]:
    """Train (or reuse from ``cache_dir``) one model per leave-sequences-out fold of ``data``.

    Folds: :func:`deep_speed_ins.speed.cross_validation.sequence_folds` (sorted names dealt
    round-robin). Fold ``k`` trains with seed ``seed + 1000 k`` and stops early on held-out training
    sequences (seed ``seed + k``), its variance scale fitted there, exactly like the LSO cross-validation of
    :func:`deep_speed_ins.speed.cross_validation.cross_validate` that the shipped model's card reports.
    """
    from deep_speed_ins.speed.cross_validation import random_window_folds, sequence_folds  # noqa: PLC0415
    from deep_speed_ins.speed.model_file import save_model  # noqa: PLC0415
    from deep_speed_ins.speed.training import train_model  # noqa: PLC0415

    names = data.sequence_names()
    groups = sequence_folds(names, folds)
    cache_dir.mkdir(parents=True, exist_ok=True)
    out: list[FoldModel] = []
    for k, test in enumerate(groups):
        train_names = sorted(n for n in names if n not in test)
        val_names = _val_sequences(train_names, train_config.seed + k)
        key = fold_key(train_names, val_names, train_config, windowing, ground_truth)
        path = cache_dir / f"fold-{key}.safetensors"
        train_all = data.subset(~np.isin(data.sequence, test))
        mean_speed = float(np.mean(train_all.speed_mps))
        start = time.perf_counter()
        cached = path.is_file()
        if not cached:
            if val_names:
                is_val = np.isin(train_all.sequence, val_names)
            else:
                is_val = random_window_folds(len(train_all), 10, train_config.seed + k + 7919) == 0
            cfg_k = replace(train_config, seed=train_config.seed + 1000 * k)
            res = train_model(
                train_all.subset(~is_val), train_all.subset(is_val), cfg_k, desc=f"fold {k + 1}"
            )
            save_model(
                path,
                res.model,
                architecture=train_config.architecture,
                hyperparameters=res.hyperparameters,
                window_s=windowing.window_s,
                rate_hz=windowing.rate_hz,
                normalization=res.normalization,
                extra_metadata={
                    **res.calibration_metadata(),
                    "training": {
                        "data": {
                            "sequences": train_names,
                            "validation_sequences": val_names,
                            "test_sequences": list(test),
                            "ground_truth": ground_truth,
                            "n_windows": len(train_all),
                        },
                        "config": {k2: v for k2, v in asdict(train_config).items() if k2 != "progress"},
                        "windowing": asdict(windowing),
                        "best_epoch": res.best_epoch,
                        "training_mean_speed_mps": mean_speed,
                        "fold_key": key,
                        "command": "deep-speed-ins evaluate --cross-validate",
                    },
                },
            )
        wall = time.perf_counter() - start
        if log:
            log(
                f"fold {k + 1}/{folds} ({', '.join(test)}): "
                f"{'cached' if cached else 'trained'} {path} {wall:.0f} s"
            )
        out.append(
            FoldModel(
                k, tuple(test), tuple(train_names), tuple(val_names), path, key, cached, wall, mean_speed
            )
        )
    return out
