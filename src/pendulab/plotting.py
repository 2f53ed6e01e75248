"""The trajectory figure (x, alpha and V against time), drawn by ``pendulab simulate
--plot`` and the cross-evaluation. Figure setup helpers live in
:mod:`pendulab._internal.figures`."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pendulab import models
from pendulab._internal.figures import bounded_ylim, draw_bounds, pyplot, save_figure
from pendulab.simulation import Trajectory

__all__ = ["plot_trajectories", "wrapped_line"]


def plot_trajectories(trajectories: Sequence[Trajectory], labels: Sequence[str],
                      path: str | Path, *, title: str = "", x_bound: float = 0.2,
                      alpha_bound: float = 0.2, angle_unit: str = "deg",
                      voltage_limit: float | None = None, wrap_angle: bool = False) -> None:
    """Cart position, pendulum angle and voltage against time, one colour and line style
    per run. Dashed red lines bound the paper's safe region (|x| <= 0.2 m,
    |alpha| <= 0.2 rad); the y-ranges stop at 4x the bounds, so a diverging run leaves
    the frame instead of flattening the others. ``wrap_angle`` (a swing-up): the angle
    wrapped to (-180, 180] deg on a full-turn axis, the line broken where it passes
    hanging."""
    plt = pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(8.5, 7.5), sharex=True,
                             gridspec_kw={"hspace": 0.12, "height_ratios": (1, 1, 0.7)})
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    styles = ("-", "--", "-.", ":")
    scale = np.degrees(1.0) if angle_unit == "deg" else 1.0
    for k, (tr, label) in enumerate(zip(trajectories, labels, strict=True)):
        kw = dict(color=colors[k % len(colors)], ls=styles[k % len(styles)], lw=1.5)
        axes[0].plot(tr.t, tr.z[:, 0], label=label, **kw)
        alpha = wrapped_line(tr.z[:, 2]) if wrap_angle else tr.z[:, 2]
        axes[1].plot(tr.t, scale * alpha, **kw)
        axes[2].step(tr.t, tr.V, where="post", alpha=0.85, **{**kw, "lw": 1.0})
    draw_bounds(axes[0], x_bound)
    bounded_ylim(axes[0], [tr.z[:, 0] for tr in trajectories], x_bound)
    draw_bounds(axes[1], scale * alpha_bound)
    if wrap_angle:
        axes[1].set_ylim(-1.08 * np.pi * scale, 1.08 * np.pi * scale)
        axes[1].set_yticks(np.array([-1, -0.5, 0, 0.5, 1]) * np.pi * scale)
    else:
        bounded_ylim(axes[1], [scale * tr.z[:, 2] for tr in trajectories], scale * alpha_bound)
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


def wrapped_line(alpha: np.ndarray) -> np.ndarray:
    """``alpha`` wrapped (:func:`pendulab.models.wrap_angle`) for a line plot, with a gap
    (NaN) where it passes hanging, so that the line does not cross the axis there."""
    a = models.wrap_angle(np.array(alpha, dtype=float))
    a[1:][np.abs(np.diff(a)) > np.pi] = np.nan
    return a
