"""Line plots of training curves and grouped bar charts of results (matplotlib, Agg), one PNG per figure."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
os.environ.setdefault("MPLCONFIGDIR", str(Path.home() / ".cache" / "matplotlib"))


def plot_curves(path: Path, panels: list[dict], title: str) -> Path:
    """One row of panels; each panel ``{"title", "xlabel", "ylabel", "log": bool, "lines": [(label, xs, ys)]}``."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 3.8), squeeze=False)
    for ax, panel in zip(axes[0], panels, strict=True):
        for label, xs, ys in panel["lines"]:
            ax.plot(xs, ys, label=label, linewidth=1.4)
        ax.set_title(panel["title"], fontsize=10)
        ax.set_xlabel(panel.get("xlabel", "step"))
        ax.set_ylabel(panel.get("ylabel", ""))
        if panel.get("log"):
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_bars(path: Path, panels: list[dict], title: str) -> Path:
    """One row of grouped bar charts; each panel ``{"title", "ylabel", "groups": [names], "series":
    [(label, [value per group or None])], "lines": [(label, [value per group or None])], "log": bool}`` (``lines``
    are drawn as a short horizontal mark over each group, e.g. a constant-depth baseline)."""
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(1, len(panels), figsize=(5.6 * len(panels), 3.9), squeeze=False)
    for ax, panel in zip(axes[0], panels, strict=True):
        groups, series = panel["groups"], panel["series"]
        width = 0.8 / max(len(series), 1)
        x = np.arange(len(groups))
        for i, (label, values) in enumerate(series):
            ys = [np.nan if v is None else v for v in values]
            ax.bar(x - 0.4 + (i + 0.5) * width, ys, width, label=label)
        for label, values in panel.get("lines", []):
            for j, v in enumerate(values):
                if v is not None:
                    ax.hlines(v, x[j] - 0.45, x[j] + 0.45, colors="k", linestyles="--", linewidth=1.2,
                              label=label if j == 0 else None)
        long = max((len(g) for g in groups), default=0) > 14
        ax.set_xticks(x, groups, fontsize=8, rotation=25 if long else 0, ha="right" if long else "center")
        ax.set_title(panel["title"], fontsize=10)
        ax.set_ylabel(panel.get("ylabel", ""))
        if panel.get("log"):
            ax.set_yscale("log")
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
