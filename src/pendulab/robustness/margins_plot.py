"""Bode and Nyquist figures of one loop with its margins marked (one PNG per controller
and loop variant)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from pendulab._internal.figures import pyplot, save_figure
from pendulab.robustness.margins import frequency_grid
from pendulab.robustness.margins_study import ControllerMargins

__all__ = ["NYQUIST_VIEW", "plot_margins"]

#: Half-width of the Nyquist view around the critical point -1 (the loop of an unstable
#: plant with an integrator runs off to infinity at low frequency).
NYQUIST_VIEW = 2.5


def _fmt(k: float) -> str:
    return "inf" if math.isinf(k) else f"{k:.3g}"


def _bode(ax_mag, ax_ph, w, L, m) -> None:
    mag = 20 * np.log10(np.abs(L))
    ph = np.degrees(np.unwrap(np.angle(L)))
    ax_mag.semilogx(w, mag, color="tab:blue")
    ax_mag.axhline(0.0, color="0.4", lw=0.8)
    ax_ph.semilogx(w, ph, color="tab:blue")
    shift = 360.0 * np.round((np.interp(m.w_gc, w, ph) + 180.0) / 360.0) if math.isfinite(
        m.w_gc) else 0.0
    ax_ph.axhline(-180.0 + shift, color="0.4", lw=0.8, label=f"{-180 + shift:.0f} deg")
    if math.isfinite(m.w_gc):
        ax_mag.axvline(m.w_gc, color="tab:green", ls="--", lw=0.9)
        ax_ph.axvline(m.w_gc, color="tab:green", ls="--", lw=0.9,
                      label=f"PM {m.pm_deg:.1f} deg at {m.w_gc:.3g} rad/s; "
                            f"delay margin {1e3 * m.delay_s:.3g} ms")
    for k, wk, color, name in ((m.k_low, m.w_low, "tab:red", "lower"),
                               (m.k_high, m.w_high, "tab:purple", "upper")):
        if math.isfinite(k) and k > 0 and math.isfinite(wk) and wk > 0:
            ax_mag.axvline(wk, color=color, ls=":", lw=1.1,
                           label=f"{name} GM x{_fmt(k)} ({20 * math.log10(k):+.1f} dB) "
                                 f"at {wk:.3g} rad/s")
    ax_mag.set_ylabel("|L| [dB]")
    ax_ph.set_ylabel("arg L [deg]")
    ax_ph.set_xlabel("frequency [rad/s]")
    lo, hi = np.percentile(mag, [1, 99])
    ax_mag.set_ylim(max(lo, -80) - 5, min(hi, 80) + 5)
    for ax in (ax_mag, ax_ph):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, loc="lower left")


def _nyquist(ax, loop, L, m) -> None:
    ax.plot(L.real, L.imag, color="tab:blue", label="L, w > 0")
    ax.plot(L.real, -L.imag, color="tab:blue", ls="--", lw=0.8, alpha=0.6, label="w < 0")
    t = np.linspace(0, 2 * math.pi, 361)
    ax.plot(np.cos(t), np.sin(t), color="0.6", lw=0.7)
    ax.plot([-1], [0], "kx", ms=8, mew=2, label="-1")
    for k, color, name in ((m.k_low, "tab:red", "-1/k_low"),
                           (m.k_high, "tab:purple", "-1/k_high")):
        if math.isfinite(k) and k > 0:
            ax.plot([-1 / k], [0], "o", color=color, ms=5, label=f"{name} = {-1 / k:.3g}")
    lo, hi = m.disk_gain
    if math.isfinite(m.disk_alpha) and lo > 0 and math.isfinite(hi):
        # the critical disk of the symmetric disk margin: real-axis points -1/lo, -1/hi
        c, r = -0.5 * (1 / lo + 1 / hi), 0.5 * (1 / lo - 1 / hi)
        ax.add_patch(pyplot().Circle((c, 0), r, color="tab:orange", alpha=0.15,
                                     label=f"disk alpha {m.disk_alpha:.3g}"))
    if math.isfinite(m.w_disk):
        Ld = loop.response([m.w_disk])[0]
        ax.plot([Ld.real], [Ld.imag], "s", color="tab:orange", ms=5,
                label=f"worst disk point, {m.w_disk:.3g} rad/s")
    left = -1 - NYQUIST_VIEW
    if math.isfinite(m.k_low) and m.k_low > 0:
        left = min(left, -1.15 / m.k_low)
    left = max(left, -25.0)
    half = 0.5 * (1 + NYQUIST_VIEW - left) * 0.8
    ax.set_xlim(left, 1 + NYQUIST_VIEW - 1.0)
    ax.set_ylim(-half, half)
    ax.set_aspect("equal")
    ax.axhline(0, color="0.8", lw=0.6)
    ax.axvline(0, color="0.8", lw=0.6)
    ax.set_xlabel("Re L")
    ax.set_ylabel("Im L")
    ax.legend(fontsize=7, loc="upper right")
    ax.grid(True, alpha=0.3)


def plot_margins(result: ControllerMargins, path: str | Path) -> None:
    """Bode (magnitude, phase) and Nyquist of ``L`` with the margins marked.

    Parameters
    ----------
    result
        One controller on one loop variant.
    path
        The PNG to write (atomically).
    """
    plt = pyplot()
    m, loop = result.margins, result.loop
    w = frequency_grid(loop, 2000)
    if loop.dt is not None:   # at pi / T, L is real: its phase flips on rounding
        w = w[w < 0.999 * w[-1]]
    L = loop.response(w)
    fig = plt.figure(figsize=(13, 6.5))
    grid = fig.add_gridspec(2, 2, width_ratios=[1.35, 1])
    ax_mag, ax_ph = fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[1, 0])
    ax_ph.sharex(ax_mag)
    _bode(ax_mag, ax_ph, w, L, m)
    _nyquist(fig.add_subplot(grid[:, 1]), loop, L, m)
    T = "" if loop.dt is None else f", T = {1e3 * loop.dt:.3g} ms"
    kink = " (origin on a ReLU kink)" if result.linearization.kink else ""
    fig.suptitle(f"{result.name}: loop broken at the plant input, {loop.variant}{T}{kink}\n"
                 f"gain x({_fmt(m.k_low)}, {_fmt(m.k_high)}), PM {m.pm_deg:.1f} deg, "
                 f"delay {1e3 * m.delay_s:.3g} ms, disk alpha {m.disk_alpha:.3g} "
                 f"(gain x[{_fmt(m.disk_gain[0])}, {_fmt(m.disk_gain[1])}], "
                 f"phase +/-{m.disk_phase_deg:.1f} deg)", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
