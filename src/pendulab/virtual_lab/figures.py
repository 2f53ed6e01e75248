"""The virtual lab's per-controller figures (``runs.png``, ``overlay.png``): the cart
position and the pendulum angle against time with the watchdog limits, the track ends,
the taps and the stop marked; from hanging the angle is wrapped to (-180, 180] deg.
:func:`pendulab.virtual_lab.report.write_report` draws them."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from pendulab.plotting import wrapped_line
from pendulab.virtual_lab.lab import LabRun

__all__ = ["plot_overlay", "plot_runs"]


def _decorate(ax_x, ax_a, res: LabRun, i: int | None) -> None:
    """Watchdog limits (dashed red), track ends (grey band), tap times (dotted, signed)."""
    cfg = res.config
    sa = cfg.safety
    hanging = cfg.protocol.start == "hanging"
    if sa.watchdog:
        for s in (-1, 1):
            ax_x.axhline(s * sa.x_limit, color="tab:red", ls="--", lw=0.9)
            if not hanging:      # from hanging the angle is free
                ax_a.axhline(s * math.degrees(sa.alpha_limit), color="tab:red", ls="--",
                             lw=0.9)
    lim = max(sa.track_limit, sa.x_limit) * 1.08
    for s in (-1, 1):
        ax_x.axhspan(s * sa.track_limit, s * lim, color="0.8", lw=0)
    ax_x.set_ylim(-lim, lim)
    if hanging:
        ax_a.set_ylim(-195, 195)
        ax_a.set_yticks([-180, -90, 0, 90, 180])
    else:
        a_lim = math.degrees(sa.alpha_limit) * 1.3
        ax_a.set_ylim(-a_lim, a_lim)
    for tap in cfg.protocol.taps:
        for ax in (ax_x, ax_a):
            ax.axvline(tap.time, color="tab:green", ls=":", lw=1.0)
        label = f"{math.degrees(tap.angle):+.0f}°".replace("-", "\u2212")
        ax_a.annotate(label, (tap.time, 0.98), xytext=(2, 0), textcoords="offset points",
                      fontsize=7, xycoords=("data", "axes fraction"), ha="left", va="top",
                      color="tab:green")
    if i is not None and math.isfinite(res.metrics[i].fail_time):
        m = res.metrics[i]
        for ax in (ax_x, ax_a):
            ax.axvline(m.fail_time, color="k", lw=0.9)
        late = m.fail_time > 0.7 * cfg.protocol.duration
        ax_a.annotate(f"stop: {m.reason}\nat {m.fail_time:.2f} s", (m.fail_time, 0.5),
                      xytext=(-3 if late else 3, 0), textcoords="offset points", fontsize=7,
                      xycoords=("data", "axes fraction"), ha="right" if late else "left",
                      va="center")
    for ax in (ax_x, ax_a):
        ax.grid(True, lw=0.4, alpha=0.6)
        ax.set_xlim(0, cfg.protocol.duration)


def plot_runs(res: LabRun, path: str | Path) -> None:
    """One row per run: cart position (left) and pendulum angle (right) against time."""
    from pendulab._internal.figures import pyplot, save_figure

    plt = pyplot()
    n = len(res.metrics)
    fig, axes = plt.subplots(n, 2, figsize=(11, 1.9 * n + 0.9), sharex=True, squeeze=False,
                             layout="constrained")
    for i, m in enumerate(res.metrics):
        k = res.rows(i)
        ax_x, ax_a = axes[i]
        ax_x.plot(res.t[:k], res.z[i, :k, 0], color="tab:blue", lw=0.9)
        ax_a.plot(res.t[:k], _angle_deg(res, i, k), color="tab:orange", lw=0.9)
        _decorate(ax_x, ax_a, res, i)
        state = "survived" if m.survived else "failed"
        ax_x.set_ylabel(f"run #{m.run}: {state}\nx [m]", fontsize=8)
        ax_a.set_ylabel("α [deg]", fontsize=8)
    axes[-1, 0].set_xlabel("time t [s]")
    axes[-1, 1].set_xlabel("time t [s]")
    axes[0, 0].set_title("cart position", fontsize=9)
    axes[0, 1].set_title("pendulum angle (counter-clockwise +)", fontsize=9)
    fig.suptitle(_title(res), fontsize=10)
    save_figure(fig, path)
    plt.close(fig)


def plot_overlay(res: LabRun, path: str | Path) -> None:
    """All runs overlaid: cart position (top) and pendulum angle (bottom)."""
    from pendulab._internal.figures import pyplot, save_figure

    plt = pyplot()
    fig, (ax_x, ax_a) = plt.subplots(2, 1, figsize=(9, 5.8), sharex=True, layout="constrained")
    for i, m in enumerate(res.metrics):
        k = res.rows(i)
        stopped = math.isfinite(m.fail_time)
        label = f"run #{m.run}" + ("" if m.survived else f" ({m.reason} at {m.fail_time:.1f} s)"
                                   if stopped else f" ({m.reason})")
        ax_x.plot(res.t[:k], res.z[i, :k, 0], lw=0.9, label=label)
        ax_a.plot(res.t[:k], _angle_deg(res, i, k), lw=0.9)
        if stopped:
            ax_x.plot(res.t[k - 1], res.z[i, k - 1, 0], "kx", ms=6)
            ax_a.plot(res.t[k - 1], _angle_deg(res, i, k)[-1], "kx", ms=6)
    _decorate(ax_x, ax_a, res, None)
    ax_x.set_ylabel("cart position x [m]")
    ax_a.set_ylabel("pendulum angle α [deg]")
    ax_a.set_xlabel("time t [s]")
    ax_x.legend(loc="upper right", fontsize=7, ncol=2, framealpha=0.85)
    fig.suptitle(_title(res), fontsize=10)
    save_figure(fig, path)
    plt.close(fig)


def _angle_deg(res: LabRun, i: int, k: int) -> np.ndarray:
    """Run ``i``'s true angle up to sample ``k`` (deg), wrapped from hanging (a swing-up
    goes over the top; the line breaks where it passes hanging instead of crossing the
    plot)."""
    alpha = res.z[i, :k, 2]
    if res.config.protocol.start != "hanging":
        return np.degrees(alpha)
    return np.degrees(wrapped_line(alpha))


def _title(res: LabRun) -> str:
    cfg = res.config
    return (f"{res.name} in the virtual lab ({cfg.name}): {res.survived}/{len(res.metrics)} "
            f"runs survived {cfg.protocol.duration:g} s\ndashed red: watchdog, grey: track "
            "ends, dotted green: taps, black: stop")
