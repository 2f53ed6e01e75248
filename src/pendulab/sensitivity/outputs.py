"""The files of a global analysis: the measures, the ranking table, the bar chart of the
paper's Figure ``fig:sensitivity-l2-cost`` and a JSON summary."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pendulab._internal.io import atomic_write_text
from pendulab.errors import PendulabError
from pendulab.models import STATE_NAMES
from pendulab.params import NAMES
from pendulab.sensitivity.closed_loop import GlobalSensitivity
from pendulab.sensitivity.ranking import Ranking, rank, ranking_table
from pendulab.sensitivity.sobol import SobolTotal

__all__ = ["measures_csv", "plot_bounds", "ranking_csv", "write_outputs"]

#: Bars and markers below this are drawn at it (a log axis has no 0).
_FLOOR = 1e-12


def _draw_system(axes: Any, i: int, r: GlobalSensitivity, st: SobolTotal | None,
                 width: float, colour: str) -> None:
    m = r.measures
    x = np.arange(len(NAMES)) - 0.4 + width * (i + 0.5)
    for j, ax in enumerate(axes):
        b = np.maximum(m.bound[j], _FLOOR)
        err = np.vstack([b - np.maximum(m.ci_low[j], _FLOOR),
                         np.maximum(m.ci_high[j], _FLOOR) - b])
        ax.bar(x, b, width, color=colour, label=r.label or f"#{i}",
               yerr=np.maximum(err, 0), capsize=2, ecolor="0.3")
        if st is not None:
            ax.scatter(x, np.maximum(st.total[j], _FLOOR), marker="D", s=16,
                       facecolor="white", edgecolor="k", linewidth=0.8, zorder=3,
                       label="SALib total Sobol index" if (i == 0 and j == 0) else None)


def plot_bounds(results: Sequence[GlobalSensitivity], path: str | Path, *,
                sobol: Sequence[SobolTotal | None] | None = None) -> None:
    """The paper's Figure ``fig:sensitivity-l2-cost``: for each state's l2 norm, the
    DGSM bound ``(b - a)^2 E[(dY/dp)^2] / (pi^2 Var Y)`` of every parameter (bars,
    bootstrap interval as error bars), one colour per closed loop; SALib's total indices
    as diamonds where given. Log scale: the measures span many decades."""
    from pendulab._internal.figures import pyplot, save_figure

    if not results:
        raise PendulabError("plot_bounds: need at least one result")
    plt = pyplot()
    fig, axes = plt.subplots(4, 1, figsize=(11, 11), sharex=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    sobol = list(sobol) if sobol is not None else [None] * len(results)
    for i, (r, st) in enumerate(zip(results, sobol, strict=True)):
        _draw_system(axes, i, r, st, 0.8 / len(results), colours[i % len(colours)])
    for j, ax in enumerate(axes):
        ax.set_yscale("log")
        ax.set_ylabel(f"bound on S_tot\nl2({STATE_NAMES[j]})")
        ax.grid(axis="y", alpha=0.3)
    axes[-1].set_xticks(np.arange(len(NAMES)), NAMES)
    handles, names = axes[0].get_legend_handles_labels()
    fig.suptitle("DGSM: Sobol–Kucherenko bound (b-a)² E[(dY/dp)²] / (π² Var Y) of each "
                 "state's l2 norm, with 95 % bootstrap intervals")
    fig.legend(handles, names, ncol=min(5, len(handles)), fontsize=9, loc="upper center",
               bbox_to_anchor=(0.5, 0.965), frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    save_figure(fig, path)
    plt.close(fig)


def _csv(rows: Sequence[Sequence[Any]]) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(rows)
    return buf.getvalue()


def _e(v: float) -> str:
    return f"{v:.6e}"


def measures_csv(results: Sequence[GlobalSensitivity],
                 sobol: Sequence[SobolTotal | None]) -> str:
    """``measures.csv``: every system x state x parameter: box, nu, bound and its
    interval, SALib's total index and half-width, the rank for that state."""
    rows: list[list[str]] = [["system", "output", "parameter", "low", "high", "nu", "bound",
                              "ci_low", "ci_high", "sobol_total", "sobol_total_conf", "rank"]]
    for r, st in zip(results, sobol, strict=True):
        m = r.measures
        for j, output in enumerate(m.outputs):
            labels = rank(r, output).labels
            for k, name in enumerate(m.inputs):
                rows.append([r.label, output, name, f"{r.box.low[k]:.6g}",
                             f"{r.box.high[k]:.6g}", _e(m.nu[j, k]), _e(m.bound[j, k]),
                             _e(m.ci_low[j, k]), _e(m.ci_high[j, k]),
                             "" if st is None else _e(st.total[j, k]),
                             "" if st is None else _e(st.conf[j, k]), labels[name]])
    return _csv(rows)


def ranking_csv(rankings: Mapping[str, Ranking]) -> str:
    """``ranking.csv``: one row per parameter; rank, measure and interval per system."""
    rows: list[list[str]] = [["parameter", *(f"{c} {col}" for c in rankings
                                             for col in ("rank", "measure", "ci_low",
                                                         "ci_high"))]]
    for name in NAMES:
        row = [name]
        for rk in rankings.values():
            row += [rk.labels[name], _e(rk.measure[name]), _e(rk.ci[name][0]),
                    _e(rk.ci[name][1])]
        rows.append(row)
    return _csv(rows)


def _summary(results: Sequence[GlobalSensitivity], sobol: Sequence[SobolTotal | None],
             rankings: Mapping[str, Ranking], by: str, settings: Mapping[str, Any]) -> str:
    systems = [{"label": r.label, "samples": r.measures.n,
                "confidence": r.measures.confidence,
                "variance": dict(zip(r.measures.outputs, map(float, r.measures.variance),
                                     strict=True)),
                "structural_ties": [list(g) for g in r.ties],
                "box": r.box.as_dict(),
                "sobol_evaluations": None if st is None else st.evaluations,
                "ranking": list(rankings[r.label].order)}
               for r, st in zip(results, sobol, strict=True)]
    summary = {"settings": dict(settings), "rank_by": by, "systems": systems}
    return json.dumps(summary, indent=2) + "\n"


def write_outputs(out: str | Path, results: Sequence[GlobalSensitivity],
                  sobol: Sequence[SobolTotal | None] | None = None, *, by: str = "mean",
                  settings: Mapping[str, Any] | None = None) -> dict[str, Ranking]:
    """Write the files of a global analysis into ``out``; return the rankings.

    ``measures.csv`` (:func:`measures_csv`), ``ranking.csv`` (:func:`ranking_csv`) and
    ``ranking.md`` (the paper's table, ranked by ``by``: ``mean`` or a state), ``dgsm.png``
    (:func:`plot_bounds`) and ``summary.json`` (``settings``, variances, structural ties,
    box, order). ``results`` need distinct labels; ``sobol`` is one SALib result (or
    None) per result.
    """
    out = Path(out)
    labels = [r.label for r in results]
    if len(set(labels)) != len(labels):
        raise PendulabError(f"write_outputs: systems need distinct labels, got {labels}")
    sobol = list(sobol) if sobol is not None else [None] * len(results)
    rankings = {r.label: rank(r, by) for r in results}
    atomic_write_text(out / "measures.csv", measures_csv(results, sobol))
    atomic_write_text(out / "ranking.csv", ranking_csv(rankings))
    what = "the mean over the four states" if by == "mean" else f"l2({by})"
    atomic_write_text(out / "ranking.md",
                      f"Parameter ranking by the DGSM bound of {what} (1 = most "
                      "sensitive; a/b = tie).\n\n" + ranking_table(rankings))
    plot_bounds(results, out / "dgsm.png", sobol=sobol)
    atomic_write_text(out / "summary.json", _summary(results, sobol, rankings, by,
                                                     settings or {}))
    return rankings
