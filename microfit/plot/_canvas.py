"""Figure plumbing of :mod:`microfit.plot`: an Agg canvas without pyplot, atomic writes,
channel colours, markers and line styles (distinct in all three)."""

from __future__ import annotations

import io
from pathlib import Path

CHANNEL_COLOURS = {"r": "tab:red", "g": "tab:green", "b": "tab:blue", "value": "0.2"}
DEFAULT_COLOURS = ("tab:red", "tab:green", "tab:blue", "tab:orange", "tab:purple", "0.3")
MARKERS = ("o", "s", "^", "D", "v", "P")
LINESTYLES = ("-", (0, (5, 3)), (0, (1.5, 1.5)), "-.", (0, (8, 2, 1, 2)), "-")
CHANNEL_WORDS = {"r": "R", "g": "G", "b": "B"}


def new_figure(figsize):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def check_output(path, force):
    if path is None:
        return None
    path = Path(path)
    if path.exists() and not force:
        raise FileExistsError(f"{path}: already exists (use --force / force=True to overwrite)")
    if not path.parent.exists():
        raise FileNotFoundError(f"{path}: directory {path.parent} does not exist")
    return path


def save_figure(fig, path, force, dpi=120):
    """Save ``fig`` to ``path`` atomically; the format follows the suffix (png, pdf, svg)."""
    from ..io.atomic import atomic_write

    if path is None:
        return
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, dpi=dpi)
    atomic_write(path, buf.getvalue(), force=force)


def axes_of(ax, figsize):
    """``(fig, ax)``: the given axes or a new single-axes figure."""
    if ax is not None:
        return ax.figure, ax
    fig = new_figure(figsize)
    return fig, fig.add_subplot(1, 1, 1)


def channel_colours(channels):
    return [CHANNEL_COLOURS.get(c, DEFAULT_COLOURS[i % len(DEFAULT_COLOURS)])
            for i, c in enumerate(channels)]


def channel_style(channels, c):
    """Colour, marker, line style and label of channel ``c`` (distinct in all three)."""
    return dict(color=channel_colours(channels)[c], marker=MARKERS[c % len(MARKERS)],
                ls=LINESTYLES[c % len(LINESTYLES)],
                label=CHANNEL_WORDS.get(channels[c], channels[c]))


def channel_indices(table, channel):
    names = list(table.channels)
    if channel is None:
        return list(range(len(names)))
    if isinstance(channel, str):
        if channel not in names:
            raise ValueError(f"unknown channel {channel!r}; the table has {names}")
        return [names.index(channel)]
    return [int(channel)]
