"""One constrained controller's call at the rig's rate (issue 28's timing target): the
MPC's QP solve (DAQP, warm-started) and the safety filter, against the LQR's call, all
measured in the same run on the same states.

The states are those the controllers meet on the rig: the MPC's own run through the
virtual lab's protocol with taps (``quanser-ip02``, 40 s at 500 Hz, taps
``10:+14deg,25:-14deg``, seed 0, run 1: 20,000 samples, the taps' active constraints
included), fed in order, so the warm start sees what it sees in the loop. Each
controller is called as the rig loop calls it (:func:`pendulab.rig.loop` ``_policy_fn``:
the LQR and the filter compiled ahead of time, the MPC's NumPy solve as is). The filter
wraps the LQR (its own cost, not a network's). Target: the MPC's and the filter's p99
under 0.5 ms (the rig's 2 ms period leaves the rest for the read, the estimator and the
write). Ratios are against the LQR's median, measured in the same run.

Run: ``python benchmarks/bench_mpc.py`` (about a minute). Exits 1 when a target is missed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import numpy as np

import pendulab as pl
from pendulab import lqr, mpc
from pendulab.safety import GUARD_TAP_DEG, safety_filter
from pendulab.virtual_lab.config import load_config, parse_taps
from pendulab.virtual_lab.lab import run_lab
from pendulab.virtual_lab.sensors import tap_velocity

TARGET_P99_S = 0.5e-3


def states(runs: int = 1) -> np.ndarray:
    """The measured states the MPC saw in the lab's protocol, ``(n, 4)``."""
    import dataclasses

    cfg = load_config("quanser-ip02")
    cfg = dataclasses.replace(cfg, protocol=dataclasses.replace(
        cfg.protocol, runs=runs, taps=parse_taps("10:+14deg,25:-14deg")))
    res = run_lab(mpc.design("lab"), cfg)
    y, v = res.y[0], res.v[0]
    return np.stack([y[:, 0], v[:, 0], y[:, 1], v[:, 1]], axis=-1)


def compiled(controller):
    fn = jax.jit(lambda p, s: p(s)).lower(controller, np.zeros(4)).compile()
    return lambda s: float(fn(controller, s))


def times(call, zs: np.ndarray) -> np.ndarray:
    out = np.empty(len(zs))
    for i, z in enumerate(zs):
        t0 = time.perf_counter()
        call(z)
        out[i] = time.perf_counter() - t0
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="also write the figures to this file")
    args = ap.parse_args()
    zs = states()
    K = lqr.design("lab")
    m = mpc.design("lab")
    f = safety_filter(K, tap=tap_velocity(np.radians(GUARD_TAP_DEG), pl.Params()))
    cases = {"lqr": compiled(K), "mpc": m.scalar, "filter": compiled(f)}
    for call in cases.values():                 # warm-up (compilation, caches)
        times(call, zs[:200])
    m.stats.__init__()
    res = {name: times(call, zs) for name, call in cases.items()}
    base = float(np.median(res["lqr"]))
    rows, ok = {}, True
    print(f"{len(zs)} states of the MPC's lab run with taps; times per call (us)")
    print(f"{'case':8s} {'median':>8s} {'p99':>8s} {'max':>8s} {'median / lqr':>13s}")
    for name, t in res.items():
        med, p99, mx = (float(np.median(t)), float(np.percentile(t, 99)), float(t.max()))
        rows[name] = {"median_s": med, "p99_s": p99, "max_s": mx, "ratio_median": med / base}
        print(f"{name:8s} {1e6 * med:8.1f} {1e6 * p99:8.1f} {1e6 * mx:8.1f} {med / base:13.1f}")
        if name != "lqr" and p99 > TARGET_P99_S:
            ok = False
    s = m.stats
    print(f"mpc solver: {s.solves} solves, {s.failures} failures, {s.soft_violations} with a "
          f"soft limit violated, iterations mean {s.iterations / max(s.solves, 1):.2f}, max "
          f"{s.max_iterations}")
    rows["mpc_solver"] = {"solves": s.solves, "failures": s.failures,
                          "soft_violations": s.soft_violations,
                          "max_iterations": s.max_iterations}
    print(f"target: p99 under {1e3 * TARGET_P99_S:g} ms for mpc and filter: "
          f"{'met' if ok else 'MISSED'}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
