"""The calibration plot of a speed model's variances: observed coverage against the nominal level
(:func:`deep_speed_ins.metrics.coverage_curve`), pooled and per motion mode; ``train`` writes it from
the out-of-fold predictions, ``evaluate`` from its pooled predictions."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from deep_speed_ins.metrics import CALIBRATION_LEVELS, coverage_curve

__all__ = ["MIN_MODE_WINDOWS", "calibration_block", "plot_calibration"]

MIN_MODE_WINDOWS = 100
"""A motion mode gets its own curve when it has at least this many windows."""


def calibration_block(
    predicted: NDArray[np.float64],
    target: NDArray[np.float64],
    variance: NDArray[np.float64],
    modes: NDArray[np.str_] | None = None,
) -> dict[str, Any]:
    """``{"levels": CALIBRATION_LEVELS, "observed": {"all": curve, <mode>: curve, ...}}`` (the block
    reports and metrics carry), a mode only with at least :data:`MIN_MODE_WINDOWS` windows."""
    observed = {"all": coverage_curve(predicted, target, variance)}
    if modes is not None:
        for mode in sorted(set(modes.tolist())):
            sel = modes == mode
            if int(sel.sum()) >= MIN_MODE_WINDOWS:
                observed[str(mode)] = coverage_curve(predicted[sel], target[sel], variance[sel])
    return {"levels": list(CALIBRATION_LEVELS), "observed": observed}


def plot_calibration(path: Path, block: dict[str, Any], title: str, *, dpi: int = 110) -> Path:
    """Write the curves of a :func:`calibration_block` (observed against nominal, the diagonal is a
    calibrated model) to ``path`` (PNG); returns it."""
    import matplotlib  # noqa: PLC0415  (only where a plot is written)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    levels = np.asarray(block["levels"])
    fig, ax = plt.subplots(figsize=(5.0, 4.6))
    ax.plot([0, 1], [0, 1], "k--", lw=0.8, label="calibrated")
    for name, curve in block["observed"].items():
        ax.plot(levels, curve, marker="o", ms=3, lw=2.0 if name == "all" else 1.0, label=name)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("nominal level of the Gaussian interval")
    ax.set_ylabel("share of errors inside it")
    ax.set_title(title)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
