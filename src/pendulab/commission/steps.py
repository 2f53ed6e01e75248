"""The steps of a commissioning, each a function of its :class:`StepContext` that writes
into its own folder and returns its JSON result (``docs/commission.md``).

1. :func:`experiments`: the hanging chirp and free swing to fit, a hanging step sequence
   to validate (voltage and travel limits of the rig file enforced);
2. :func:`identify`: :func:`pendulab.sysid.run.identify` with Coulomb friction and the
   motor gain, the held-out validation and the adequacy check;
3. :func:`design`: the LQR candidates designed on the fitted plant and the recipes'
   controllers trained on it with the fit's uncertainty randomized, each run through the
   protocol on scenarios drawn from the fit (:mod:`.scenarios`), the best kept;
4. :func:`certify`: the kept controller's margins on the fitted plant and the protocol
   on fresh scenarios: the predicted probability of 5/5 with its Clopper-Pearson
   interval, and the decision;
5. :func:`deploy`: the protocol on the board, after the operator's go-ahead;
6. the report (:mod:`.report`).

On a virtual board the experiments and the deployment run as the virtual lab's compiled
program: the same logs as ``pendulab rig`` on that board, bit for bit (``test_rig.py``),
in a fraction of the time. On a real board they run through :func:`pendulab.rig.run_rig`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from pendulab._internal.jsonfile import read_json
from pendulab.commission.config import CommissionConfig
from pendulab.commission.loop import (
    LQR_REACH,
    MIN_DISK_MARGIN,
    PROTOCOL_TAP_DEG,
    compensation_volts,
    loop_margins,
    lqr_candidate,
    scenario_lab,
    tap_bound_on,
    tune_gains,
)
from pendulab.commission.scenarios import (
    CERTIFY,
    DESIGN,
    FitSummary,
    Scenario,
    draw_scenarios,
    training_randomization,
)
from pendulab.controllers import Policy
from pendulab.errors import PendulabError, warn
from pendulab.params import Params
from pendulab.stats import clopper_pearson
from pendulab.telemetry import sink_for

__all__ = [
    "EXPERIMENTS",
    "LQR_REACH",
    "MIN_DISK_MARGIN",
    "PROTOCOL_TAP_DEG",
    "StepContext",
    "certify",
    "chosen_controller",
    "deploy",
    "design",
    "experiments",
    "filtered",
    "identify",
    "judge_scenarios",
    "loop_margins",
    "tap_bound_on",
]

#: The identification experiments: (file stem, signal, role).
EXPERIMENTS: tuple[tuple[str, str, str], ...] = (
    ("chirp-hanging", "chirp", "fit"),
    ("free-swing-hanging", "free-swing", "fit"),
    ("steps-hanging", "steps", "validation"),
)


@dataclass
class StepContext:
    """What a step sees: its folder, the board, the settings, the earlier results, the
    nominal parameters and the plausible box of the parameters not fitted, the rig file,
    the operator's go-ahead (``ask(question) -> bool``) and the progress display."""

    dir: Path
    out: Path
    board: str
    config: CommissionConfig
    nominal: Params
    box: dict[str, tuple[float, float]]
    rig: Any
    results: dict[str, dict[str, Any]]
    ask: Callable[[str], bool]
    progress: Any
    log: Callable[[str], None] = print
    extra: dict[str, Any] = field(default_factory=dict)

    def live(self, run: str) -> str | None:
        """The live view's sink for one run on the board (None: none;
        :func:`pendulab.telemetry.sink_for`)."""
        sink = self.extra.get("live")
        return None if sink is None else sink_for(sink, run)

    @property
    def virtual(self) -> bool:
        return self.board.startswith("virtual:")

    @property
    def board_config(self) -> Any:
        """A virtual board's lab configuration (a hidden rig stays hidden)."""
        from pendulab.virtual_lab.config import load_config

        return load_config(self.board.removeprefix("virtual:"), "--board virtual:PRESET",
                           "commission")

    def path(self, step: str) -> Path:
        """The folder of an earlier step."""
        return self.out / self.results[step]["folder"]


def _go_ahead(ctx: StepContext, what: str) -> None:
    if not ctx.virtual and not ctx.ask(f"{what} on {ctx.board}: start? [y/N] "):
        raise PendulabError(f"commission: the operator declined: {what} (rerun the same "
                            "command to resume here)")


def experiments(ctx: StepContext) -> dict[str, Any]:
    """The identification experiments' logs (``<stem>.csv``)."""
    from pendulab.runlog import write_log
    from pendulab.virtual_lab.excite import run_experiment

    cfg = ctx.config
    amplitude = {"chirp": cfg.chirp_amplitude, "free-swing": cfg.swing_angle, "steps": None}
    task = ctx.progress.add("experiments", total=len(EXPERIMENTS))
    logs = []
    for k, (stem, signal, role) in enumerate(EXPERIMENTS):
        path = ctx.dir / f"{stem}.csv"
        if ctx.virtual:
            _, (log,) = run_experiment(signal, ctx.board_config, ctx.nominal,
                                       amplitude=amplitude[signal], seed=cfg.seed, runs=1)
            write_log(log, path)
        else:
            _real_experiment(ctx, signal, amplitude[signal], path)
        logs.append({"file": path.name, "signal": signal, "role": role})
        ctx.progress.update(task, k + 1, signal)
    return {"logs": logs}


def _real_experiment(ctx: StepContext, signal: str, amplitude: Any, path: Path) -> None:
    import shutil

    from pendulab.rig.experiment import RELEASE_HINT, open_experiment
    from pendulab.rig.loop import run_rig

    _go_ahead(ctx, f"the {signal} experiment, pendulum hanging" +
              (f" ({RELEASE_HINT})" if signal == "free-swing" else ""))
    backend, controller, duration, excitation = open_experiment(
        ctx.board, ctx.rig, signal, amplitude=amplitude, seed=ctx.config.seed,
        params=ctx.nominal)
    folder = ctx.dir / f"{path.stem}-rig"
    res = run_rig(controller, backend, ctx.rig, folder, duration=duration,
                  excitation=excitation, live=ctx.live(folder.name))
    if res.reason not in ("completed", "duration"):
        raise PendulabError(f"commission: the {signal} experiment stopped: {res.reason} "
                            "(see its log; rerun to retry)")
    shutil.copyfile(res.log, path)


def identify(ctx: StepContext) -> dict[str, Any]:
    """The fit (``fit.json``, ``params.toml``, ``fit.md``, figures)."""
    from pendulab.runlog import read_log
    from pendulab.sysid.report import write_fit
    from pendulab.sysid.run import RunOffError
    from pendulab.sysid.run import identify as fit
    from pendulab.sysid.zero import zero_record

    folder = ctx.path("experiments")
    logs = ctx.results["experiments"]["logs"]
    read = {e["file"]: read_log(folder / e["file"]) for e in logs}
    train = [read[e["file"]] for e in logs if e["role"] == "fit"]
    check = [read[e["file"]] for e in logs if e["role"] == "validation"]
    task = ctx.progress.add("identify", total=100)

    def show(stage: str, k: int, cost: float) -> None:
        ctx.progress.update(task, min(k, 100), f"{stage}: cost {cost:.4g}")

    names, dropped = list(ctx.config.fit), []
    while True:
        try:
            res = fit(train, names, nominal=ctx.nominal, validation=check, bootstrap=0,
                      seed=ctx.config.seed, callback=show)
            break
        except RunOffError as err:
            # as the error advises: fix it at its nominal value, where the scenarios draw
            # it from the plausible box
            dropped.append({"name": err.name, "why": str(err)})
            names.remove(err.name)
            if not names:
                return {"converged": False, "dropped": dropped, "fitted": {},
                        "why": f"every parameter ran off ({dropped[-1]['why']})",
                        "adequate": None, "warnings": [], "inflation": None,
                        "nrmse_validation": None}
    write_fit(res, ctx.dir)
    ad = res.adequacy
    swing = [read[e["file"]] for e in logs if e.get("signal") == "free-swing"]
    zero = zero_record(swing[0]) if swing else None     # reported, not corrected for
    warnings = [f"{d['name']} is not fitted: {d['why']}" for d in dropped]
    if zero and zero["warning"]:
        warn(f"identify: {zero['warning']}")
        warnings.append(zero["warning"])
    return {"converged": bool(res.converged), "dropped": dropped,
            "why": None if res.converged else
            "the identification did not converge (a solve stopped at its iteration "
            "limit): the model does not fit this rig (see 2-identify/fit.md)",
            "fitted": {n: res.get(n) for n in res.names},
            "adequate": None if ad is None else bool(ad.adequate),
            "warnings": warnings + ([] if ad is None else list(ad.warnings)),
            "inflation": None if ad is None else float(ad.inflation),
            "nrmse_validation": None if ad is None else ad.nrmse_validation,
            "pendulum_zero": zero}


def fit_summary(ctx: StepContext) -> FitSummary:
    """The fit of step 2, read back from its ``fit.json``."""
    doc = read_json(ctx.path("identify") / "fit.json", "commission: fit.json", 1 << 24)
    return FitSummary.from_fit_json(doc, ctx.nominal)


def _scenario_protocol(cfg: CommissionConfig, scenario: Scenario, i: int,
                       **changes: Any) -> Any:
    """The protocol on scenario ``i`` of a stream with the controller's filter: the one
    seed per scenario that judging and tuning share (``changes``: duration, x_limit)."""
    kw = {"runs": cfg.runs, "duration": cfg.duration, "taps": cfg.taps.split(","),
          "seed": cfg.seed * 7919 + i, "cutoff_hz": cfg.cutoff_hz, **changes}
    return scenario_lab(scenario, **kw)


def judge_scenarios(controller: Policy, scenarios: list[Scenario], ctx: StepContext,
                    label: str) -> list[dict[str, Any]]:
    """The protocol on every scenario: per scenario the runs survived and the largest
    cart excursion (m) and pendulum angle (rad) of its runs."""
    from pendulab.virtual_lab.lab import run_lab

    cfg = ctx.config
    task = ctx.progress.add(label, total=len(scenarios))
    out = []
    for i, sc in enumerate(scenarios):
        lab = _scenario_protocol(cfg, sc, i)
        res = run_lab(controller, lab, ctx.nominal)
        out.append({"survived": int(res.survived),
                    "max_abs_x": max(m.max_abs_x for m in res.metrics),
                    "max_abs_alpha": max(m.max_abs_alpha for m in res.metrics),
                    "reasons": sorted({m.reason for m in res.metrics if not m.survived})})
        passed = sum(r["survived"] == cfg.runs for r in out)
        ctx.progress.update(task, i + 1, f"{passed}/{i + 1} scenarios 5/5")
    return out


def _trained(fit: FitSummary, recipe: str, ctx: StepContext) -> tuple[Policy | None, str]:
    """``recipe`` trained on the fitted plant with the fit's uncertainty randomized
    (:func:`.scenarios.training_randomization`), seed ``config.seed``, in
    ``3-design/train-RECIPE``; ``None`` and why where it does not converge."""
    import pendulab.train as T
    from pendulab.params import NAMES

    cfg = ctx.config
    tc = T.preset(recipe).replace(
        params={n: float(getattr(fit.params, n)) for n in NAMES},
        randomize=training_randomization(fit, ctx.box), seeds=(cfg.seed,),
        max_episodes=cfg.train_episodes)
    task = ctx.progress.add(f"train {recipe}", total=cfg.train_episodes)

    def shown(info: Any) -> bool:
        ctx.progress.update(task, int(info.episodes[0]),
                            f"return {float(info.running_mean[0]):.0f}")
        return True

    res = T.train(tc, ctx.dir / f"train-{recipe}", callback=shown)
    seed = res.seeds[0]
    if seed.policy is None:
        return None, (f"did not reach its threshold in {seed.episodes} episodes "
                      f"(mean return {seed.running_mean})")
    return Policy.load(seed.policy), f"converged in {seed.converged_at} episodes"


def _tuned(fit: FitSummary, ctx: StepContext, scenarios: list[Scenario]
           ) -> tuple[Policy | None, str]:
    """The first LQR candidate's gains tuned in the rig's loop on the first
    ``tune_scenarios`` design scenarios (:func:`.loop.tune_gains`), their runs cut
    :data:`.loop.TUNE_AFTER_TAP` after the last tap."""
    from pendulab.commission.loop import TUNE_AFTER_TAP, TUNE_X_LIMIT
    from pendulab.virtual_lab.config import parse_taps

    cfg = ctx.config
    start = lqr_candidate(fit.params, cfg.candidates[0], 0.0, 1.0)   # plain: tuned as V = w z
    if start is None:
        return None, "the first LQR candidate has no solution on the fitted plant"
    duration = min(cfg.duration, max(t.time for t in parse_taps(cfg.taps)) + TUNE_AFTER_TAP)
    labs = [_scenario_protocol(cfg, sc, i, duration=duration, x_limit=TUNE_X_LIMIT)
            for i, sc in enumerate(scenarios[:cfg.tune_scenarios])]
    task = ctx.progress.add("tune gains", total=cfg.tune)
    policy, rec = tune_gains(start, labs, ctx.nominal, cfg.tune, lambda k, j: ctx.progress.update(
        task, min(k, cfg.tune), f"travel cost {j:.3f}"))
    return policy, (f"tuned in {rec['evaluations']} evaluations: cost {rec['cost_from']:.3f}"
                    f" -> {rec['cost']:.3f}")


def _candidates(fit: FitSummary, ctx: StepContext, scenarios: list[Scenario]
                ) -> list[tuple[dict[str, Any], Callable[[], tuple[Policy | None, str]]]]:
    """Each candidate's description and how to make it (trained or tuned ones only when
    judged)."""
    out, cfg = [], ctx.config
    volts = compensation_volts(fit.coulomb, fit.params, cfg.compensation)
    comp = f" + Coulomb compensation {volts:.2f} V" if volts > 0 else ""

    def lqr_of(q: tuple[float, ...]) -> Policy | None:
        return lqr_candidate(fit.params, q, volts, cfg.compensation_velocity)

    for q in cfg.candidates:
        out.append(({"kind": "lqr", "name": f"LQR Q={list(q[:4])}, R={q[4]}{comp}",
                     "Q": list(q[:4]), "R": q[4], "compensation_volts": volts},
                    lambda q=q: (lqr_of(q), "designed")))
    if ctx.config.tune:
        q = ctx.config.candidates[0]
        out.append(({"kind": "tuned", "name": f"LQR Q={list(q[:4])}, R={q[4]}, gains tuned "
                     f"in the loop", "Q": list(q[:4]), "R": q[4]},
                    lambda: _tuned(fit, ctx, scenarios)))
    for q in ctx.config.candidates if ctx.config.safety_filter else ():
        out.append(({"kind": "lqr+filter", "name": f"LQR Q={list(q[:4])}, R={q[4]}{comp} + "
                     "safety filter", "Q": list(q[:4]), "R": q[4], "safety_filter": True,
                     "compensation_volts": volts},
                    lambda q=q: (lqr_of(q), "designed, behind the safety filter")))
    for recipe in ctx.config.recipes:
        out.append(({"kind": "trained", "name": f"{recipe} recipe trained on the fit",
                     "recipe": recipe},
                    lambda recipe=recipe: _trained(fit, recipe, ctx)))
    return out


def design(ctx: StepContext) -> dict[str, Any]:
    """Every candidate (the LQR weights and the training recipes) on the fitted plant,
    judged on the design scenarios; of those with a disk margin of
    :data:`MIN_DISK_MARGIN` in the rig's loop, the one that passes most of them 5/5
    (then: the smallest typical cart excursion) is kept as ``controller.json``."""
    cfg = ctx.config
    if not ctx.results["identify"]["converged"]:
        return {"skipped": ctx.results["identify"]["why"]}
    fit = fit_summary(ctx)
    scenarios = draw_scenarios(fit, ctx.nominal, ctx.box, cfg.design_scenarios, cfg.seed,
                               DESIGN)
    rows, best, best_score = [], None, None
    made = _candidates(fit, ctx, scenarios)
    for k, (row, make) in enumerate(made):
        policy, how = make()
        # behind the filter: the policy's margins (the filter is the identity upright)
        margins = None if policy is None else loop_margins(policy, fit.params,
                                                            cfg.cutoff_hz)
        row = {**row, "how": how, "margins": margins}
        if policy is None or not margins["stable"] or \
                (margins["disk_alpha"] or 0.0) < MIN_DISK_MARGIN:
            rows.append({**row, "feasible": False})
            continue
        judged = judge_scenarios(filtered(policy, fit.params, row, ctx.rig), scenarios, ctx,
                                 f"design {k + 1}/{len(made)}")
        passed = sum(r["survived"] == cfg.runs for r in judged)
        x_typ = float(np.median([r["max_abs_x"] for r in judged]))
        rows.append({**row, "feasible": True, "passed": passed, "scenarios": len(judged),
                     "median_max_abs_x": x_typ,
                     "runs_survived": sum(r["survived"] for r in judged)})
        score = (passed, -x_typ)
        if best_score is None or score > best_score:
            best, best_score = (k, policy), score
    if best is None:
        return {"skipped": f"no candidate has a disk margin of {MIN_DISK_MARGIN} in the "
                           "rig's loop on the fitted plant", "candidates": rows}
    best[1].save(ctx.dir / "controller.json")
    return {"candidates": rows, "chosen": best[0], "name": rows[best[0]]["name"],
            "controller": "controller.json",
            "safety_filter": bool(rows[best[0]].get("safety_filter", False))}


def filtered(policy: Policy, params: Params, row: dict[str, Any], rig: Any) -> Any:
    """``policy`` behind the safety filter designed on the fitted plant where ``row`` (a
    design candidate, or the design step's result) says so, on ``params`` (the fit's)
    at the rig file's rate
    inside its watchdog, guarding the protocol's 14 deg tap; else ``policy``."""
    if not row.get("safety_filter"):
        return policy
    from pendulab.virtual_lab.taps import loop_safety_filter

    return loop_safety_filter(policy, params, rig.period, rig.x_limit, rig.alpha_limit)


def chosen_controller(ctx: StepContext) -> Any:
    """The design step's controller, behind the safety filter where it was chosen so."""
    policy = Policy.load(ctx.path("design") / "controller.json")
    return filtered(policy, fit_summary(ctx).params, ctx.results["design"], ctx.rig)


def certify(ctx: StepContext) -> dict[str, Any]:
    """The kept controller's margins on the fitted plant, and the protocol on
    ``scenarios`` fresh scenarios: ``p_hat`` (the fraction passed 5/5) with its 95 %
    Clopper-Pearson interval; deployable where ``p_hat >= threshold``."""
    cfg = ctx.config
    if "skipped" in ctx.results["design"]:
        return {"p_hat": None, "ci95": [None, None], "deploy": False,
                "reasons": [ctx.results["design"]["skipped"]], "threshold": cfg.threshold,
                "per_scenario": []}
    fit = fit_summary(ctx)
    policy = Policy.load(ctx.path("design") / "controller.json")
    margins = loop_margins(policy, fit.params, cfg.cutoff_hz)
    scenarios = draw_scenarios(fit, ctx.nominal, ctx.box, cfg.scenarios, cfg.seed, CERTIFY)
    judged = judge_scenarios(chosen_controller(ctx), scenarios, ctx, "certify")
    passed = sum(r["survived"] == cfg.runs for r in judged)
    runs = sum(r["survived"] for r in judged)
    p_hat = passed / len(judged)
    lo, hi = clopper_pearson(passed, len(judged))
    run_lo, run_hi = clopper_pearson(runs, len(judged) * cfg.runs)
    reasons = []
    if p_hat < cfg.threshold:
        reasons.append(f"the predicted probability of surviving the protocol 5/5 is "
                       f"{p_hat:.2f} [{lo:.2f}, {hi:.2f}], below the threshold "
                       f"{cfg.threshold:.2f}")
    if not margins["stable"] or (margins["disk_alpha"] or 0.0) < MIN_DISK_MARGIN:
        reasons.append(f"the controller's disk margin in the rig's loop on the fitted plant "
                       f"is below {MIN_DISK_MARGIN}")
    return {"p_hat": p_hat, "ci95": [lo, hi], "passed": passed, "scenarios": len(judged),
            "runs_survived": runs, "runs": len(judged) * cfg.runs,
            "run_rate": runs / (len(judged) * cfg.runs), "run_ci95": [run_lo, run_hi],
            "threshold": cfg.threshold, "deploy": not reasons, "reasons": reasons,
            "margins": margins, "tap_bound": tap_bound_on(fit.params, ctx.nominal),
            "per_scenario": judged}


def deploy(ctx: StepContext) -> dict[str, Any]:
    """The protocol on the board (5 runs of 40 s, the taps), after the operator's
    go-ahead; nothing where the certification refused or ``deploy`` is off."""
    cfg, cert = ctx.config, ctx.results["certify"]
    if not cert["deploy"]:
        return {"deployed": False, "why": "; ".join(cert["reasons"])}
    if not cfg.deploy:
        return {"deployed": False, "why": "--no-deploy"}
    policy = chosen_controller(ctx)
    if ctx.virtual:
        return _deploy_virtual(ctx, policy)
    return _deploy_real(ctx, policy)


def _deploy_virtual(ctx: StepContext, policy: Any) -> dict[str, Any]:
    from pendulab.virtual_lab.lab import run_lab
    from pendulab.virtual_lab.report import write_report

    cfg = ctx.config
    lab = scenario_lab(None, runs=cfg.runs, duration=cfg.duration, taps=cfg.taps.split(","),
                       seed=cfg.seed, cutoff_hz=cfg.cutoff_hz, base=ctx.board_config)
    task = ctx.progress.add("deploy", total=1)
    res = run_lab(policy, lab, ctx.nominal, name="commissioned")
    write_report({"commissioned": res}, ctx.dir)
    ctx.progress.update(task, 1, f"{res.survived}/{cfg.runs} survived")
    return {"deployed": True, "survived": int(res.survived), "runs": cfg.runs,
            "first_time_right": int(res.survived) == cfg.runs,
            "failures": [m.reason for m in res.metrics if not m.survived]}


def _deploy_real(ctx: StepContext, policy: Any) -> dict[str, Any]:
    from pendulab.rig.backend import open_backend
    from pendulab.rig.loop import run_rig
    from pendulab.virtual_lab.config import parse_taps

    cfg = ctx.config
    rig = replace(ctx.rig, cutoff_hz=cfg.cutoff_hz).validated()    # the designed filter
    times = [t.time for t in parse_taps(cfg.taps)]
    task = ctx.progress.add("deploy", total=cfg.runs)
    survived, failures = 0, []
    for i in range(cfg.runs):
        _go_ahead(ctx, f"deployment run {i + 1}/{cfg.runs} (raise the pendulum by hand; "
                       f"tap it at {cfg.taps})")
        backend = open_backend(ctx.board, rig, duration=cfg.duration, seed=cfg.seed,
                               params=ctx.nominal)
        res = run_rig(policy, backend, rig, ctx.dir / f"run-{i + 1}",
                      duration=cfg.duration, taps=times, notes="commissioned controller",
                      live=ctx.live(f"run-{i + 1}"))
        ok = res.reason in ("completed", "duration")
        survived += ok
        if not ok:
            failures.append(res.reason)
        ctx.progress.update(task, i + 1, f"{survived}/{i + 1} survived")
    return {"deployed": True, "survived": survived, "runs": cfg.runs,
            "first_time_right": survived == cfg.runs, "failures": failures}
