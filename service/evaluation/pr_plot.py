"""Drawing precision-recall curves to an image file (matplotlib, Agg backend)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from viewfinder.service.evaluation.metrics import interpolated_precision

NUM_RECALL_LEVELS = 101  # recall levels 0, 0.01, ..., 1 at which curves are drawn


def plot_precision_recall(
    curves: Mapping[str, tuple[np.ndarray, np.ndarray]],
    path: Path,
    title: str = "Precision-recall",
) -> Path:
    """Draw one interpolated precision-recall curve per label and save it to ``path``.

    Each value is ``(precision (K,), recall (K,))``, normally the mean interpolated curve of a
    benchmark's queries (:func:`viewfinder.service.evaluation.metrics.mean_interpolated_curve`); it is drawn as its
    interpolated precision at evenly spaced recall levels, which leaves such a mean curve
    unchanged.

    Returns:
        ``path``; its format follows its suffix (``.png``, ``.svg``, ``.pdf``).
    """
    path = Path(path)
    levels = np.linspace(0.0, 1.0, NUM_RECALL_LEVELS)
    # A bare Figure on an Agg canvas: no pyplot state, safe in a server thread.
    figure = Figure(figsize=(6.0, 4.5), dpi=120)
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    for label, (precision, recall) in curves.items():
        drawn = interpolated_precision(precision, recall, levels)
        axes.plot(levels, drawn, label=label, linewidth=1.5)
    axes.set_xlim(0.0, 1.0)
    axes.set_ylim(0.0, 1.02)
    axes.set_xlabel("recall")
    axes.set_ylabel("interpolated precision")
    axes.set_title(title)
    axes.grid(True, alpha=0.3)
    if curves:
        axes.legend(loc="lower left", fontsize="small")
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.tight_layout()
    figure.savefig(path)
    return path
