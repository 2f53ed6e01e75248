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


def plot_trajectories(trajectories: Sequence[Trajectory], labels: Sequence[str],
                      path: str | Path, *, title: str = "", x_bound: float = 0.2,
                      alpha_bound: float = 0.2) -> None:
    """Cart position, pendulum angle and voltage against time, one colour per run.

    Dashed red lines bound the paper's safe region (|x| <= 0.2 m, |alpha| <= 0.2 rad).
    """
    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(8, 7.5), sharex=True,
                             gridspec_kw={"hspace": 0.12})
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, (tr, label) in enumerate(zip(trajectories, labels, strict=True)):
        c = colors[k % len(colors)]
        axes[0].plot(tr.t, tr.z[:, 0], color=c, lw=1.4, label=label)
        axes[1].plot(tr.t, np.degrees(tr.z[:, 2]), color=c, lw=1.4)
        axes[2].step(tr.t, tr.V, where="post", color=c, lw=1.0)
    for ax, bound in ((axes[0], x_bound), (axes[1], np.degrees(alpha_bound))):
        for sign in (-1, 1):
            ax.axhline(sign * bound, color="tab:red", lw=0.8, ls="--", alpha=0.7)
    axes[0].set_ylabel("cart position x [m]")
    axes[1].set_ylabel("pendulum angle α [deg]")
    axes[2].set_ylabel("voltage V [V]")
    axes[2].set_xlabel("time t [s]")
    for ax in axes:
        ax.grid(True, lw=0.4, alpha=0.6)
        ax.margins(x=0)
    if len(trajectories) > 1 or labels[0]:
        axes[0].legend(loc="upper right", frameon=False, fontsize=9)
    if title:
        axes[0].set_title(title)
    save_figure(fig, path)
    plt.close(fig)
