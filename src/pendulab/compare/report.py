"""The comparison's outputs: ``results.json``, ``results.csv``, ``report.md`` and the
figures (``aggregate.png``, ``taps.png``, ``recovery.png``).

``results.csv`` has one row per unit (recipe, model, seed, training, every metric);
``results.json`` holds the settings, every unit, the aggregate table (IQM and its 95 %
stratified-bootstrap interval per recipe and metric, over all models and per model), the
probability of improvement of every recipe over every other, and the tap bound;
``report.md`` the tables a reader needs and the figures.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pendulab._internal.figures import pyplot, save_figure
from pendulab._internal.io import atomic_write_text
from pendulab.compare.result import CompareResult, plain
from pendulab.params import DEFAULTS
from pendulab.robustness.atlas_report import tap_bracket
from pendulab.virtual_lab.config import parse_taps

__all__ = ["KEY_METRICS", "LABELS", "csv_text", "markdown", "write_report"]

#: Metric -> its label in tables and figures.
LABELS = {
    "reached_threshold": "reached threshold", "train_wall_s": "training wall time (s)",
    "energy_survived": "+/-14 deg taps, energy: survived",
    "closed_survived": "+/-14 deg taps, closed-loop: survived",
    "energy_largest_tap_deg": "largest tap, energy (deg)",
    "closed_largest_tap_deg": "largest tap, closed-loop (deg)",
    "energy_recovery_ccw_s": "recovery ccw, energy (s)",
    "energy_recovery_cw_s": "recovery cw, energy (s)",
    "closed_recovery_ccw_s": "recovery ccw, closed-loop (s)",
    "closed_recovery_cw_s": "recovery cw, closed-loop (s)",
    "margin_disk": "disk margin (rig loop)", "margin_delay_ms": "delay margin (ms)",
    "margin_pm_deg": "phase margin (deg)", "atlas_breaks_plausible":
    "atlas: knobs broken at plausible size", "atlas_joint_breaks": "atlas: joint worst breaks",
    "interventions_free": "filter interventions, no taps (share of samples)",
    "interventions_energy": "filter interventions, energy taps (share of samples)",
}
#: The metrics of the figure and of the probability-of-improvement table.
KEY_METRICS = ("eval_lab", "eval_lti", "energy_survived", "closed_survived",
               "energy_largest_tap_deg", "closed_largest_tap_deg")
_UNIT_COLUMNS = ("unit", "recipe", "model", "seed", "kind", "reached_threshold",
                 "wall_time_s", "episodes", "policy", "judge_wall_s")


def _label(metric: str) -> str:
    if metric.startswith("eval_"):
        return f"success on {metric[5:]}"
    return LABELS.get(metric, metric)


def _f(v: Any, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def _est(e: dict[str, Any]) -> str:
    """``IQM [low, high]``, with ``(n = k)`` where values were missing."""
    if e["n"] == 0:
        return "-"
    text = _f(e["iqm"]) if e["low"] == e["high"] else (
        f"{_f(e['iqm'])} [{_f(e['low'])}, {_f(e['high'])}]")
    return text + (f" (n = {e['n']})" if e.get("missing") else "")


# -- results.csv -----------------------------------------------------------------------------
def csv_text(result: CompareResult) -> str:
    """One row per unit: its columns, then every metric (NaN empty); a metric that is
    also a unit column (``reached_threshold``) is written once, as the unit's."""
    metrics = [k for k in result.aggregate["metrics"] if k not in _UNIT_COLUMNS]
    extra = sorted({k for u in result.units for k, v in u["metrics"].items()
                    if k not in metrics and k not in _UNIT_COLUMNS
                    and isinstance(v, int | float)})
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([*_UNIT_COLUMNS, *metrics, *extra])
    for u in result.units:
        m = u["metrics"]
        w.writerow([_csv(u.get(c)) for c in _UNIT_COLUMNS]
                   + [_csv(m.get(k)) for k in [*metrics, *extra]])
    return buf.getvalue()


def _csv(v: Any) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    return repr(v) if isinstance(v, float) else str(v)


# -- report.md -------------------------------------------------------------------------------
def _table(result: CompareResult, metrics: Sequence[str]) -> list[str]:
    agg = result.aggregate
    lines = ["| recipe | " + " | ".join(_label(m) for m in metrics) + " |",
             "|---" * (len(metrics) + 1) + "|"]
    for r in agg["recipes"]:
        cells = [_est(agg["table"][r][m]["all"]) for m in metrics]
        lines.append(f"| {r} | " + " | ".join(cells) + " |")
    return lines


def _poi_lines(result: CompareResult) -> list[str]:
    agg = result.aggregate
    recipes = agg["recipes"]
    if len(recipes) < 2:
        return ["(one recipe: nothing to compare)"]
    base = "paper" if "paper" in recipes else recipes[0]
    metrics = [m for m in KEY_METRICS if m in agg["metrics"]]
    lines = [f"P(recipe better than {base}) with its 95 % stratified-bootstrap interval "
             "(0.5: no difference; a deterministic recipe is one score per model).", "",
             "| recipe | " + " | ".join(_label(m) for m in metrics) + " |",
             "|---" * (len(metrics) + 1) + "|"]
    for r in recipes:
        if r == base:
            continue
        cells = []
        for m in metrics:
            p = agg["poi"][m][f"{r} > {base}"]
            cells.append("-" if not p["strata"] else
                         f"{p['p']:.2f} [{p['low']:.2f}, {p['high']:.2f}]")
        lines.append(f"| {r} | " + " | ".join(cells) + " |")
    return lines


def _bound_lines(result: CompareResult) -> list[str]:
    b = result.bound
    if not b.get("available"):
        why = "; ".join(b.get("notes", [])) or "not computed"
        return [f"The tap bound is not available in this run ({why})."]
    return [
        "What any controller could do (trajectory optimisation over admissible voltages "
        "on the nominal lab model, `pendulab.robustness.tap_bound`):", "",
        f"- largest survivable push, as its energy-calibrated angle: "
        f"{_f(b.get('bound_energy_deg'))} deg",
        f"- largest deflection some controller still recovers (closed-loop calibration): "
        f"{_f(b.get('bound_closed_deg'))} deg",
        f"- least cart travel to survive a tap deflecting the pendulum by "
        f"{_f(b.get('angle_deg'))} deg: {_f(b.get('bound_travel_m'))} m (watchdog "
        f"{_f(b.get('x_limit_m'))} m)", "",
        "Every recipe's largest survivable tap against it (IQM over seeds, and the best "
        "controller's bracket: its largest survived tap is a lower bound):", "",
        "| recipe | energy (deg) | best | of the bound | closed-loop (deg) | best | of the "
        "bound |", "|---|---|---|---|---|---|---|",
        *(_against_bound(result, r) for r in result.aggregate["recipes"])]


def _against_bound(result: CompareResult, recipe: str) -> str:
    """One recipe's row of the bound table: IQM, the best controller's bracket and the
    share of the bound it reaches at least, per calibration."""
    b, cells = result.bound, []
    for cal in ("energy", "closed"):
        m = f"{cal}_largest_tap_deg"
        units = [u["metrics"] for u in result.units if u["recipe"] == recipe
                 and u["metrics"].get(m) is not None and math.isfinite(u["metrics"][m])]
        best = max(units, key=lambda u: u[m], default=None)
        bound = b.get(f"bound_{cal}_deg")
        frac = best[m] / bound if bound and best is not None else math.nan
        cells += [_est(result.aggregate["table"][recipe][m]["all"]),
                  "-" if best is None else tap_bracket(
                      best[m], best.get(f"{cal}_first_failing_tap_deg")),
                  "-" if math.isnan(frac) else f"at least {100 * frac:.0f} %"]
    return f"| {recipe} | " + " | ".join(cells) + " |"


def _tap_criterion(result: CompareResult) -> list[str]:
    """The one definition of the largest survivable tap, as every table here uses it."""
    return [f"Survival is judged by the virtual lab's watchdog (`{result.config.settings.preset}`"
            " preset), every run of the protocol. The largest survivable tap is the largest "
            "size theta at which every run of the protocol, its taps set to +/-theta (signs "
            "and times kept), survives; its search brackets it, so a value is a lower bound "
            "('14 to 14.6': survived at 14, failed at 14.6; 'at least': none failed up to "
            "the search's end). `pendulab atlas` uses the same criterion for its largest "
            "tap, on its own protocol (one tap at mid-run).", ""]


def _unit_lines(result: CompareResult) -> list[str]:
    cols = ("reached_threshold", "train_wall_s", "eval_lab", "eval_lti", "energy_survived",
            "energy_recovery_ccw_s", "energy_recovery_cw_s", "closed_survived",
            "energy_largest_tap_deg", "closed_largest_tap_deg", "margin_disk",
            "atlas_breaks_plausible")
    lines = ["| unit | " + " | ".join(_label(c) for c in cols) + " |",
             "|---" * (len(cols) + 1) + "|"]
    for u in result.units:
        m = u["metrics"]
        lines.append(f"| {u['unit']} | " + " | ".join(
            tap_bracket(m.get(c), m.get(c.replace("largest", "first_failing")))
            if c.endswith("largest_tap_deg") else _f(m.get(c)) for c in cols) + " |")
    return lines


def _plant_sentence(params: dict[str, float]) -> str:
    """The nominal plant where it is not the paper's table (``""`` on the table).

    >>> _plant_sentence({"B_c": 4.2})
    "Nominal plant: the paper's table with B_c = 4.2 (paper 5.4). "
    """
    if not params:
        return ""
    values = ", ".join(f"{n} = {v:.6g} (paper {DEFAULTS[n]:g})" for n, v in params.items())
    return f"Nominal plant: the paper's table with {values}. "


def markdown(result: CompareResult, figures: Sequence[str]) -> str:
    """``report.md``: settings, the aggregate tables, the probability of improvement,
    the tap bound against the largest taps, every unit, notes."""
    cfg, s = result.config, result.config.settings
    files = ("Policy files judged as they are: " + ", ".join(
        f"{n} (`{p}`)" for n, p in cfg.policies) + ". ") if cfg.policies else ""
    lines = ["# Comparison of training recipes", "",
             files +
             f"Recipes {', '.join(cfg.recipes) or 'none'}; trained on "
             f"{', '.join(cfg.models)}; seeds "
             f"{', '.join(map(str, cfg.seeds))}{' (quick settings)' if cfg.quick else ''}; "
             f"evaluated on {', '.join(cfg.eval_models)} ({s.eval_episodes} starts); "
             f"virtual lab `{s.preset}` with taps `{s.taps}` in both calibrations. "
             f"{_plant_sentence(cfg.params)}"
             f"Wall time of this session: {result.wall_time_s:.0f} s.", "",
             "Each cell: interquartile mean over seeds (all models pooled, strata = models) "
             "[95 % stratified-bootstrap interval]; survival is the fraction of the "
             "protocol's runs.", "", "## Training and cross-evaluation", ""]
    lines += _table(result, ["reached_threshold", "train_wall_s",
                             *(f"eval_{m}" for m in cfg.eval_models)])
    lines += ["", "## The virtual lab's tap protocol", "", *_tap_criterion(result)]
    lines += _table(result, [f"{c}_{k}" for c in ("energy", "closed") for k in (
        "survived", "recovery_ccw_s", "recovery_cw_s", "largest_tap_deg")])
    lines += ["", "## Margins and the mismatch atlas", ""]
    lines += _table(result, ["margin_disk", "margin_delay_ms", "margin_pm_deg",
                             "atlas_breaks_plausible", "atlas_joint_breaks"])
    lines += ["", "## Probability of improvement", "", *_poi_lines(result)]
    lines += ["", "## The tap bound", "", *_bound_lines(result)]
    lines += ["", "## Every controller", "", *_unit_lines(result), ""]
    lines += [f"![{f}]({f})" for f in figures]
    notes = [*result.skipped, *(f"{u['unit']}: {n}" for u in result.units
                                for n in u["metrics"].get("notes") or [])]
    if notes:
        lines += ["", "## Notes", "", *(f"- {n}" for n in notes)]
    return "\n".join(lines) + "\n"


# -- figures ---------------------------------------------------------------------------------
def _colors(recipes: Sequence[str]) -> dict[str, Any]:
    cmap = pyplot().get_cmap("tab10")
    return {r: cmap(i % 10) for i, r in enumerate(recipes)}


def _plot_aggregate(result: CompareResult, path: Path) -> None:
    """One panel per key metric: each unit a dot, the IQM and its interval a bar."""
    plt = pyplot()
    agg = result.aggregate
    recipes, metrics = agg["recipes"], [m for m in KEY_METRICS if m in agg["metrics"]]
    color = _colors(recipes)
    fig, axes = plt.subplots(1, len(metrics), figsize=(2.6 * len(metrics), 0.5 * len(
        recipes) + 1.6), sharey=True, squeeze=False)
    for ax, m in zip(axes[0], metrics, strict=True):
        for i, r in enumerate(recipes):
            e = agg["table"][r][m]["all"]
            vals = [u["metrics"].get(m) for u in result.units if u["recipe"] == r]
            vals = np.asarray([v for v in vals if v is not None], float)
            jitter = np.linspace(-0.15, 0.15, len(vals)) if len(vals) > 1 else np.zeros(
                len(vals))
            ax.scatter(vals, i + jitter, s=9, color=color[r], alpha=0.45, lw=0)
            if e["n"]:
                ax.plot([e["low"], e["high"]], [i, i], color=color[r], lw=5, alpha=0.6,
                        solid_capstyle="butt")
                ax.plot([e["iqm"]], [i], "|", color="k", ms=12, mew=2)
        if m.startswith("eval_") or m.endswith("_survived"):
            ax.set_xlim(-0.05, 1.05)         # fractions: the whole range
        ax.set_title(_label(m), fontsize=8)
        ax.grid(axis="x", alpha=0.3)
    axes[0][0].set_yticks(range(len(recipes)), recipes)
    axes[0][0].invert_yaxis()
    fig.suptitle("IQM over seeds (black) with 95 % stratified-bootstrap interval; dots: "
                 "controllers", fontsize=9, y=1.0 + 0.35 / (0.5 * len(recipes) + 1.6))
    save_figure(fig, path)
    plt.close(fig)


def _plot_taps(result: CompareResult, path: Path) -> None:
    """Largest survivable tap, energy against closed-loop calibration, with the bound."""
    plt = pyplot()
    recipes = result.aggregate["recipes"]
    color = _colors(recipes)
    fig, ax = plt.subplots(figsize=(5.2, 4.2))
    for r in recipes:
        pts = [(u["metrics"].get("energy_largest_tap_deg"),
                u["metrics"].get("closed_largest_tap_deg"))
               for u in result.units if u["recipe"] == r]
        pts = np.asarray([p for p in pts if None not in p], float).reshape(-1, 2)
        ax.scatter(pts[:, 0], pts[:, 1], color=color[r], label=r, s=22, alpha=0.8)
    b = result.bound
    for key, draw, ls, text in (
            ("bound_energy_deg", ax.axvline, "--", "bound, any controller (energy)"),
            ("bound_closed_deg", ax.axhline, "-.", "bound, any controller (closed-loop)")):
        v = b.get(key)
        if b.get("available") and v is not None and math.isfinite(v):
            draw(v, color="tab:red", ls=ls, lw=1, label=text)
    angle = max(abs(t.angle) for t in parse_taps(result.config.settings.taps, "taps",
                                                 "compare"))
    ax.axvline(math.degrees(angle), color="grey", ls=":", lw=1)
    ax.axhline(math.degrees(angle), color="grey", ls=":", lw=1, label="protocol's tap")
    ax.set_xlabel("largest survivable tap, energy calibration (deg)")
    ax.set_ylabel("largest survivable tap, closed-loop calibration (deg)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    save_figure(fig, path)
    plt.close(fig)


def _plot_recovery(result: CompareResult, path: Path) -> None:
    """Recovery time after counter-clockwise against clockwise taps (energy)."""
    plt = pyplot()
    recipes = result.aggregate["recipes"]
    color = _colors(recipes)
    fig, ax = plt.subplots(figsize=(4.6, 4.2))
    top = 0.0
    for r in recipes:
        pts = [(u["metrics"].get("energy_recovery_ccw_s"),
                u["metrics"].get("energy_recovery_cw_s"))
               for u in result.units if u["recipe"] == r]
        pts = np.asarray([p for p in pts if None not in p], float).reshape(-1, 2)
        pts = pts[np.isfinite(pts).all(axis=1)]
        if len(pts):
            top = max(top, float(pts.max()))
            ax.scatter(pts[:, 0], pts[:, 1], color=color[r], label=r, s=22, alpha=0.8)
    top = 1.1 * top if top > 0 else 1.0
    ax.plot([0, top], [0, top], color="grey", lw=0.8, ls="--")
    ax.set_xlim(0, top)
    ax.set_ylim(0, top)
    ax.set_xlabel("recovery after ccw taps (s)")
    ax.set_ylabel("recovery after cw taps (s)")
    ax.set_title("energy calibration; controllers that recovered", fontsize=8)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    save_figure(fig, path)
    plt.close(fig)


def write_report(result: CompareResult) -> list[Path]:
    """Write every output into the run folder; returns the paths written."""
    out = result.out_dir
    figures = {"aggregate.png": _plot_aggregate, "taps.png": _plot_taps,
               "recovery.png": _plot_recovery}
    written = []
    for name, plot in figures.items():
        plot(result, out / name)
        written.append(out / name)
    data = {"settings": result.config.to_dict(), "wall_time_s": result.wall_time_s,
            "skipped": result.skipped, "bound": result.bound, "units": result.units,
            "aggregate": result.aggregate}
    atomic_write_text(out / "results.json",
                      json.dumps(plain(data), indent=1, allow_nan=False) + "\n")
    atomic_write_text(out / "results.csv", csv_text(result))
    atomic_write_text(out / "report.md", markdown(result, list(figures)))
    return [*written, out / "results.json", out / "results.csv", out / "report.md"]
