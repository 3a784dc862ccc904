"""``train``'s whole job: cross-validate, train the final model, write it and its reports.

:func:`run_training` runs the protocols of :mod:`deep_speed_ins.speed.cross_validation` (and the
``paper`` network as a baseline), trains the final model on all the data for the median best epoch of
the leave-sequences-out folds, calibrates its variances on the out-of-fold predictions, and writes the
model file (:func:`deep_speed_ins.speed.model_file.save_model`) with the metrics in its metadata, the
metrics JSON, the plots and the out-of-fold predictions.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins import __version__
from deep_speed_ins.data.datasets import WindowingConfig, WindowSet
from deep_speed_ins.errors import DataError
from deep_speed_ins.metrics import fit_variance_scale
from deep_speed_ins.speed.barometer_correction import BarometerCorrection
from deep_speed_ins.speed.calibration_plot import calibration_block, plot_calibration
from deep_speed_ins.speed.cross_validation import CvResult, cross_validate, summarize
from deep_speed_ins.speed.model_file import save_model
from deep_speed_ins.speed.predictions import labels_in_g, velocity_variance_scales
from deep_speed_ins.speed.training import TrainConfig, train_model

__all__ = ["run_training"]


def _plot_loss(path: Path, curves: dict[str, list[float]], ylabel: str) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, ax = plt.subplots(figsize=(7, 4))
    for label, values in curves.items():
        ax.plot(np.arange(1, len(values) + 1), values, label=label)
    ax.set_xlabel("epoch")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_scatter(path: Path, data: WindowSet, cv: CvResult, title: str) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    for m in sorted(set(data.mode.tolist())):
        sel = data.mode == m
        ax.scatter(
            data.speed_mps[sel], cv.predictions.speed_mps[sel], s=2, alpha=0.35, label=f"{m} ({sel.sum()})"
        )
    top = float(max(data.speed_mps.max(), cv.predictions.speed_mps.max(), 0.5))
    ax.plot([0, top], [0, top], "k--", lw=0.8)
    ax.set_xlabel("true speed [m/s]")
    ax.set_ylabel("predicted speed [m/s]")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, markerscale=4)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _save_oof(path: Path, data: WindowSet, cv: CvResult) -> None:
    """Out-of-fold predictions with window end times and sequence names (for later re-evaluation)."""
    p = cv.predictions
    variance = p.variance_mps2 if p.variance_mps2 is not None else np.full(len(data), np.nan)
    extra: dict[str, Any] = {}
    if p.velocity_g_mps is not None:
        extra = {
            "velocity_g_mps": p.velocity_g_mps,
            "velocity_g_variance_mps2": p.velocity_g_variance_mps2,
            "rot_dev_g": p.rot_dev_g,
            "label_velocity_mps": data.velocity_mps,
        }
    np.savez_compressed(
        path,
        **extra,
        t_end_ns=data.t_end_ns,
        sequence=data.sequence,
        mode=data.mode,
        fold=cv.fold,
        speed_mps=p.speed_mps,
        variance_mps2=variance,
        label_speed_mps=data.speed_mps,
    )


F64 = NDArray[np.float64]


def _oof_parts(cv: CvResult) -> F64 | None:
    """The out-of-fold total, horizontal and vertical speeds ``(n, 3)``, None without the parts."""
    p = cv.predictions
    if p.horizontal_mps is None or p.vertical_mps is None:
        return None
    return np.stack([p.speed_mps, p.horizontal_mps, p.vertical_mps], axis=1).astype(np.float64)


def _barometer_correction(
    data: WindowSet, cv: CvResult | None, config: TrainConfig, log: Callable[[str], None] | None
) -> tuple[BarometerCorrection, dict[str, Any]] | None:
    """The barometer correction fitted on the leave-sequences-out predictions (they come from models
    that never saw the windows' sequences), and its report: the correction of each fold fitted on the
    other folds and scored on it (RMSE of the total speed before and after, pooled and per mode).
    None without a barometer, without LSO predictions with parts, or with too few climbing windows."""
    vz = data.barometer_vertical_mps
    if cv is None or vz is None or config.architecture == "paper":
        return None
    pred = _oof_parts(cv)
    if pred is None:
        return None
    truth = np.stack([data.speed_mps, data.horizontal_mps, data.vertical_mps], axis=1).astype(np.float64)
    vz64 = vz.astype(np.float64)
    try:
        final = BarometerCorrection.fit(pred, vz64, truth)
    except DataError as why:
        if log:
            log(f"no barometer correction: {why}")
        return None
    after = pred[:, 0].copy()
    for k in np.unique(cv.fold).tolist():
        test = cv.fold == k
        try:
            corr = BarometerCorrection.fit(pred[~test], vz64[~test], truth[~test])
        except DataError:
            continue
        after[test] = corr.corrected_speeds(pred[test], vz64[test])[:, 0]
    has = np.isfinite(vz64)

    def rmse(values: F64, mask: NDArray[np.bool_]) -> float:
        return float(np.sqrt(np.mean((values[mask] - truth[mask, 0]) ** 2))) if mask.any() else math.nan

    report: dict[str, Any] = {
        **final.as_dict(),
        "lso_windows_with_barometer": int(has.sum()),
        "lso_rmse_before_mps": rmse(pred[:, 0], has),
        "lso_rmse_after_mps": rmse(after, has),
        "lso_by_mode": {
            str(m): {
                "n": int((has & (data.mode == m)).sum()),
                "rmse_before_mps": rmse(pred[:, 0], has & (data.mode == m)),
                "rmse_after_mps": rmse(after, has & (data.mode == m)),
            }
            for m in np.unique(data.mode[has]).tolist()
        },
    }
    if log:
        log(
            f"barometer correction: {final.n_fitted} climbing windows; out of fold on the "
            f"{report['lso_windows_with_barometer']} windows with a barometer RMSE "
            f"{report['lso_rmse_before_mps']:.3f} -> {report['lso_rmse_after_mps']:.3f} m/s"
        )
    return final, report


def run_training(
    data: WindowSet,
    out_model: Path,
    config: TrainConfig,
    *,
    windowing: WindowingConfig,
    report_dir: Path,
    protocols: Sequence[str] = ("lso", "random"),
    lso_folds: int = 5,
    random_folds: int = 10,
    paper_baseline: Sequence[str] = ("lso",),
    paper_config: TrainConfig | None = None,
    data_description: dict[str, Any] | None = None,
    command: str = "",
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Cross-validate, train the final model on all of ``data``, write the model file and the reports.

    The final model trains for the median best epoch of the leave-sequences-out folds (or
    ``config.epochs`` without LSO); its variance scale is fitted on the LSO out-of-fold predictions
    of the fold models (raw variances), i.e. on sequences those models never saw. Writes
    ``out_model``, ``report_dir/metrics.json``, ``loss_curve.png`` and ``scatter_<protocol>.png``.
    ``oof_<protocol>.npz`` keeps the out-of-fold predictions, ``calibration_<protocol>.png`` plots their
    coverage against the nominal level (pooled and per mode; the curves also in the metrics). Returns
    the metrics dict.
    """
    report_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results: dict[str, Any] = {"cross_validation": {}, "paper_baseline": {}}
    cvs: dict[str, CvResult] = {}
    for protocol in protocols:
        folds = lso_folds if protocol in ("lso", "venue") else random_folds  # venue: one per venue
        cv = cross_validate(data, protocol, folds, config, log=log)
        cvs[protocol] = cv
        _save_oof(report_dir / f"oof_{protocol}.npz", data, cv)
        results["cross_validation"][protocol] = summarize(data, cv)
        _plot_scatter(
            report_dir / f"scatter_{protocol}.png",
            data,
            cv,
            f"{config.architecture}, {protocol} CV, RMSE "
            f"{results['cross_validation'][protocol]['pooled']['speed']['rmse']:.3f} m/s",
        )
        pred = cv.predictions
        if pred.variance_mps2 is not None:  # the paper's network predicts no variance
            block = calibration_block(
                pred.speed_mps.astype(np.float64),
                data.speed_mps.astype(np.float64),
                pred.variance_mps2.astype(np.float64),
                data.mode,
            )
            plot_calibration(
                report_dir / f"calibration_{protocol}.png",
                block,
                f"{config.architecture}, {protocol} CV: coverage by level",
            )
            results["cross_validation"][protocol]["calibration"] = block
        (report_dir / "metrics.json").write_text(json.dumps(results, indent=1))
    pcfg = paper_config or replace(config, architecture="paper", hyperparameters={})
    for protocol in paper_baseline:
        folds = lso_folds if protocol in ("lso", "venue") else random_folds  # venue: one per venue
        cv = cross_validate(data, protocol, folds, pcfg, log=log)
        _save_oof(report_dir / f"oof_paper_{protocol}.npz", data, cv)
        results["paper_baseline"][protocol] = summarize(data, cv)
        (report_dir / "metrics.json").write_text(json.dumps(results, indent=1))

    if "lso" in cvs:
        final_epochs = int(np.median(cvs["lso"].best_epochs))
        raw = cvs["lso"].predictions
        assert raw.variance_mps2 is not None or config.architecture == "paper"
    else:
        final_epochs = config.epochs
    final_epochs = max(final_epochs, 1)
    res = train_model(data, None, config, epochs=final_epochs, desc="final", log=log)
    variance_scale = 1.0
    velocity_scales: tuple[float, float] | None = None
    if "lso" in cvs and config.architecture == "velocity":
        cv = cvs["lso"]
        pv = cv.predictions
        assert pv.velocity_g_variance_mps2 is not None
        assert pv.rot_dev_g is not None
        raw_vv = np.empty_like(pv.velocity_g_variance_mps2)
        for k, (sh, sv) in enumerate(cv.velocity_variance_scales):
            sel = cv.fold == k
            raw_vv[sel] = pv.velocity_g_variance_mps2[sel] / np.array([sh, sh, sv])
        raw_p = replace(pv, velocity_g_variance_mps2=raw_vv)
        velocity_scales = velocity_variance_scales(raw_p, labels_in_g(data.velocity_mps, pv.rot_dev_g))
    elif config.architecture == "velocity":
        velocity_scales = (1.0, 1.0)
    if "lso" in cvs and config.architecture != "paper":
        cv = cvs["lso"]
        raw_var = np.empty(len(data))
        for k, s in enumerate(cv.variance_scales):
            sel = cv.fold == k
            assert cv.predictions.variance_mps2 is not None
            raw_var[sel] = cv.predictions.variance_mps2[sel] / s
        variance_scale = fit_variance_scale(cv.predictions.speed_mps, data.speed_mps, raw_var)
    barometer = _barometer_correction(data, cvs.get("lso"), config, log)
    if barometer is not None:
        results["barometer_correction"] = barometer[1]
    lso_pooled = results["cross_validation"].get("lso", {}).get("pooled", {})
    metrics_meta = {
        "lso_speed_rmse_mps": lso_pooled.get("speed", {}).get("rmse"),
        "random_speed_rmse_mps": results["cross_validation"]
        .get("random", {})
        .get("pooled", {})
        .get("speed", {})
        .get("rmse"),
        "lso_coverage_1sigma": lso_pooled.get("speed", {}).get("coverage_1sigma"),
        "lso_coverage_2sigma": lso_pooled.get("speed", {}).get("coverage_2sigma"),
        "baseline_constant_rmse_mps": lso_pooled.get("baseline_constant_rmse"),
        "baseline_mean_rmse_mps": lso_pooled.get("baseline_mean_rmse"),
        "paper_lso_speed_rmse_mps": results["paper_baseline"]
        .get("lso", {})
        .get("pooled", {})
        .get("speed", {})
        .get("rmse"),
        "variance_rmse_mps": lso_pooled.get("speed", {}).get("rmse"),
        **({"lso_velocity": lso_pooled["velocity"]} if "velocity" in lso_pooled else {}),
        "protocol_note": "lso = leave-sequences-out (honest); random = random-window k-fold (optimistic)",
    }
    total_wall = time.perf_counter() - t0
    meta = save_model(
        out_model,
        res.model,
        architecture=config.architecture,
        hyperparameters=res.hyperparameters,
        window_s=windowing.window_s,
        rate_hz=windowing.rate_hz,
        normalization=res.normalization,
        storage_dtype="float16",
        extra_metadata={
            "variance_scale": variance_scale,
            **({} if velocity_scales is None else {"velocity_variance_scale": list(velocity_scales)}),
            **({} if barometer is None else {"barometer_correction": barometer[0].as_dict()}),
            "training": {
                "data": data_description or {},
                "config": {k: v for k, v in asdict(config).items() if k != "progress"},
                "windowing": asdict(windowing),
                "final_epochs": final_epochs,
                "final_train_wall_s": round(res.wall_s, 1),
                "total_wall_s": round(total_wall, 1),
                "command": command,
            },
            "metrics": metrics_meta,
        },
    )
    results["final"] = {
        "epochs": final_epochs,
        "train_loss": res.train_loss,
        "wall_s": round(res.wall_s, 1),
        "variance_scale": variance_scale,
        "velocity_variance_scale": None if velocity_scales is None else list(velocity_scales),
        "model": str(out_model),
        "weights_sha256": meta["weights_sha256"],
        "package_version": __version__,
        "total_wall_s": round(total_wall, 1),
    }
    curves = {"final: train loss (beta-NLL / MSE)": res.train_loss}
    for protocol, cv in cvs.items():
        for k, curve in enumerate(cv.val_curves):
            curves[f"{protocol} fold {k + 1}: val RMSE [m/s]"] = curve
    _plot_loss(report_dir / "loss_curve.png", curves, "loss / validation RMSE")
    (report_dir / "metrics.json").write_text(json.dumps(results, indent=1))
    return results
