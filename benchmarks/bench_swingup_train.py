"""The trained swing-up (issue 29): the compiled JAX PPO's seeds on the protocol from
hanging, and its training time beside Stable-Baselines3 PPO's on the same task.

Training: ``pendulab train-swingup`` (:mod:`pendulab.swingup.trained`) with the default
:class:`pendulab.train.ppo.PPOHyper` (12 M steps of 10 ms per seed, 64 environments, a
plant of the plausible box per episode, exact state), seeds 0-7, into ``--out`` (a killed
benchmark resumes there). Each seed's policy is judged on the energy swing-up's protocol
(``benchmarks/bench_swingup.py``, the same seeds): 200 starts hanging on the nominal lab
model (generator seed 2) and 40 corners of the plausible box x 5 starts (seed 3), RK4 at
500 Hz, exact state, 45 s; with ``--lab`` also 20 runs through the virtual lab's loop
(``quanser-ip02``, ``start = "hanging"``, lab seed 4: quantized encoders, the 10 Hz
filter, one sample of delay, the x watchdog at 0.3 m). A seed passes issue 29's bar at
>= 90 % of the nominal 200. The seeds were fixed before any result was seen.

``--sensors rig`` trains with the rig's sensing in the loop (``PPOHyper(sensors="rig")``:
the encoders, the 10 Hz filter and one sample of delay in the task; docs/swingup.md), and
``--lab`` then also judges each policy through the virtual lab over the 40 corners x 5
(lab seed 5) and on the 40 development hidden rigs ``unknown:3000``-``3039`` x 5 (lab seed
5), as ``bench_swingup.py --lab`` judges the energy law. The rule that picks the default
between ``none`` and ``rig``, fixed before either ran with these cases (2026-12-25):
``rig`` becomes the default if its seeds meet the bar (>= 90 % nominal for >= 6 of 8) and
their runs succeeded over the three lab cases (20 + 200 + 200 per seed) outnumber the
exact-state seeds'.

The peer: SB3's PPO on ``pendulab/LabCartPoleSwingUp-v0`` with the same task, networks
and PPO numbers (``PPOConfig(task="swingup")``), seed 0, for ``--sb3-steps`` steps
(default 100 000; ``--sb3-steps 12000000`` trains it as long as a JAX seed): its wall time
and steps per second beside the JAX PPO's, what 12 M steps take it at that rate (an
extrapolation below 12 M, said as one), and its actor on the same protocol.

Run: ``python benchmarks/bench_swingup_train.py [--lab] [--seeds 0-7] [--out DIR]``
(about 35 minutes on this 2-core machine). Exits 1 when fewer than 6 of the seeds reach
90 %.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import pendulab  # noqa: F401  (float64)
from pendulab.controllers import Policy
from pendulab.robustness.uncertainty import load_uncertainty
from pendulab.stats import clopper_pearson
from pendulab.swingup.protocol import exact_cases, judge
from pendulab.swingup.trained import train_run
from pendulab.train.config import PLAUSIBLE_BOX, parse_seeds
from pendulab.train.ppo import PPOHyper

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import load_note


def protocol(policy: Policy) -> dict[str, dict]:
    """The energy swing-up's cases for one policy (module docstring)."""
    return exact_cases(policy, load_uncertainty().box())


def lab_case(policy: Policy) -> dict:
    from pendulab.virtual_lab.config import load_config
    from pendulab.virtual_lab.lab import run_lab

    cfg = load_config("quanser-ip02").replace("bench", protocol={
        "start": "hanging", "duration": 45.0, "taps": (), "runs": 20, "seed": 4})
    res = run_lab(policy, cfg)
    return judge(res.t, res.z, res.status)


def lab_wide_cases(policy: Policy, P) -> tuple[dict, dict]:
    """Through the virtual lab: the 40 corners x 5 runs and the 40 development hidden rigs
    x 5 runs of ``bench_swingup.py --lab`` (module docstring)."""
    from pendulab.params import NAMES, Params
    from pendulab.virtual_lab.config import load_config
    from pendulab.virtual_lab.lab import run_lab

    proto = {"start": "hanging", "duration": 45.0, "taps": (), "runs": 5, "seed": 5}
    cfg = load_config("quanser-ip02").replace("bench", protocol=proto)

    def runs(cfg, params=None):
        res = run_lab(policy, cfg, params)
        return judge(res.t, res.z, res.status)

    def joined(parts):
        return {k: np.concatenate([d[k] for d in parts]) for k in parts[0]}

    corners = joined([runs(cfg, Params.tree_unflatten(
        None, [np.asarray(getattr(P, n))[5 * i] for n in NAMES])) for i in range(40)])
    rigs = joined([runs(load_config(f"unknown:{seed}").replace("bench", protocol=proto))
                   for seed in range(3000, 3040)])
    return corners, rigs


def sb3_run(hp: PPOHyper, steps: int) -> tuple[float, float, Policy]:
    """SB3 PPO on the same task (module docstring): its wall time, steps per second and
    deterministic actor (exactly, as a ``sincos`` policy)."""
    from pendulab.baselines.ppo import make_agent
    from pendulab.baselines.ppo_config import PPOConfig
    from pendulab.baselines.sb3_policy import policy_from_sb3

    cfg = PPOConfig(task="swingup", randomize=dict(PLAUSIBLE_BOX), horizon=hp.horizon,
                    n_envs=hp.n_envs, n_steps=hp.n_steps,
                    batch_size=hp.n_envs * hp.n_steps // hp.minibatches,
                    n_epochs=hp.epochs, learning_rate=hp.learning_rate, gamma=hp.gamma,
                    gae_lambda=hp.gae_lambda, clip_range=hp.clip, ent_coef=hp.ent_coef,
                    vf_coef=hp.vf_coef, max_grad_norm=hp.max_grad_norm,
                    net_arch=hp.hidden, vf_arch=hp.hidden, log_std_init=hp.log_std_init,
                    normalize_obs=False, normalize_reward=False).resolved()
    t0 = time.perf_counter()
    model, _ = make_agent(cfg, 0)
    model.learn(steps)
    wall = time.perf_counter() - t0
    return wall, model.num_timesteps / wall, policy_from_sb3(model)


def _cell(j: dict) -> str:
    k, n = int(j["ok"].sum()), len(j["ok"])
    lo, hi = clopper_pearson(k, n)
    return f"{k}/{n} [{lo:.2f}, {hi:.2f}]"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="0-7")
    ap.add_argument("--out", default="runs/bench-swingup-train")
    ap.add_argument("--sb3-steps", type=int, default=100_000)
    ap.add_argument("--lab", action="store_true")
    ap.add_argument("--sensors", default="none", choices=("none", "rig"))
    args = ap.parse_args()
    print(load_note(), flush=True)
    hp = PPOHyper(sensors=args.sensors).validated()
    seeds = parse_seeds(args.seeds)
    body = train_run(hp, seeds, args.out, judge_runs=0, progress=True)
    print("| seed | wall time | nominal, 200 | 40 corners x 5 | time to upright (median) |"
          + (" lab, 20 runs | lab, 40 corners x 5 | lab, 40 hidden rigs x 5 |"
             if args.lab else ""))
    print("|---:|---:|---:|---:|---:|" + ("---:|---:|---:|" if args.lab else ""))
    passing, walls, lab_total = 0, [], 0
    for res in body["seeds"]:
        policy = Policy.load(Path(args.out) / f"policy-seed{res['seed']}.json")
        cases = protocol(policy)
        nom = cases["nominal"]
        passing += nom["ok"].mean() >= 0.9
        walls.append(res["wall_time_s"])
        up = nom["t_up"][np.isfinite(nom["t_up"])]
        lab = ""
        if args.lab:
            wide = (lab_case(policy), *lab_wide_cases(policy, cases["corner_params"]))
            lab_total += sum(int(j["ok"].sum()) for j in wide)
            lab = "".join(f" {_cell(j)} |" for j in wide)
        print(f"| {res['seed']} | {res['wall_time_s']:.0f} s | {_cell(nom)} | "
              f"{_cell(cases['corners'])} | "
              f"{np.median(up) if up.size else float('nan'):.2f} s |{lab}", flush=True)
    print(f"seeds at >= 90 % nominal: {passing} of {len(seeds)}"
          + (f"; lab runs succeeded, all three cases: {lab_total} of {420 * len(seeds)}"
             if args.lab else ""))
    jax_rate = hp.iterations * hp.n_envs * hp.n_steps / float(np.median(walls))
    if args.sb3_steps <= 0:
        print(f"JAX PPO: {np.median(walls):.0f} s per seed (median; {jax_rate:.0f} steps/s); "
              "SB3 not run (--sb3-steps 0)")
        return 0 if passing >= 6 else 1
    if hp.sensors != "none":
        print("SB3's environment has no sensing: its peer trains the exact-state task")
    wall, rate, sb3 = sb3_run(hp, args.sb3_steps)
    print(f"JAX PPO: {np.median(walls):.0f} s per seed (median; {jax_rate:.0f} steps/s, "
          f"compilation included); SB3 PPO: {wall:.0f} s for {args.sb3_steps} steps, "
          f"{rate:.0f} steps/s -> JAX/SB3 {jax_rate / rate:.1f}x; 12 M steps at SB3's rate "
          f"take {hp.iterations * hp.n_envs * hp.n_steps / rate / 3600:.2f} h"
          + (" (extrapolated)" if args.sb3_steps < hp.total_steps else ""))
    cases = protocol(sb3)
    lab = f", lab {_cell(lab_case(sb3))}" if args.lab else ""
    print(f"SB3 PPO seed 0 after {args.sb3_steps} steps: nominal {_cell(cases['nominal'])}, "
          f"corners {_cell(cases['corners'])}{lab}")
    return 0 if passing >= 6 else 1


if __name__ == "__main__":
    sys.exit(main())
