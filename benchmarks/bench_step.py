"""Single-environment step() rate: pendulab/LabCartPole-v0 against Gymnasium's CartPole-v1.

Target (project issue): pendulab's single env must step at least half as fast as
``CartPole-v1``, measured in the same run. Both envs come from ``gymnasium.make``, so
both carry the default wrappers (PassiveEnvChecker, OrderEnforcing, TimeLimit), and both
are driven the same way: precomputed random actions, ``reset()`` whenever an episode
ends (resets are part of real use, so they are timed too). Repeats alternate between
the two envs, so that load from other processes on the machine hits both alike, and the
median repeat is reported.

Run: ``python benchmarks/bench_step.py`` (about 10 s; ``--help`` for options). Exits with
status 1 when the ratio is below the target.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import gymnasium as gym
import numpy as np

import pendulab  # noqa: F401  (registers the pendulab/ IDs)

PENDULAB_ID = "pendulab/LabCartPole-v0"
CARTPOLE_ID = "CartPole-v1"


def steps_per_second(env: gym.Env, actions: list, n_steps: int) -> float:
    """Time ``n_steps`` calls of ``env.step`` (plus the resets they trigger)."""
    step, reset = env.step, env.reset
    n_act = len(actions)
    reset(seed=0)
    t0 = time.perf_counter()
    for i in range(n_steps):
        _, _, terminated, truncated, _ = step(actions[i % n_act])
        if terminated or truncated:
            reset()
    return n_steps / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=50_000, help="steps per repeat")
    parser.add_argument("--repeats", type=int, default=9, help="repeats per env (odd)")
    parser.add_argument("--target", type=float, default=0.5,
                        help="required rate ratio pendulab / CartPole-v1")
    args = parser.parse_args(argv)

    rng = np.random.default_rng(0)
    envs = {PENDULAB_ID: gym.make(PENDULAB_ID), CARTPOLE_ID: gym.make(CARTPOLE_ID)}
    actions = {
        PENDULAB_ID: [np.array([v], dtype=np.float32) for v in rng.uniform(-10, 10, 4096)],
        CARTPOLE_ID: [int(a) for a in rng.integers(0, 2, 4096)],
    }
    for env_id, env in envs.items():  # warm-up: first-step checker, caches
        steps_per_second(env, actions[env_id], 2_000)

    rates: dict[str, list[float]] = {env_id: [] for env_id in envs}
    for _ in range(args.repeats):
        for env_id, env in envs.items():
            rates[env_id].append(steps_per_second(env, actions[env_id], args.steps))

    median = {env_id: statistics.median(r) for env_id, r in rates.items()}
    ratio = median[PENDULAB_ID] / median[CARTPOLE_ID]
    print(f"single-env step() rate, median of {args.repeats} interleaved repeats of "
          f"{args.steps} steps (gymnasium.make, default wrappers, resets included)")
    for env_id in envs:
        spread = f"{min(rates[env_id]):.3g}..{max(rates[env_id]):.3g}"
        print(f"  {env_id:26s} {median[env_id]:12,.0f} steps/s   (range {spread})")
    verdict = "PASS" if ratio >= args.target else "FAIL"
    print(f"  ratio pendulab / CartPole-v1 = {ratio:.2f}   target >= {args.target:g}: "
          f"{verdict}")
    for env in envs.values():
        env.close()
    return 0 if verdict == "PASS" else 1


if __name__ == "__main__":
    sys.exit(main())
