"""Figures written by score, eval and the benchmarks (PNG, no display needed).

Figures are built with ``matplotlib.figure.Figure`` and the Agg canvas directly, never through
``pyplot``, so they work headless and leave the caller's matplotlib backend untouched.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from transcamp.io import write_atomic_bytes
from transcamp.metrics import error_cdf


def _save(fig: Figure, path) -> Path:
    """Render ``fig`` in memory and write it atomically (``io.write_atomic_bytes``), in the format of its suffix."""
    path = Path(path)
    FigureCanvasAgg(fig)
    buffer = io.BytesIO()
    fig.savefig(buffer, dpi=120, format=path.suffix.lstrip(".") or "png")
    return write_atomic_bytes(path, buffer.getvalue())


def plot_cdf(path, errors_by_label: dict, units: str = "m", num_missing: dict | None = None,
             title: str | None = None) -> Path:
    """Translation and rotation error CDFs side by side, one curve per method (paper Fig. 4).

    ``errors_by_label`` maps a label to ``(translation_errors, rotation_errors_deg)``; non-finite
    errors and ``num_missing[label]`` frames count as failures (the curve ends below 100 %).
    """
    fig = Figure(figsize=(10, 4))
    axes = fig.subplots(1, 2)
    parts = ((0, f"translation error [{units}]"), (1, "rotation error [deg]"))
    for col, xlabel in parts:
        ax = axes[col]
        xmax = 0.0
        for label, errs in errors_by_label.items():
            missing = (num_missing or {}).get(label, 0)
            x, y = error_cdf(errs[col], missing)
            if x.size:
                xmax = max(xmax, float(x[-1]))
                ax.step(np.concatenate(([0.0], x)), np.concatenate(([0.0], y)) * 100, where="post",
                        label=label)
        ax.set_xlim(0, xmax * 1.05 if xmax > 0 else 1.0)
        ax.set_ylim(0, 100)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("frames with smaller error [%]")
        ax.grid(True, alpha=0.3)
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(loc="lower right")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_trajectory(path, t_gt, t_pred_by_label: dict, units: str = "m", title: str | None = None) -> Path:
    """Top-down view of camera centres: ground truth against each method's predictions.

    The view uses the two world axes along which the ground truth extends most. Rows of NaN in a
    prediction (missing frames) leave gaps.
    """
    t_gt = np.asarray(t_gt, dtype=np.float64)
    extent = np.nanmax(t_gt, axis=0) - np.nanmin(t_gt, axis=0)
    a, b = (int(i) for i in np.argsort(-extent, kind="stable")[:2])
    fig = Figure(figsize=(6, 6))
    ax = fig.subplots()
    for label, t_pred in t_pred_by_label.items():
        t_pred = np.asarray(t_pred, dtype=np.float64)
        ax.plot(t_pred[:, a], t_pred[:, b], ".-", lw=0.5, ms=3, alpha=0.6, label=label)
    ax.plot(t_gt[:, a], t_gt[:, b], "-", color="black", lw=1.0, zorder=3, label="ground truth")
    axis_names = "xyz"
    ax.set_xlabel(f"{axis_names[a]} [{units}]")
    ax.set_ylabel(f"{axis_names[b]} [{units}]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return _save(fig, path)
