"""The region-of-attraction figure (the paper's Figure ``fig:ROA_more_samples``): a 4 x 4
pairplot of the stable initial conditions of every system of a
:class:`~pendulab.roa.result.ROAResult`, overlaid.
:func:`pendulab.roa.outputs.write_outputs` draws it as ``roa.png``."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np

from pendulab._internal.io import atomic_write_bytes
from pendulab.roa.config import ROAConfig
from pendulab.roa.result import ROAResult
from pendulab.roa.sampling import PLOT_STREAM, seeded_rng

__all__ = ["plot_pairplot"]

_AXIS_LABELS = ("cart position $x$ [m]", r"cart velocity $\dot{x}$ [m/s]",
                r"pendulum angle $\alpha$ [rad]", r"angular velocity $\dot{\alpha}$ [rad/s]")
_METHOD_NAMES = {"uniform": "uniform Monte Carlo", "sobol": "scrambled Sobol' QMC",
                 "adaptive": "adaptive neighbourhood sampling"}


def plot_pairplot(result: ROAResult, path: str | Path, *, max_points: int = 2500,
                  title: str | None = None) -> None:
    """The paper's Figure ``fig:ROA_more_samples``: a 4 x 4 pairplot of the stable initial
    conditions, one colour per system, overlaid.

    Off the diagonal, the six planes spanned by pairs of states (both triangles, as in
    seaborn's pairplot); on the diagonal, kernel density estimates of each state. Each
    system's density is scaled by its number of stable samples (a common norm), so the
    curves compare the systems' sizes too. At most ``max_points`` points are drawn for
    the largest system; every system is thinned at that same rate (seeded), so relative
    densities stay true and the PNG stays small.
    """
    import seaborn as sns

    from pendulab._internal.figures import pyplot

    plt = pyplot()
    c = result.config
    n = result.labels.shape[1]
    counts = result.labels.sum(axis=1)
    points, rate = _thinned(result, counts, max_points)
    colors = sns.color_palette("tab10", len(c.systems))
    fig, axes = plt.subplots(4, 4, figsize=(11.5, 11), gridspec_kw={"hspace": 0.08,
                                                                     "wspace": 0.08})
    draw_order = np.argsort(-counts, kind="stable")  # largest first, smallest on top
    for i in range(4):
        for j in range(4):
            _panel(axes[i, j], i, j, c, points, colors, draw_order, sns)
    handles = [plt.Line2D([], [], ls="", marker="o", ms=6, color=colors[s],
                          label=f"{system.label}: {_legend_text(est, n)}")
               for s, (system, est) in enumerate(zip(c.systems, result.estimates,
                                                     strict=True))]
    if title is None:
        title = (f"Region of attraction: stable initial conditions "
                 f"({_METHOD_NAMES[c.method]}, {n:,} samples, {c.duration:g} s)")
    fig.suptitle(title, fontsize=12, y=0.995)
    fig.text(0.5, 0.972, _caption(c, rate), ha="center", va="top", fontsize=8.5,
             color="0.25")
    fig.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 0.945),
               ncol=1 if len(handles) > 2 else len(handles), fontsize=8.5, frameon=False)
    fig.subplots_adjust(top=0.935 - 0.018 * len(handles) if len(handles) > 2 else 0.91)
    _save_png_256(fig, path, dpi=100)
    plt.close(fig)


def _thinned(result: ROAResult, counts: np.ndarray, max_points: int
             ) -> tuple[list[np.ndarray], float]:
    """The stable points of each system, thinned at one seeded rate for all."""
    rate = min(1.0, max_points / max(1, int(counts.max(initial=0))))
    rng = seeded_rng(result.seed, PLOT_STREAM)
    points = []
    for lab in result.labels:
        idx = np.flatnonzero(lab)
        if rate < 1:
            idx = idx[rng.random(idx.size) < rate]
        points.append(result.z0[idx])
    return points, rate


def _panel(ax, i: int, j: int, c: ROAConfig, points: list[np.ndarray], colors: Any,
           draw_order: np.ndarray, sns: Any) -> None:
    """Row ``i``, column ``j``: the (state j, state i) plane, or state i's densities."""
    from matplotlib.ticker import MaxNLocator

    low, high = c.low, c.high
    ax.set_xlim(low[j], high[j])
    ax.set_ylim(low[i], high[i])  # the diagonal too: its left ticks are the row's
    ax.xaxis.set_major_locator(MaxNLocator(5, prune="both"))
    ax.yaxis.set_major_locator(MaxNLocator(5, prune="both"))
    if i != j:
        for s in draw_order:
            p = points[s]
            ax.scatter(p[:, j], p[:, i], s=1.5, alpha=1.0, lw=0, color=colors[s],
                       rasterized=True)
    else:
        _diagonal(ax, points, colors, [s.label for s in c.systems], low[i], high[i], sns)
    ax.grid(True, lw=0.5, color="0.88")
    ax.tick_params(labelsize=7)
    if i < 3:
        ax.tick_params(labelbottom=False)
    else:
        ax.set_xlabel(_AXIS_LABELS[j], fontsize=9)
    if j > 0:
        ax.tick_params(labelleft=False)
    else:
        ax.set_ylabel(_AXIS_LABELS[i], fontsize=9)


def _legend_text(est: Any, n: int) -> str:
    if est.biased:
        return f"{est.successes:,}/{n:,} stable = {100 * est.fraction:.1f} % (biased)"
    return (f"{est.successes:,}/{n:,} stable = {100 * est.fraction:.2f} % "
            f"[{100 * est.ci_low:.2f}, {100 * est.ci_high:.2f}]")


def _caption(c: ROAConfig, rate: float) -> str:
    crit = (f"success: |x| ≤ {c.x_limit:g} m at every step and |α| < {c.alpha_limit:g} rad "
            f"in the final {c.final_window:g} s; "
            + (f"fraction of the box with {100 * c.confidence:g} % "
               f"{'Clopper-Pearson' if c.interval == 'clopper-pearson' else 'Wilson'} interval"
               if c.method != "adaptive" else
               "fractions of the adaptive samples (biased, not volume fractions)"))
    crit += "\noff the diagonal: the six planes of pairs of states; on it: kernel density "
    crit += "estimates (common norm: areas compare the systems)"
    if rate < 1:
        crit += f"; points thinned to {100 * rate:.2g} %"
    return crit


def _save_png_256(fig, path: str | Path, dpi: int) -> None:
    """Save as a 256-colour PNG: thousands of scattered points compress badly in RGBA
    (~0.8 MB), while the figure has only a few real colours (~0.2 MB quantized)."""
    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight", facecolor="white")
    buf.seek(0)
    with Image.open(buf) as im:
        small = im.convert("RGB").quantize(colors=256, method=Image.Quantize.FASTOCTREE,
                                           dither=Image.Dither.NONE)
    out = io.BytesIO()
    small.save(out, format="PNG", optimize=True)
    atomic_write_bytes(path, out.getvalue())


def _diagonal(ax, points, colors, labels, lo, hi, sns) -> None:
    """KDE of one state per system on a twin axis (the row's scale stays on the left)."""
    import pandas as pd

    twin = ax.twinx()
    twin.set_yticks([])
    col = ax.get_subplotspec().colspan.start
    keep = [s for s, p in enumerate(points) if len(p) >= 2 and np.ptp(p[:, col]) > 0]
    if not keep:  # a density needs spread; the legend still counts the points
        ax.text(0.5, 0.5, "no stable\nsamples", ha="center", va="center",
                transform=ax.transAxes, fontsize=8, color="0.4")
        return
    df = pd.DataFrame({"v": np.concatenate([points[s][:, col] for s in keep]),
                       "system": np.repeat([labels[s] for s in keep],
                                           [len(points[s]) for s in keep])})
    # common_norm: each curve's area is its system's share of the stable points drawn
    sns.kdeplot(data=df, x="v", hue="system", hue_order=[labels[s] for s in keep],
                palette=[colors[s] for s in keep], common_norm=True, fill=True, alpha=0.12,
                lw=1.6, clip=(lo, hi), ax=twin, legend=False, warn_singular=False)
    twin.set_ylim(bottom=0)
    twin.set_ylabel("")
    twin.set_xlabel("")
