"""The report's figures: a fixed layout on matplotlib's Agg canvas, rendered to PNG bytes.

Every plot of the report and the certificate has a known shape (its axes, its
labels, where its legend sits), so its margins are set once, in inches, by
:func:`fixed_figure` instead of being solved for at every draw: matplotlib's
constrained layout measures every tick label and title several times per
figure, and was most of the report's drawing time.  :func:`png` draws a
figure once and encodes it (no global backend, no display).
"""

from __future__ import annotations

import io

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

PNG_DPI = 100


def fixed_figure(width_in: float, height_in: float, *, left_in: float = 0.8, right_in: float = 0.25,
                 top_in: float = 0.45, bottom_in: float = 0.6, wspace: float = 0.2,
                 hspace: float = 0.2) -> Figure:
    """A figure whose subplot area has fixed margins (inches from each edge).

    ``wspace`` and ``hspace`` are the gaps between subplots, as fractions of
    the mean axes width and height (matplotlib's ``subplots_adjust``).
    """
    fig = Figure(figsize=(width_in, height_in))
    fig.subplots_adjust(left=left_in / width_in, right=1.0 - right_in / width_in,
                        top=1.0 - top_in / height_in, bottom=bottom_in / height_in,
                        wspace=wspace, hspace=hspace)
    return fig


def png(fig: Figure, dpi: int = PNG_DPI) -> bytes:
    """The figure drawn once on the Agg canvas, as PNG bytes."""
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def colorbar_axes(fig: Figure, right_in: float = 0.85, width_in: float = 0.18):
    """Axes for a colorbar at the figure's right edge, as tall as the subplot area, ``right_in``
    inches from the edge (room for its ticks and label)."""
    width, _ = fig.get_size_inches()
    sp = fig.subplotpars
    return fig.add_axes((1.0 - (right_in + width_in) / width, sp.bottom, width_in / width, sp.top - sp.bottom))
