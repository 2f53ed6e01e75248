"""Why some hidden rigs defeat every LQR: the tap bound on each rig's true parameters
(issue 24's diagnostic; docs/commission.md, "The tap bound on each rig's truth").

For each rig ``unknown:SEED`` its truth is revealed (after the commissioning benchmark's
results were recorded: this reads what a user cannot) and two numbers are computed:

* the **bound**: the least peak cart travel with which *any* voltage sequence within the
  rig's voltage limit (10 V times its amplifier gain) recovers the protocol's 14 deg
  energy tap on the lab model with the rig's true parameters
  (:func:`pendulab.robustness.tap_bound.min_peak_travel`, exact state, no delay, no
  Coulomb friction, stiction, cable or backlash: a lower bound for the real loop's
  controllers only in the model's terms), and the largest tap any controller survives.
  The tap is the protocol's: the alpha_dot jump of 14 deg calibrated on the paper's table
  (1.15 rad/s on every rig, as the lab applies it), and the largest tap is given in the
  same calibration (protocol degrees: the table's pendulum);
* the **LQR on the truth**: pendulab's default LQR designed on the rig's true parameters,
  judged on the commissioning benchmark's protocol (5 runs of 40 s, taps +14 deg at 10 s
  and -14 deg at 25 s, energy calibration, the rig's loop: quantized encoders, the
  velocity filter commissioning deploys with (``--cutoff-hz``, default commissioning's
  60 Hz; the rig's 10 Hz before stop 42), one sample of delay, every unmodelled effect;
  judging seed 2026).

Rigs: the benchmark's (``unknown:1001`` to ``unknown:1024``, default) or any list
(``--seeds 4000-4039``: the development rigs of this diagnostic). The rows are sorted by
the bound's travel, so the rank the bound gives and the LQR's outcome sit side by side.

Run: ``python benchmarks/bench_commission_bound.py [--seeds 1001-1024]`` (about 10 s a
rig on this 2-core machine).
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import pendulab  # noqa: F401  (float64)
from pendulab import lqr
from pendulab.commission import CommissionConfig
from pendulab.commission.steps import tap_bound_on
from pendulab.params import Params
from pendulab.robustness.tap_bound import BoundSettings, energy_angle, largest_survivable_kick
from pendulab.train.config import parse_seeds

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import load_note
from bench_commission import SEEDS, judge, truth


def row(seed: int, cutoff_hz: float) -> dict:
    p, gain = truth(seed)
    s = BoundSettings(params=p, voltage_limit=10.0 * gain)
    t0 = time.perf_counter()
    travel = tap_bound_on(p, voltage_limit=10.0 * gain)["travel_m"]  # as certification
    kick = largest_survivable_kick(s)
    return {"seed": seed, "travel": math.inf if travel is None else travel,
            "max_tap_deg": math.degrees(energy_angle(kick.value, Params()))
            if kick.recovered else math.nan,
            "lqr_truth": judge(lqr.design("lab", p), seed, cutoff_hz),
            "l_p": p.l_p, "m_c": p.m_c, "gain": gain, "s": time.perf_counter() - t0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default=f"{SEEDS[0]}-{SEEDS[-1]}")
    ap.add_argument("--cutoff-hz", type=float, default=CommissionConfig.cutoff_hz,
                    help="the LQR's velocity filter (Hz)")
    args = ap.parse_args(argv)
    print(f"{load_note()}; the LQR's velocity filter {args.cutoff_hz:g} Hz", flush=True)
    rows = []
    for seed in parse_seeds(args.seeds):
        rows.append(row(seed, args.cutoff_hz))
        r = rows[-1]
        print(f"  unknown:{seed}: bound {r['travel']:.3f} m, LQR on the truth "
              f"{r['lqr_truth']}/5 ({r['s']:.0f} s)", flush=True)
    print("\n| rig | bound: least travel after a 14 deg tap | bound: largest tap (protocol "
          "deg) | l_p | m_c | amplifier gain | LQR on the truth, runs of 5 |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for r in sorted(rows, key=lambda r: -r["travel"]):
        print(f"| unknown:{r['seed']} | {r['travel']:.3f} m | {r['max_tap_deg']:.2f} deg | "
              f"{r['l_p']:.4f} m | {r['m_c']:.3f} kg | {r['gain']:.3f} | "
              f"{r['lqr_truth']}/5 |")
    ok = [r["travel"] for r in rows if r["lqr_truth"] == 5]
    bad = [r["travel"] for r in rows if r["lqr_truth"] < 5]
    if ok and bad:
        print(f"\nLQR 5/5 up to a bound of {max(ok):.3f} m; failed from {min(bad):.3f} m "
              f"({len(bad)} of {len(rows)} rigs failed)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
