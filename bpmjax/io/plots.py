"""The commands' figures: matplotlib (an optional extra) without a screen, and one way to save them."""
from __future__ import annotations

DPI = 110


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend (no display needed); ImportError when matplotlib is absent."""
    import matplotlib  # noqa: PLC0415 (optional extra)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415 (optional extra)

    return plt


def save_figure(fig, path: str, rect=None) -> None:
    """Lay ``fig`` out (inside ``rect``, figure fractions, when given), write it to ``path`` and free it."""
    import matplotlib.pyplot as plt  # noqa: PLC0415 (optional extra)

    fig.tight_layout() if rect is None else fig.tight_layout(rect=rect)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
