"""Anomalies: where two analyses of the same controller disagree, flagged with the likely
reason, so that a reader does not have to find them across the report's tables.

Each rule compares two stage results for one seed's controller and fires only on a
contradiction a reader would otherwise trust blindly, for example a controller with 100 %
success in the cross-evaluation, a 0 % region of attraction and 0 of 5 runs in the
virtual lab. The rules, in :func:`anomalies`:

``evaluate vs roa``
    success from the training box (at least 90 %) but no stable sample in the ROA's box.
``evaluate vs lab``
    success from the training box on the lab model (at least 90 %) but no balancing run
    survived in the virtual lab.
``evaluate vs margins``
    success from the training box on the lab model but a linearised sampled loop that is
    unstable at upright (no margins at all).
``lab vs margins``
    balancing runs survive in the virtual lab, whose loop is the one the margins are
    computed on, while that loop is unstable at upright.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from pendulab.evaluate.core import DEFAULT_BOX
from pendulab.roa.config import PAPER_BOX
from pendulab.study.stages.common import TRAINED

__all__ = ["EVAL_OK", "Anomaly", "anomalies"]

Results = Mapping[str, Any]
#: A controller "balances" in the cross-evaluation from this success rate on.
EVAL_OK = 0.9


@dataclass(frozen=True)
class Anomaly:
    """One disagreement: which seed and controller, the two analyses, what each says, and
    the likely reason."""

    seed: str
    controller: str
    analyses: str
    disagreement: str
    likely: str


def _eval(results: Results, model: str, seed: str, on: str) -> tuple[int, int] | None:
    row = results.get("evaluate", {}).get("rows", {}).get(f"{model}-seed{seed}@{on}")
    return None if row is None else (row["successes"], row["n"])


def _roa(results: Results, seed: str, system: str) -> tuple[int, int] | None:
    entry = results.get("roa", {}).get("per_seed", {}).get(seed, {}).get("uniform")
    row = (entry or {}).get("systems", {}).get(system)
    return None if row is None else (row["successes"], row["n"])


def _lab(results: Results, seed: str, name: str) -> tuple[int, int] | None:
    e = results.get("lab", {}).get("per_seed", {}).get(seed, {}).get("balance", {}).get(name)
    return None if e is None else (e["survived"], e["runs"])


def _margins(results: Results, seed: str, name: str) -> Mapping[str, Any] | None:
    ms = results.get("robustness", {}).get("margins", {}).get("per_seed", {}).get(seed)
    if ms is None or ms.get(name) is None:
        return None
    return {"variant": ms.get("variant", "sampled")} | ms[name]


def _unstable(m: Mapping[str, Any] | None) -> bool:
    """Whether the margins say the sampled loop is unstable at upright (an older result
    without ``stable`` counts as unstable only when every margin is missing)."""
    if m is None:
        return False
    if "stable" in m:
        return not m["stable"]
    return all(v is None for k, v in m.items() if k not in ("variant", "stable"))


def _box(low: Any, high: Any) -> str:
    lo, hi = ([low] * 4 if isinstance(low, float | int) else list(low),
              [high] * 4 if isinstance(high, float | int) else list(high))
    return ", ".join(f"{n} in [{a:g}, {b:g}]" for n, a, b in
                     zip(("x", "x_dot", "alpha", "alpha_dot"), lo, hi, strict=True))


def anomalies(results: Results) -> list[Anomaly]:
    """Every disagreement of the module docstring's rules, seed by seed.

    Parameters
    ----------
    results : mapping
        Stage name -> that stage's ``result.json`` content (a stage that did not run
        is skipped), plus ``study_config`` when available (the durations).

    Returns
    -------
    list of Anomaly
        In seed order, then controller, then rule.
    """
    cfg = results.get("study_config", {})
    eval_s, roa_s = cfg.get("eval_duration", 20.0), cfg.get("roa_duration", 40.0)
    seeds = sorted({k.partition("@")[0].rpartition("-seed")[2]
                    for k in results.get("evaluate", {}).get("rows", {})}, key=int)
    out: list[Anomaly] = []
    for seed in seeds:
        for name, model in TRAINED.items():
            ev = _eval(results, model, seed, "lab")
            if ev is None or not ev[1] or ev[0] / ev[1] < EVAL_OK:
                continue
            said = f"cross-evaluation on the lab model {ev[0]}/{ev[1]}"
            roa = _roa(results, seed, f"{name} on lab")
            if roa is not None and roa[0] == 0:
                out.append(Anomaly(
                    seed, name, "evaluate vs roa",
                    f"{said}; region of attraction 0/{roa[1]} samples",
                    f"the evaluation starts in the training box ({_box(*DEFAULT_BOX)}) and "
                    f"asks only for {eval_s:g} s inside the track; the ROA samples the "
                    f"paper's wider box ({_box(*PAPER_BOX)}) and asks for |alpha| < 0.05 "
                    f"rad over the last second of {roa_s:g} s: the controller holds the "
                    "pendulum up near upright but neither recovers from the wider box nor "
                    "settles (a slow drift or a limit cycle wider than 0.05 rad)"))
            lab = _lab(results, seed, name)
            m = _margins(results, seed, name)
            unstable = _unstable(m)
            if lab is not None and lab[0] == 0:
                why = ("its sampled loop is unstable at upright (Robustness: no margins)"
                       if unstable else
                       f"its delay margin on that loop is {1e3 * m['delay_s']:.0f} ms"
                       if m and m.get("delay_s") is not None else "")
                out.append(Anomaly(
                    seed, name, "evaluate vs lab",
                    f"{said}; virtual lab balancing runs 0/{lab[1]}",
                    "the evaluation runs the exact state at the training period; the "
                    "virtual lab adds the rig's sensing (encoder counts, the 10 Hz "
                    "velocity filter), its 500 Hz loop with one sample of delay, and the "
                    "watchdog" + (f": {why}" if why else "")))
            if unstable:
                out.append(Anomaly(
                    seed, name, "evaluate vs margins",
                    f"{said}; the linearised rig loop ({m.get('variant', 'sampled')}) is "
                    "unstable at upright",
                    "the rig loop's 500 Hz sampling, one sample of delay and velocity "
                    "filter move a closed-loop pole outside the unit circle, while the "
                    "evaluation's loop (exact state, no delay) is stable"))
                if lab is not None and lab[0] > 0:
                    out.append(Anomaly(
                        seed, name, "lab vs margins",
                        f"virtual lab balancing runs {lab[0]}/{lab[1]}; the linearised "
                        "rig loop is unstable at upright",
                        "a slow unstable mode that the watchdog does not reach in the run's "
                        "length, or a limit cycle the nonlinear loop settles into (the "
                        "linearisation's verdict holds only near upright)"))
    return out
