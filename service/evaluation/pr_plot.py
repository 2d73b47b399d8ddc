"""Drawing precision-recall curves to an image file (matplotlib, Agg backend)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from viewfinder.service.evaluation.metrics import interpolated_precision

NUM_RECALL_LEVELS = 101  # recall levels 0, 0.01, ..., 1 at which curves are drawn
MARK_EVERY = 10  # a marker every this many recall levels (every 0.1 of recall)
#: Line style, marker and first marked level of each mode; other modes are drawn solid with
#: circles. The modes' markers alternate along the recall axis, so that a curve lying on
#: another (verification that changed nothing) still shows its own markers.
MODE_STYLES = {"bow": ("--", "s", MARK_EVERY // 2), "verified": ("-", "o", 0)}
#: Room left around the unit square, so that curves at precision or recall 1 (and 0) stay
#: visible instead of running along the frame.
AXIS_MARGIN = 0.03
#: When every curve stays above this precision, an inset magnifies the band they occupy
#: (curves near 1 otherwise lie on top of each other along the top of the frame).
INSET_BELOW = 0.7


@dataclass(frozen=True)
class PrCurve:
    """One curve: a benchmark's mean interpolated precision-recall curve in one mode."""

    benchmark: str  # name of the benchmark; one colour per benchmark
    mode: str  # "bow" or "verified" (line style); "" for a curve without a mode
    precision: np.ndarray  # (K,) float64
    recall: np.ndarray  # (K,) float64
    mean_ap: float | None = None  # mAP shown in the legend, when known

    @property
    def label(self) -> str:
        name = f"{self.benchmark} {self.mode}".strip()
        return name if self.mean_ap is None else f"{name} (mAP {self.mean_ap:.3f})"


def plot_curves(curves: Sequence[PrCurve], path: Path, title: str = "Precision-recall") -> Path:
    """Draw each curve as its interpolated precision at evenly spaced recall levels (which
    leaves a mean interpolated curve unchanged), one colour per benchmark and one line style
    per mode, a marker every 0.1 of recall (the modes' in turn), with the mAP in the legend;
    when every curve stays above `INSET_BELOW`, an inset magnifies their band. Save to `path`
    and return it; its format follows its suffix (`.png`, `.svg`, `.pdf`).
    """
    path = Path(path)
    levels = np.linspace(0.0, 1.0, NUM_RECALL_LEVELS)
    # A bare Figure on an Agg canvas: no pyplot state, safe in a server thread.
    figure = Figure(figsize=(7.0, 5.0), dpi=120)
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    colours: dict[str, str] = {}
    palette = [f"C{i}" for i in range(10)]
    drawn = [interpolated_precision(c.precision, c.recall, levels) for c in curves]
    lowest = min((float(d.min()) for d in drawn), default=0.0)
    inset = None
    if curves and lowest >= INSET_BELOW:
        inset = axes.inset_axes((0.12, 0.1, 0.8, 0.55))
        pad = max((1.0 - lowest) * 0.1, 0.002)
        inset.set_xlim(-AXIS_MARGIN, 1.0 + AXIS_MARGIN)
        inset.set_ylim(lowest - pad, 1.0 + pad)
        inset.grid(True, alpha=0.3)
        inset.tick_params(labelsize="x-small")
        inset.set_title(f"precision {lowest:.3f}–1, magnified", fontsize="x-small")
    for curve, values in zip(curves, drawn, strict=True):
        colour = colours.setdefault(curve.benchmark, palette[len(colours) % len(palette)])
        style, marker, first = MODE_STYLES.get(curve.mode, ("-", "o", 0))
        for target, label in ((axes, curve.label), (inset, None)):
            if target is not None:
                target.plot(
                    levels,
                    values,
                    label=label,
                    color=colour,
                    linestyle=style,
                    linewidth=1.6,
                    marker=marker,
                    markersize=4.5,
                    markevery=(first, MARK_EVERY),
                    clip_on=target is inset,
                )
    axes.set_xlim(-AXIS_MARGIN, 1.0 + AXIS_MARGIN)
    axes.set_ylim(-AXIS_MARGIN, 1.0 + AXIS_MARGIN)
    axes.set_xticks(np.linspace(0.0, 1.0, 6))
    axes.set_yticks(np.linspace(0.0, 1.0, 6))
    axes.set_xlabel("recall")
    axes.set_ylabel("interpolated precision")
    axes.set_title(title)
    axes.grid(True, alpha=0.3)
    if curves:
        # Below the axes, where it cannot cover a curve.
        axes.legend(
            loc="upper center",
            bbox_to_anchor=(0.5, -0.13),
            ncol=2 if len(curves) > 1 else 1,
            fontsize="small",
            frameon=False,
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.tight_layout()
    figure.savefig(path)
    return path


def plot_precision_recall(
    curves: Mapping[str, tuple[np.ndarray, np.ndarray]],
    path: Path,
    title: str = "Precision-recall",
) -> Path:
    """Draw one curve per label, each value `(precision (K,), recall (K,))`, normally the
    mean interpolated curve of a benchmark's queries
    (`viewfinder.service.evaluation.metrics.mean_interpolated_curve`); see `plot_curves`.
    """
    return plot_curves(
        [PrCurve(label, "", precision, recall) for label, (precision, recall) in curves.items()],
        path,
        title,
    )
