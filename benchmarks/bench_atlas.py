"""The mismatch atlas: lock-step batched bisection against one call per point.

The issue's target: the full atlas for 2 controllers x (24 parameter directions + 8
imperfections), 64 runs per bisection point, in under 60 s on the 2-core machine.
Controllers: the lab LQR and the same gain in the paper's 4-36-10-1 ReLU network
(``controllers.linear_as_mlp``: a network with a trained one's arithmetic). Success: the
paper's criterion (default).

* **batched** - :func:`pendulab.robustness.atlas.run_atlas`: every knob's midpoint in one
  batched call per iteration (parameters: one ``batch.rollout`` per controller with
  per-trajectory parameters; imperfections: the lab kernel vmapped over points, one
  compilation per loop delay / rate value).
* **baseline** - the same bisection (same points, same runs), one evaluation call per
  point: ``evaluate.pair_metrics`` for a parameter, ``virtual_lab.run_lab`` for an
  imperfection (the criterion's lab configuration, the evaluation's starts).

The full atlas (with the plausible points, the joint worst case and the largest
survivable tap) is timed cold, compilation included (a user's first run), against the
baseline's bisection alone, also cold; then the batched bisection alone once more in the
same process (its compiled programs reused). Run:
``python benchmarks/bench_atlas.py`` (a few minutes: the baseline dominates);
``--knobs B_c,delay`` for a subset. Exits with status 1 when the target is missed.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

import pendulab  # noqa: F401  (float64)
from pendulab.batch import configure_cpu_devices

configure_cpu_devices()

from pendulab import controllers, lqr  # noqa: E402
from pendulab.evaluate.core import DEFAULT_BOX, eval_settings, initial_states, pair_metrics  # noqa: E402
from pendulab.params import Params  # noqa: E402
from pendulab.robustness.atlas import imperfection_config, run_atlas  # noqa: E402
from pendulab.robustness.bisect import bisect_lockstep  # noqa: E402
from pendulab.robustness.knobs import select_knobs  # noqa: E402
from pendulab.virtual_lab.config import load_config  # noqa: E402
from pendulab.virtual_lab.lab import run_lab  # noqa: E402

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import load_note  # noqa: E402


def baseline(ctrls: dict, knobs: list[str] | None, runs: int, iterations: int) -> list:
    """The same bisection, one pair_metrics / run_lab call per point."""
    cfg = load_config("quanser-ip02")
    s = eval_settings(episodes=runs)
    z0 = initial_states(runs, DEFAULT_BOX, 0)
    ccfg = cfg.replace("bench", protocol={"runs": runs, "taps": (), "duration": s.duration},
                       safety={"watchdog": True, "x_limit": s.x_bound,
                               "alpha_limit": s.alpha_bound})
    nominal = Params()
    out = []
    for ctrl in ctrls.values():
        for knob in select_knobs(cfg, knobs):
            def one(points, knob=knob, ctrl=ctrl):
                (_, v), = points
                if knob.kind == "parameter":
                    p = Params(**{knob.name: getattr(nominal, knob.name) * (1 + v)})
                    return [pair_metrics("lab", ctrl, z0, eval_settings(episodes=runs,
                                                                        params=p)).successes]
                c, tap = imperfection_config(ccfg, knob, v)
                if tap:
                    from pendulab.virtual_lab.sections import Tap
                    c = c.replace(protocol={"taps": (Tap(0.5 * s.duration, np.radians(tap)),)})
                return [run_lab(ctrl, c, z0=z0).survived]

            # lock-step machinery with one knob: one call per point
            out += bisect_lockstep([knob], lambda pts, f=one: f(pts), runs,
                                   lambda k, n: k / n < 0.5, iterations=iterations)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=64)
    parser.add_argument("--iterations", type=int, default=8)
    parser.add_argument("--knobs", default="", help="comma-separated knob specs (all)")
    parser.add_argument("--target", type=float, default=60.0, help="seconds, full atlas")
    parser.add_argument("--no-baseline", action="store_true")
    args = parser.parse_args(argv)
    knobs = [k for k in args.knobs.split(",") if k] or None
    K = lqr.design("lab").metadata["K"]
    ctrls = {"lqr": lqr.design("lab"), "mlp": controllers.linear_as_mlp(K)}
    print(f"# mismatch atlas, 2 controllers, {args.runs} runs/point, "
          f"{args.iterations} iterations; {load_note()}")
    # cold first (compilation included, as a user's first run), then the bisection alone
    # in the same process (compiled programs reused: the run time proper)
    t0 = time.perf_counter()
    run_atlas(ctrls, runs=args.runs, iterations=args.iterations, knobs=knobs)
    t_full = time.perf_counter() - t0
    t0 = time.perf_counter()
    run_atlas(ctrls, runs=args.runs, iterations=args.iterations, knobs=knobs,
              joint=False, tap=False)
    t_batched = time.perf_counter() - t0
    print("| case | seconds | ratio to baseline |")
    print("|---|---:|---:|")
    if not args.no_baseline:
        t0 = time.perf_counter()
        baseline(ctrls, knobs, args.runs, args.iterations)
        t_base = time.perf_counter() - t0
        print(f"| baseline: one call per point (bisection only, cold) | {t_base:.1f} | "
              "1.00x |")
        print(f"| batched: full atlas (+ plausible, joint worst case, largest tap), cold | "
              f"{t_full:.1f} | {t_base / t_full:.2f}x faster |")
        print(f"| batched: bisection only, compiled programs reused | {t_batched:.1f} | "
              f"{t_base / t_batched:.2f}x faster |")
    else:
        print(f"| batched: full atlas, cold | {t_full:.1f} | - |")
        print(f"| batched: bisection only, compiled programs reused | {t_batched:.1f} | - |")
    if knobs is None and t_full > args.target:
        print(f"MISSED: full atlas {t_full:.1f} s > target {args.target:g} s")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
