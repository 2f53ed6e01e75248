"""Figures. Each function draws one figure and writes it as a PNG, atomically."""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pendulab.io import atomic_write_bytes
from pendulab.simulate import Trajectory


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: str | Path, dpi: int = 150) -> None:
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


def plot_trajectories(trajectories: Sequence[Trajectory], labels: Sequence[str],
                      path: str | Path, *, title: str = "", x_bound: float = 0.2,
                      alpha_bound: float = 0.2, angle_unit: str = "deg",
                      voltage_limit: float | None = None) -> None:
    """Cart position, pendulum angle and voltage against time, one colour and line style
    per run. Dashed red lines bound the paper's safe region (|x| <= 0.2 m,
    |alpha| <= 0.2 rad); the y-ranges stop at 4x the bounds, so a diverging run leaves
    the frame instead of flattening the others."""
    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(8.5, 7.5), sharex=True,
                             gridspec_kw={"hspace": 0.12, "height_ratios": (1, 1, 0.7)})
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    styles = ("-", "--", "-.", ":")
    scale = np.degrees(1.0) if angle_unit == "deg" else 1.0
    for k, (tr, label) in enumerate(zip(trajectories, labels, strict=True)):
        kw = dict(color=colors[k % len(colors)], ls=styles[k % len(styles)], lw=1.5)
        axes[0].plot(tr.t, tr.z[:, 0], label=label, **kw)
        axes[1].plot(tr.t, scale * tr.z[:, 2], **kw)
        axes[2].step(tr.t, tr.V, where="post", alpha=0.85, **{**kw, "lw": 1.0})
    for ax, bound, col in ((axes[0], x_bound, 0), (axes[1], scale * alpha_bound, 2)):
        draw_bounds(ax, bound)
        bounded_ylim(ax, [scale ** (col // 2) * tr.z[:, col] for tr in trajectories], bound)
    if voltage_limit is not None:
        axes[2].set_ylim(-1.1 * voltage_limit, 1.1 * voltage_limit)
    axes[0].set_ylabel("cart position x [m]")
    axes[1].set_ylabel(f"pendulum angle α [{angle_unit}]")
    axes[2].set_ylabel("voltage V [V]")
    axes[2].set_xlabel("time t [s]")
    for ax in axes:
        ax.grid(True, lw=0.4, alpha=0.6)
        ax.margins(x=0)
    if any(labels):
        axes[0].legend(loc="upper right", fontsize=9, framealpha=0.85)
    if title:
        axes[0].set_title(title, fontsize=10)
    save_figure(fig, path)
    plt.close(fig)
