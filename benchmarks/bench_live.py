"""The live view's cost to the rig loop (issue 30's "done when": a ``--live`` run's
per-period cost unchanged within noise), on the clocked virtual board
(``--board virtual-rt:quanser-ip02``: the plant on the wall clock in a process of its
own, so a loop slowed by the viewer shows as late samples, not only as cost).

Cases, alternated round by round, A B C then C B A (drift and other people's load hit
all alike):

* **plain**: ``run_rig`` without a live view (the baseline, measured in the same run);
* **rrd**: ``live="FILE.rrd"``: the viewer's process encodes every sample and writes the
  recording (what ``--live-to FILE.rrd`` does on a machine without a display);
* **relay**: ``live="rerun+http://127.0.0.1:PORT/proxy"``: streamed over gRPC to a
  ``rerun --serve-relay`` process started here at the lowest priority, as ``--live``'s
  default ``spawn`` starts the viewer (from the demoted sender,
  :func:`pendulab.telemetry.demote`); a native viewer's drawing is left out: there is
  no display here.

Per case, the medians over rounds of: the loop's cost per engaged period (sample to
voltage written, median and p99) over ``T = 2 ms``; the late samples (read a period or
more after their tick) as a fraction of the periods; the board's own stalls; and the
samples sent and dropped for the viewer. The figure: each live case's cost over plain's
(1.00: no cost). "Unchanged within noise": a ratio within the spread of plain's own
rounds, and late samples within the 0.1 % target of bench_realtime.py.

The protocol is fixed before any result: LQR (``lqr.design("lab")``), 20 s, tap
``10:+14deg``, seed 0, 3 rounds.

Run: ``python benchmarks/bench_live.py`` (about 4 minutes; the live extra).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import load_note
from pendulab import lqr
from pendulab.rig.backend import open_backend
from pendulab.rig.config import RigConfig
from pendulab.rig.loop import run_rig
from pendulab.telemetry import rerun_available
from pendulab.virtual_lab import parse_taps

DURATION, SEED, TAPS, ROUNDS = 20.0, 0, "10:+14deg", 3
LATE_TARGET = 0.001


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def relay() -> Iterator[str | None]:
    """A ``rerun --serve-relay`` process for the block: its URL (None: no rerun binary)."""
    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    if not Path(exe).exists():
        yield None
        return
    port = _free_port()
    # demoted in a small launcher that then becomes the relay (no preexec_fn: a fork of
    # this multithreaded JAX process)
    launch = ("import os, sys; from pendulab.telemetry import demote; demote(); "
              "os.execv(sys.argv[1], sys.argv[1:])")
    proc = subprocess.Popen([sys.executable, "-c", launch, exe, "--serve-relay", "--port",
                             str(port), "--server-memory-limit", "25%"],
                            start_new_session=True,   # the wrapper and its Rust binary
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for _ in range(100):           # until it listens
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.1)
        yield f"rerun+http://127.0.0.1:{port}/proxy"
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(10)


def one_run(policy, out: Path, live: str | None) -> dict:
    rig = RigConfig()
    backend = open_backend("virtual-rt:quanser-ip02", rig, duration=DURATION, seed=SEED,
                           taps=parse_taps(TAPS))
    r = run_rig(policy, backend, rig, out, duration=DURATION, taps=[10.0], live=live)
    T = rig.period
    periods = max(r.board_timing.get("board_ticks", 1), 1)
    return {"survived": r.survived, "cost_median": r.cost_median / T,
            "cost_p99": r.cost_p99 / T, "late": r.late / periods,
            "stalls": r.board_timing.get("board_late_ticks", 0),
            "sent": r.live.get("sent", 0), "dropped": r.live.get("dropped", 0)}


def main() -> int:
    argparse.ArgumentParser(description=__doc__.split("\n\n")[0]).parse_args()
    if not rerun_available():
        print("bench_live: needs the live extra (pip install 'pendulab[live]')")
        return 1
    print(f"bench_live ({load_note()})")
    print(f"  protocol: virtual-rt:quanser-ip02, LQR, {DURATION:g} s, tap {TAPS}, seed {SEED},"
          f" {ROUNDS} rounds, alternated")
    work = Path(tempfile.mkdtemp(prefix="bench-live-"))
    policy = lqr.design("lab")
    records: dict[str, list[dict]] = {"plain": [], "rrd": [], "relay": []}
    try:
        with relay() as url:
            sinks = {"plain": None, "rrd": str(work / "live.rrd"), "relay": url}
            cases = [c for c in records if c == "plain" or sinks[c] is not None]
            for k in range(ROUNDS):
                order = cases if k % 2 == 0 else cases[::-1]
                for case in order:
                    out = work / f"{case}-{k}"
                    records[case].append(one_run(policy, out, sinks[case]))
                    shutil.rmtree(out, ignore_errors=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    plain = records["plain"]
    base = statistics.median(r["cost_median"] for r in plain)
    base99 = statistics.median(r["cost_p99"] for r in plain)
    spread = max(r["cost_median"] for r in plain) / min(r["cost_median"] for r in plain)
    ok = True
    print(f"  {'case':<6} {'cost med/T':>10} {'p99/T':>7} {'ratio med':>9} {'ratio p99':>9}"
          f" {'late':>7} {'stalls':>6} {'sent':>6} {'dropped':>7} survived")
    for case, rs in records.items():
        if not rs:
            print(f"  {case:<6} skipped (no rerun binary beside the interpreter)")
            continue
        med = statistics.median(r["cost_median"] for r in rs)
        p99 = statistics.median(r["cost_p99"] for r in rs)
        late = statistics.median(r["late"] for r in rs)
        print(f"  {case:<6} {med:10.3f} {p99:7.3f} {med / base:9.2f} {p99 / base99:9.2f}"
              f" {late:7.3%} {statistics.median(r['stalls'] for r in rs):6.0f}"
              f" {statistics.median(r['sent'] for r in rs):6.0f}"
              f" {statistics.median(r['dropped'] for r in rs):7.0f}"
              f" {sum(r['survived'] for r in rs)}/{len(rs)}")
        ok &= late <= LATE_TARGET and (case == "plain" or med / base <= max(spread, 1.10))
    print(f"  plain's own spread over rounds (max/min cost median): {spread:.2f}; target: "
          f"each live case's ratio within max(spread, 1.10), late <= {LATE_TARGET:.1%}")
    print("  PASS" if ok else "  MISS")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
