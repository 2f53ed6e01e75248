"""System identification: do the 95 % intervals cover the truth, and what does the exact
Jacobian buy against finite differences?

1. **Coverage** (issue 15's "done when"). The virtual lab's true plant has known offsets,
   ``B_c`` +30 %, ``B_p`` -40 %, ``J_m`` +20 %; per seeded repetition three logs are
   recorded with the rig's quantization and velocity filter at 500 Hz (each 20 s): a
   hanging chirp and a hanging free swing (the gantry experiments) and an upright PRBS
   under the LQR (``pendulab.virtual_lab.excite.run_experiment``), and ``B_c, B_p, J_m``
   are fitted (``pendulab.sysid.run.identify``, the other nine at the paper's
   values, which the true plant has). Target: each parameter's interval covers the
   truth in at least 90 % of 20 repetitions.
2. **Timing**: fitting 6 parameters (``B_c, B_p, J_m, R_m, l_p, g``, the set
   ``--fit all`` chooses) to the three logs of the first repetition by
   :func:`scipy.optimize.least_squares` (trust-region reflective, LSMR on the sparse
   Jacobian), with the exact JAX Jacobian against 2-point finite differences with the
   block-sparsity pattern (scipy groups the columns: ``P + 4`` evaluations a Jacobian),
   both from the same start (the initial states fitted at the nominal parameters),
   alternating, compilation excluded (one warm-up solve each). Reported: the ratio of the
   median wall times, iterations, the final cost and the largest error of the estimates
   against the truth.
3. **Identifiability by differences**: the rank and singular values the analysis finds
   for all 12 parameters from the exact Jacobian and from forward differences.

Run: ``python benchmarks/bench_sysid.py`` (about 5 minutes on 2 cores); ``--reps 5``
for a shorter coverage run. Exits with status 1 on a FAIL of the coverage target.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

import pendulab  # noqa: F401  (float64)

sys.path.insert(0, str(Path(__file__).parent))
from _common import load_note
from pendulab.params import NAMES, Params
from pendulab.sysid.fit import fit_states, least_squares
from pendulab.sysid.identifiability import analyse, reduced_sensitivity
from pendulab.sysid.problem import build_problem, jacobian_blocks, residuals
from pendulab.sysid.run import identify
from pendulab.virtual_lab.config import load_config
from pendulab.virtual_lab.excite import run_experiment

OFFSETS = {"B_c": 0.3, "B_p": -0.4, "J_m": 0.2}
TRUTH = Params(**{n: getattr(Params(), n) * (1 + d) for n, d in OFFSETS.items()})
EXPERIMENTS = (("chirp", "hanging"), ("free-swing", "hanging"), ("prbs", "upright"))


def record(seed: int, duration: float = 20.0) -> list:
    """The three logs of one repetition."""
    cfg = load_config("quanser-ip02").replace(plant={"param_offset": OFFSETS})
    logs = []
    for signal, mounting in EXPERIMENTS:
        _, (log,) = run_experiment(signal, cfg, mounting=mounting, duration=duration,
                                   seed=seed, runs=1)
        logs.append(log)
    return logs


def coverage(reps: int) -> dict[str, float]:
    names = tuple(OFFSETS)
    inside = {n: 0 for n in names}
    for seed in range(reps):
        t0 = time.perf_counter()
        res = identify(record(seed), names)
        line = []
        for i, n in enumerate(res.names):
            truth = getattr(TRUTH, n)
            lo, hi = res.interval[i]
            inside[n] += int(lo <= truth <= hi)
            line.append(f"{n} {(res.value[i] - truth) / truth:+.2e} "
                        f"(z {np.log(res.value[i] / truth) / res.sigma[i]:+.2f})")
        print(f"  seed {seed:2d}: {'; '.join(line)}; converged {res.converged}, "
              f"{time.perf_counter() - t0:.1f} s", flush=True)
    return {n: inside[n] / reps for n in names}


def timing(repeats: int) -> None:
    names = ("B_c", "B_p", "J_m", "R_m", "l_p", "g")
    prob = build_problem(record(0), names)
    z0 = fit_states(prob, np.zeros(len(names))).z0
    phi0 = np.zeros(len(names))
    runs = {"exact": [], "2-point": []}
    sols = {}
    for how in runs:  # warm-up: compile (exact) and scipy's first call
        sols[how] = least_squares(prob, phi0, z0, jac=how, max_iterations=200)
    for _ in range(repeats):
        for how in runs:
            t0 = time.perf_counter()
            sols[how] = least_squares(prob, phi0, z0, jac=how, max_iterations=200)
            runs[how].append(time.perf_counter() - t0)
    truth = np.log([getattr(TRUTH, n) / getattr(Params(), n) for n in names])
    for how, sol in sols.items():
        err = np.abs(sol.phi - truth)
        print(f"  {how:8s}: median {statistics.median(runs[how]):.2f} s "
              f"(runs {', '.join(f'{t:.2f}' for t in runs[how])}), {sol.iterations} "
              f"iterations, {sol.evaluations} evaluations, cost {sol.cost:.10g}, "
              f"converged {sol.converged}, largest |log error| {err.max():.2e}")
    ratio = statistics.median(runs["2-point"]) / statistics.median(runs["exact"])
    print(f"  finite differences / exact Jacobian wall time: {ratio:.2f}x "
          f"({prob.n_segments} segments, {prob.n_residuals} residuals, "
          f"{len(names) + 4 * prob.n_segments} unknowns)")


def identifiability_by_differences() -> None:
    """The rank the analysis finds for all 12 parameters from the exact Jacobian and from
    forward differences (step sqrt(eps) relative, scipy's default): the structural ties
    sit at rounding level only if the derivatives are exact to rounding."""
    names = NAMES
    prob = build_problem(record(0, duration=10.0), names)
    phi = np.zeros(len(names))
    z0 = fit_states(prob, phi).z0
    exact = analyse(reduced_sensitivity(*jacobian_blocks(prob, phi, z0)), names)
    r0 = residuals(prob, phi, z0)
    step = np.sqrt(np.finfo(float).eps)
    j_phi = np.stack([(residuals(prob, phi + step * np.eye(len(names))[i], z0) - r0) / step
                      for i in range(len(names))], axis=-1)
    j_z = np.stack([(residuals(prob, phi, z0 + step * max(1.0, np.abs(z0).max())
                               * np.eye(4)[i]) - r0) / (step * max(1.0, np.abs(z0).max()))
                    for i in range(4)], axis=-1)
    fd = analyse(reduced_sensitivity(j_phi, j_z), names)
    for label, an in (("exact", exact), ("differences", fd)):
        print(f"  {label:11s}: rank {an.rank} of 12, singular values 6-8 "
              + ", ".join(f"{v:.1e}" for v in an.singular_values[5:8])
              + f", ties found: {len(an.ties)}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    print(f"bench_sysid ({load_note()})")
    print(f"coverage of the 95 % intervals, {args.reps} repetitions:")
    cov = coverage(args.reps)
    ok = all(v >= 0.9 for v in cov.values())
    print("  " + ", ".join(f"{n} {v:.0%}" for n, v in cov.items())
          + f": {'PASS' if ok else 'FAIL'} (target >= 90 % each)")
    print("timing, 6 parameters, 3 logs of 20 s at 500 Hz:")
    timing(args.repeats)
    print("identifiability of all 12 parameters (3 logs of 10 s):")
    identifiability_by_differences()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
