"""PPO (Stable-Baselines3) against REINFORCE: wall time to the paper's threshold.

Per seed, one after the other and alternating (the machine is shared; see ``_common``):

* REINFORCE: ``pendulab.train.train`` with the ``paper`` preset on one device, one
  seed, compilation included (``chunks.clear_executables()`` first, as a fresh
  ``pendulab train --seeds N`` process), as ``bench_train.py``'s single-seed runs;
* PPO: ``pendulab.baselines.train_ppo`` with the default :class:`PPOConfig` (the
  baseline's measured hyper-parameters), one torch thread, building the agent and
  writing its files included.

Both stop a seed when the mean undiscounted return of its last 100 training episodes
reaches 1950 (the paper's criterion, over the stochastic training episodes). The ratio
is the median PPO wall time over the median REINFORCE wall time, over the same seeds;
PPO's timesteps and episodes to the threshold are printed per seed.

Target (project issue 14): PPO reaches the threshold (every seed here); its ratio to
REINFORCE is reported, not bounded. Needs the ``sb3`` extra.

Run: ``python benchmarks/bench_ppo.py`` (seeds 0-2, about 6 minutes on 2 cores);
``--quick``: seed 0 only (about 2 minutes). Exits with status 1 on a FAIL.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import pendulab
from pendulab.batch import configure_cpu_devices

configure_cpu_devices()  # before any JAX computation

sys.path.insert(0, str(Path(__file__).parent))
import pendulab.train as T  # noqa: E402
from _common import load_note  # noqa: E402
from pendulab.baselines import PPOConfig, train_ppo  # noqa: E402
from pendulab.train import chunks as C  # noqa: E402
from pendulab.train.config import parse_seeds  # noqa: E402


def reinforce(seed: int, model: str, folder: Path) -> tuple[float, bool, int]:
    """(wall s, converged, episodes) of one REINFORCE seed, compile included."""
    C.clear_executables()
    t0 = time.perf_counter()
    r = T.train(T.preset("paper").replace(model=model, seeds=(seed,)), folder, devices=1)
    s = r.seeds[0]
    return time.perf_counter() - t0, s.converged, s.converged_at or s.episodes


def ppo(seed: int, cfg: PPOConfig, folder: Path):
    """(wall s, the seed's result) of one PPO seed, agent built and files written."""
    t0 = time.perf_counter()
    r = train_ppo(cfg.replace(seeds=(seed,)), folder)
    return time.perf_counter() - t0, r.seeds[0]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0-2", help="seeds, e.g. 0-2 or 0,3")
    parser.add_argument("--model", default="lab")
    parser.add_argument("--quick", action="store_true", help="seed 0 only")
    args = parser.parse_args(argv)
    seeds = (0,) if args.quick else parse_seeds(args.seeds)
    cfg = PPOConfig(model=args.model)
    print(f"pendulab {pendulab.__version__} PPO vs REINFORCE to the threshold "
          f"(mean of the last 100 returns >= 1950) on {args.model}; {load_note()}")
    print(f"  PPO: n_envs {cfg.n_envs}, n_steps {cfg.n_steps}, batch {cfg.batch_size}, "
          f"epochs {cfg.n_epochs}, lr {cfg.learning_rate:g}, log_std_init "
          f"{cfg.log_std_init:g}, actor {cfg.net_arch} ReLU, {cfg.torch_threads} thread")
    rf, pp = [], []
    with tempfile.TemporaryDirectory() as d:
        for s in seeds:
            wall, conv, eps = reinforce(s, args.model, Path(d) / f"rf{s}")
            rf.append((wall, conv))
            print(f"  seed {s}: REINFORCE {wall:6.1f} s, "
                  + (f"converged after {eps} episodes" if conv else "NOT converged"),
                  flush=True)
            wall, r = ppo(s, cfg, Path(d) / f"ppo{s}")
            pp.append((wall, r.converged))
            state = (f"converged after {r.timesteps_to_threshold} timesteps, "
                     f"{r.converged_at} episodes, at {r.wall_time_to_threshold_s:.1f} s"
                     if r.converged else f"NOT converged ({r.timesteps} timesteps)")
            print(f"  seed {s}: PPO       {wall:6.1f} s, {state}", flush=True)
    med_rf = statistics.median(w for w, _ in rf)
    med_pp = statistics.median(w for w, _ in pp)
    ratio = med_pp / med_rf
    print(f"  median wall time to threshold: REINFORCE {med_rf:.1f} s, PPO {med_pp:.1f} s; "
          f"ratio PPO / REINFORCE = {ratio:.1f}x ({len(seeds)} seed"
          f"{'s' if len(seeds) > 1 else ''})")
    ok = all(c for _, c in pp)
    print(f"  {'PASS' if ok else 'FAIL'}  PPO reaches the threshold on every seed "
          f"({sum(c for _, c in pp)}/{len(seeds)}); ratio {ratio:.1f}x reported")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
