"""The report of a cross-evaluation: ``metrics.csv``, ``metrics.md`` and the trajectory
figures of the paper's kind (one per controller on every model, and a grid)."""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pendulab._internal.budget import check_memory
from pendulab._internal.io import atomic_write_text
from pendulab._internal.validate import check_state
from pendulab.errors import PendulabError
from pendulab.evaluate.core import CSV_COLUMNS, EvalSettings, PairMetrics
from pendulab.evaluate.limits import check_duration, figure_bytes
from pendulab.simulation import Trajectory, simulate

__all__ = ["DEFAULT_X0", "metrics_csv", "metrics_markdown", "write_report"]

#: Initial state of the trajectory figures: cart centred and at rest, pendulum at rest and
#: tilted 0.05 rad (2.9 deg). That is the lab's start ("a stationary upright pendulum on a
#: cart near the centre of the rail"), inside the training box so every controller was
#: trained for it, and far enough from upright that the transient is visible. (The paper
#: does not state the initial condition of its figures.)
DEFAULT_X0: tuple[float, float, float, float] = (0.0, 0.0, 0.05, 0.0)


# -- the table ------------------------------------------------------------------------------
def _fmt(v: Any) -> str:
    if isinstance(v, bool | int | np.integer | str):
        return str(v)
    return f"{float(v):.10g}"


def metrics_csv(results: Sequence[PairMetrics]) -> str:
    """The ``metrics.csv`` text: a header and one row per pair (floats to 10 digits)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in results:
        w.writerow([_fmt(v) for v in r.as_row().values()])
    return buf.getvalue()


def _md(text: str) -> str:
    return str(text).replace("|", "\\|")


def _pct(v: float) -> str:
    return f"{100 * v:.1f}"


def _box_text(s: EvalSettings) -> str:
    lo, hi = np.asarray(s.box_low), np.asarray(s.box_high)
    if np.all(lo == lo[0]) and np.all(hi == hi[0]):
        return f"({lo[0]:g}, {hi[0]:g})^4"
    return " x ".join(f"({a:g}, {b:g})" for a, b in zip(lo, hi, strict=True))


def _table_row(r: PairMetrics) -> str:
    settle = "not settled" if math.isnan(r.settling_time) else f"{r.settling_time:.2f}"
    return (f"| {_md(r.controller)} | {_md(r.model)} | {r.successes}/{r.n} | "
            f"{_pct(r.success_rate)} [{_pct(r.ci_low)}, {_pct(r.ci_high)}] | "
            f"{r.mean_steps:.1f} / {r.n_steps} | {r.max_abs_x:.4g} | {r.rms_voltage:.3g} | "
            f"{r.voltage_tv_per_s:.4g} | {settle} | {_pct(r.settled_fraction)} % | "
            f"{r.n_diverged} |")


def _definitions(s: EvalSettings) -> list[str]:
    return [
        "Definitions (per run, over the whole horizon):",
        "",
        f"- success: |x| <= {s.x_bound:g} m and |alpha| <= {s.alpha_bound:g} rad at every "
        "step (the training bounds); CI: Clopper-Pearson (exact).",
        "- steps survived: steps before the first state outside the bounds (capped at the "
        "horizon); the training environment's episode return.",
        "- max abs x: largest |x| over the whole run (also after leaving the bounds), worst "
        "run; inf if a run diverged.",
        "- RMS V and total variation sum |V_k - V_(k-1)| / duration (chattering): mean over "
        "runs that did not diverge.",
        f"- alpha settling time: first time after which |alpha| <= {s.settle_alpha:g} rad "
        f"until the end; a run is settled if that band held for at least "
        f"{s.settle_hold:g} s at the end. Median over settled runs only; 'not settled' if "
        "none.",
        "- diverged: runs whose state became NaN or inf.",
    ]


def metrics_markdown(results: Sequence[PairMetrics], figures: Sequence[str] = ()) -> str:
    """A markdown report: the settings, the table, the definitions and the figures."""
    s = results[0].settings
    lines = [
        "# Cross-evaluation: controllers x models",
        "",
        f"{s.episodes} initial states drawn uniformly from {_box_text(s)} (x, x_dot, alpha, "
        f"alpha_dot; seed {s.seed}), the same states for every pair. Each run: "
        f"{s.duration:g} s = {s.n_steps} steps, semi-implicit Euler, h = {s.h:g} s, control "
        f"period {s.h:g} s, voltage saturated at +/-{s.voltage_limit:g} V.",
        "",
        "| controller | model | successes | success rate % [95 % CI] | mean steps survived "
        "| max abs x (m) | RMS V (V) | V total variation (V/s) | alpha settling time, "
        "median (s) | settled | diverged |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        *(_table_row(r) for r in results),
        "",
        *_definitions(s),
    ]
    if figures:
        lines += ["", "## Trajectories", ""]
        lines += [f"![{_md(f)}]({f})" for f in figures]
    return "\n".join(lines) + "\n"


# -- the figures ----------------------------------------------------------------------------
def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._") or "controller"


def _slugs(names: Sequence[str]) -> dict[str, str]:
    """name -> a file-name-safe slug, distinct for distinct names."""
    out: dict[str, str] = {}
    for c in names:
        slug, k = _slug(c), 2
        while slug in out.values():
            slug, k = f"{_slug(c)}_{k}", k + 1
        out[c] = slug
    return out


def _exit_time(tr: Trajectory, x_bound: float, alpha_bound: float) -> float | None:
    inside = (np.abs(tr.z[:, 0]) <= x_bound) & (np.abs(tr.z[:, 2]) <= alpha_bound)
    return None if inside.all() else float(tr.t[int(np.argmin(inside))])


def _plot_controller(name: str, trajs: Sequence[tuple[str, Trajectory]], s: EvalSettings,
                     x0: Sequence[float], path: Path) -> None:
    from pendulab.plotting import plot_trajectories

    labels = []
    for model, tr in trajs:
        t_out = _exit_time(tr, s.x_bound, s.alpha_bound)
        note = "stays within bounds" if t_out is None else f"leaves bounds at {t_out:.2f} s"
        labels.append(f"{model} model ({note})")
    x0s = ", ".join(f"{v:g}" for v in x0)
    plot_trajectories([tr for _, tr in trajs], labels, path,
                      title=f"controller {name} simulated on each model, z0 = ({x0s}); "
                            f"dashed: training bounds ±{s.x_bound:g} m, "
                            f"±{s.alpha_bound:g} rad",
                      x_bound=s.x_bound, alpha_bound=s.alpha_bound, angle_unit="rad",
                      voltage_limit=s.voltage_limit)


def _draw_cell(ax: Any, tr: Trajectory, r: PairMetrics, s: EvalSettings) -> None:
    from pendulab._internal.figures import bounded_ylim, draw_bounds

    ax.plot(tr.t, tr.z[:, 0], color="tab:blue", lw=1.3, label="x [m]")
    ax.plot(tr.t, tr.z[:, 2], color="tab:orange", lw=1.3, label="α [rad]")
    # Each cell has its own y-range (a diverging pair would squash the others flat); the
    # dashed bounds in every cell make the scales comparable.
    bounded_ylim(ax, [tr.z[:, 0], tr.z[:, 2]], max(s.x_bound, s.alpha_bound))
    draw_bounds(ax, s.x_bound)
    if s.alpha_bound != s.x_bound:
        draw_bounds(ax, s.alpha_bound)
    t_out = _exit_time(tr, s.x_bound, s.alpha_bound)
    if t_out is not None:
        ax.axvline(t_out, color="0.3", lw=0.8, ls=":")
    ax.set_title(f"{r.controller} on {r.model}: success {_pct(r.success_rate)} % "
                 f"[{_pct(r.ci_low)}, {_pct(r.ci_high)}]", fontsize=9)
    ax.grid(True, lw=0.4, alpha=0.6)
    ax.margins(x=0)


def _plot_grid(results: Sequence[PairMetrics], trajs: dict[tuple[str, str], Trajectory],
               s: EvalSettings, x0: Sequence[float], path: Path) -> None:
    from pendulab._internal.figures import pyplot, save_figure

    plt = pyplot()
    ctrls = list(dict.fromkeys(r.controller for r in results))
    models = list(dict.fromkeys(r.model for r in results))
    by_pair = {(r.controller, r.model): r for r in results}
    fig, axes = plt.subplots(len(ctrls), len(models), squeeze=False, sharex=True,
                             figsize=(4.8 * len(models), 2.7 * len(ctrls) + 0.5),
                             layout="constrained")
    for i, c in enumerate(ctrls):
        for j, m in enumerate(models):
            _draw_cell(axes[i, j], trajs[(c, m)], by_pair[(c, m)], s)
        axes[i, 0].set_ylabel(f"{c}\nx [m], α [rad]", fontsize=9)
    for ax in axes[-1]:
        ax.set_xlabel("time t [s]")
    axes[0, 0].legend(loc="upper right", fontsize=8, framealpha=0.85)
    x0s = ", ".join(f"{v:g}" for v in x0)
    fig.suptitle(f"Trajectories from z0 = ({x0s}); rows: controllers, columns: models\n"
                 f"dashed: training bounds, dotted: first exit; success rates [95 % CI] over "
                 f"{s.episodes} random initial states", fontsize=10)
    save_figure(fig, path)
    plt.close(fig)


def _write_figures(results: Sequence[PairMetrics], out: Path, z0: Sequence[float],
                   t_plot: float) -> list[str]:
    """Simulate every pair from ``z0`` for ``t_plot`` s and draw; return the file names."""
    s = results[0].settings
    trajs = {(r.controller, r.model): simulate(r.model, r.policy, z0, t_plot, s.params,
                                               h=s.h, voltage_limit=s.voltage_limit,
                                               check_finite=False)
             for r in results}
    figures = []
    for c, slug in _slugs(list(dict.fromkeys(r.controller for r in results))).items():
        pairs = [(r.model, trajs[(c, r.model)]) for r in results if r.controller == c]
        _plot_controller(c, pairs, s, z0, out / f"trajectories_{slug}.png")
        figures.append(f"trajectories_{slug}.png")
    _plot_grid(results, trajs, s, z0, out / "trajectories_grid.png")
    return [*figures, "trajectories_grid.png"]


def _checked(results: Sequence[PairMetrics], out: Path) -> EvalSettings:
    if not results or not all(isinstance(r, PairMetrics) for r in results):
        raise PendulabError("write_report: expected the non-empty list of PairMetrics that "
                            "evaluate() returns")
    if out.exists() and not out.is_dir():
        raise PendulabError(f"write_report: out {out} exists and is not a folder")
    s = results[0].settings
    if any(r.settings != s for r in results):
        raise PendulabError("write_report: the results come from evaluations with different "
                            "settings; report one evaluate() call at a time")
    return s


def write_report(results: Sequence[PairMetrics], out_dir: str | Path, *,
                 x0: Sequence[float] = DEFAULT_X0, plot_duration: float | None = None,
                 plots: bool = True) -> list[Path]:
    """Write ``metrics.csv``, ``metrics.md`` and the figures into ``out_dir``.

    Parameters
    ----------
    results : sequence of PairMetrics
        What one :func:`pendulab.evaluate.core.evaluate` call returned.
    out_dir : path
        The folder (created if missing). Every file is written atomically.
    x0 : 4 numbers
        Initial state of the figures (default :data:`DEFAULT_X0`).
    plot_duration : float, optional
        Seconds shown in the figures, a multiple of ``h`` (default: the evaluation's
        duration; a shorter one shows the transient larger), bounded as the duration is
        (:func:`pendulab.evaluate.limits.check_duration`).
    plots : bool
        Draw ``trajectories_<controller>.png``, one per controller, x, alpha and V on
        every model overlaid (the paper's "Control Learned with LTI Systems Simulated
        with Different Systems"), and ``trajectories_grid.png``, rows controllers,
        columns models.

    Returns
    -------
    list of Path
        The files written: ``metrics.csv``, ``metrics.md``, then the figures.
    """
    results, out = list(results), Path(out_dir)
    s = _checked(results, out)
    z0 = tuple(float(v) for v in check_state("write_report", "x0", x0))
    t_plot = s.duration if plot_duration is None else plot_duration
    steps = check_duration("write_report", "plot_duration", t_plot, s.h)
    if plots:
        check_memory("write_report", "plot_duration", t_plot,
                     figure_bytes(steps, len(results)), "lower plot_duration")
    figures = _write_figures(results, out, z0, float(t_plot)) if plots else []
    atomic_write_text(out / "metrics.csv", metrics_csv(results))
    atomic_write_text(out / "metrics.md", metrics_markdown(results, figures))
    return [out / "metrics.csv", out / "metrics.md", *(out / f for f in figures)]
