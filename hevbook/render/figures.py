"""Figures for the book's page: its width, legible text, and the legend of the class colours.

The built book shows a figure at most about 800 pixels wide, and matplotlib's inline figures
are drawn at 100 dots per inch, so a figure of :data:`PAGE_WIDTH_IN` inches is shown at its own
size and its text at its own size: 10 points is 14 pixels. A wider figure is scaled down, text
and all (an 18-inch figure shows 7-point text at 4 pixels), so the book's figures are at most
:data:`PAGE_WIDTH_IN` wide with text of at least :data:`MIN_FONT_PT`, and panels that would not
fit are split across figures.
"""

from __future__ import annotations

import numpy as np

from .grids import CHANNEL_COLORS

#: the width of a figure that the book shows at its own size, in inches (800 px at 100 dpi).
PAGE_WIDTH_IN = 8.0
#: the smallest font of a figure's text on the page, in points (14 px at 100 dpi).
MIN_FONT_PT = 10.0
#: matplotlib settings for figures at the page's width: text of at least :data:`MIN_FONT_PT`.
PAGE_STYLE = {"font.size": MIN_FONT_PT + 1, "axes.titlesize": MIN_FONT_PT + 1,
              "axes.labelsize": MIN_FONT_PT + 1, "xtick.labelsize": MIN_FONT_PT,
              "ytick.labelsize": MIN_FONT_PT, "legend.fontsize": MIN_FONT_PT,
              "figure.titlesize": MIN_FONT_PT + 2, "figure.dpi": 100}


def use_page_style() -> None:
    """Set matplotlib's defaults to :data:`PAGE_STYLE` (call once, at the top of a chapter)."""
    import matplotlib

    matplotlib.rcParams.update(PAGE_STYLE)


def class_legend(target, channel_names, title: str | None = None, ncol: int | None = None,
                 **kwargs):
    """A legend of the class colours of :func:`~hevbook.render.grids.grid_rgb`, one patch per
    channel, for a figure of grid or map pictures.

    Args:
        target: a matplotlib ``Figure`` (the legend goes below its panels) or ``Axes``.
        channel_names: the channels painted, in the grid's order.
        title: the legend's title (none by default).
        ncol: legend columns (default: all in one row, up to 6).
        **kwargs: passed to ``legend``.

    Returns:
        The legend.

    Raises:
        ValueError: for a channel name without a colour in
            :data:`~hevbook.render.grids.CHANNEL_COLORS`.
    """
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    names = list(dict.fromkeys(channel_names))
    unknown = [n for n in names if n not in CHANNEL_COLORS]
    if unknown:
        raise ValueError(f"no colour for channel(s) {unknown}; known: {sorted(CHANNEL_COLORS)}")
    handles = [Patch(facecolor=np.array(CHANNEL_COLORS[n]) / 255, edgecolor="0.3", label=n)
               for n in names]
    ncol = ncol or min(len(names), 6)
    if isinstance(target, Figure):
        kwargs.setdefault("loc", "lower center")
        kwargs.setdefault("bbox_to_anchor", (0.5, 0.0))
        kwargs.setdefault("frameon", False)
    return target.legend(handles=handles, ncol=ncol, title=title, **kwargs)


def reserve_legend_space(fig, rows: int = 1, inches: float = 0.4) -> None:
    """Lay out a figure's panels leaving room at the bottom for :func:`class_legend`.

    Args:
        fig: the figure (its height is read).
        rows: legend rows to leave room for.
        inches: height of one legend row.
    """
    bottom = min(0.4, rows * inches / fig.get_figheight())
    fig.tight_layout(rect=(0, bottom, 1, 1))
