"""Stage ``lab``: the paper's lab protocol (balancing runs, tapped runs) on the virtual
rig, whose true plants are drawn around the study's nominal plant, and the GIFs of the
first seed."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from pendulab import lqr
from pendulab.params import Params
from pendulab.stats import over_seeds
from pendulab.study.report.animation import lab_animation
from pendulab.study.stage import Stage, StageContext, finite_or_none
from pendulab.study.stages.common import (
    FILTERED,
    need_pairs,
    plant,
    plant_changes,
    plant_inputs,
    policy,
)
from pendulab.virtual_lab import config as VC
from pendulab.virtual_lab import lab as VL
from pendulab.virtual_lab import report as VR
from pendulab.virtual_lab.taps import loop_safety_filter, tap_velocities

if TYPE_CHECKING:  # annotations only: the study's settings are not the stage's code
    from pendulab.study.config import StudyConfig

__all__ = ["PAPER_LAB", "STAGE", "run_lab"]

PAPER_LAB = {"lti_failures": 3, "lab_failures": 0, "runs": 5, "tap_deg": 14}


def _lab_inputs(c: StudyConfig) -> dict[str, Any]:
    # the preset's content, not its name: an edited TOML file redoes the stage
    return {"runs": c.lab_runs, "preset": VC.load_config(c.lab_preset).to_dict(),
            "taps": c.lab_taps, "gif": c.gif} | plant_inputs(c)


def _lab_entry(res: Any) -> dict[str, Any]:
    ms = res.metrics
    return {"survived": int(res.survived), "runs": len(ms),
            "reasons": [m.reason for m in ms],
            "fail_times": [finite_or_none(m.fail_time) for m in ms],
            "voltage_tv_per_s": [finite_or_none(m.voltage_tv_per_s) for m in ms],
            "rms_x": [finite_or_none(m.rms_x) for m in ms],
            "tap_peaks_deg": [[finite_or_none(math.degrees(p)) for p in m.tap_peaks]
                              for m in ms],
            "tap_recoveries": [[finite_or_none(r) for r in m.tap_recoveries] for m in ms],
            "tap_swing_backs_deg": [[finite_or_none(math.degrees(b)) for b in m.tap_swing_backs]
                                    for m in ms],
            # behind the safety filter: the share of engaged samples it changed (else None)
            "interventions": res.intervention_share}


def _median_or_none(values: list[float | None]) -> float | None:
    xs = [v for v in values if v is not None]
    return float(np.median(xs)) if xs else None


def _tap_facts(cfg: VC.LabConfig, p: Params | None) -> dict[str, Any]:
    """How the taps are sized on the nominal plant ``p`` (None: the paper's table): the
    calibration and, by energy, each tap's alpha_dot jump (the same push for every
    controller; closed-loop kicks differ per controller)."""
    how = cfg.protocol.tap_calibration
    nominal = Params() if p is None else p
    kicks = list(tap_velocities(cfg, nominal)) if how == "energy" else None
    return {"calibration": how, "kicks_rad_s": kicks,
            "angles_deg": [math.degrees(t.angle) for t in cfg.protocol.taps]}


def _summary(out: dict[str, Any], seeds: list[int], protocols: Any) -> dict[str, Any]:
    """Per protocol and trained controller, over seeds: runs survived, chattering, the
    cart's RMS distance from the centre (a controller that balances off centre is near
    the watchdog before any tap) and the peak deflection of the taps."""
    def per_seed(proto: str, name: str, field: str) -> list[float | None]:
        return [_median_or_none(out["per_seed"][str(s)][proto][name][field]) for s in seeds]

    def peaks(name: str) -> list[float | None]:
        return [_median_or_none([abs(p) for run in out["per_seed"][str(s)]["taps"][name]
                                 ["tap_peaks_deg"] for p in run if p is not None])
                for s in seeds]

    summary: dict[str, Any] = {}
    for proto in protocols:
        summary[proto] = {}
        for name in ("LTI-trained", "lab-trained"):
            entry = {"survived": over_seeds([out["per_seed"][str(s)][proto][name]
                                             ["survived"] for s in seeds]),
                     "chatter_tv_per_s": over_seeds(per_seed(proto, name,
                                                             "voltage_tv_per_s")),
                     "rms_x": over_seeds(per_seed(proto, name, "rms_x"))}
            if proto == "taps":
                entry["tap_peak_deg"] = over_seeds(peaks(name))
            summary[proto][name] = entry
    return summary


def run_lab(ctx: StageContext) -> dict[str, Any]:
    """The paper's two lab experiments on the virtual rig: balancing runs without taps
    (where its LTI-trained controller failed 3 of 5 times) and runs with taps (which its
    lab-trained controller rejected)."""
    c = ctx.config
    seeds = need_pairs(ctx)
    base = VC.load_config(c.lab_preset)
    protocols = {
        "balance": base.replace("reproduce", protocol={"runs": c.lab_runs, "taps": ()}),
        "taps": base.replace("reproduce", protocol={"runs": c.lab_runs,
                                                    "taps": VC.parse_taps(c.lab_taps)})}
    p = plant(c)
    out: dict[str, Any] = {"preset": c.lab_preset, "runs": c.lab_runs, "taps": c.lab_taps,
                           "paper": PAPER_LAB, "per_seed": {}, "figures": [], "gifs": {},
                           "tap_facts": _tap_facts(protocols["taps"], p),
                           "watchdog_x": base.safety.x_limit, "params": plant_changes(c)}
    lqr_pol = lqr.design("lab", p)
    loop = base.period, base.safety.x_limit, base.safety.alpha_limit
    for seed in seeds:
        ctrls = {"LTI-trained": policy(ctx, "lti", seed),
                 "lab-trained": policy(ctx, "lab", seed)}
        # the paper's lab-trained controller behind the safety filter (docs/mpc.md)
        ctrls[FILTERED] = loop_safety_filter(ctrls["lab-trained"], p, *loop)
        if seed == seeds[0]:
            ctrls["LQR (lab model)"] = lqr_pol
        entry: dict[str, Any] = {}
        for proto, cfg in protocols.items():
            results = VL.run_protocol(ctrls, cfg, p)
            d = ctx.dir / f"seed{seed}-{proto}"
            written = VR.write_report(results, d, plots=(seed == seeds[0]))
            entry[proto] = {name: _lab_entry(res) for name, res in results.items()}
            ctx.log(f"    seed {seed}, {proto}: " + ", ".join(
                f"{name} {res.survived}/{len(res.metrics)}" for name, res in results.items()))
            if seed == seeds[0]:
                out["figures"] += [ctx.rel(p) for p in written
                                   if str(p).endswith("runs.png")]
                out[f"summary_md_{proto}"] = ctx.rel(d / "summary.md")
                if c.gif and proto == "taps":
                    for name, res in results.items():
                        if name == FILTERED:
                            continue
                        path = ctx.dir / f"{VR.slug(name)}.gif"
                        lab_animation(res, 0, path, seconds=30.0)
                        out["gifs"][name] = ctx.rel(path)
        out["per_seed"][str(seed)] = entry
    out["summary"] = _summary(out, seeds, protocols)
    return out


STAGE = Stage("lab", "virtual lab protocol", run_lab, _lab_inputs, ("train",))
