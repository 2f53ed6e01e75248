"""The report's *Constraint-aware control* section: the safety filter (the virtual lab's
lab-trained controllers behind it, the comparison's ``RECIPE+filter`` recipes) and the
MPC (the comparison's ``mpc``), each sentence computed from its numbers."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from pendulab.compare.config import FILTER_SUFFIX, base_recipe
from pendulab.study.report.values import count, fixed, interval_cell, num, pct, table
from pendulab.study.stages.common import FILTERED

__all__ = ["FILTER_FREE_GOAL", "section_constraints"]

Results = Mapping[str, Any]

#: Issue 28's target for the filter in the tap-free runs: at most this share of the
#: samples changed (docs/mpc.md: met by controllers whose cart balances near the centre).
FILTER_FREE_GOAL = 0.01


def _filter_rows(tr: Mapping[str, Any]) -> tuple[list[list[Any]], list[str]]:
    """One row per recipe behind the filter and its base recipe; the sentences."""
    rows, said = [], []
    pr = tr["per_recipe"]
    f2 = fixed(2)
    for name in [r for r in tr["recipes"] if r.endswith(FILTER_SUFFIX)]:
        base = base_recipe(name)
        for r in ([base] if base in pr else []) + [name]:
            e = pr[r]
            rows.append([r, f"{e['survived_all_energy']}/{e['units']}",
                         interval_cell(e["energy_survived"], f2),
                         interval_cell(e["energy_largest_tap_deg"], fixed(1)),
                         interval_cell(e.get("interventions_free", {}), pct),
                         interval_cell(e.get("interventions_energy", {}), pct)])
        e = pr[name]
        free = [v for v in e.get("interventions_free_units", []) if v is not None]
        line = (f"Behind the filter, {e['survived_all_energy']} of {e['units']} {base} "
                f"controllers survive every run of the +/-14 deg energy protocol")
        if base in pr:
            line += f" ({pr[base]['survived_all_energy']} of {pr[base]['units']} without)"
        if not free:
            line += "; its interventions were not measured."
        else:
            within = sum(v <= FILTER_FREE_GOAL for v in free)
            line += (f"; in the runs without taps it changes the voltage in at most "
                     f"{pct(max(free))} of the samples, and the target of at most "
                     f"{pct(FILTER_FREE_GOAL)} is met by {within} of {len(free)}"
                     f"{' controller' if len(free) == 1 else ' controllers'} (a controller "
                     "that balances off centre needs more: docs/mpc.md).")
        said.append(line)
    return rows, said


def _mpc_sentence(tr: Mapping[str, Any]) -> str:
    """The MPC's largest energy tap beside the LQR's and the bound."""
    pr, b = tr["per_recipe"], tr["bound"]
    if "mpc" not in pr:
        return ("The MPC (`mpc` recipe) is not among this run's recipes (`transfer_recipes`; "
                "the full preset has it): `pendulab compare --recipe mpc` judges it.\n")

    def tap(r: str) -> str:
        return interval_cell(pr[r]["energy_largest_tap_deg"], fixed(1)) + " deg"
    parts = [f"{tap('mpc')} for the MPC"]
    if "lqr" in pr:
        parts.append(f"{tap('lqr')} for the LQR")
    bound = (f"; no controller survives a push above {num(b['bound_energy_deg'])} deg "
             "(the tap bound)" if b.get("available") else "")
    m = pr["mpc"]
    return ("The largest survivable energy tap (the watchdog, every run of the protocol; "
            "a lower bound, the search's last survivor) is at least " + ", ".join(parts)
            + bound + f". The MPC survives every run of the +/-14 deg energy protocol in "
            f"{m['survived_all_energy']} of {m['units']} "
            f"{'unit' if m['units'] == 1 else 'units'}.\n")


def _lab_filter_sentence(lb: Mapping[str, Any]) -> str:
    """The virtual lab's lab-trained controllers with and without the filter, pooled
    over seeds, and the filter's interventions in the balancing runs, per seed."""
    per = lb["per_seed"]
    seeds = [s for s, e in per.items() if FILTERED in e.get("taps", {})]
    if not seeds:
        return ""

    def pooled(proto: str, name: str) -> tuple[int, int, list[str]]:
        k = sum(per[s][proto][name]["survived"] for s in seeds)
        n = sum(per[s][proto][name]["runs"] for s in seeds)
        full = [s for s in seeds if per[s][proto][name]["survived"]
                == per[s][proto][name]["runs"]]
        return k, n, full

    kf, nf, full_f = pooled("taps", FILTERED)
    kb, nb, full_b = pooled("taps", "lab-trained")
    shares = {s: per[s]["balance"][FILTERED].get("interventions") for s in seeds
              if FILTERED in per[s].get("balance", {})}
    known = {s: v for s, v in shares.items() if v is not None}
    line = (f"In the virtual lab ({lb['preset']}, taps {lb['taps']}), the lab-trained "
            f"controllers behind the filter survive {count(kf, nf)} runs with taps, every "
            f"run in {len(full_f)} of {len(seeds)} seeds; without it {count(kb, nb)}, every "
            f"run in {len(full_b)} of {len(seeds)}.")
    if known:
        within = [s for s, v in known.items() if v <= FILTER_FREE_GOAL]
        line += (" In the balancing runs (no taps) the filter changes the voltage in "
                 + ", ".join(f"{pct(v)} (seed {s})" for s, v in known.items())
                 + f" of the samples: the target of at most {pct(FILTER_FREE_GOAL)} is met "
                 f"in {len(within)} of {len(known)} seeds (a controller that balances off "
                 "centre needs more: docs/mpc.md).")
    return line + "\n"


def section_constraints(results: Results) -> list[str]:
    """The safety filter (the virtual lab's lab-trained controllers behind it; the
    comparison's ``RECIPE+filter`` recipes) and the MPC (the comparison's ``mpc``)."""
    tr = results["transfer"]
    md = ["## Constraint-aware control\n",
          "Two controllers that know the track (docs/mpc.md): the predictive safety filter "
          "(`RECIPE+filter`) passes a controller's voltage unchanged unless, after it, "
          "the backup LQR would no longer keep the predicted cart, pendulum and voltage "
          "inside their limits (inside the watchdog's) and survive a 14 deg tap, and then "
          "applies the closest voltage that does; the linear MPC solves a QP with the "
          "same limits every sample. Both predict with the nominal linear model: model "
          "mismatch, the velocity filter's lag and the loop's delay are not in the "
          "prediction, so the guarantee is the model's, not the rig's; where no voltage "
          "keeps the prediction inside, the filter applies the backup's own voltage, and "
          "where the MPC's QP fails the loop applies the backup LQR's. The comparison's "
          "rows are judged as in the section above (cells: IQM over seeds [interval]).\n"]
    lab_line = _lab_filter_sentence(results["lab"]) if "lab" in results else ""
    if lab_line:
        md.append(lab_line)
    rows, said = _filter_rows(tr)
    if rows:
        md.append(table(["recipe", "seeds surviving every run (energy)",
                         "runs survived (energy)", "largest tap, energy [deg]",
                         "filter interventions, no taps", "filter interventions, energy taps"],
                        rows))
        md += [line + "\n" for line in said]
    else:
        md.append("No recipe of the comparison behind the safety filter in this run "
                  "(`transfer_recipes`; the full preset has `paper+filter`).\n")
    md.append(_mpc_sentence(tr))
    return md
