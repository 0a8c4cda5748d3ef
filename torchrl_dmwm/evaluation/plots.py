"""Figures of the evaluation report, drawn with matplotlib's object API on the Agg canvas.

No ``pyplot`` and no global backend switch: the functions work headless and leave a notebook's
backend alone. Each takes plain data (numbers, lists, numpy arrays) and writes one PNG.

A *series* is a dict ``{"label": str, "x": [...], "mean": [...], "std": [...] (optional)}``;
*panels* map a panel title to its list of series.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

__all__ = ["plot_heatmaps", "plot_lines"]


def _figure(n_panels: int, *, panel_size=(5.0, 3.6), max_cols: int = 3):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    cols = max(1, min(max_cols, n_panels))
    rows = max(1, math.ceil(n_panels / cols))
    fig = Figure(figsize=(panel_size[0] * cols, panel_size[1] * rows), dpi=100)
    FigureCanvasAgg(fig)
    axes = [fig.add_subplot(rows, cols, i + 1) for i in range(max(1, n_panels))]
    return fig, axes


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, format="png")
    return path


def plot_lines(
    panels: Mapping[str, Sequence[Mapping]],
    path: str | Path,
    *,
    xlabel: str,
    ylabel: str,
    title: str | None = None,
    marker: str | None = None,
    logy: bool = False,
) -> Path:
    """One panel per entry of ``panels``, one line (mean) with a ± std band per series.

    Args:
        panels: ``{panel title: [series, ...]}`` (see the module docstring).
        path: PNG file to write.

    Keyword Args:
        xlabel: x-axis label.
        ylabel: y-axis label.
        title: figure title.
        marker: matplotlib marker of the points (e.g. ``"o"`` for sweeps).
        logy: logarithmic y axis (non-positive values are clipped for display).

    Returns:
        ``path``.
    """
    fig, axes = _figure(len(panels))
    for ax, (panel, series) in zip(axes, panels.items(), strict=False):
        for s in series:
            x = np.asarray(s["x"], dtype=float)
            mean = np.asarray(s["mean"], dtype=float)
            (line,) = ax.plot(x, mean, marker=marker, label=s["label"])
            std = s.get("std")
            if std is not None:
                std = np.asarray(std, dtype=float)
                low, high = mean - std, mean + std
                if logy:  # keep the band on the positive axis
                    positive = mean[mean > 0]
                    low = np.maximum(low, positive.min() / 10 if positive.size else 1e-12)
                ax.fill_between(x, low, high, alpha=0.2, color=line.get_color(), linewidth=0)
        if logy:
            ax.set_yscale("log")
        ax.set_title(panel, fontsize=10)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if series:
            ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_heatmaps(
    maps: Sequence[Mapping],
    path: str | Path,
    *,
    title: str | None = None,
) -> Path:
    """The paper's Figure 3 layout, one panel per map: ``imshow`` of ``[α, α]`` strengths.

    Args:
        maps: ``[{"title": str, "data": [α, α] array}, ...]``; rows are past actions ``a_j``,
            columns past states ``s_i``.
        path: PNG file to write.

    Keyword Args:
        title: figure title.

    Returns:
        ``path``.
    """
    from matplotlib.ticker import MaxNLocator

    fig, axes = _figure(len(maps), panel_size=(4.6, 4.0))
    for ax, entry in zip(axes, maps, strict=False):
        data = np.asarray(entry["data"], dtype=float)
        image = ax.imshow(data, cmap="viridis", origin="upper", aspect="equal")
        fig.colorbar(image, ax=ax, fraction=0.046, pad=0.04, label="logical strength")
        ax.set_title(entry["title"], fontsize=9)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("past state $s_i$")
        ax.set_ylabel("past action $a_j$")
    if title:
        fig.suptitle(title)
    return _save(fig, path)
