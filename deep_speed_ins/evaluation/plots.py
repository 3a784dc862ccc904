"""Figures of the evaluation (matplotlib, Agg backend, small PNGs like the seed paper's).

* ``scatter_by_mode.png``: predicted vs ground-truth window speed, coloured by motion mode (pooled);
* ``calibration.png``: the speed variances' coverage against the nominal level, pooled and per mode
  (:mod:`deep_speed_ins.speed.calibration_plot`);
* ``error_histograms.png``: speed errors (model and constant baseline) and smoothed path errors of the
  three speed modes (pooled);
* ``speed_<sequence>.png``: speed over time with the motion mode as the background, the model's
  1-sigma band and the ground truth;
* ``paths_<sequence>.png``: the three smoothed paths (none / constant / cnn), the dead-reckoning track,
  the ground truth and the fix points, seen from above.

Figures are written at 80 dpi (each well under 200 kB).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from deep_speed_ins.speed.calibration_plot import plot_calibration
from deep_speed_ins.units import NS_PER_S

if TYPE_CHECKING:
    from deep_speed_ins.evaluation.recordings import Recording

__all__ = ["MODE_COLOURS", "plot_pooled", "plot_sequence"]

MODE_COLOURS: dict[str, str] = {
    "standing": "#4c72b0",
    "walking": "#55a868",
    "stairs": "#c44e52",
    "escalator": "#8172b2",
    "elevator": "#ccb974",
    "unknown": "#999999",
}
_PATH_COLOURS = {"none": "#c44e52", "constant": "#dd8452", "cnn": "#4c72b0"}
_DPI = 80


def _pyplot() -> Any:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    return plt


def _colour(mode: str) -> str:
    return MODE_COLOURS.get(mode, MODE_COLOURS["unknown"])


def plot_pooled(
    out_dir: Path, arrays: list[dict[str, Any]], calibration: dict[str, Any] | None = None
) -> list[Path]:
    """The pooled scatter and histograms from
    :func:`deep_speed_ins.evaluation.experiments.evaluate_recording`'s
    arrays, and the calibration plot of ``calibration`` (the report's pooled block, computed once
    there); returns the files written."""
    plt = _pyplot()
    written: list[Path] = []
    if not arrays:
        return written
    pred = np.concatenate([a["speed_pred"] for a in arrays])
    true = np.concatenate([a["speed_true"] for a in arrays])
    modes = np.concatenate([a["modes"] for a in arrays])
    fig, ax = plt.subplots(figsize=(5.0, 4.6))
    top = float(max(np.max(true, initial=1.0), np.max(pred, initial=1.0))) * 1.05
    for mode in sorted(set(modes.tolist())):
        sel = modes == mode
        ax.scatter(true[sel], pred[sel], s=3, alpha=0.35, color=_colour(mode), label=f"{mode} ({sel.sum()})")
    ax.plot([0, top], [0, top], "k--", lw=0.8)
    ax.set_xlim(0, top)
    ax.set_ylim(0, top)
    ax.set_xlabel("ground-truth window speed [m/s]")
    ax.set_ylabel("predicted speed [m/s]")
    ax.set_title("Predicted vs true speed by motion mode")
    ax.legend(markerscale=4, fontsize=8, loc="upper left")
    fig.tight_layout()
    path = out_dir / "scatter_by_mode.png"
    fig.savefig(path, dpi=_DPI)
    plt.close(fig)
    written.append(path)

    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.6))
    err = pred - true
    bins = np.linspace(-1.5, 1.5, 61)
    axes[0].hist(err, bins=bins, alpha=0.7, label="CNN", color="#4c72b0")
    axes[0].hist(0.75 - true, bins=bins, alpha=0.5, label="constant 0.75 m/s", color="#dd8452")
    axes[0].set_xlabel("speed error [m/s]")
    axes[0].set_ylabel("windows")
    axes[0].legend(fontsize=8)
    axes[0].set_title("Window speed errors")
    for mode in ("none", "constant", "cnn"):
        e = np.concatenate([a["path_err"][mode] for a in arrays])
        if e.size:
            hi = float(np.percentile(e, 99))
            axes[1].hist(
                np.clip(e, 0, 10),
                bins=np.linspace(0, 10, 51),
                histtype="step",
                lw=1.5,
                color=_PATH_COLOURS[mode],
                label=f"{mode} (99th pct {hi:.1f} m)",
            )
    axes[1].set_xlabel("smoothed position error [m] (clipped at 10)")
    axes[1].set_ylabel("samples (every 0.5 s)")
    axes[1].set_yscale("log")
    axes[1].legend(fontsize=8)
    axes[1].set_title("Path errors, fixes every 17 s")
    fig.tight_layout()
    path = out_dir / "error_histograms.png"
    fig.savefig(path, dpi=_DPI)
    plt.close(fig)
    written.append(path)
    if calibration is not None:  # the report's pooled block (report.pool_results)
        title = "Speed variances: coverage by level"
        written.append(plot_calibration(out_dir / "calibration.png", calibration, title, dpi=_DPI))
    return written


def plot_sequence(out_dir: Path, rec: Recording, data: dict[str, Any]) -> list[Path]:
    """Speed-over-time and path figures of one sequence (``data`` as passed by
    :func:`deep_speed_ins.evaluation.experiments.evaluate_recording` to its ``plot`` callback)."""
    plt = _pyplot()
    written: list[Path] = []
    t0 = int(rec.imu_t_ns[0])
    fig, ax = plt.subplots(figsize=(9.0, 3.2))
    for start, end, mode in rec.labels:
        ax.axvspan(start - t0 / NS_PER_S, end - t0 / NS_PER_S, color=_colour(mode), alpha=0.15, lw=0)
    ends_s = (np.asarray(data["window_end_ns"]) - t0) / NS_PER_S
    if ends_s.size:
        sigma = np.sqrt(np.asarray(data["speed_var"]))
        pred = np.asarray(data["speed_pred"])
        ax.fill_between(ends_s, pred - sigma, pred + sigma, color="#4c72b0", alpha=0.25, lw=0)
        ax.plot(ends_s, pred, color="#4c72b0", lw=1.0, label="CNN")
        ax.plot(ends_s, data["speed_true"], color="k", lw=1.0, label="ground truth")
    handles = [
        plt.Rectangle((0, 0), 1, 1, color=_colour(m), alpha=0.3)
        for m in sorted({m for _, _, m in rec.labels})
    ]
    names = sorted({m for _, _, m in rec.labels})
    h0, l0 = ax.get_legend_handles_labels()
    ax.legend(h0 + handles, l0 + names, fontsize=7, ncol=4, loc="upper right")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("window speed [m/s]")
    ax.set_title(f"{rec.name}: speed over time (mode as background)")
    fig.tight_layout()
    path = out_dir / f"speed_{rec.name}.png"
    fig.savefig(path, dpi=_DPI)
    plt.close(fig)
    written.append(path)

    fig, ax = plt.subplots(figsize=(5.6, 5.2))
    truth = np.asarray(data["truth_m"])
    ax.plot(truth[:, 0], truth[:, 1], color="k", lw=1.6, label="ground truth")
    for mode, pr in data["paths"].items():
        if mode not in _PATH_COLOURS:  # ins_only drifts off the figure
            continue
        ax.plot(
            pr.position_m[::10, 0],
            pr.position_m[::10, 1],
            color=_PATH_COLOURS[mode],
            lw=1.0,
            label=f"{mode}: RMSE {pr.rmse_m:.2f} m",
        )
    dr = data["dead_reckoning"]
    ax.plot(
        dr.position_m[:, 0],
        dr.position_m[:, 1],
        color="#4c72b0",
        lw=0.8,
        ls=":",
        label=f"cnn, no fixes: final {dr.final_error_pct:.1f} %",
    )
    fixes = data["paths"]["cnn"].fix_position_m
    ax.scatter(
        fixes[:, 0], fixes[:, 1], marker="o", s=18, facecolor="none", edgecolor="k", label="fix points"
    )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_title(f"{rec.name}: smoothed paths, fixes every {data['entry']['path']['fix_interval_s']:g} s")
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    path = out_dir / f"paths_{rec.name}.png"
    fig.savefig(path, dpi=_DPI)
    plt.close(fig)
    written.append(path)
    return written
