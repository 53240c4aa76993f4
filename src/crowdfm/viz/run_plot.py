"""One PNG of a whole run: every episode's robot path over the walls, coloured by outcome."""

from __future__ import annotations

from typing import TYPE_CHECKING

import os
from collections import Counter
from pathlib import Path

from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from crowdfm.errors import CrowdFMError
from crowdfm.sim.world import OUTCOMES

if TYPE_CHECKING:  # only for annotations: viz sits below eval and imports nothing from it
    from crowdfm.eval.trace import Trace
from crowdfm.viz.episode import OUTCOME_COLOURS, draw_world, figure_size


def plot_run(traces: list[Trace], path: str | os.PathLike, size: float = 6.0, dpi: int = 100) -> Path:
    """Draw the traces' robot paths (all in the same world) over the first trace's walls; write a PNG."""
    if not traces:
        raise CrowdFMError("plot_run needs at least one trace, got none")
    fig = Figure(figsize=figure_size(traces[0], size), dpi=dpi, layout="tight")
    ax = fig.add_subplot()
    draw_world(ax, traces[0])
    for trace in traces:
        colour = OUTCOME_COLOURS[trace.outcome]
        ax.plot(trace.robot[:, 0], trace.robot[:, 1], color=colour, lw=1.0, alpha=0.8)
        ax.plot(*trace.robot[-1, :2], marker="x", ms=5, color=colour)
    ax.plot(*traces[0].robot[0, :2], marker="o", ms=6, color="k")
    counts = Counter(trace.outcome for trace in traces)
    handles = [Line2D([], [], color=OUTCOME_COLOURS[o], label=f"{o} ({counts[o]})") for o in OUTCOMES if counts[o]]
    ax.legend(handles=handles, fontsize=7, loc="best")
    ax.set_title(f"{len(traces)} episodes, {counts['success']} successful", fontsize=9)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path
