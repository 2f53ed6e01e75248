"""What the virtual lab's unmodelled effects cost: the 5-run, 40 s protocol with taps on a
hidden rig (every effect on: Stribeck friction, pivot friction, amplifier, dead zone,
cable, encoder play, scale and zero errors, jitter) against the same protocol on
``quanser-ip02`` (no effects: the program without them), both warm, alternated repeat by
repeat in the same run. The figure is the ratio of the two wall times (that every effect
off is the program without them is a test: ``tests/test_effects.py``).

Run: ``python benchmarks/bench_effects.py`` (about a minute). The hidden rig is
``unknown:5``, a development seed (never one of the commissioning benchmark's 1001-1024).
"""

from __future__ import annotations

import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import interleaved, load_note, spread
from pendulab import lqr
from pendulab.virtual_lab import load_config, parse_taps, run_lab

TAPS = parse_taps("10:+14deg,25:-14deg")
REPEATS = 7


def main() -> int:
    print(f"bench_effects ({load_note()})")
    ctrl = lqr.design("lab")
    plain = load_config("quanser-ip02").replace(protocol={"taps": TAPS})
    hidden = load_config("unknown:5").replace(protocol={"taps": TAPS})
    runs = {name: (lambda c=c: run_lab(ctrl, c)) for name, c in
            (("quanser-ip02 (no effects)", plain), ("unknown:5 (every effect)", hidden))}
    for fn in runs.values():
        fn()  # compile
    times = interleaved(runs, REPEATS)
    for name, t in times.items():
        print(f"  {name:28s} {spread(t)}")
    base, eff = (statistics.median(t) for t in times.values())
    print(f"  ratio, effects / none: {eff / base:.2f} (5 runs x 40 s at 500 Hz, 1 ms RK4)")
    return 0

if __name__ == "__main__":
    sys.exit(main())
