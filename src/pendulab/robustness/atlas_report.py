"""The atlas's files: ``atlas.csv``, ``atlas.md``, ``atlas.json`` and the tornado charts.

``atlas.csv`` has one row per controller and knob: ``controller, knob, direction, kind,
unit, status, breaking_value, successes, runs, ci_low, ci_high, last_ok, plausible,
plausible_successes, breaks_at_plausible, search_end`` (values in the knob's reported
unit: relative changes for parameters, the rate in Hz). ``tornado-<controller>.png``
draws, per knob, how far the controller goes before it breaks relative to the plausible
size (the *margin factor* ``(v_break - v_0) / (v_plausible - v_0)``; below 1 it breaks
inside the plausible range), parameters down to the left and up to the right;
``tornado.png`` puts the controllers side by side.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np

from pendulab._internal.figures import pyplot, save_figure
from pendulab._internal.io import atomic_write_text
from pendulab.evaluate.metrics import ALPHA_BOUND, X_BOUND
from pendulab.robustness.atlas import Atlas, AtlasRow

__all__ = ["CSV_COLUMNS", "atlas_csv", "atlas_json", "atlas_markdown", "margin_factor",
           "write_atlas"]

CSV_COLUMNS = ("controller", "knob", "direction", "kind", "unit", "status", "breaking_value",
               "successes", "runs", "ci_low", "ci_high", "last_ok", "plausible",
               "plausible_successes", "breaks_at_plausible", "search_end")
#: Margin factors drawn beyond this are clipped (and marked).
_FACTOR_MAX = 1e3


def _row(r: AtlasRow) -> dict:
    k = r.knob
    return {"controller": r.controller, "knob": k.name, "direction": k.direction,
            "kind": k.kind, "unit": k.shown_unit, "status": r.status,
            "breaking_value": k.shown(r.value) if r.status != "not broken" else math.nan,
            "successes": r.successes, "runs": r.runs, "ci_low": r.ci[0], "ci_high": r.ci[1],
            "last_ok": k.shown(r.last_ok) if math.isfinite(r.last_ok) else math.nan,
            "plausible": k.shown(r.plausible), "plausible_successes": r.plausible_successes,
            "breaks_at_plausible": r.breaks_at_plausible, "search_end": k.shown(k.end)}


def margin_factor(r: AtlasRow) -> float:
    """``(v_break - v_0) / (v_plausible - v_0)`` (in the searched unit); for a knob not
    broken within the range, the search end's factor (a lower bound); inf when the table
    allows no change, 0 when broken at nominal."""
    k = r.knob
    if r.status == "broken at nominal":
        return 0.0
    span = r.plausible - k.start
    if span == 0:
        return math.inf
    return ((k.end if r.status == "not broken" else r.value) - k.start) / span


def atlas_csv(atlas: Atlas) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, CSV_COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in atlas.rows:
        w.writerow({c: (f"{v:.6g}" if isinstance(v, float) else v)
                    for c, v in _row(r).items()})
    return buf.getvalue()


def atlas_json(atlas: Atlas) -> str:
    def clean(v):
        return None if isinstance(v, float) and not math.isfinite(v) else v

    data = {"settings": atlas.settings,
            "rows": [{c: clean(v) for c, v in _row(r).items()} for r in atlas.rows],
            "joint_worst_case": [{"controller": j.controller, "corner": j.corner,
                                  "successes": j.successes, "runs": j.runs,
                                  "ci": list(j.ci), "breaks": j.breaks,
                                  "corners": j.corners, "screened": j.screened}
                                 for j in atlas.joint],
            "largest_tap": [{"controller": t.controller, "angle_deg": clean(t.angle_deg),
                             "peak_deg": clean(t.peak_deg), "broken_deg": clean(t.broken_deg),
                             "runs": t.runs} for t in atlas.taps]}
    return json.dumps(data, indent=1) + "\n"


def _fmt(v: float) -> str:
    return "-" if not math.isfinite(v) else f"{v:.3g}"


def _show(r: AtlasRow, v: float) -> str:
    """A reported value with its unit: parameters as a signed percentage."""
    if not math.isfinite(v):
        return "-"
    if r.knob.kind == "parameter":
        return f"{100 * v:+.3g} %"
    return f"{v:.3g} {r.knob.shown_unit}"


def criterion_label(atlas: Atlas) -> str:
    """The atlas's success criterion in a few words (the command's summary line)."""
    sa = atlas.config.safety
    if atlas.settings["success"] == "criterion":
        return f"success criterion |x| <= {X_BOUND:g} m, |alpha| <= {ALPHA_BOUND:g} rad"
    return (f"the protocol's watchdog |x| <= {sa.x_limit:g} m, |alpha| <= "
            f"{math.degrees(sa.alpha_limit):.0f} deg")


def success_text(atlas: Atlas) -> str:
    """The criterion the atlas's rows are judged by, in words (the largest tap has its own,
    :func:`tap_text`)."""
    s, sa = atlas.settings, atlas.config.safety
    judged = (f"a point breaks where fewer than {100 * s['level']:.0f} % of its "
              f"{s['runs']} runs succeed")
    if s["success"] == "criterion":
        return (f"Success criterion: the paper's, as `pendulab evaluate` judges it (|x| <= "
                f"{X_BOUND:g} m and |alpha| <= {ALPHA_BOUND:g} rad throughout 20 s, from "
                f"the evaluation's starts); {judged}.")
    return (f"Success criterion: surviving the {s['preset']} protocol, judged by the "
            f"virtual lab's watchdog (|x| <= {sa.x_limit:g} m, |alpha| <= "
            f"{math.degrees(sa.alpha_limit):.0f} deg); {judged}.")


def tap_text(atlas: Atlas) -> str:
    """How the largest tap is judged: its own protocol and criterion."""
    sa = atlas.config.safety
    return (f"One counter-clockwise energy-calibrated tap at mid-run, added to the "
            f"{atlas.settings['preset']} protocol; judged by the virtual lab's watchdog "
            f"(|x| <= {sa.x_limit:g} m, |alpha| <= {math.degrees(sa.alpha_limit):.0f} deg) "
            "with every run surviving, not by the success criterion of the table above. "
            "The search brackets the answer: at least the largest tap that survived, less "
            "than the first that failed ('at least' where none failed up to the search's "
            "end).")


def tap_bracket(largest: float | None, first_failing: float | None) -> str:
    """A largest survivable tap as its search's bracket (deg): ``14 to 14.6`` (the largest
    that survived, the first that failed), ``at least 60`` where none failed up to the
    search's end, ``-`` where none was measured; the atlas's and the comparison's.

    >>> tap_bracket(14.0, 14.62), tap_bracket(60.0, float("nan")), tap_bracket(None, None)
    ('14 to 14.6', 'at least 60', '-')
    """
    if largest is None or not math.isfinite(largest):
        return "-"
    if first_failing is None or not math.isfinite(first_failing):
        return f"at least {largest:.3g}"
    return f"{largest:.3g} to {first_failing:.3g}"


def atlas_markdown(atlas: Atlas) -> str:
    s = atlas.settings
    lines = [f"# Mismatch atlas ({s['success']} success, level {s['level']:g}, {s['runs']} "
             f"runs per point, preset {s['preset']})", "", success_text(atlas), "",
             "| controller | knob | status | breaking value | k/n there (95 % CI) | "
             "plausible | k/n at plausible | breaks at plausible |",
             "|---|---|---|---:|---|---:|---|---|"]
    for r in atlas.rows:
        d = _row(r)
        value = (f"beyond {_show(r, d['search_end'])}" if r.status == "not broken"
                 else _show(r, d["breaking_value"]))
        lines.append(f"| {r.controller} | {r.knob.label} | {r.status} | "
                     f"{value} | {r.successes}/{r.runs} "
                     f"({r.ci[0]:.2f}-{r.ci[1]:.2f}) | {_show(r, d['plausible'])} | "
                     f"{r.plausible_successes}/{r.runs} | "
                     f"{'**yes**' if r.breaks_at_plausible else 'no'} |")
    if atlas.joint:
        searched = any(j.screened and j.screened < j.corners for j in atlas.joint)
        lines += ["", "## Joint worst case in the plausible box (corners, screened with the "
                  "criterion)", "",
                  *(["Too many corners to screen each: a local search from the all-low, "
                     "all-high and two random corners, each moving to its worst single-"
                     "parameter neighbour while that is worse. It finds the worst corner "
                     "where each parameter moves success one way whatever the others do; "
                     "otherwise the worst corner it met.", ""] if searched else []),
                  "| controller | corners | screened | worst corner | k/n | breaks |",
                  "|---|---:|---:|---|---|---|"]
        for j in atlas.joint:
            corner = ", ".join(f"{k} {v:+.3g}" for k, v in j.corner.items())
            lines.append(f"| {j.controller} | {j.corners} | {j.screened or j.corners} | "
                         f"{corner} | {j.successes}/{j.runs} "
                         f"({j.ci[0]:.2f}-{j.ci[1]:.2f}) | {'**yes**' if j.breaks else 'no'} |")
    if atlas.taps:
        lines += ["", "## Largest tap every protocol run survives (watchdog)", "",
                  tap_text(atlas), "",
                  "| controller | largest tap (energy, deg) | survived (deg) | peak deflection "
                  "there (deg) | first failing (deg) |", "|---|---|---:|---:|---:|"]
        for t in atlas.taps:
            lines.append(f"| {t.controller} | {tap_bracket(t.angle_deg, t.broken_deg)} | "
                         f"{_fmt(t.angle_deg)} | "
                         f"{_fmt(t.peak_deg)} | {_fmt(t.broken_deg)} |")
    return "\n".join(lines) + "\n"


def _draw(ax, rows: list[AtlasRow], labels: list[str], offset: float, height: float,
          color: str, name: str | None) -> None:
    for j, lab in enumerate(labels):
        for r in rows:
            if (r.knob.name if r.knob.kind == "parameter" else r.knob.label) != lab:
                continue
            f = margin_factor(r)
            side = -1.0 if r.knob.kind == "parameter" and r.knob.direction == "-" else 1.0
            length = math.log10(min(max(f, 1e-3), _FACTOR_MAX)) if f > 0 else -3.0
            lower = r.status == "not broken" or not math.isfinite(f)
            ax.barh(j + offset, side * (length + 3.0), left=0.0, height=height,
                    color=color, alpha=0.35 if lower else 0.85, hatch="//" if lower else None,
                    edgecolor=color, label=name)
            if r.status == "broken at nominal":
                ax.plot([0.15 * side], [j + offset], marker="x", color=color, ms=7, mew=2)
            elif r.status == "broken":
                ax.text(side * (length + 3.0) + 0.1 * side, j + offset,
                        _show(r, _row(r)["breaking_value"]), fontsize=6,
                        va="center", ha="left" if side > 0 else "right")
            name = None


def _tornado(ax, atlas: Atlas, controllers: list[str]) -> None:
    rows = [r for r in atlas.rows if r.controller in controllers]
    labels = []
    for r in rows:
        lab = r.knob.name if r.knob.kind == "parameter" else r.knob.label
        if lab not in labels:
            labels.append(lab)
    # a knob whose plausible change is zero has no factor to draw: named below the axis
    unscaled = [lab for lab in labels if all(r.plausible == r.knob.start for r in rows
                                             if lab in (r.knob.name, r.knob.label))]
    labels = [lab for lab in labels if lab not in unscaled]
    # the order of the fragility ranks (pendulab reproduce's table): the smallest breaking
    # factor over the drawn controllers first, a knob not broken in its range last
    # (its drawn factor is only a lower bound), ties by name; drawn from the top down
    worst = {lab: min((margin_factor(r) if r.status != "not broken" else math.inf
                       for r in rows if lab in (r.knob.name, r.knob.label)),
                      default=math.inf) for lab in labels}
    labels.sort(key=lambda lab: (worst[lab], lab), reverse=True)
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple"]
    h = 0.8 / len(controllers)
    for i, name in enumerate(controllers):
        _draw(ax, [r for r in rows if r.controller == name], labels,
              (i - (len(controllers) - 1) / 2) * h, h, colors[i % len(colors)],
              name if len(controllers) > 1 else None)
    ax.set_yticks(range(len(labels)), labels)
    ticks = np.arange(-6, 7)
    ax.set_xticks(ticks, [f"{10.0 ** (abs(t) - 3):g}" for t in ticks], fontsize=7)
    for x in (-3, 3):
        ax.axvline(x, color="tab:red", ls="--", lw=1)
    ax.axvline(0, color="black", lw=0.8)
    ax.set_xlim(-7.2, 7.2)
    ax.set_xlabel("margin factor: breaking change / plausible change (log; red: = 1)\n"
                  "<- parameter down | parameter up, imperfections ->  (hatched: not "
                  "broken in the range, at least this; x: broken at nominal)" +
                  (f"\nnot drawn (no plausible change to compare with; see atlas.md): "
                   f"{', '.join(unscaled)}" if unscaled else ""))


def write_atlas(atlas: Atlas, out: str | Path) -> list[Path]:
    """Write every file into ``out`` (atomically); returns their paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "atlas.csv", out / "atlas.md", out / "atlas.json"]
    atomic_write_text(paths[0], atlas_csv(atlas))
    atomic_write_text(paths[1], atlas_markdown(atlas))
    atomic_write_text(paths[2], atlas_json(atlas))
    plt = pyplot()
    names = list(dict.fromkeys(r.controller for r in atlas.rows))
    n_knobs = len({r.knob.name if r.knob.kind == "parameter" else r.knob.label
                   for r in atlas.rows})
    for name in [*names, None]:
        ctrls = names if name is None else [name]
        fig, ax = plt.subplots(figsize=(8, 1.0 + 0.28 * n_knobs * (1 + 0.3 * (len(ctrls) - 1))))
        _tornado(ax, atlas, ctrls)
        ax.set_title(f"mismatch atlas: {'all controllers' if name is None else name} "
                     f"({atlas.settings['success']}, level {atlas.settings['level']:g})")
        if name is None and len(ctrls) > 1:
            ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
        path = out / ("tornado.png" if name is None else f"tornado-{_safe(name)}.png")
        save_figure(fig, path)
        plt.close(fig)
        paths.append(path)
    return paths


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
