"""First time right on rigs nobody has seen: ``pendulab commission`` from scratch on the
hidden rigs ``unknown:1001`` ... ``unknown:1024``, against four baselines on the same
rigs (docs/commission.md, "The benchmark, fixed before any result").

Per rig: commissioning's wall time, its predicted probability of surviving the protocol
5/5 and its decision; then the judgement, the benchmark's own protocol run, which no step
of commissioning sees: ``pendulab lab --preset unknown:SEED --runs 5 --duration 40 --taps
10:+14deg,25:-14deg --tap-calibration energy --seed 2026`` with the deployed controller.
A refused rig is not first time right (the rate), and is reported apart; the prediction's
calibration (Brier score) compares the predicted probability with the judged outcome of
the controller commissioning certified, deployed or not.

Baselines, judged the same way: the LQR designed on the paper's table; the LQR (default
weights) designed on commissioning's fitted plant; the paper recipe and the robust recipe
trained once on the table (REINFORCE, seed 0, the lab model) without identification; all
with the rig's default velocity filter (10 Hz). Where commissioning runs another filter
(``--cutoff-hz``), the LQR on the table with that filter is a fifth baseline
(``lqr-table-60hz``), so that a faster filter alone is not counted as commissioning's.

Two diagnostics read the rig's truth after its commissioning has finished (never an
input to it): the LQR candidates of commissioning (``DEFAULT_CANDIDATES``) designed on the
rig's true parameters, judged the same way: ``lqr-truth`` the default weights, ``truth-any``
whether any candidate passes 5/5 (what the LQR family could do with the parameters known
exactly; the unmodelled effects stay unknown to it), at the rig's 10 Hz velocity filter
as when they were defined (``bench_commission_bound.py --cutoff-hz`` judges the LQR on
the truth at another).

The rigs and the judging seed are fixed here and in docs/commission.md; never change them
to make a number pass.

A third diagnostic (added 2026-12-25, declared before it was computed): the judgement is one
draw of a 5-run protocol, so a controller whose runs each survive with probability 0.75
passes 5/5 one time in four. ``p_true`` repeats the judging protocol on the rig's truth
with :data:`TRUTH_RUNS` fresh protocol seeds (``JUDGE_SEED + 1000 j``, ``j = 1 ...``; the
judge's own excluded) and counts the 5/5: for the controller commissioning certified, and
for the table's LQR at commissioning's filter. From it: the *expected* first-time-right
rate (the mean over rigs of ``p_true`` where deployed, 0 where refused; for the blind
baseline the mean of its ``p_true``), and the prediction's calibration against the
truth's rate (the mean of ``(p_hat - p_true)^2``). Never an input to commissioning or to
the judgement.

A fourth, for the target restated in docs/commission.md (proposed in stops 42-44, before
this was computed): each rig's tap bound on its truth (``bound_m``, the true parameters and
10 V times the true amplifier gain, as ``bench_commission_bound.py``), which sorts the rigs
into those within the LQR family's measured reach (below ``LQR_REACH[0]``), beyond it (from
``LQR_REACH[1]``) and the band between; per group the expected first time right, and the
deployments whose ``p_true`` is below the threshold. Never an input to commissioning.

Prints a line per rig and the totals with 95 % Clopper-Pearson
intervals; ``--json FILE`` writes everything.

    python benchmarks/bench_commission.py              # about 24 x 4 min + training
    python benchmarks/bench_commission.py --rigs 4     # the first 4 rigs only
    python benchmarks/bench_commission.py --out DIR    # keep everything; rerun resumes
    python benchmarks/bench_commission.py --seeds 4000-4039 --out DIR   # development rigs
    python benchmarks/bench_commission.py --out DIR --plot calibration.png

``--seeds`` runs the same on other hidden rigs (the development rigs 4000-4039, where
commissioning's settings are chosen; the targets are judged on the benchmark's rigs only).
``--plot PNG`` draws the prediction against the truth's rate, one point per rig.

With ``--out`` each judged rig's record is kept (``DIR/rig-SEED/bench.json``) and a rerun
takes it as it is, so an interrupted benchmark resumes where it stopped (its wall times
are those of the first, uninterrupted commissioning of each rig).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import load_note
from pendulab import lqr
from pendulab._internal.io import atomic_write_text as write_atomic
from pendulab.commission import CommissionConfig, commission
from pendulab.commission.config import DEFAULT_CANDIDATES, STEPS
from pendulab.commission.steps import filtered
from pendulab.controllers import Policy
from pendulab.params import Params
from pendulab.rig.config import load_rig
from pendulab.stats import clopper_pearson
from pendulab.train.config import parse_seeds
from pendulab.virtual_lab import load_config, parse_taps, run_lab

#: The hidden rigs of the benchmark (docs/commission.md): fixed before any result.
SEEDS: tuple[int, ...] = tuple(range(1001, 1025))
#: The judging protocol's seed (docs/commission.md).
JUDGE_SEED = 2026
TAPS = "10:+14deg,25:-14deg"
BASELINES = ("lqr-table", "lqr-fit", "paper-table", "robust-table")
#: The truth's rate: repetitions of the judging protocol on the rig's truth (module
#: docstring), fixed before it was computed.
TRUTH_RUNS = 24


def judge(controller: Policy, seed: int, cutoff_hz: float = 10.0,
          protocol_seed: int = JUDGE_SEED) -> int:
    """Runs (of 5) ``controller`` survives on ``unknown:seed``: the benchmark's protocol,
    with the velocity filter ``controller`` is deployed with (the rig's default 10 Hz for
    every baseline; commissioning's ``cutoff_hz``); ``protocol_seed`` the judge's own
    unless the truth's rate repeats it (:func:`truth_rate`)."""
    cfg = load_config(f"unknown:{seed}").replace(
        "bench_commission", protocol={"runs": 5, "duration": 40.0, "seed": protocol_seed,
                                      "taps": parse_taps(TAPS), "tap_calibration": "energy",
                                      "start": "hand-raise"},
        sensors={"filter_cutoff_hz": float(cutoff_hz)})
    return int(run_lab(controller, cfg).survived)


def truth_judged(seed: int) -> dict[str, int]:
    """The diagnostics: every LQR candidate designed on the rig's true parameters, judged."""
    from pendulab.virtual_lab.unknown import true_parameters

    truth = true_parameters(seed)
    runs = [judge(lqr.design("lab", truth, Q=q[:4], R=q[4]), seed) for q in DEFAULT_CANDIDATES]
    return {"lqr-truth": runs[0], "truth-any": 5 if max(runs) == 5 else max(runs)}


def truth_rate(controller: Policy | None, seed: int, cutoff_hz: float) -> float:
    """``p_true``: the fraction of :data:`TRUTH_RUNS` repetitions of the judging protocol
    (fresh protocol seeds, the judge's own excluded) that ``controller`` survives 5/5 on
    ``unknown:seed`` (0 where there is no controller)."""
    if controller is None:
        return 0.0
    return sum(judge(controller, seed, cutoff_hz, JUDGE_SEED + 1000 * j) == 5
               for j in range(1, TRUTH_RUNS + 1)) / TRUTH_RUNS


def truth_rates(certified: Policy | None, lqr_table: Policy, seed: int,
                cutoff_hz: float) -> dict[str, float]:
    """The record's ``p_true``: of the certified controller, and of the table's LQR at
    commissioning's filter."""
    return {"commission": truth_rate(certified, seed, cutoff_hz),
            _faster(cutoff_hz): truth_rate(lqr_table, seed, cutoff_hz)}


def truth(seed: int) -> tuple[Params, float]:
    """``unknown:seed``'s true parameters and its amplifier's gain (revealed)."""
    from pendulab.virtual_lab.unknown import true_parameters, unknown_sections

    gain = unknown_sections(seed).get("effects", {}).get("amplifier_gain", 1.0)
    return true_parameters(seed), float(gain)


def truth_bound(seed: int) -> float | None:
    """The tap bound on ``unknown:seed``'s truth (m; None where no voltage sequence
    recovers the tap): its true parameters, 10 V times its true amplifier gain."""
    from pendulab.commission.loop import tap_bound_on

    p, gain = truth(seed)
    return tap_bound_on(p, voltage_limit=10.0 * gain)["travel_m"]


def reach_summary(rows: list[dict], threshold: float) -> str:
    """The restated target's figures (module docstring): per reach group the rigs, the
    expected first time right, and the deployments below ``threshold`` by ``p_true``."""
    from pendulab.commission.loop import LQR_REACH

    def bound(r: dict) -> float:
        return float("inf") if r["bound_m"] is None else r["bound_m"]

    groups = {"within": [r for r in rows if bound(r) < LQR_REACH[0]],
              "band": [r for r in rows if LQR_REACH[0] <= bound(r) < LQR_REACH[1]],
              "beyond": [r for r in rows if bound(r) >= LQR_REACH[1]]}
    out = []
    for name, group in groups.items():
        expected = sum(r["p_true"]["commission"] * r["deployed"] for r in group)
        low = sum(r["deployed"] and r["p_true"]["commission"] < threshold for r in group)
        refused = sum(not r["deployed"] for r in group)
        out.append(f"{name} {len(group)} rigs: expected first time right {expected:.2f}"
                   f"/{len(group)}, refused {refused}, deployed below {threshold:g} by "
                   f"p_true {low}")
    return (f"by the truth's tap bound (reach {LQR_REACH[0]:g}-{LQR_REACH[1]:g} m): "
            + "; ".join(out))


def certified_in(folder: Path) -> Policy | None:
    """The controller a finished commissioning in ``folder`` certified (behind the safety
    filter where its design chose it), or None."""
    design, identify = (folder / f"{STEPS.index(s) + 1}-{s}" for s in ("design", "identify"))
    if not (design / "controller.json").is_file():      # nothing certified
        return None
    result = json.loads((design / "step.json").read_text())["result"]
    return filtered(Policy.load(design / "controller.json"),
                    Params.from_toml(identify / "params.toml"), result, load_rig())


def trained(recipe: str, folder: Path) -> tuple[Policy | None, float]:
    """The recipe's controller trained on the table (seed 0), and its training time."""
    import pendulab.train as T

    run = folder / recipe
    res = (T.resume(run) if (run / "config.toml").is_file()     # an interrupted benchmark
           else T.train(T.preset(recipe).replace(seeds=(0,)), run))
    seed = res.seeds[0]
    policy = Policy.load(seed.policy) if seed.policy is not None else None
    return policy, float(seed.wall_time_s or 0.0)


def commission_rig(seed: int, out: Path, config: CommissionConfig | None = None) -> dict:
    """Commission ``unknown:seed`` from scratch into ``out`` (default settings where
    ``config`` is None); its record."""
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    res = commission(f"virtual:unknown:{seed}", out, config or CommissionConfig(),
                     progress=False, log=lambda _line: None)
    wall = time.perf_counter() - t0
    fitted = out / res["identify"]["folder"] / "params.toml"    # absent: no converged fit
    p_hat = res["certify"]["p_hat"]
    return {"seed": seed, "wall_s": wall, "p_hat": 0.0 if p_hat is None else p_hat,
            "deployed": bool(res["deploy"]["deployed"]), "controller": certified_in(out),
            "lqr_fit": lqr.design("lab", Params.from_toml(fitted)) if fitted.is_file()
            else None,
            "steps_s": {k: json.loads((out / v["folder"] / "step.json").read_text())["seconds"]
                        for k, v in res.items()}}


def plot_calibration(rows: list[dict], path: Path, title: str) -> None:
    """Each rig's predicted P(5/5) against its certified controller's truth's rate
    ``p_true``, deployed and refused apart, with the threshold and the diagonal."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(5.2, 5.6), dpi=150)
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, zorder=1, label="prediction = truth")
    threshold = CommissionConfig.threshold
    ax.axvline(threshold, color="0.3", ls=":", lw=1, label=f"threshold {threshold:g}")
    jitter = np.random.default_rng(0)   # points on one spot drawn apart, a little
    for deployed, colour, label in ((True, "tab:green", "deployed"),
                                    (False, "tab:red", "refused")):
        pts = [(r["p_hat"], r["p_true"]["commission"]) for r in rows
               if bool(r["deployed"]) is deployed]
        if not pts:
            continue
        x, y = np.asarray(pts).T + jitter.uniform(-0.008, 0.008, (2, len(pts)))
        ax.scatter(x, y, s=28, color=colour, alpha=0.75, edgecolor="k", lw=0.4, zorder=3,
                   label=f"{label} ({len(pts)})")
    for r in rows:
        p, t = r["p_hat"], r["p_true"]["commission"]
        if abs(p - t) > 0.2 or 0.3 < p < 0.9:      # the misses and the middling
            ax.annotate(str(r["seed"]), (p, t), textcoords="offset points", xytext=(5, -9),
                        fontsize=7)
    ax.set(xlim=(-0.04, 1.04), ylim=(-0.04, 1.04), xlabel="certification's P(5/5)",
           ylabel=f"truth's rate: 5/5 in {TRUTH_RUNS} repetitions of the protocol",
           title=f"Commissioning's prediction against the truth\n({title})")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2, fontsize=8,
              frameon=False)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def _faster(cutoff_hz: float) -> str:
    """The name of the baseline "the LQR on the table with commissioning's filter"."""
    return f"lqr-table-{cutoff_hz:g}hz"


def _rate(k: int, n: int) -> str:
    lo, hi = clopper_pearson(k, n)
    return f"{k}/{n} = {k / n:.0%} [{lo:.0%}, {hi:.0%}]"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rigs", type=int, default=len(SEEDS))
    parser.add_argument("--out", type=Path, default=None, help="keep the commissionings")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--safety-filter", action="store_true",
                        help="each LQR candidate also behind the safety filter")
    parser.add_argument("--cutoff-hz", type=float, default=CommissionConfig.cutoff_hz,
                        help="commissioning's velocity filter (Hz)")
    parser.add_argument("--tune", type=int, default=CommissionConfig.tune,
                        help="commissioning's gain-tuning evaluations (0: off)")
    parser.add_argument("--compensation", type=float, default=CommissionConfig.compensation,
                        help="commissioning's Coulomb compensation (fraction of the fit's)")
    parser.add_argument("--seeds", default=None,
                        help="other hidden rigs, e.g. 4000-4039 (default: the benchmark's)")
    parser.add_argument("--plot", type=Path, default=None,
                        help="draw the prediction against the truth's rate (PNG)")
    args = parser.parse_args(argv)
    seeds = SEEDS[:args.rigs] if args.seeds is None else tuple(parse_seeds(args.seeds))
    print(f"bench_commission ({load_note()}); rigs {seeds[0]}-{seeds[-1]}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = args.out or Path(tmp)
        table = {"lqr-table": lqr.design("lab", Params())}
        for recipe in ("paper", "robust"):
            policy, seconds = trained(recipe, work / "train")
            table[f"{recipe}-table"] = policy
            print(f"  trained {recipe} on the table in {seconds:.0f} s"
                  + ("" if policy is not None else " (diverged: counts as failing)"))
        for seed in seeds:
            kept = work / f"rig-{seed}" / "bench.json"
            if args.out is not None and kept.is_file():
                rec = json.loads(kept.read_text())
                if "truth" not in rec:          # kept by an earlier version of this script
                    rec["truth"] = truth_judged(seed)
                    write_atomic(kept, json.dumps(rec, indent=1, default=float))
                faster = _faster(args.cutoff_hz)
                if args.cutoff_hz != 10.0 and faster not in rec["baselines"]:
                    rec["baselines"][faster] = judge(table["lqr-table"], seed, args.cutoff_hz)
                    write_atomic(kept, json.dumps(rec, indent=1, default=float))
                if "p_true" not in rec:         # the truth's rate, added 2026-12-25
                    rec["p_true"] = truth_rates(certified_in(kept.parent),
                                                table["lqr-table"], seed, args.cutoff_hz)
                    write_atomic(kept, json.dumps(rec, indent=1, default=float))
                if "bound_m" not in rec:        # the truth's tap bound, added in stop 44
                    rec["bound_m"] = truth_bound(seed)
                    write_atomic(kept, json.dumps(rec, indent=1, default=float))
                rows.append(rec)
                print(f"  unknown:{seed}: kept from {kept}; LQR on the truth "
                      f"{rec['truth']['lqr-truth']}/5, any candidate "
                      f"{rec['truth']['truth-any']}/5", flush=True)
                continue
            config = CommissionConfig(safety_filter=args.safety_filter,
                                      cutoff_hz=args.cutoff_hz, tune=args.tune,
                                      compensation=args.compensation)
            rec = commission_rig(seed, work / f"rig-{seed}", config)
            certified, lqr_fit = rec.pop("controller"), rec.pop("lqr_fit")
            survived = judge(certified, seed, args.cutoff_hz) if certified is not None else 0
            base = {"lqr-fit": judge(lqr_fit, seed) if lqr_fit is not None else 0}
            for name, policy in table.items():
                base[name] = judge(policy, seed) if policy is not None else 0
            if args.cutoff_hz != 10.0:      # the table's LQR with commissioning's filter too
                base[_faster(args.cutoff_hz)] = judge(table["lqr-table"], seed,
                                                      args.cutoff_hz)
            rec.update(survived=survived, right=rec["deployed"] and survived == 5,
                       baselines=base, truth=truth_judged(seed),
                       p_true=truth_rates(certified, table["lqr-table"], seed,
                                          args.cutoff_hz), bound_m=truth_bound(seed))
            rows.append(rec)
            write_atomic(kept, json.dumps(rec, indent=1, default=float))
            print(f"  unknown:{seed}: {rec['wall_s']:.0f} s, P(5/5) {rec['p_hat']:.2f}, "
                  f"{'deployed' if rec['deployed'] else 'refused'}, certified controller "
                  f"{survived}/5; baselines " + ", ".join(f"{k} {v}/5" for k, v in base.items()),
                  flush=True)
    n = len(rows)
    right = sum(r["right"] for r in rows)
    refused = [r for r in rows if not r["deployed"]]
    brier = statistics.fmean((r["p_hat"] - (r["survived"] == 5)) ** 2 for r in rows)
    deployed_fail = sum(r["deployed"] and r["survived"] < 5 for r in rows)
    print(f"decisions: deployed and survived {right}, deployed and failed {deployed_fail}, "
          f"refused where the certified controller survives "
          f"{sum(r['survived'] == 5 for r in refused)}, refused where it fails "
          f"{sum(r['survived'] < 5 for r in refused)}")
    print(f"commission: first time right {_rate(right, n)}; refused {len(refused)} "
          f"(of which the certified controller would have failed: "
          f"{sum(r['survived'] < 5 for r in refused)}); Brier score {brier:.3f}; wall time "
          f"median {statistics.median(r['wall_s'] for r in rows):.0f} s, max "
          f"{max(r['wall_s'] for r in rows):.0f} s")
    best_baseline = 0
    for name in BASELINES + ((_faster(args.cutoff_hz),) if args.cutoff_hz != 10.0 else ()):
        k = sum(r["baselines"][name] == 5 for r in rows)
        best_baseline = max(best_baseline, k)
        print(f"  baseline {name:13s} first time right {_rate(k, n)}")
    for name in ("lqr-truth", "truth-any"):
        print(f"  diagnostic {name:11s} 5/5 on "
              f"{_rate(sum(r['truth'][name] == 5 for r in rows), n)}")
    p_true = [r["p_true"]["commission"] for r in rows]
    expected = statistics.fmean(p * r["deployed"] for p, r in zip(p_true, rows, strict=True))
    blind = statistics.fmean(r["p_true"][_faster(args.cutoff_hz)] for r in rows)
    calibration = statistics.fmean((r["p_hat"] - p) ** 2
                                   for p, r in zip(p_true, rows, strict=True))
    print(f"  diagnostic p_true ({TRUTH_RUNS} repetitions on the truth): expected first "
          f"time right {expected:.1%}, the table's LQR at {args.cutoff_hz:g} Hz {blind:.1%}; "
          f"calibration mean (p_hat - p_true)^2 {calibration:.3f}")
    print("  diagnostic " + reach_summary(rows, CommissionConfig().threshold))
    if args.json:
        write_atomic(args.json, json.dumps(rows, indent=1, default=float))
    if args.plot:
        plot_calibration(rows, args.plot, "benchmark rigs" if args.seeds is None
                         else f"hidden rigs {args.seeds}")
    # issue 24's targets: 95 % first time right, more often than every baseline, and one
    # rig in at most 5 minutes
    met = right >= 0.95 * n and right > best_baseline \
        and max(r["wall_s"] for r in rows) <= 300.0 and seeds == SEEDS
    print("targets " + ("met" if met else "missed"))
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
