"""The rig loop in real time (issue 25's "done when"): on the clocked virtual board
(``--board virtual-rt:quanser-ip02``, the plant on the wall clock in a process of its
own), the LQR and a robust-recipe controller balance 40 s with taps, this machine idle
and with every core kept busy by busy loops at normal priority.

For each controller and load, one run of ``run_rig`` (the loop of ``pendulab rig``):

* **late**: samples the loop read one or more periods after their tick, as a fraction of
  the periods (target: at most 0.1 %), and the worst (``behind_max``);
* **period max after engagement** over ``T = 2 ms`` (target: at most 2);
* **the loop's cost** per engaged period (sample to voltage written: median, p99, max)
  over the 2 ms budget;
* **the board's stalls**: its own process held up by the machine (its clock pauses:
  those are not the loop's, but a run whose board stalled says less);
* **survival** against ``pendulab lab`` run 1 with the same seed and taps (``run_lab``):
  the same verdict is the target.

The protocol is fixed before any result: 40 s, taps ``10:+14deg,25:-14deg`` (issue 24's
protocol), seed 0, run 1; the robust controller is trained here (``pendulab train
--recipe robust --seeds 0``, about a minute) unless ``--policy FILE`` gives one. The
load: one ``while True: pass`` process per usable core. Each case also runs with
``--realtime`` hygiene (one core, SCHED_FIFO, memory locked; reported refused where this
machine does not allow it).

Run: ``python benchmarks/bench_realtime.py`` (about 12 minutes). Exits 1 when a target
is missed.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import load_note
from pendulab import lqr
from pendulab.cli import main as cli
from pendulab.controllers import load_controller
from pendulab.rig.backend import open_backend
from pendulab.rig.config import RigConfig
from pendulab.rig.loop import run_rig
from pendulab.virtual_lab import load_config, parse_taps, run_lab

TAPS = "10:+14deg,25:-14deg"
DURATION, SEED = 40.0, 0
LATE_TARGET, PERIOD_TARGET = 0.001, 2.0


@contextlib.contextmanager
def busy(cores: int) -> Iterator[None]:
    """``cores`` busy loops at normal priority for the block."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
             for _ in range(cores)]
    try:
        yield
    finally:
        for p in procs:
            p.kill()
            p.wait()


def robust_policy(out: Path) -> Path:
    code = cli(["train", "--recipe", "robust", "--seeds", "0", "--out", str(out)])
    if code != 0:
        raise SystemExit(f"training the robust controller failed (exit {code})")
    return out / "policy-seed0.json"


def one_run(policy, out: Path, realtime: bool) -> dict:
    rig = RigConfig()
    backend = open_backend("virtual-rt:quanser-ip02", rig, duration=DURATION, seed=SEED,
                           taps=parse_taps(TAPS), realtime=realtime)
    r = run_rig(policy, backend, rig, out, duration=DURATION, taps=[10.0, 25.0],
                realtime=realtime)
    T = rig.period
    periods = max(r.board_timing.get("board_ticks", 1), 1)
    return {"survived": r.survived, "reason": r.reason, "late": r.late,
            "late_frac": r.late / periods, "behind_max": r.behind_max,
            "period_max_T": r.period_max_engaged / T, "cost": (r.cost_median / T,
                                                               r.cost_p99 / T,
                                                               r.cost_max / T),
            "stalls": r.board_timing.get("board_late_ticks", 0),
            "stalled_s": r.board_timing.get("board_stalled", 0.0),
            "hygiene": {**r.hygiene}, "board_hygiene": r.board_timing.get("board_hygiene")}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy", type=Path, help="the robust controller (default: "
                        "trained here)")
    args = parser.parse_args()
    print(f"bench_realtime ({load_note()})")
    work = Path(tempfile.mkdtemp(prefix="bench-realtime-"))
    path = args.policy or robust_policy(work / "train")
    controllers = {"lqr": lqr.design("lab"), "robust": load_controller(path)}
    cfg = load_config("quanser-ip02").replace(protocol={
        "duration": DURATION, "seed": SEED, "taps": parse_taps(TAPS)})
    lab = {name: run_lab(pol, cfg).metrics[0].survived for name, pol in controllers.items()}
    cores = len(os.sched_getaffinity(0))
    ok = True
    print(f"  protocol: {DURATION:g} s, taps {TAPS}, seed {SEED}; targets: late <= "
          f"{LATE_TARGET:.1%} of periods, period max after engagement <= {PERIOD_TARGET:g} T"
          f", survival = pendulab lab's")
    for load in ("idle", f"{cores} busy loops"):
        for realtime in (False, True):
            for name, pol in controllers.items():
                with busy(cores) if load != "idle" else contextlib.nullcontext():
                    r = one_run(pol, work / f"{name}-{load[:4]}-{realtime}", realtime)
                hit = (r["late_frac"] <= LATE_TARGET and r["period_max_T"] <= PERIOD_TARGET
                       and r["survived"] == lab[name])
                ok &= hit
                hyg = ", ".join(f"{k} {v.split(':')[0]}" for k, v in r["hygiene"].items())
                print(f"  {load:<13} {'--realtime' if realtime else 'plain     '} {name:<7}"
                      f" {'PASS' if hit else 'MISS'}: {r['reason']} (lab: "
                      f"{'survived' if lab[name] else 'failed'}); late {r['late']} = "
                      f"{r['late_frac']:.3%} (worst {r['behind_max']}); period max "
                      f"{r['period_max_T']:.2f} T; cost median/p99/max "
                      f"{r['cost'][0]:.3f}/{r['cost'][1]:.3f}/{r['cost'][2]:.3f} T; board "
                      f"stalls {r['stalls']} ({r['stalled_s'] * 1e3:.1f} ms); {hyg}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
