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
  the same verdict is the target;
* **the machine's own ceiling**, measured beside the runs: a C program sleeping to each
  tick of a 2 ms clock for 40 s (``clock_nanosleep``, ``TIMER_ABSTIME``: a ``cyclictest``
  in miniature), how often and how late it wakes. No loop on this machine can be on time
  more often than that.

The protocol is fixed before any result: 40 s, taps ``10:+14deg,25:-14deg`` (issue 24's
protocol), seed 0, run 1; the robust controller is trained here (``pendulab train
--recipe robust --seeds 0``, about a minute) unless ``--policy FILE`` gives one. The
load: one ``while True: pass`` process per usable core. Each case runs plain, with
``--realtime affinity`` and with ``--realtime fifo`` (reported refused where this
machine does not allow it; ``mlock`` is left out: with it this VM's kernel wedged a run,
:mod:`pendulab.rig.hygiene`), each in a child process that a guard demotes and kills if
it wedges.

Run: ``python benchmarks/bench_realtime.py`` (about 15 minutes). Exits 1 when a target
is missed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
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
#: The hygiene steps of each case: none, the loop on one core, SCHED_FIFO.
STEPS = ("", "affinity", "fifo")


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


#: The machine's own timer latency at the rig's rate (a ``cyclictest`` in miniature):
#: sleep to each absolute tick of a 2 ms clock for 40 s, record how late each wake-up is.
#: The ceiling for any loop on this machine, measured beside it.
CYCLIC = r"""
#include <stdio.h>
#include <time.h>
int main(void) {
    struct timespec next, now;
    long n = 20000, period = 2000000, over_t = 0, over_half = 0;
    double worst = 0.0;
    clock_gettime(CLOCK_MONOTONIC, &next);
    for (long i = 0; i < n; ++i) {
        next.tv_nsec += period;
        if (next.tv_nsec >= 1000000000L) { next.tv_nsec -= 1000000000L; next.tv_sec += 1; }
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL);
        clock_gettime(CLOCK_MONOTONIC, &now);
        double late = (now.tv_sec - next.tv_sec) * 1e9 + (now.tv_nsec - next.tv_nsec);
        if (late > worst) worst = late;
        over_t += late > period;
        over_half += late > period / 2;
    }
    printf("%ld %ld %ld %.0f\n", n, over_half, over_t, worst);
    return 0;
}
"""


def cyclic(work: Path) -> str:
    """The timer-latency baseline, compiled and run now (``cc``; "no C compiler" else)."""
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        return "no C compiler"
    src, exe = work / "cyclic.c", work / "cyclic"
    src.write_text(CYCLIC)
    subprocess.run([cc, "-O2", "-o", str(exe), str(src)], check=True)
    n, half, over, worst = subprocess.run([str(exe)], capture_output=True, text=True,
                                          check=True).stdout.split()
    return (f"{int(half)} of {n} wake-ups over T/2 late ({int(half) / int(n):.3%}), "
            f"{int(over)} over T ({int(over) / int(n):.3%}), worst {float(worst) / 1e6:.2f} ms")


def one_run(policy_path: str, out: Path, steps: str) -> dict:
    """One case, in this process (``--case``): the run's record as a dict."""
    rig = RigConfig()
    policy = lqr.design("lab") if policy_path == "lqr" else load_controller(policy_path)
    backend = open_backend("virtual-rt:quanser-ip02", rig, duration=DURATION, seed=SEED,
                           taps=parse_taps(TAPS), realtime=steps)
    r = run_rig(policy, backend, rig, out, duration=DURATION, taps=[10.0, 25.0],
                realtime=steps)
    T = rig.period
    periods = max(r.board_timing.get("board_ticks", 1), 1)
    return {"survived": r.survived, "reason": r.reason, "late": r.late,
            "late_frac": r.late / periods, "behind_max": r.behind_max,
            "period_max_T": r.period_max_engaged / T,
            "cost": [r.cost_median / T, r.cost_p99 / T, r.cost_max / T],
            "stalls": r.board_timing.get("board_late_ticks", 0),
            "stalled_s": r.board_timing.get("board_stalled", 0.0),
            "hygiene": {**r.hygiene}, "board_hygiene": r.board_timing.get("board_hygiene")}


def guarded(policy: str, out: Path, steps: str, limit: float = 180.0) -> dict:
    """:func:`one_run` in a child process, demoted to SCHED_IDLE and killed if it is not
    done in ``limit`` s (a SCHED_FIFO process can wedge in the kernel: pendulab.rig.
    hygiene's hazard; SIGKILL alone did not end it)."""
    out.mkdir(parents=True, exist_ok=True)
    child = subprocess.Popen([sys.executable, __file__, "--case", policy, str(out),
                              steps or "-"])
    try:
        child.wait(limit)
    except subprocess.TimeoutExpired:
        for task in Path(f"/proc/{child.pid}/task").iterdir():
            with contextlib.suppress(OSError):
                os.sched_setscheduler(int(task.name), os.SCHED_IDLE, os.sched_param(0))
        child.kill()
        child.wait()
        return {"survived": False, "reason": f"wedged (over {limit:g} s)", "late": 0,
                "late_frac": 1.0, "behind_max": 0, "period_max_T": float("inf"),
                "cost": [0.0, 0.0, 0.0], "stalls": 0, "stalled_s": 0.0, "hygiene": {}}
    return json.loads((out / "case.json").read_text())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy", type=Path, help="the robust controller (default: "
                        "trained here)")
    parser.add_argument("--case", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.case:
        policy, out, steps = args.case
        record = one_run(policy, Path(out), "" if steps == "-" else steps)
        (Path(out) / "case.json").write_text(json.dumps(record))
        return 0
    print(f"bench_realtime ({load_note()})")
    work = Path(tempfile.mkdtemp(prefix="bench-realtime-"))
    path = args.policy or robust_policy(work / "train")
    controllers = {"lqr": "lqr", "robust": str(path)}
    cfg = load_config("quanser-ip02").replace(protocol={
        "duration": DURATION, "seed": SEED, "taps": parse_taps(TAPS)})
    lab = {name: run_lab(lqr.design("lab") if p == "lqr" else load_controller(p),
                         cfg).metrics[0].survived for name, p in controllers.items()}
    cores = len(os.sched_getaffinity(0))
    ok = True
    print(f"  protocol: {DURATION:g} s, taps {TAPS}, seed {SEED}; targets: late <= "
          f"{LATE_TARGET:.1%} of periods, period max after engagement <= {PERIOD_TARGET:g} T"
          f", survival = pendulab lab's")
    for load in ("idle", f"{cores} busy loops"):
        with busy(cores) if load != "idle" else contextlib.nullcontext():
            print(f"  {load:<13} timer baseline (C, clock_nanosleep at 500 Hz, 40 s): "
                  f"{cyclic(work)}", flush=True)
        for steps in STEPS:
            for name, pol in controllers.items():
                with busy(cores) if load != "idle" else contextlib.nullcontext():
                    r = guarded(pol, work / f"{name}-{load[:4]}-{steps or 'plain'}", steps)
                hit = (r["late_frac"] <= LATE_TARGET and r["period_max_T"] <= PERIOD_TARGET
                       and r["survived"] == lab[name])
                ok &= hit
                hyg = ", ".join(f"{k} {v.split(':')[0]}" for k, v in r["hygiene"].items())
                print(f"  {load:<13} {steps or 'plain':<9} {name:<7}"
                      f" {'PASS' if hit else 'MISS'}: {r['reason']} (lab: "
                      f"{'survived' if lab[name] else 'failed'}); late {r['late']} = "
                      f"{r['late_frac']:.3%} (worst {r['behind_max']}); period max "
                      f"{r['period_max_T']:.2f} T; cost median/p99/max "
                      f"{r['cost'][0]:.3f}/{r['cost'][1]:.3f}/{r['cost'][2]:.3f} T; board "
                      f"stalls {r['stalls']} ({r['stalled_s'] * 1e3:.1f} ms); {hyg}",
                      flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
