"""The report's text: markdown, one function per section (the self-contained HTML of it
is :mod:`pendulab.study.report.htmlpage`'s)."""

from __future__ import annotations

import json
import math
import re
from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from pendulab.params import NAMES
from pendulab.study.report.anomalies import anomalies
from pendulab.study.report.constraints import section_constraints
from pendulab.study.report.plant import (
    OTHER_PLANT,
    describe_plant,
    off_plant_note,
    on_paper_plant,
    plant_rows,
    stage_plant_note,
)
from pendulab.study.report.swingup import section_swingup
from pendulab.study.report.values import (
    Claim,
    dist,
    fixed,
    interval_cell,
    num,
    pct,
    seeds_word,
    table,
)

__all__ = [
    "SECTIONS",
    "figure",
    "markdown",
    "section_anomalies",
    "section_claims",
    "section_constraints",
    "section_dgsm",
    "section_environment",
    "section_errata",
    "section_evaluate",
    "section_lab",
    "section_plant",
    "section_roa",
    "section_robustness",
    "section_sensitivity",
    "section_stages",
    "section_training",
    "section_transfer",
    "slug",
    "table",
]

SECTIONS = ("Plant", "Claims", "Anomalies", "Training", "Cross-evaluation",
            "Local sensitivity", "Global sensitivity (DGSM)", "Region of attraction",
            "Virtual lab", "Robustness", "Training that transfers",
            "Constraint-aware control", "Swing-up", "Model errata", "Stages", "Environment")
#: The paper's stable fractions (adaptive sampling), beside this run's.
PAPER_ROA = {"LTI-trained on LTI": "33 %", "LTI-trained on lab": "20 %",
             "lab-trained on lab": "57 %"}

Results = Mapping[str, Any]


def slug(title: str) -> str:
    """A heading's anchor, as GitHub makes it (and :func:`to_html` gives each heading).

    >>> slug("Global sensitivity (DGSM)")
    'global-sensitivity-dgsm'
    """
    return re.sub(r"[^\w\- ]", "", title).strip().lower().replace(" ", "-")


def contents() -> list[str]:
    """The table of contents: one link per section."""
    return ["**Contents:** " + " · ".join(f"[{t}](#{slug(t)})" for t in SECTIONS) + "\n"]


def figure(path: str, caption: str) -> str:
    """A markdown image with its caption below."""
    return f"![{caption}]({path})\n\n*{caption}*\n"


# -- the sections ----------------------------------------------------------------------
def section_environment(results: Results, env: Mapping[str, Any]) -> list[str]:
    cfg = json.dumps(results.get("study_config", {}))
    rows = [["pendulab", env["pendulab"]], ["git commit", env["git_commit"] or "n/a"],
            ["python", env["python"]], ["machine", f"{env['machine']}, {env['cpus']} CPUs, "
                                                   f"{env['system']}"],
            ["created", env["created"]], ["study settings", f"`{cfg}`"]]
    rows += [[p, v or "not installed"] for p, v in env["packages"].items()]
    return ["## Environment\n", table(["what", "version or value"], rows)]


def section_plant(results: Results) -> list[str]:
    """The plant every stage ran on; when not the paper's table, every parameter beside
    the paper's and what that means for the claims (:mod:`pendulab.study.report.plant`)."""
    md = ["## Plant\n", f"The study's nominal plant: {describe_plant(results)}.\n"]
    if not on_paper_plant(results):
        md += [table(["parameter", "this study", "paper", "unit", "ratio"],
                     plant_rows(results)), OTHER_PLANT]
    note = off_plant_note(results)
    return md + ([note] if note else [])


def section_claims(cl: Sequence[Claim]) -> list[str]:
    return ["## Claims\n",
            table(["claim", "paper", "this run", "verdict"],
                  [[c.title, c.paper, c.measured, f"**{c.verdict}**: {c.reason}"]
                   for c in cl])]


def section_anomalies(results: Results) -> list[str]:
    """Where two analyses of one controller disagree, each with the likely reason
    (:mod:`pendulab.study.report.anomalies`); said plainly when none do."""
    found = anomalies(results)
    head = "## Anomalies\n"
    if not found:
        return [head, "No two analyses of the same controller contradict each other "
                     "(checked for every seed: the cross-evaluation against the region of "
                     "attraction, the virtual lab and the margins; the virtual lab against "
                     "the margins).\n"]
    return [
        head,
        f"{len(found)} disagreement{'s' if len(found) > 1 else ''} between analyses of the "
        "same controller. Read that controller's numbers in the sections below with "
        "these in mind.\n",
        table(["seed", "controller", "analyses", "what they say", "likely reason"],
              [[a.seed, a.controller, a.analyses, a.disagreement, a.likely]
               for a in found])]


def _converged(seeds: Sequence[Mapping[str, Any]]) -> str:
    """``k/n``, the seeds that did not converge named (a count, not a median of 0s and
    1s)."""
    missed = [str(r["seed"]) for r in seeds if not r["converged"]]
    return (f"{len(seeds) - len(missed)}/{len(seeds)}"
            + (f" (not: {seeds_word(missed)})" if missed else ""))


def section_training(results: Results) -> list[str]:
    tr = results["train"]["models"]
    md = ["## Training\n",
          table(["model", "seeds converged", "episodes to converge", "learning rate",
                 "wall time"],
                [[m, _converged(tr[m]["seeds"]),
                  dist(tr[m]["episodes_to_converge"], fixed(0)),
                  f"{tr[m]['learning_rate']:g}", f"{tr[m]['wall_time_s']:.1f} s"]
                 for m in ("lti", "lab")])]
    for m in ("lti", "lab"):
        md.append(figure(tr[m]["curves"], f"Learning curves, {m} model (the paper's "
                                          "training figure), one line per seed"))
    return md


def section_evaluate(results: Results) -> list[str]:
    ev = results["evaluate"]
    n_starts = next(iter(ev["rows"].values()))["n"]
    md = ["## Cross-evaluation\n",
          f"Every trained controller on both models from {n_starts} seeded starts in "
          "the training box (the same starts for every pair).\n",
          table(["controller on model", "success", "max |x| [m]", "V TV [V/s]"],
                [[k, dist(v["success_rate"]), dist(v["max_abs_x"], num),
                  dist(v["voltage_tv_per_s"], lambda x: f"{x:.3g}")]
                 for k, v in ev["summary"].items()])]
    for f in ev["figures"]:
        what = Path(f).stem.removeprefix("trajectories_")
        what = ("every controller on every model" if what == "grid" else
                f"controller {what} on both models")
        md.append(figure(f, f"Seed {ev['figure_seed']}, {what}: trajectories from x0 = "
                            f"{tuple(ev['figure_x0'])} (the paper's 'Control learned with "
                            "different systems')"))
    return md


def section_sensitivity(results: Results) -> list[str]:
    se = results["sensitivity"]
    rows = []
    for case in ("uncontrolled", "controlled_linear"):
        for pair, e in se[case]["errors"].items():
            if pair.endswith("vs forward"):
                rows.append([case.replace("_", " "), pair, num(e, ".2e")])
    t = se["timing"]["seconds"]
    return [
        "## Local sensitivity\n",
        table(["system", "methods", "relative MSE"], rows),
        table(["method", f"seconds for {se['timing']['horizon']:g} s, 12 parameters"],
              [[m, f"{s:.4g}"] for m, s in t.items()]),
        figure(se["uncontrolled"]["figures"][0], "Uncontrolled lab model: sensitivity to "
               "K_t, methods overlaid"),
        figure(se["controlled_linear"]["figures"][0], "Controlled linear system (LTI-"
               "trained controller on the LTI model): sensitivity to K_t; the naive "
               "complex step leaves the exact curves (the paper's Figure "
               "sensitivity_controlled_lin_lin_Kt)"),
        figure(se["controlled_linear"]["figures"][1], "All 12 parameters, controlled "
               "linear system"),
    ]


def section_dgsm(results: Results) -> list[str]:
    dg = results["dgsm"]
    rows = []
    for n in NAMES:
        row = [n]
        for system in ("uncontrolled", "LTI-trained", "lab-trained"):
            d = dg["summary"][system]["rank_over_seeds"][n]
            row.append(dist(d, fixed(1)).replace(" over ", " / "))
            if system in dg["paper"]:
                row.append(dg["paper"][system][n])
        rows.append(row)
    return [
        "## Global sensitivity (DGSM)\n",
        f"Sobol–Kucherenko bounds from {dg['samples']} scrambled Sobol points of the "
        f"+/-10 % box, SALib total indices from {dg['sobol_samples']} base samples. "
        "Rank over seeds: median [range] of the rank position (ties count as the "
        "mean of their positions).\n",
        table(["parameter", "uncontrolled", "LTI-trained", "LTI-trained (paper)",
               "lab-trained", "lab-trained (paper)"], rows),
        figure(dg["first"]["figure"], f"Seed {dg['first']['seed']}: DGSM bounds per "
               "state and parameter (the paper's Figure sensitivity-l2-cost)"),
    ]


def section_roa(results: Results) -> list[str]:
    ro = results["roa"]
    rows = []
    for method, systems in ro["summary"].items():
        for label, d in systems.items():
            rows.append([method + (" (biased)" if method == "adaptive" else " (unbiased)"),
                         label, dist(d),
                         PAPER_ROA.get(label, "—") if method == "adaptive" else "—"])
    md = ["## Region of attraction\n",
          table(["method", "system", "stable fraction", "paper (adaptive)"], rows)]
    first = str(ro["seeds"][0])
    for method in ro["per_seed"][first]:
        fig = ro["per_seed"][first][method].get("figure")
        if fig:
            md.append(figure(fig, f"Seed {first}, {method} sampling: stable initial "
                                  "conditions (the paper's Figure ROA_more_samples)"))
    paired = ro["per_seed"][first]["uniform"]["paired"]
    md.append(f"Seed {first}, uniform sampling: paired differences of the stable fractions "
              "(every system runs from the same samples; 95 % intervals for the "
              "difference).\n")
    md.append(table(["first", "second", "difference", "95 % interval", "larger"],
                    [[p["first"], p["second"], pct(p["difference"]),
                      f"[{pct(p['ci_low'])}, {pct(p['ci_high'])}]", p["larger"] or "tie"]
                     for p in paired]))
    return md


def _lab_rows(lb: Mapping[str, Any]) -> list[list[Any]]:
    """One row per seed, protocol and controller: runs survived, why the others stopped."""
    rows = []
    for s, entry in lb["per_seed"].items():
        for proto, byname in entry.items():
            for name, e in byname.items():
                fails = [f"{r} at {t:.1f} s" for r, t in zip(e["reasons"], e["fail_times"],
                                                               strict=True) if t is not None]
                stops = "; ".join(f"{k} x {f}" if k > 1 else f
                                  for f, k in Counter(fails).items())
                peaks = [abs(p) for run in e["tap_peaks_deg"] for p in run if p is not None]
                backs = [b for run in e.get("tap_swing_backs_deg", []) for b in run
                         if b is not None]
                rms = [v for v in e["rms_x"] if v is not None]
                rows.append([s, proto, name, f"{e['survived']}/{e['runs']}",
                             stops or "none",
                             ", ".join(num(v, ".0f") for v in e["voltage_tv_per_s"]),
                             f"{100 * max(rms):.1f}" if rms else "n/a",
                             f"{max(peaks):.1f}" if peaks else "—",
                             f"{max(backs):.1f}" if backs else "—"])
    return rows


def _tap_sentence(lb: Mapping[str, Any]) -> str:
    facts = lb["tap_facts"]
    if facts["calibration"] == "energy":
        kicks = ", ".join(f"{k:+.2f}" for k in facts["kicks_rad_s"])
        how = (f"sized by energy: each is the alpha_dot jump that would swing the hanging "
               f"pendulum out to the tap's angle, the same push for every controller "
               f"({kicks} rad/s)")
    else:
        how = ("calibrated in closed loop: per controller, the jump after which it lets "
               "the pendulum reach the tap's angle in the training simulation")
    return (f"Taps are {how}. How far the pendulum then deflects depends on the "
            "controller (the largest peak over the runs, in the tap's direction, and the "
            "largest swing back to the other side after it). A controller "
            "whose cart balances off centre (RMS x) starts each tap closer to the "
            f"{100 * lb['watchdog_x']:.0f} cm watchdog.\n")


def section_lab(results: Results) -> list[str]:
    lb = results["lab"]
    md = ["## Virtual lab\n",
          f"The {lb['preset']} preset (the rig's encoders, velocity filter, 500 Hz loop "
          f"with delay, watchdog; docs/virtual-lab.md), {lb['runs']} runs per controller "
          f"and seed: balancing runs, then runs with taps {lb['taps']}.\n",
          _tap_sentence(lb),
          table(["seed", "protocol", "controller", "survived", "stops",
                 "V TV per run [V/s]", "max RMS x [cm]", "max tap peak [deg]",
                 "max swing back [deg]"],
                _lab_rows(lb))]
    for f in lb.get("figures", []):
        md.append(figure(f, f"Virtual lab, {Path(f).parent.parent.name.split('-')[-1]} "
                            f"protocol, {Path(f).parent.name}: cart position and pendulum "
                            "angle of every run (the paper's appendix)"))
    for name, g in lb.get("gifs", {}).items():
        md.append(figure(g, f"Animation: {name}, first run with taps"))
    return md


def _missing_margins(per_seed: Mapping[str, Any], name: str) -> dict[str, str]:
    """Margin field -> why some seeds have no value for controller ``name``: an unstable
    sampled loop (no margin is defined) or no crossing (that margin is infinite)."""
    why: dict[str, list[str]] = {}
    for seed, entry in per_seed.items():
        m = entry.get(name) or {}
        for f, v in m.items():
            if f in ("stable", "variant") or v is not None:
                continue
            unstable = m.get("stable") is False
            why.setdefault(f, []).append(
                f"seed {seed}, {'loop unstable at upright' if unstable else 'infinite'}")
    return {f: "; ".join(w) for f, w in why.items()}


def section_robustness(results: Results) -> list[str]:
    rb = results["robustness"]
    ms, at = rb["margins"], rb["atlas"]
    variant = next(iter(ms["per_seed"].values()))["variant"]
    rows = []
    for name, fields in ms["summary"].items():
        why = _missing_margins(ms["per_seed"], name)
        cells = [dist(fields[f], fmt, why.get(f, "")).replace(" over ", " / ")
                 for f, fmt in (("k_low", fixed(3)), ("k_high", fixed(2)),
                                ("pm_deg", fixed(1)),
                                ("delay_s", lambda v: f"{1e3 * v:.1f} ms"),
                                ("disk_alpha", fixed(2)))]
        rows.append([name, *cells])
    # the tornado's order: the smaller breaking factor over the controllers first
    def fragility(n: str) -> tuple[float, str]:
        f = [at["factor"][c][n] for c in at["factor"]]
        return min((v for v in f if v is not None), default=math.inf), n

    ranks = [[n, *(num(at["rank"][c][n], "g") for c in at["rank"])]
             for n in sorted(NAMES, key=fragility)]
    return [
        "## Robustness\n",
        f"Linear margins of the closed loop at upright, broken at the plant input, on the "
        f"{rb['preset']} preset's sampled loop (`{variant}`; docs/robustness.md): median "
        "[range] over seeds.\n",
        table(["controller", "lower gain margin", "upper gain margin", "phase margin [deg]",
               "delay margin", "disk margin"], rows),
        f"Mismatch atlas, seed {at['seed']}, {at['runs']} starts per point, judged by the "
        "paper's success criterion (|x| <= 0.2 m, |alpha| <= 0.2 rad for 20 s; a point "
        "breaks below half its runs): the rank of each parameter by how small a change "
        "(as a multiple of its plausible uncertainty) breaks the controller, 1 = most "
        "fragile; rows in the tornado's order (the smaller factor over the controllers "
        "first, parameters no change breaks last).\n",
        table(["parameter", *at["rank"]], ranks),
        figure(at["figure"], f"Seed {at['seed']}: the mismatch atlas (margin factor per "
                             "parameter direction; red lines: the plausible size)"),
    ]


def section_transfer(results: Results) -> list[str]:
    tr = results["transfer"]
    f2, f1 = fixed(2), fixed(1)
    cells = (("energy_survived", f2), ("energy_recovery_ccw_s", f2),
             ("energy_recovery_cw_s", f2), ("energy_largest_tap_deg", f1),
             ("closed_survived", f2), ("closed_largest_tap_deg", f1), ("train_wall_s", f1),
             ("eval_lab", f2))
    rows = [[name, f"{r['survived_all_energy']}/{r['units']}",
             *(interval_cell(r[m], fmt) for m, fmt in cells)]
            for name, r in tr["per_recipe"].items()]
    b = tr["bound"]
    bound = (f"The tap bound (any voltage sequence, exact state, nominal lab model; "
             f"docs/robustness.md): no controller survives a push above "
             f"{num(b['bound_energy_deg'])} deg (energy), nor a closed-loop-calibrated tap "
             f"above {num(b['bound_closed_deg'])} deg.\n" if b.get("available")
             else "The tap bound was not available in this run.\n")
    poi = tr.get("poi_robust_over_paper")
    poi_line = ("" if not poi or poi.get("p") is None else
                f"Probability that a robust seed survives more of the protocol than a paper "
                f"seed: {poi['p']:.2f} [{num(poi['low'], '.2f')}, {num(poi['high'], '.2f')}]."
                "\n")
    md = [
        "## Training that transfers\n",
        f"Recipes {', '.join(tr['recipes'])} trained on the lab model (seeds "
        f"{', '.join(map(str, tr['seeds']))}; {'quick' if tr['quick'] else 'full'} "
        "settings of `pendulab compare`, docs/compare.md and docs/training.md), each "
        "controller through the virtual lab's quanser-ip02 protocol with +/-14 deg taps. "
        "Cells: interquartile mean over seeds [95 % stratified-bootstrap interval]. "
        "Survival is judged by the virtual lab's watchdog, every run; a largest tap is "
        "the largest size at which every run of the protocol, its taps set to that size, "
        "survives, and is a lower bound (the search's last survivor; the first failing "
        "size is in the comparison's report).\n"
        + stage_plant_note(results, "transfer"),
        table(["recipe", "seeds surviving every run (energy)", "runs survived (energy)",
               "recovery ccw [s]", "recovery cw [s]", "largest tap, energy [deg]",
               "runs survived (closed-loop)", "largest tap, closed-loop [deg]",
               "training wall time [s]", "success on lab"], rows),
        bound + poi_line,
    ]
    for name, caption in (("taps", "Largest survivable tap per controller, both "
                                   "calibrations, and the bound"),
                          ("aggregate", "The recipes' aggregates over seeds")):
        if name in tr["figures"]:
            md.append(figure(tr["figures"][name], caption))
    md.append(f"Every controller's numbers: `{tr['report_md']}`.\n")
    return md


def section_errata(errata: Mapping[str, Any]) -> list[str]:
    return [
        "## Model errata\n",
        "The paper's printed lab equations have two errors (docs/models.md, Errata); "
        "pendulab "
        "uses the Lagrangian-consistent model. Simulated side by side:\n",
        table(["case", "max |dx| [m]", "max |dalpha| [rad]"],
              [[k, num(v["max_abs_dx"]), num(v["max_abs_dalpha"])]
               for k, v in errata["cases"].items()]),
        figure(errata["figure"], "Printed vs corrected lab model"),
    ]


def section_stages(results: Results) -> list[str]:
    return ["## Stages\n",
            table(["stage", "wall time"],
                  [[k, f"{v.get('wall_s', 0):.1f} s"] for k, v in results.items()
                   if isinstance(v, Mapping) and "wall_s" in v])]


def markdown(results: Results, cl: list[Claim], env: Mapping[str, Any],
             errata: Mapping[str, Any]) -> str:
    """The report as markdown (figures as paths relative to the run directory).

    Parameters
    ----------
    results : mapping
        Stage name -> result, plus ``study_config`` (the study's settings).
    cl : list of Claim
        The claims (:func:`pendulab.study.report.claims.claims`).
    env : mapping
        The environment (:func:`pendulab.study.report.write.environment`).
    errata : mapping
        ``cases`` (name -> ``max_abs_dx``, ``max_abs_dalpha``) and ``figure``.

    Returns
    -------
    str
        One ``## `` section per entry of :data:`SECTIONS`, in that order.
    """
    md = ["# pendulab: the study of Xu & Tran, reproduced\n",
          "Each claim of the paper, the paper's number or statement, this run's "
          "measurement and a verdict. Every number below was measured in this run "
          "(`report.json` says where each one came from); numbers labelled *paper* are "
          "the paper's.\n"]
    if not on_paper_plant(results):
        md.append(f"**This study's plant is not the paper's:** {describe_plant(results)} "
                  "(see [Plant](#plant)).\n")
    md += contents()
    md += section_plant(results)
    md += section_claims(cl)
    md += section_anomalies(results)
    for section in (section_training, section_evaluate, section_sensitivity, section_dgsm,
                    section_roa, section_lab, section_robustness, section_transfer,
                    section_constraints, section_swingup):
        md += section(results)
    md += section_errata(errata)
    md += section_stages(results)
    md += section_environment(results, env)
    return "\n".join(md)
