"""The paper's claims, one function each: the statement, this run's measurement (every
value read from the stage results with its source) and the verdict with its reason.

Verdicts: ``reproduced`` (the measurement supports the paper's statement), ``not
reproduced`` (it contradicts it) and ``differs`` (same direction, different size, or a
statement that depends on the paper's particular controllers); on a study of another
plant than the paper's table, ``not comparable`` for a claim resting on a number printed
for the paper's plant (:func:`pendulab.study.report.plant.qualify`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from pendulab.study.report.paper import PAPER
from pendulab.study.report.plant import on_paper_plant, qualify
from pendulab.study.report.values import (
    DIFFERS,
    NOT_REPRODUCED,
    REPRODUCED,
    Claim,
    count,
    dist,
    fixed,
    num,
    seeds_word,
)

__all__ = [
    "CLAIMS", "claim_complex_step", "claim_dgsm_ranking", "claim_lab_protocol",
    "claim_lti_on_lab", "claim_mismatch", "claim_roa", "claim_training", "claim_transfer",
    "claim_uncontrolled_sensitivity", "claims",
]

Results = Mapping[str, Any]
EV = "evaluate:summary"
LAB = "lab:summary"

def _new(cid: str) -> Claim:
    """The claim ``cid`` with the paper's title and statement, nothing measured yet."""
    return Claim(cid, *PAPER[cid])


def _own_model_success(c: Claim, results: Results, model: str) -> dict[str, tuple[int, int]]:
    """Seed -> (successes, starts) of that seed's ``model``-trained controller on
    ``model`` (the evaluation's rows ``"{model}-seed{s}@{model}"``), each recorded."""
    out = {}
    for key in results["evaluate"]["rows"]:
        ctrl, _, on = key.partition("@")
        if on == model and ctrl.startswith(f"{model}-seed"):
            seed = ctrl.removeprefix(f"{model}-seed")
            out[seed] = tuple(c.read(results, {
                f"{model}_seed{seed}_{f}": f"evaluate:rows.{key}.{f}"
                for f in ("successes", "n")}))
    return out


def claim_training(results: Results) -> Claim:
    """Every seed counted: converged or not, and its controller's successes from the
    evaluation's starts on its own model (a median over seeds would hide a failed seed)."""
    c = _new("training")
    seeds_lti, seeds_lab = c.read(results, {"seeds_lti": "train:models.lti.seeds",
                                            "seeds_lab": "train:models.lab.seeds"})
    own = {m: _own_model_success(c, results, m) for m in ("lti", "lab")}
    conv = {m: [str(r["seed"]) for r in rows if r["converged"]]
            for m, rows in (("lti", seeds_lti), ("lab", seeds_lab))}
    n_seeds = {"lti": len(seeds_lti), "lab": len(seeds_lab)}
    good = {m: sorted((s for s, (k, n) in own[m].items() if n and k / n >= 0.95), key=int)
            for m in own}

    def pooled(m: str) -> str:
        k, n = (sum(v[i] for v in own[m].values()) for i in (0, 1))
        return count(k, n)

    c.measured = (f"converged: LTI {len(conv['lti'])}/{n_seeds['lti']} seeds, lab "
                  f"{len(conv['lab'])}/{n_seeds['lab']}; balanced for the whole episode "
                  f"from the evaluation's starts in the training box, pooled over seeds: "
                  f"LTI-trained on LTI {pooled('lti')}, lab-trained on lab {pooled('lab')}; "
                  f"seeds with at least 95 % success on their own model: LTI-trained "
                  f"{len(good['lti'])}/{len(own['lti'])}, lab-trained "
                  f"{len(good['lab'])}/{len(own['lab'])}.")
    bad = {m: sorted(set(own[m]) - set(good[m]), key=int) for m in own}
    n_bad = len(bad["lti"]) + len(bad["lab"])
    total = len(own["lti"]) + len(own["lab"])
    if total and not n_bad:
        c.verdict, c.reason = REPRODUCED, ("every seed's controller balances at least 95 % "
                                           "of the starts on its own model")
    else:
        which = "; ".join(f"{name} {seeds_word(bad[m])}" for m, name in
                          (("lti", "LTI-trained"), ("lab", "lab-trained")) if bad[m])
        c.verdict = DIFFERS if 2 * n_bad <= total else NOT_REPRODUCED
        c.reason = (f"below 95 % success on its own model: {which}" if total
                    else "no evaluation rows")
    return c


def claim_lti_on_lab(results: Results) -> Claim:
    c = _new("lti_on_lab")
    excursions, printed, on_lab = c.read(results, {
        "max_x_from_figure_x0": "evaluate:lti_on_lab_max_x_from_figure_x0",
        "max_x_on_printed_model": "evaluate:lti_on_printed_lab_max_x_from_figure_x0",
        "lti_on_lab_success": f"{EV}.lti@lab.success_rate",
    })
    past = sum(v > 0.2 for v in excursions.values())
    past_printed = sum(v > 0.2 for v in printed.values())
    c.measured = (f"from the figure's start (alpha = 0.05 rad) the cart passes 0.2 m in "
                  f"{past} of {len(excursions)} seeds on the (corrected) lab model (max "
                  f"abs x {', '.join(f'{v:.3g}' for v in excursions.values())} m), and in "
                  f"{past_printed} of {len(printed)} on the lab model as printed in the "
                  f"paper; success from the training box on the lab model {dist(on_lab)}.")
    if past > len(excursions) / 2:
        c.verdict, c.reason = REPRODUCED, "most LTI-trained seeds leave the 0.2 m band"
    elif past:
        c.verdict, c.reason = DIFFERS, "only some LTI-trained seeds leave the 0.2 m band"
    else:
        c.verdict, c.reason = NOT_REPRODUCED, (
            "on the Lagrangian-consistent lab model the LTI-trained controllers transfer"
            + (" (they fail only on the printed model, whose errors also topple a "
               "controller trained on the corrected one: see Model errata)"
               if past_printed else ""))
    return c


def _lab_counts(c: Claim, results: Results, protocol: str, name: str,
                ) -> tuple[int, int, list[str]]:
    """Runs survived and run, pooled over seeds, and the seeds that survived every run, of
    controller ``name`` in ``protocol`` (``balance`` or ``taps``); each count recorded."""
    k = n = 0
    every = []
    for seed in results["lab"]["per_seed"]:
        src = f"lab:per_seed.{seed}.{protocol}.{name}"
        survived, runs = c.read(results, {f"{protocol}_{name}_seed{seed}_{f}": f"{src}.{f}"
                                          for f in ("survived", "runs")})
        k, n = k + survived, n + runs
        if survived == runs:
            every.append(seed)
    return k, n, every


def _lab_verdict(c: Claim, counts: Mapping[str, tuple[int, int, list[str]]]) -> None:
    """The lab claim's verdict from the pooled counts (``bl``/``bb``: balancing, LTI- and
    lab-trained; ``tl``/``tb``: with taps), each sentence true of every run."""
    (bl, nl, _), (bb, nb, _), (tl, ntl, _), (tb, ntb, _) = (
        counts[k] for k in ("bl", "bb", "tl", "tb"))
    if not (nl and nb):
        c.verdict, c.reason = NOT_REPRODUCED, "no virtual lab runs"
        return

    def taps(k: int, n: int) -> str:
        return ("every tapped run" if k == n else "no tapped run" if k == 0
                else f"{k} of {n} tapped runs")

    after = (f"after the taps the LTI-trained controller survives {taps(tl, ntl)}, the "
             f"lab-trained one {taps(tb, ntb)}")
    if bb == nb and tb == ntb and bl < nl:
        c.verdict, c.reason = REPRODUCED, (
            f"the LTI-trained controller fails {nl - bl} of {nl} balancing runs; the "
            f"lab-trained one survives every balancing and tapped run")
    elif bb == nb and bl == nl:
        c.verdict, c.reason = NOT_REPRODUCED, (
            "both controllers balance every run in the virtual lab: its imperfections do "
            f"not break the LTI-trained controller; {after}")
    else:
        fails = "; ".join(f"the {who} controller fails {n - k} of {n} balancing runs"
                          for who, k, n in (("LTI-trained", bl, nl), ("lab-trained", bb, nb))
                          if k < n)
        c.verdict, c.reason = DIFFERS, f"{fails}; {after} (per seed: Virtual lab section)"


def _tap_text(facts: Mapping[str, Any]) -> str:
    """How the taps were sized, in words (docs/virtual-lab.md, Taps)."""
    if facts["calibration"] == "energy":
        kicks = ", ".join(f"{k:+.2f}" for k in facts["kicks_rad_s"])
        return (f"each tap is an alpha_dot jump sized by energy, the kick that would swing "
                f"the hanging pendulum out to the tap's angle (the same push for every "
                f"controller: {kicks} rad/s)")
    return ("each tap is the alpha_dot jump after which that controller, in the training "
            "simulation, lets the pendulum reach the tap's angle")


def claim_lab_protocol(results: Results) -> Claim:
    """Runs counted, pooled over seeds, with the seeds that survived every run; the
    verdict's sentences hold for every run (:func:`_lab_verdict`)."""
    c = _new("lab_protocol")
    runs, tv_lti, tv_lab, taps = c.read(results, {
        "runs": "lab:runs",
        "lti_chatter": f"{LAB}.balance.LTI-trained.chatter_tv_per_s",
        "lab_chatter": f"{LAB}.balance.lab-trained.chatter_tv_per_s",
        "taps": "lab:taps",
    })
    facts, peak_lti, peak_lab, x_lti, x_lab, limit = c.read(results, {
        "tap_facts": "lab:tap_facts",
        "lti_tap_peak": f"{LAB}.taps.LTI-trained.tap_peak_deg",
        "lab_tap_peak": f"{LAB}.taps.lab-trained.tap_peak_deg",
        "lti_rms_x": f"{LAB}.balance.LTI-trained.rms_x",
        "lab_rms_x": f"{LAB}.balance.lab-trained.rms_x",
        "watchdog_x": "lab:watchdog_x",
    })
    counts = {key: _lab_counts(c, results, proto, name) for key, proto, name in (
        ("bl", "balance", "LTI-trained"), ("bb", "balance", "lab-trained"),
        ("tl", "taps", "LTI-trained"), ("tb", "taps", "lab-trained"))}
    n_seeds = len(results["lab"]["per_seed"])

    def runs_of(key: str) -> str:
        k, n, every = counts[key]
        return f"{count(k, n)}, every run in {len(every)}/{n_seeds} seeds"

    volts, deg, cm = fixed(0, " V/s"), fixed(1, " deg"), lambda v: f"{100 * v:.1f} cm"
    c.measured = (f"virtual lab ({results['lab']['preset']} preset), {runs} runs per seed "
                  f"and controller, runs survived pooled over {n_seeds} seeds: balancing, "
                  f"LTI-trained {runs_of('bl')}, lab-trained {runs_of('bb')}; with taps "
                  f"{taps}, LTI-trained {runs_of('tl')}, lab-trained {runs_of('tb')}. "
                  f"Voltage total variation while balancing (chattering): LTI-trained "
                  f"{dist(tv_lti, volts)}, lab-trained {dist(tv_lab, volts)}. "
                  f"The taps: {_tap_text(facts)}; the pendulum's peak deflection after a "
                  f"tap, LTI-trained {dist(peak_lti, deg)}, lab-trained "
                  f"{dist(peak_lab, deg)}. While balancing, the cart sits off centre (RMS "
                  f"distance from the centre: LTI-trained {dist(x_lti, cm)}, lab-trained "
                  f"{dist(x_lab, cm)}), closer to the {100 * limit:.0f} cm watchdog before "
                  f"any tap: the paper's reward never penalises the cart position.")
    _lab_verdict(c, counts)
    return c


def claim_uncontrolled_sensitivity(results: Results) -> Claim:
    c = _new("uncontrolled_sensitivity")
    top2, local = c.read(results, {
        "dgsm_top2": "dgsm:uncontrolled_top2",
        "local_order": "sensitivity:uncontrolled.order_by_peak",
    })
    c.measured = (f"DGSM ranking (uncontrolled, lab model): top two {', '.join(top2)}; "
                  f"local sensitivity peaks: {', '.join(local[:3])}, ...")
    c.judge(set(top2) == {"l_p", "g"}, "l_p and g rank first and second",
            "another parameter is in the top two")
    return c


def claim_complex_step(results: Results) -> Claim:
    c = _new("complex_step")
    errors = "sensitivity:controlled_linear.errors"
    e_unc, e_ctl, e_naive, t, horizon = c.read(results, {
        "uncontrolled_cs_vs_forward": "sensitivity:uncontrolled.errors.complex-step vs forward",
        "controlled_cs_vs_forward": f"{errors}.complex-step vs forward",
        "controlled_naive_vs_forward": f"{errors}.complex-step-naive vs forward",
        "timing": "sensitivity:timing.seconds",
        "timing_horizon": "sensitivity:timing.horizon",
    })
    block = c.add(results, "reverse_block", "sensitivity:timing.reverse_block")
    speed = t["reverse"] / t["complex-step"]
    forward_gain = t["complex-step"] / t["forward"]   # > 1: forward mode is the faster
    c.measured = (f"relative MSE complex step vs forward AD: uncontrolled {e_unc:.2g}, "
                  f"ReLU-controlled linear system {e_ctl:.2g}; the naive complex step "
                  f"{num(e_naive, '.2g')}. Over {horizon:g} s: complex step "
                  f"{1e3 * t['complex-step']:.1f} ms, reverse-mode JAX "
                  f"{1e3 * t['reverse']:.0f} ms ({speed:.0f}x; {block} output rows per "
                  f"backward pass), forward-mode JAX "
                  f"{1e3 * t['forward']:.1f} ms.")
    agrees = e_unc < 1e-5 and e_ctl < 1e-5 and (e_naive is None or e_naive > 1e-5)
    if not agrees:
        c.verdict, c.reason = DIFFERS, ("see the numbers: the agreement or the naive "
                                        "complex step's failure differs")
    elif speed >= 5 and forward_gain <= 1:
        c.verdict, c.reason = REPRODUCED, (
            f"agreement < 1e-5, the naive complex step fails with ReLU, and the complex "
            f"step beats both reverse-mode ({speed:.0f}x) and forward-mode JAX")
    else:
        c.verdict, c.reason = DIFFERS, (
            f"agreement < 1e-5 and the naive complex step fails with ReLU as in the paper; "
            f"the complex step beats reverse-mode JAX ({speed:.0f}x) but not forward-mode "
            f"JAX, which is {forward_gain:.1f}x faster than the complex step"
            if speed >= 5 else
            f"agreement < 1e-5, but the complex step is only {speed:.1f}x faster than "
            f"reverse-mode JAX")
    return c


def claim_dgsm_ranking(results: Results) -> Claim:
    c = _new("dgsm_ranking")
    rho_lti, rho_lab, bc_lti, bc_lab, km_lti, km_lab = c.read(results, {
        "spearman_lti": "dgsm:summary.LTI-trained.spearman_vs_paper",
        "spearman_lab": "dgsm:summary.lab-trained.spearman_vs_paper",
        "B_c_lti": "dgsm:summary.LTI-trained.rank_over_seeds.B_c",
        "B_c_lab": "dgsm:summary.lab-trained.rank_over_seeds.B_c",
        "K_m_lti": "dgsm:summary.LTI-trained.rank_over_seeds.K_m",
        "K_m_lab": "dgsm:summary.lab-trained.rank_over_seeds.K_m",
    })
    rank, rho = fixed(1), fixed(2)
    c.measured = (f"Spearman correlation with the paper's ranks: LTI-trained "
                  f"{dist(rho_lti, rho)}, lab-trained {dist(rho_lab, rho)}; rank of B_c: "
                  f"LTI-trained {dist(bc_lti, rank)}, lab-trained {dist(bc_lab, rank)}; "
                  f"rank of K_m: LTI-trained {dist(km_lti, rank)}, lab-trained "
                  f"{dist(km_lab, rank)}.")
    bc_dir = (bc_lti.get("median") or 0) < (bc_lab.get("median") or 0)
    good = (rho_lti.get("median") or 0) > 0.5 and (rho_lab.get("median") or 0) > 0.5
    c.judge(good and bc_dir,
            "the rankings correlate with the paper's and B_c matters more for the "
            "LTI-trained controller",
            "the ranking depends on the particular trained controller (the paper's "
            "are not available); see the per-seed table" +
            ("; B_c does matter more for the LTI-trained controller" if bc_dir else ""),
            DIFFERS)
    return c


def claim_roa(results: Results) -> Claim:
    c = _new("roa")
    names = ("LTI-trained on LTI", "LTI-trained on lab", "lab-trained on lab")
    uni = {n: c.add(results, f"uniform {n}", f"roa:summary.uniform.{n}") for n in names}
    ada = ({n: c.add(results, f"adaptive {n}", f"roa:summary.adaptive.{n}") for n in names}
           if "adaptive" in results["roa"]["summary"] else None)
    order = c.add(results, "paper_order_fraction", "roa:paper_order_fraction")

    def fractions(by_name: Mapping[str, Any]) -> str:
        return "; ".join(f"({k}) {dist(by_name[n])}" for k, n in zip("abc", names, strict=True))

    c.measured = f"uniform Monte Carlo (unbiased volume fraction of the box): {fractions(uni)}."
    if ada:
        c.measured += f" Adaptive sampling (biased, like the paper's): {fractions(ada)}."
    n_seeds = len(results["roa"]["seeds"])
    c.measured += (f" The paper's order c > a > b holds in {round(order * n_seeds)} of "
                   f"{n_seeds} seeds.")
    if order > 0.5:
        c.verdict, c.reason = REPRODUCED, (
            "the paper's order holds for most seeds (the absolute fractions depend on "
            "the sampling scheme and on the controllers)")
    elif order > 0:
        c.verdict, c.reason = DIFFERS, "the paper's order holds in some seeds, not in most"
    else:
        c.verdict, c.reason = NOT_REPRODUCED, (
            "the paper's order c > a > b holds in no seed" +
            # the paper's fractions are of its plant: no yardstick for another one
            (" and the paper's adaptive fractions lie outside this run's ranges"
             if ada and on_paper_plant(results)
             and not _paper_inside(ada, c.add(results, "paper", "roa:paper")) else ""))
    return c


def _paper_inside(ada: Mapping[str, Any], paper: Mapping[str, float]) -> bool:
    """Whether each of the paper's adaptive fractions (``paper``: system letter ->
    fraction) lies inside this run's 2.5-97.5 % range over seeds."""
    names = ("LTI-trained on LTI", "LTI-trained on lab", "lab-trained on lab")
    return all(ada[n].get("low") is not None and ada[n]["low"] <= paper[k] <= ada[n]["high"]
               for k, n in zip("abc", names, strict=True))


def claim_mismatch(results: Results) -> Claim:
    """The paper's hypothesis against the mismatch atlas: where B_c and K_m rank among
    the parameters whose change breaks each controller (1 = breaks at the smallest
    multiple of its plausible uncertainty), beside their DGSM ranks."""
    c = _new("mismatch")
    atlas = "robustness:atlas"
    rank, top3, broken, seed, dg_bc, dg_km = c.read(results, {
        "atlas_rank": f"{atlas}.rank", "atlas_top3": f"{atlas}.top3",
        "breaks_at_plausible": f"{atlas}.breaks_at_plausible", "atlas_seed": f"{atlas}.seed",
        "dgsm_B_c": "dgsm:summary.LTI-trained.rank_over_seeds.B_c",
        "dgsm_K_m": "dgsm:summary.LTI-trained.rank_over_seeds.K_m"})
    lti, lab = rank["LTI-trained"], rank["lab-trained"]
    rk = fixed(1)
    c.measured = (f"mismatch atlas (seed {seed}, each parameter up and down, the paper's "
                  f"success criterion): rank of B_c among the 12 parameters by how little "
                  f"of a change breaks the controller, LTI-trained {lti['B_c']:g}, "
                  f"lab-trained {lab['B_c']:g}; of K_m {lti['K_m']:g} and {lab['K_m']:g}. "
                  f"Most fragile: LTI-trained {', '.join(top3['LTI-trained'])}; lab-trained "
                  f"{', '.join(top3['lab-trained'])}. Broken by a single mismatch of "
                  f"plausible size: LTI-trained {', '.join(broken['LTI-trained']) or 'none'}"
                  f", lab-trained {', '.join(broken['lab-trained']) or 'none'}. DGSM ranks "
                  f"(LTI-trained): B_c {dist(dg_bc, rk)}, K_m {dist(dg_km, rk)}.")
    suspects = {"B_c", "K_m"}
    lead = sorted(suspects & set(top3["LTI-trained"]))
    breaks = {b.rstrip("+-") for b in broken["LTI-trained"]} & suspects
    # the paper's explanation needs them to matter more for the LTI-trained controller
    sharper = [p for p in lead if lti[p] < lab[p]]
    names = f"{' and '.join(lead)} {'ranks' if len(lead) == 1 else 'rank'}"
    if lead and breaks and sharper:
        c.verdict, c.reason = REPRODUCED, (
            f"{names} among the three most fragile parameters of the LTI-trained controller,"
            " higher than for the lab-trained one, and a plausible change breaks it")
    elif lead:
        why = ("no plausible change of them breaks it" if not breaks else
               "they rank as high for the lab-trained controller")
        if not sharper and not breaks:
            why += ", and they rank as high for the lab-trained controller"
        c.verdict, c.reason = DIFFERS, (
            f"{names} among the LTI-trained controller's three most fragile parameters, "
            f"but {why}")
    else:
        c.verdict, c.reason = NOT_REPRODUCED, (
            "neither B_c nor K_m is among the LTI-trained controller's three most fragile "
            f"parameters ({', '.join(top3['LTI-trained']) or 'none breaks in the range'})"
            + ("" if breaks else ", and no plausible change of them breaks it"))
    return c


def claim_transfer(results: Results) -> Claim:
    """The paper's tapped lab runs against the recipes: how many seeds of each survive
    every run of the +/-14 deg (energy-calibrated) protocol, the recovery times by
    direction, and the largest survivable tap beside the bound."""
    c = _new("transfer")
    per, bound = c.read(results, {"per_recipe": "transfer:per_recipe",
                                  "bound": "transfer:bound"})

    def n_of(recipe: str) -> str:
        r = per[recipe]
        return f"{r['survived_all_energy']}/{r['units']}"

    def iqm(recipe: str, metric: str, unit: str) -> str:
        v = per[recipe][metric]["iqm"]
        return "none" if v is None else f"{v:.3g}{unit}"

    parts = [f"{name} {n_of(name)} (largest survivable tap at least "
             f"{iqm(name, 'energy_largest_tap_deg', ' deg')}, "
             f"recovery ccw {iqm(name, 'energy_recovery_ccw_s', ' s')} / cw "
             f"{iqm(name, 'energy_recovery_cw_s', ' s')})" for name in per]
    bnd = (f"; no controller survives a push above {bound['bound_energy_deg']:.3g} deg, nor "
           f"a closed-loop-calibrated tap above {bound['bound_closed_deg']:.3g} deg "
           "(the tap bound)" if bound.get("available") and bound.get("bound_energy_deg")
           else "")
    c.measured = ("controllers surviving every run of the +/-14 deg protocol (energy "
                  "calibration, quanser-ip02; survival judged by the virtual lab's watchdog, "
                  "the largest tap an IQM over seeds of each search's lower end): "
                  + "; ".join(parts) + bnd + ".")
    frac = {r: per[r]["survived_all_energy"] / max(per[r]["units"], 1) for r in per}
    robust, paper = frac.get("robust"), frac.get("paper")
    if robust is None:
        c.verdict, c.reason = NOT_REPRODUCED, "the robust recipe was not compared"
    elif robust >= 7 / 8 and (paper is None or robust > paper):
        c.verdict, c.reason = REPRODUCED, (
            "trained with taps, a centring reward, randomized plants and an odd policy, "
            "the controllers reject the 14 deg taps" + (
                " that every paper-recipe controller fails" if paper == 0 else ""))
    elif robust > (paper or 0):
        c.verdict, c.reason = DIFFERS, (
            "the robust recipe survives the taps more often than the paper's, but fewer "
            "than 7 in 8 of its seeds")
    else:
        c.verdict, c.reason = NOT_REPRODUCED, "the robust recipe does not reject the taps"
    return c


#: The claims in the order of the report.
CLAIMS: tuple[Callable[[Results], Claim], ...] = (
    claim_training, claim_lti_on_lab, claim_lab_protocol, claim_uncontrolled_sensitivity,
    claim_complex_step, claim_dgsm_ranking, claim_mismatch, claim_transfer, claim_roa)


def claims(results: Results) -> list[Claim]:
    """Every claim of :data:`CLAIMS`, measured on the stage results of one run.

    Parameters
    ----------
    results : mapping
        Stage name -> that stage's ``result.json`` content.

    Returns
    -------
    list of Claim
        Each with its measured text, verdict, reason and the values with their sources;
        on another plant than the paper's table, each reason says what it was judged on
        (:func:`~pendulab.study.report.plant.qualify`).
    """
    return qualify(results, [claim(results) for claim in CLAIMS])
