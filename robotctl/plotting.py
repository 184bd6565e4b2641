"""Figures as PNG files: matplotlib's object-oriented API on the Agg canvas, no pyplot.

No pyplot means no global figure state and no GUI backend chosen from the environment, so
plots are written the same on a headless machine, in CI and on a desktop. matplotlib is
imported by `figure()` itself (about 0.3 s), never at import of this module, so commands
that do not plot do not pay for it.

    fig, axes = figure(2, 3, title="...")
    axes[0][0].plot(t, q, color=colour(0))
    save_png(fig, "out.png")
"""

from __future__ import annotations

from pathlib import Path

from robotctl.errors import RobotctlError

DPI = 110  # on-screen size without zoom; a 3 x 2 panel figure is about 1400 x 850 px
PANEL_IN = (4.2, 3.2)  # width, height of one panel in inches

# matplotlib's default colour cycle ("tab10"), by index: one colour per joint or quantity
# throughout a report
_TAB10 = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd",
          "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf")  # fmt: skip


class PlotError(RobotctlError):
    """A figure cannot be written where asked (wrong file type, unwritable folder)."""


def colour(i: int) -> str:
    return _TAB10[i % len(_TAB10)]


def figure(rows: int, cols: int, title: str | None = None, panel_in=PANEL_IN, **subplots):
    """A Figure with a rows x cols grid of axes on the Agg canvas; returns (fig, axes), axes
    always 2-D (axes[row][col]). Extra keywords go to Figure.subplots (sharex=...)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(panel_in[0] * cols, panel_in[1] * rows), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False, **subplots)
    if title:
        fig.suptitle(title)
    return fig, axes


def save_png(fig, path: str | Path) -> Path:
    """Write `fig` as PNG to `path` (which must end in .png); returns the path."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise PlotError(f"{path}: figures are written as PNG: give a file name ending in .png")
    try:
        fig.savefig(path, format="png", dpi=DPI)
    except OSError as e:
        raise PlotError(f"{path}: cannot write the figure: {e}") from None
    return path
