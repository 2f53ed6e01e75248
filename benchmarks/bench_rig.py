"""The rig loop (``pendulab rig``) against the virtual lab's compiled kernel: the same run,
and what a period costs against the rig's 2 ms.

1. **The same run**: ``pendulab rig --board virtual:quanser-ip02 --policy lqr --duration
   40`` with taps of +/-8 deg at 10 and 20 s, against run 1 of ``pendulab lab`` with the
   same seed and taps (``run_lab``): positions, velocity estimates and the controller's
   output must be equal bit for bit, the written voltage one sample ahead of the applied
   one (the preset's loop delay). Issue 16's "done when" (CI checks 5 s of it).
2. **A period's cost**: the rig loop's wall time per period on the virtual board (the
   loop, the policy and the virtual plant's step) over the period ``T = 2 ms``; below 1 it
   keeps up with the rig's clock on this machine. Beside it, the compiled kernel's time per
   simulated period for the 5-run protocol (warm), measured in the same run: why
   ``pendulab lab`` keeps its batch kernel and the rig its real-time loop (the two are held
   equal by (1), not by being one function).

Run: ``python benchmarks/bench_rig.py`` (about a minute). Exits 1 if the runs differ.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _common import load_note
from pendulab import lqr
from pendulab.cli import main as cli
from pendulab.runlog import read_log
from pendulab.virtual_lab import load_config, parse_taps, run_lab

TAPS = "10:+8deg,20:-8deg"


def main() -> int:
    print(f"bench_rig ({load_note()})")
    out = Path(tempfile.mkdtemp())
    t0 = time.perf_counter()
    code = cli(["rig", "--board", "virtual:quanser-ip02", "--policy", "lqr", "--duration",
                "40", "--seed", "0", "--taps", TAPS, "--no-keys", "--out", str(out)])
    rig_s = time.perf_counter() - t0
    rig = read_log(out / "rig.csv")
    cfg = load_config("quanser-ip02").replace(protocol={"duration": 40.0, "seed": 0,
                                                        "taps": parse_taps(TAPS)})
    K = lqr.design("lab")
    run_lab(K, cfg)  # compile
    t0 = time.perf_counter()
    lab = run_lab(K, cfg)
    lab_s = time.perf_counter() - t0
    ref = lab.log(0)
    same = code == 0 and len(rig.t) == len(ref.t) and all(
        np.array_equal(getattr(rig, n), getattr(ref, n))
        for n in ("x", "alpha", "x_dot", "alpha_dot")) and np.array_equal(
        rig.extra["V_cmd"], ref.extra["V_cmd"]) and np.array_equal(rig.V[:-1], ref.V[1:])
    print(f"  the same run over 40 s with taps {TAPS}: {'PASS' if same else 'FAIL'} "
          f"(rig survived: {code == 0 and len(rig.t) == 20000}, lab run 1 survived: "
          f"{lab.metrics[0].survived}; marks at samples "
          f"{[int(m) for m in np.flatnonzero(rig.extra['mark'])]})")
    T, n = cfg.period, cfg.n_samples
    per = rig_s / n
    print(f"  rig loop: {rig_s:.1f} s for {n} periods, {per * 1e3:.3f} ms a period = "
          f"{per / T:.2f} T (compile and start-up included)")
    print(f"  lab kernel: {lab_s:.3f} s for 5 runs of {n} periods, "
          f"{lab_s / (5 * n) * 1e6:.2f} us a simulated period; the rig loop is "
          f"{per / (lab_s / (5 * n)):.0f}x that")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
