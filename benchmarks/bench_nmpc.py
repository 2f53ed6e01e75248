"""The nonlinear MPC as the linear MPC's offline reference (issue 28): what predicting
with the model linearized upright costs against a tap, beside the LQR and the tap bound.

Each controller meets an energy-calibrated counter-clockwise tap from rest upright (the
state ``(0, 0, 0, dv)``, ``dv`` the alpha_dot jump of the tap's angle,
:func:`pendulab.virtual_lab.sensors.tap_velocity`) in :func:`pendulab.simulation.simulate`
on the nominal lab model (RK4, h = 2 ms, exact state, no delay: the setting where only
the control law differs) for 5 s; it survives when ``|x| <= 0.3 m`` and
``|alpha| <= 20 deg`` throughout (the watchdog's limits). The largest survivable angle is
bisected in [10, 20] deg, 7 steps (0.08 deg). The controllers: the LQR (the rig's
500 Hz), the linear MPC at 500 Hz and at 50 Hz (the NMPC's rate, to separate the
linearization from the rate), and the NMPC at 50 Hz (``pendulab.nmpc``, 1.5 s horizon,
the same soft limits 0.25 m / 18 deg), and both MPCs again with their soft limits at the
watchdog's (the LQR knows no limit but the watchdog's cut). The bound
(``pendulab.robustness.tap_bound``, any voltage sequence): no controller may exceed it;
the NMPC's answer below it is a second method's check of the bound.

Also the solve times: the NMPC's IPOPT solve against the linear MPC's DAQP solve on the
same states (the NMPC's own run after a 14 deg tap), median and p99, as a ratio.

Run: ``python benchmarks/bench_nmpc.py`` (needs the ``nmpc`` extra; about 10 minutes).
Exits 1 when a controller's largest tap exceeds the bound.
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np

import pendulab  # noqa: F401  (float64)
from pendulab import lqr, mpc
from pendulab.nmpc import design_nmpc
from pendulab.params import Params
from pendulab.robustness.tap_bound import BoundSettings, energy_angle, largest_survivable_kick
from pendulab.simulation import simulate
from pendulab.virtual_lab.sensors import tap_velocity

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import load_note

X_LIMIT, ALPHA_LIMIT, DURATION = 0.3, math.radians(20.0), 5.0


def survives(controller, period: float, angle_deg: float) -> bool:
    if hasattr(controller, "reset"):
        controller.reset()
    dv = tap_velocity(math.radians(angle_deg), Params())
    tr = simulate("lab", controller, np.array([0.0, 0.0, 0.0, dv]), DURATION,
                  control_period=period, h=0.002, integrator="rk4", check_finite=False)
    z = np.asarray(tr.z)
    return bool(np.all(np.isfinite(z)) and np.max(np.abs(z[:, 0])) <= X_LIMIT
                and np.max(np.abs(z[:, 2])) <= ALPHA_LIMIT)


def largest_tap(controller, period: float, lo: float = 10.0, hi: float = 20.0,
                steps: int = 7) -> tuple[float, float]:
    """(largest surviving, smallest failing) angle found (deg)."""
    if not survives(controller, period, lo):
        return math.nan, lo
    if survives(controller, period, hi):
        return hi, math.nan
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if survives(controller, period, mid) else (lo, mid)
    return lo, hi


def solve_times(nm, lin, states: np.ndarray) -> dict[str, np.ndarray]:
    out = {"nmpc": [], "mpc": []}
    nm.reset()
    for z in states:
        t = time.perf_counter()
        nm.scalar(z)
        out["nmpc"].append(time.perf_counter() - t)
        t = time.perf_counter()
        lin.scalar(z)
        out["mpc"].append(time.perf_counter() - t)
    return {k: np.asarray(v) for k, v in out.items()}


def main() -> int:
    print(load_note(), flush=True)
    nm = design_nmpc("lab", dt=0.02)
    ctrls = {"LQR (500 Hz)": (lqr.design("lab"), 0.002),
             "linear MPC (500 Hz)": (mpc.design("lab", period=0.002), 0.002),
             "linear MPC (50 Hz)": (mpc.design("lab", period=0.02), 0.02),
             "NMPC (50 Hz)": (nm, 0.02),
             # the soft limits at the watchdog's (the LQR has none but the watchdog)
             "linear MPC (50 Hz), limits 0.3 m / 20 deg": (
                 mpc.design("lab", period=0.02, x_max=X_LIMIT, alpha_max=ALPHA_LIMIT), 0.02),
             "NMPC (50 Hz), limits 0.3 m / 20 deg": (
                 design_nmpc("lab", dt=0.02, x_max=X_LIMIT, alpha_max=ALPHA_LIMIT), 0.02)}
    t0 = time.perf_counter()
    bound = largest_survivable_kick(BoundSettings())
    b_deg = math.degrees(energy_angle(bound.kick))
    print(f"tap bound: {b_deg:.2f} deg ({time.perf_counter() - t0:.1f} s)", flush=True)
    ok = True
    print("| controller | largest surviving tap [deg] | first failing [deg] | of the bound | "
          "wall [s] |\n|---|---:|---:|---:|---:|")
    for name, (c, period) in ctrls.items():
        t0 = time.perf_counter()
        last, first = largest_tap(c, period)
        ok &= not (last > b_deg + 0.05)
        print(f"| {name} | {last:.2f} | {first:.2f} | {100 * last / b_deg:.0f} % | "
              f"{time.perf_counter() - t0:.0f} |", flush=True)
    print(f"NMPC solves {nm.solves}, failures {nm.failures}")
    # solve times on the NMPC's own states after a 14 deg tap
    nm.reset()
    dv = tap_velocity(math.radians(14.0), Params())
    tr = simulate("lab", nm, np.array([0.0, 0.0, 0.0, dv]), 3.0, control_period=0.02,
                  h=0.002, integrator="rk4")
    states = np.asarray(tr.z)[::10][:150]
    lin = mpc.design("lab", period=0.02)
    ts = solve_times(nm, lin, states)
    med = {k: float(np.median(v)) for k, v in ts.items()}
    p99 = {k: float(np.percentile(v, 99)) for k, v in ts.items()}
    print(f"solve on {len(states)} states: NMPC median {1e3 * med['nmpc']:.1f} ms, p99 "
          f"{1e3 * p99['nmpc']:.1f} ms; linear MPC median {1e3 * med['mpc']:.3f} ms, p99 "
          f"{1e3 * p99['mpc']:.3f} ms; ratio of medians {med['nmpc'] / med['mpc']:.0f}x")
    print("no controller above the bound:", "PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
