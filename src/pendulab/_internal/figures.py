"""Figure setup shared by every figure: the headless pyplot, atomic PNG writes, the safe
region's bound lines and y-ranges that survive a diverging run."""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pendulab._internal.io import atomic_write_bytes

__all__ = ["bounded_ylim", "draw_bounds", "pyplot", "save_figure"]


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed; PNGs only), unless the
    caller imported pyplot first: a notebook's inline backend (or any the user chose) is
    kept, so that its own figures still show after pendulab drew one."""
    import sys

    import matplotlib

    if "matplotlib.pyplot" not in sys.modules:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: str | Path, dpi: int = 150) -> None:
    """Write ``fig`` as a PNG, atomically (a reader never sees half a file)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())


def draw_bounds(ax, bound: float) -> None:
    """Dashed red lines at +/- bound (the paper's safe region)."""
    for sign in (-1, 1):
        ax.axhline(sign * bound, color="tab:red", lw=0.9, ls="--", alpha=0.75)


def bounded_ylim(ax, data: Sequence[np.ndarray], bound: float) -> None:
    """Show the bounds with room around them; a run that blows up leaves the axes
    (the view stops at 4x the bound) instead of squashing every other curve flat."""
    finite = [np.abs(d[np.isfinite(d)]) for d in data]
    peak = max((float(f.max()) for f in finite if f.size), default=0.0)
    lim = min(max(1.15 * peak, 1.5 * bound), 4.0 * bound)
    ax.set_ylim(-lim, lim)
