"""Training recipes: the robust recipe's wall time to threshold against the paper's, and
whether their controllers survive the rig's tap protocol.

Trains ``--seeds`` seeds of each recipe on the lab model (the recipes alternate, ``paper``
first, so machine load hits both alike), then runs each converged controller through the
virtual lab's ``quanser-ip02`` protocol with taps ``10:+14deg,25:-14deg`` (energy
calibration, 5 runs). Prints per recipe the median wall time to the threshold per
controller, the ratio robust / paper (target: at most 3), and the seeds surviving 5/5
(target for robust: at least 7 of 8).

``--ablation`` instead trains the variants that led to the robust recipe
(docs/training.md), 4 seeds each, and prints their tap survival.

    python benchmarks/bench_recipes.py                 # about 5 minutes on 2 cores
    python benchmarks/bench_recipes.py --ablation      # about 15 minutes
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

import pendulab.train as T
from _common import load_note
from pendulab.controllers import Policy
from pendulab.virtual_lab import load_config, parse_taps, run_lab

TAPS = "10:+14deg,25:-14deg"
#: The variants of docs/training.md's table, in its order.
ABLATION: dict[str, dict] = {
    "paper": {},
    "centring": {"reward_x": 1.0, "reward_voltage": 0.05},
    "taps in 0.3 m": {"x_threshold": 0.3, "reward_x": 1.0, "reward_voltage": 0.02,
                      "tap_rate": 0.1, "tap_angle": math.radians(14), "threshold": 1800.0},
    "  + odd": {"x_threshold": 0.3, "reward_x": 1.0, "reward_voltage": 0.02, "tap_rate": 0.1,
                "tap_angle": math.radians(14), "threshold": 1800.0, "symmetry": "odd"},
    "  + upright, 0.2 taps/s": {"x_threshold": 0.3, "reward_x": 1.0, "reward_alpha": 2.0,
                                "tap_rate": 0.2, "tap_angle": math.radians(14),
                                "threshold": 1700.0, "symmetry": "odd"},
    "robust (0.25 m)": {},  # the recipe itself
}


def tap_survival(policy_path: str) -> int:
    """Runs (of 5) a controller survives the protocol with taps."""
    cfg = load_config("quanser-ip02").replace(protocol={"taps": parse_taps(TAPS)})
    return run_lab(Policy.load(policy_path), cfg).survived


def run_recipe(cfg: T.TrainConfig, out: Path) -> dict:
    t0 = time.perf_counter()
    res = T.train(cfg, out)
    wall = time.perf_counter() - t0
    times = [s.wall_time_s for s in res.seeds if s.converged and s.wall_time_s is not None]
    surv = [tap_survival(str(s.policy)) if s.converged else None for s in res.seeds]
    return {"wall": wall, "median": statistics.median(times) if times else math.nan,
            "converged": len(res.converged), "survival": surv,
            "episodes": [s.converged_at for s in res.seeds]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--ablation", action="store_true")
    parser.add_argument("--target-ratio", type=float, default=3.0)
    args = parser.parse_args(argv)
    print(load_note())
    seeds = tuple(range(4 if args.ablation else args.seeds))
    if args.ablation:
        cases = {name: (T.preset("robust") if name.startswith("robust")
                        else T.preset("paper").replace(**changes))
                 for name, changes in ABLATION.items()}
    else:
        cases = {"paper": T.preset("paper"), "robust": T.preset("robust")}
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, cfg) in enumerate(cases.items()):
            results[name] = r = run_recipe(cfg.replace(seeds=seeds), Path(tmp) / str(i))
            ok = sum(1 for s in r["survival"] if s == 5)
            print(f"{name:26s} converged {r['converged']}/{len(seeds)}, median wall time to "
                  f"threshold {r['median']:.1f} s per controller (run {r['wall']:.0f} s), "
                  f"episodes {r['episodes']}; taps survived 5/5 by {ok}/{len(seeds)} seeds "
                  f"{r['survival']}")
    if args.ablation:
        return 0
    ratio = results["robust"]["median"] / results["paper"]["median"]
    ok = sum(1 for s in results["robust"]["survival"] if s == 5)
    print(f"robust / paper wall time to threshold: {ratio:.2f}x (target <= "
          f"{args.target_ratio:g}x); robust seeds surviving the taps: {ok}/{len(seeds)} "
          f"(target >= 7/8)")
    return 0 if ratio <= args.target_ratio and ok >= math.ceil(7 * len(seeds) / 8) else 1


if __name__ == "__main__":
    sys.exit(main())
