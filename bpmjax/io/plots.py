"""The commands' figures: matplotlib (an optional extra) without a screen, and one way to save them.

The figures are made without ``matplotlib.pyplot``: a standalone ``Figure`` draws on its own Agg canvas when
saved, so writing fit.png or curve.png neither needs a display nor changes the backend, the current figure or
anything else of the caller's pyplot state (a notebook keeps showing its own plots inline after a fit).
"""
from __future__ import annotations

DPI = 110


def subplots(*args, figsize=None, **kwargs):
    """``(figure, axes)`` as ``pyplot.subplots`` gives them, on a figure pyplot does not know; ImportError when
    matplotlib is absent."""
    from matplotlib.figure import Figure  # noqa: PLC0415 (optional extra)

    fig = Figure(figsize=figsize)
    return fig, fig.subplots(*args, **kwargs)


def save_figure(fig, path: str, rect=None) -> None:
    """Lay ``fig`` out (inside ``rect``, figure fractions, when given) and write it to ``path``."""
    fig.tight_layout() if rect is None else fig.tight_layout(rect=rect)
    fig.savefig(path, dpi=DPI)
