"""Report figures as PNG bytes (matplotlib, Agg canvas; no pyplot state).

Trajectories are drawn top-down in the KITTI camera frame: x (right) horizontally, z (forward)
vertically; y points down and is dropped.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from vo.eval.kitti_devkit import SegmentErrors

DPI = 100


@dataclass(frozen=True)
class Series:
    """One estimate to draw: positions (M, 3) and a mask (M,) of frames where DVO failed."""

    label: str
    xyz: np.ndarray
    failed: np.ndarray


def _png(fig: Figure) -> bytes:
    FigureCanvasAgg(fig)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI, bbox_inches="tight")
    return buffer.getvalue()


def trajectories_png(xyz_gt: np.ndarray, series: Sequence[Series], *, title: str) -> bytes:
    """Top-down (x-z) plot of the ground truth and every estimate; DVO failures as red crosses."""
    fig = Figure(figsize=(6.4, 5.6))
    ax = fig.add_subplot()
    ax.plot(xyz_gt[:, 0], xyz_gt[:, 2], color="black", linewidth=2.0, label="ground truth")
    ax.plot(xyz_gt[0, 0], xyz_gt[0, 2], "ks", markersize=6, label="start")
    for item in series:
        ax.plot(item.xyz[:, 0], item.xyz[:, 2], linewidth=1.2, label=item.label)
    failures = [item.xyz[item.failed] for item in series if item.failed.any()]
    if failures:
        points = np.concatenate(failures)
        ax.plot(points[:, 0], points[:, 2], "x", color="red", markersize=6, label="DVO failed")
    _finish_top_down(ax, title)
    return _png(fig)


def _finish_top_down(ax, title: str) -> None:
    """Axes, equal aspect, grid, legend and title of a top-down (x-z) trajectory plot."""
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    ax.set_title(title, fontsize=10)


def error_along_png(
    xyz_gt: np.ndarray, xyz_est: np.ndarray, errors: np.ndarray, failed: np.ndarray, *, title: str
) -> bytes:
    """The estimate top-down, coloured by its position error (m); ground truth in grey."""
    fig = Figure(figsize=(6.4, 5.6))
    ax = fig.add_subplot()
    ax.plot(xyz_gt[:, 0], xyz_gt[:, 2], color="0.6", linewidth=1.0, linestyle="--", label="ground truth")
    points = ax.scatter(xyz_est[:, 0], xyz_est[:, 2], c=errors, cmap="viridis", s=6, label="estimate")
    if failed.any():
        ax.plot(xyz_est[failed, 0], xyz_est[failed, 2], "x", color="red", markersize=6, label="DVO failed")
    fig.colorbar(points, ax=ax, label="position error (m)")
    _finish_top_down(ax, title)
    return _png(fig)


def segment_errors_png(series: Sequence[tuple[str, SegmentErrors, SegmentErrors]]) -> bytes:
    """KITTI-style t_err and r_err against segment length: ``(label, se3, sim3)`` per estimate."""
    fig = Figure(figsize=(10.0, 4.0))
    ax_t, ax_r = fig.subplots(1, 2)
    for index, (label, se3, sim3) in enumerate(series):
        colour = f"C{index}"
        for segments, style, name in ((se3, "-", "SE(3)"), (sim3, "--", "Sim(3)")):
            per_length = segments.per_length()
            if not per_length:
                continue
            lengths = np.array(sorted(per_length))
            ax_t.plot(lengths, [per_length[x][0] for x in lengths], style, color=colour, marker="s",
                      label=f"{label}, {name}")
            ax_r.plot(lengths, [per_length[x][1] for x in lengths], style, color=colour, marker="s",
                      label=f"{label}, {name}")
    ax_t.set_xlabel("segment length (m)")
    ax_t.set_ylabel("translation error t_err (%)")
    ax_r.set_xlabel("segment length (m)")
    ax_r.set_ylabel("rotation error r_err (deg/100 m)")
    for ax in (ax_t, ax_r):
        ax.grid(True, alpha=0.3)
        if not ax.has_data():
            ax.text(0.5, 0.5, "path shorter than 100 m: no segments", ha="center", va="center",
                    transform=ax.transAxes)
    handles, labels = ax_t.get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=2)
    fig.suptitle("KITTI devkit errors by segment length (segments every 10 frames)", fontsize=10)
    return _png(fig)


def scale_drift_png(series: Sequence[tuple[str, np.ndarray, np.ndarray]], *, window_m: float) -> bytes:
    """Sim(3) scale of every window of ``window_m`` metres against the distance along the path."""
    fig = Figure(figsize=(10.0, 3.6))
    ax = fig.add_subplot()
    ax.axhline(1.0, color="black", linewidth=0.8)
    for label, distances, scales in series:
        if len(scales):
            ax.plot(distances, scales, linewidth=1.2, label=label)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="best")
    else:
        ax.text(0.5, 0.5, f"path shorter than {window_m:g} m: no windows", ha="center", va="center",
                transform=ax.transAxes)
    ax.set_xlabel("distance along the ground-truth path (m, window centre)")
    ax.set_ylabel("Sim(3) scale gt/est")
    ax.grid(True, alpha=0.3)
    ax.set_title(f"Scale drift: Umeyama Sim(3) scale over {window_m:g} m windows", fontsize=10)
    return _png(fig)
