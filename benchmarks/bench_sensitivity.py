"""Local sensitivity: forward-mode AD against the complex step and reverse-mode AD.

The issue's targets, on the 40 s horizon, 12 parameters, one trajectory: forward mode at
least 5x faster than the complex step (all 12 perturbations in one batched complex run)
and at least 20x faster than reverse mode (``jax.jacrev``, the paper's JAX comparison).
Every method runs the same compiled simulation
(:func:`pendulab.sensitivity.local.local_sensitivity`:
same ``control_step``, semi-implicit Euler, h = 0.01 s), compile time excluded (one
warm-up call), repeats interleaved across methods, medians reported. The agreement of the
methods (relative mean square error) is printed next to the times.

Cases: the uncontrolled lab model (the paper's 1 s figure) and the lab model under the
paper's 4-36-10 ReLU network (``controllers.linear_as_mlp`` of the LQR gain: a network of
the paper's shape that balances), each over 1 s and 40 s.

Run: ``python benchmarks/bench_sensitivity.py`` (about a minute; reverse mode over 40 s
dominates). Exits with status 1 when a target is missed.
"""

from __future__ import annotations

import argparse
import statistics
import sys

import jax

import pendulab  # noqa: F401  (float64)
from pendulab import controllers, lqr
from pendulab.sensitivity import local as sens

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import interleaved, load_note

METHODS = ("forward", "complex-step", "reverse")
Z0 = (0.0, 0.0, 0.1, 0.0)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="repeats per method (odd)")
    parser.add_argument("--horizons", default="1,40", help="comma-separated seconds")
    parser.add_argument("--target-complex", type=float, default=5.0)
    parser.add_argument("--target-reverse", type=float, default=20.0)
    args = parser.parse_args(argv)
    horizons = [float(h) for h in args.horizons.split(",")]

    cases = {"uncontrolled": controllers.zero(),
             "MLP 4-36-10": controllers.linear_as_mlp(lqr.design("lab").metadata["K"])}
    print(f"# local sensitivity, 12 parameters, lab model; {load_note()}")
    print("| controller | horizon | forward | complex step | reverse | complex/forward "
          "| reverse/forward | max rel. MSE |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    failed = []
    for name, ctrl in cases.items():
        for horizon in horizons:
            kernels, results = {}, {}
            for m in METHODS:
                kernel, kargs, _ = sens.prepare("lab", ctrl, Z0, horizon, method=m)
                jax.block_until_ready(kernel(*kargs))  # compile
                kernels[m] = lambda k=kernel, a=kargs: jax.block_until_ready(k(*a))
                results[m] = sens.local_sensitivity("lab", ctrl, Z0, horizon, method=m)
            times = interleaved(kernels, args.repeats)
            med = {m: statistics.median(t) for m, t in times.items()}
            err = max(sens.relative_mse(results[a].S, results[b].S)
                      for a in METHODS for b in METHODS if a != b)
            rc, rr = med["complex-step"] / med["forward"], med["reverse"] / med["forward"]
            print(f"| {name} | {horizon:g} s | {med['forward'] * 1e3:.2f} ms | "
                  f"{med['complex-step'] * 1e3:.2f} ms | {med['reverse'] * 1e3:.1f} ms | "
                  f"{rc:.2f}x | {rr:.0f}x | {err:.1e} |")
            if horizon == 40.0:
                if rc < args.target_complex:
                    failed.append(f"{name}: forward only {rc:.2f}x faster than the complex "
                                  f"step (target {args.target_complex}x)")
                if rr < args.target_reverse:
                    failed.append(f"{name}: forward only {rr:.1f}x faster than reverse "
                                  f"(target {args.target_reverse}x)")
    for line in failed:
        print(f"MISSED: {line}")
    if not failed:
        print("targets met")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
