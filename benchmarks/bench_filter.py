"""The safety filter on the paper recipe's controllers (issue 28's "done when"): do they
survive the +/-14 deg energy protocol behind the filter, and how often does the filter
change their voltage in a tap-free run?

Fixed before the results: the paper recipe (``pendulab train``, defaults) seeds 0-15 on
the paper's table; the virtual lab's ``quanser-ip02`` preset, 5 runs of 40 s, seed 0;
taps ``10:+14deg,25:-14deg`` (the protocol of issues 24 and 28); the filter of
``--safety-filter`` (x_max 0.25 m, alpha_max 18 deg, 1 s horizon at 500 Hz, guarding a
14 deg energy tap). Seeds 0-7 were the filter's development set (its design changed
three times on them, docs/mpc.md), seeds 8-15 were held out until the fixed-share tap
guard, seeds 16-23 until the graded guard: each set is reported apart.

Per seed: runs surviving the protocol bare and filtered (a seed counts when 5/5), the
share of engaged samples where the filter changed the voltage in the tap-free protocol,
and the controller's own cart offset (mean x over 2-10 s of its bare run: the reason
the filter must intervene, docs/mpc.md). Totals with Clopper-Pearson intervals.

Run: ``python benchmarks/bench_filter.py [--train-dir DIR]`` (about 4 minutes here with
the training; ``--train-dir`` reuses a ``pendulab train --seeds 0-23`` folder).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

import pendulab as pl
from pendulab.safety import GUARD_TAP_DEG, safety_filter
from pendulab.stats import clopper_pearson
from pendulab.train import load_config, train
from pendulab.virtual_lab.config import load_config as lab_config
from pendulab.virtual_lab.config import parse_taps
from pendulab.virtual_lab.lab import run_lab
from pendulab.virtual_lab.sensors import tap_velocity

SEEDS = tuple(range(24))
#: The sets, in the order the design met them: 0-7 shaped it (three versions), 8-15 were
#: held out until the fixed-share tap guard, 16-23 until the graded guard
#: (``GUARD_LEVELS``), made after seed 0's runs showed a cart left outside the band.
SETS = {"dev": range(0, 8), "held-1": range(8, 16), "held-2": range(16, 24)}
TAPS = "10:+14deg,25:-14deg"


def policies(train_dir: Path | None) -> dict[int, pl.Policy]:
    if train_dir is None:
        train_dir = Path(tempfile.mkdtemp(prefix="bench-filter-")) / "train"
        cfg = dataclasses.replace(load_config("paper"), seeds=SEEDS)
        train(cfg, train_dir)
    return {s: pl.Policy.load(train_dir / f"policy-seed{s}.json") for s in SEEDS}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train-dir", type=Path, default=None)
    args = ap.parse_args()
    pols = policies(args.train_dir)
    base = lab_config("quanser-ip02")
    tapped = dataclasses.replace(base, protocol=dataclasses.replace(
        base.protocol, taps=parse_taps(TAPS)))
    tap = tap_velocity(math.radians(GUARD_TAP_DEG), pl.Params())
    rows = []
    print(f"{'seed':>4s} {'set':6s} {'bare':>5s} {'filter':>6s} {'tap-free share':>15s} "
          f"{'offset [m]':>10s}")
    for s, pol in pols.items():
        filt = safety_filter(pol, period=base.period, tap=tap)
        bare, behind, quiet = run_lab(pol, tapped), run_lab(filt, tapped), run_lab(filt, base)
        t = bare.t
        keep = (t > 2) & (t < 10) & bare.active[0]
        offset = float(bare.z[0, keep, 0].mean()) if keep.any() else math.nan
        row = (s, next(k for k, r in SETS.items() if s in r), bare.survived,
               behind.survived, quiet.intervention_share, offset)
        rows.append(row)
        print(f"{s:4d} {row[1]:6s} {bare.survived:3d}/5 {behind.survived:4d}/5 "
              f"{100 * row[4]:14.2f}% {offset:10.3f}")
    for label, sel in (("development (0-7)", "dev"), ("held out (8-15)", "held-1"),
                       ("held out (16-23)", "held-2"), ("all", None)):
        part = [r for r in rows if sel is None or r[1] == sel]
        n = len(part)
        k_bare = sum(r[2] == 5 for r in part)
        k_filt = sum(r[3] == 5 for r in part)
        k_quiet = sum(r[4] <= 0.01 for r in part)
        lo, hi = clopper_pearson(k_filt, n)
        print(f"{label}: survive 5/5 bare {k_bare}/{n}, filtered {k_filt}/{n} "
              f"[{lo:.2f}, {hi:.2f}]; tap-free interventions <= 1 % for {k_quiet}/{n}; "
              f"pooled share {100 * np.mean([r[4] for r in part]):.2f} %")
    near = [r for r in rows if abs(r[5]) <= 0.02]
    print(f"controllers with |offset| <= 2 cm: {len(near)}, their largest tap-free share "
          f"{100 * max((r[4] for r in near), default=math.nan):.2f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
