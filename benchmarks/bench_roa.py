"""Region of attraction at the paper's size: pendulab.roa against plain NumPy, one run.

The study of the paper's section 4.3: 80,979 initial conditions, uniform in
D = [-0.2, 0.2] x [-10, 10] x [-0.2, 0.2] x [-10, 10], 40 s each (4,000 steps of
semi-implicit Euler, h = 0.01 s, control period h, +/-10 V), success = |x| <= 0.2 m at
every step and |alpha| < 0.05 rad throughout the final second, for three systems:

(a) an "LTI controller" on the LTI model, (b) the same controller on the lab model,
(c) a "lab controller" on the lab model.

The controllers are fixed networks of the paper's shape (4, 36, 10, 1), ReLU, output
scale 10: :func:`pendulab.controllers.linear_as_mlp` of the LQR gain designed on the LTI
model (a, b) and on the lab model (c, another seed), so the run does not depend on
training; ``--lti-policy`` / ``--lab-policy`` take trained policy files instead (same
arithmetic per step, other fractions).

Cases, all in this run:

* ``pendulab cold``: :func:`pendulab.roa.run_study` the first time in the process
  (compilation included), float32, on all CPU devices (one per core), early exit on;
* ``pendulab warm``: the same again (median of ``--repeats``);
* ``pendulab, no early exit``: ``segment=None``, every trajectory runs the full 40 s
  (the same labels; shows what the early exit saves);
* ``CLI end to end``: ``pendulab roa ... --out DIR`` in a fresh process: start-up,
  compilation, the study, chunk files, summary, samples and the pairplot;
* ``numpy`` (same early exit): the same computation written the plain NumPy way
  (``Policy.__call__`` and the core's ``semi_implicit_euler`` with ``xp=numpy``,
  vectorized over the samples, float32, with the same early exit: trajectories whose
  cart has left are dropped every second). It runs on ``--numpy-samples`` samples
  (default: all 80,979), its time scaled to the full count if fewer (printed); its
  labels are compared with pendulab's.
  ``numpy, no early exit``: the same without dropping, on ``--numpy-plain-samples``
  (default 4,096; it is slow) and scaled to the full count.

Target: the paper-size study in < 20 s wall on the 2-core machine (the cold run and the
CLI end to end, both compile included). Run: ``python benchmarks/bench_roa.py`` (about
2 minutes; ``--numpy-samples 20000`` makes it shorter). Exits 1 when the target is missed.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as in bench_batch: NumPy's best here

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import interleaved, load_note, spread, timed

TARGET_S = 20.0
N_PAPER = 80_979


def controllers(lti_policy: str | None, lab_policy: str | None):
    """(LTI controller, lab controller): policy files, or fixed nets of the paper's shape."""
    from pendulab import lqr
    from pendulab.controllers import Policy, linear_as_mlp

    lti = (Policy.load(lti_policy) if lti_policy
           else linear_as_mlp(lqr.design("lti").metadata["K"], seed=0))
    lab = (Policy.load(lab_policy) if lab_policy
           else linear_as_mlp(lqr.design("lab").metadata["K"], seed=1))
    return lti, lab


def numpy_labels(model, policy, z0, *, duration=40.0, h=0.01, window=1.0, x_limit=0.2,
                 alpha_limit=0.05, voltage_limit=10.0, segment=1.0):
    """The study's labels, the plain NumPy way (float32, vectorized over the samples)."""
    import jax
    import numpy as np

    from pendulab.controllers import saturate
    from pendulab.integrators import semi_implicit_euler
    from pendulab.params import Params

    f32 = np.float32
    pol = jax.tree.map(lambda a: np.asarray(a, f32), policy)
    p = Params()
    n_steps, w_start = round(duration / h), round((duration - window) / h)
    seg = n_steps + 1 if segment is None else round(segment / h)
    idx = np.arange(len(z0))
    z = tuple(z0[:, i].astype(f32) for i in range(4))
    cart = np.abs(z[0]) <= x_limit
    angle = np.ones(len(z0), bool)
    ok = np.zeros(len(z0), bool)
    for k in range(1, n_steps + 1):
        V = saturate(pol(np.stack(z, axis=-1), np), voltage_limit, np)
        z = semi_implicit_euler(model, z, V, p, h, np)
        cart &= np.abs(z[0]) <= x_limit
        if k >= w_start:
            angle &= np.abs(z[2]) < alpha_limit
        if k % seg == 0 and k < n_steps:  # the early exit: drop who has left
            keep = cart & np.isfinite(z[0])
            idx, cart, angle = idx[keep], cart[keep], angle[keep]
            z = tuple(c[keep] for c in z)
    ok[idx] = cart & angle
    return ok


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=N_PAPER)
    parser.add_argument("--repeats", type=int, default=2, help="repeats of the warm cases")
    parser.add_argument("--numpy-samples", type=int, default=None,
                        help="samples for the NumPy peer (default: all); time scaled up")
    parser.add_argument("--numpy-plain-samples", type=int, default=4096,
                        help="samples for the NumPy peer without early exit; time scaled up")
    parser.add_argument("--lti-policy", default=None, help="policy file for (a), (b)")
    parser.add_argument("--lab-policy", default=None, help="policy file for (c)")
    parser.add_argument("--no-cli", action="store_true", help="skip the CLI case")
    parser.add_argument("--target", type=float, default=TARGET_S, help="seconds")
    args = parser.parse_args(argv)

    import pendulab
    from pendulab import batch

    n_dev = batch.configure_cpu_devices()  # before any JAX operation
    import dataclasses

    import jax
    import numpy as np

    from pendulab import roa
    from pendulab.models import get_model

    lti, lab = controllers(args.lti_policy, args.lab_policy)
    systems = (roa.System("(a) LTI ctrl on LTI", "lti", lti),
               roa.System("(b) LTI ctrl on lab", "lab", lti),
               roa.System("(c) lab ctrl on lab", "lab", lab))
    cfg = roa.ROAConfig(systems, samples=args.samples)
    no_exit = dataclasses.replace(cfg, segment=None)
    n = args.samples
    print(f"machine: {load_note()}; pendulab {pendulab.__version__}, jax {jax.__version__}, "
          f"{n_dev} CPU device(s)")
    print(f"workload: {n:,} initial conditions in D x 40 s (4,000 steps) x 3 systems, "
          f"4-36-10-1 ReLU nets, float32, chunks of {cfg.chunk_size:,}")

    cold = timed(lambda: roa.run_study(cfg, 0))
    print(f"pendulab cold (compile included): {cold:.2f} s")
    result = roa.run_study(cfg, 0)
    print(f"warm-up no early exit: {timed(lambda: roa.run_study(no_exit, 0)):.2f} s")

    m = min(n, args.numpy_samples or n)
    z_np = result.z0[:m]
    models = [get_model(s.model) for s in systems]

    def numpy_case():
        return [numpy_labels(f, s.controller, z_np) for f, s in zip(models, systems,
                                                                     strict=True)]

    np_labels = None

    def numpy_timed():
        nonlocal np_labels
        np_labels = numpy_case()

    m_plain = min(n, args.numpy_plain_samples)
    z_plain = result.z0[:m_plain]

    def numpy_plain():
        with np.errstate(all="ignore"):  # runs that diverge overflow, as they may
            return [numpy_labels(f, s.controller, z_plain, segment=None)
                    for f, s in zip(models, systems, strict=True)]

    cases = {"pendulab warm": lambda: roa.run_study(cfg, 0),
             "pendulab, no early exit": lambda: roa.run_study(no_exit, 0),
             "numpy (same early exit)": numpy_timed,
             "numpy, no early exit": numpy_plain}
    times = interleaved(cases, args.repeats)

    cli_s = None
    if not args.no_cli:
        with tempfile.TemporaryDirectory() as tmp:
            lti.save(Path(tmp) / "lti.json")
            lab.save(Path(tmp) / "lab.json")
            exe = Path(sys.executable).with_name("pendulab")  # the installed console script
            cmd = [str(exe) if exe.exists() else "pendulab", "roa",
                   "--controller", f"{tmp}/lti.json", "--model", "lti",
                   "--controller", f"{tmp}/lti.json", "--model", "lab",
                   "--controller", f"{tmp}/lab.json", "--model", "lab",
                   "--samples", str(n), "--out", f"{tmp}/out", "--no-progress"]
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True)
            cli_s = time.perf_counter() - t0
            if proc.returncode != 0:
                print(proc.stderr[-2000:])
                return 1
            print("CLI output:\n  " + "\n  ".join(proc.stdout.strip().splitlines()))

    warm = statistics.median(times["pendulab warm"])
    plain = statistics.median(times["pendulab, no early exit"])
    numpy_s = statistics.median(times["numpy (same early exit)"]) * n / m
    print(f"\nwall time for the whole study (median of {args.repeats}; machine now: "
          f"{load_note()}):")
    print(f"  pendulab cold, compile included   {cold:7.2f} s")
    print(f"  pendulab warm                     {warm:7.2f} s   "
          f"({spread(times['pendulab warm'])})")
    print(f"  pendulab, no early exit (warm)    {plain:7.2f} s   "
          f"({spread(times['pendulab, no early exit'])})")
    if cli_s is not None:
        print(f"  CLI end to end (fresh process)    {cli_s:7.2f} s")
    scaled = f" [{m:,} samples timed, scaled x{n / m:.2f}]" if m < n else ""
    print(f"  numpy, same early exit            {numpy_s:7.2f} s{scaled}")
    numpy_plain_s = statistics.median(times["numpy, no early exit"]) * n / m_plain
    scaled = f" [{m_plain:,} samples timed, scaled x{n / m_plain:.2f}]" if m_plain < n else ""
    print(f"  numpy, no early exit              {numpy_plain_s:7.2f} s{scaled}")
    print("ratios:")
    print(f"  numpy / pendulab warm (both with early exit):    {numpy_s / warm:6.1f}x")
    print(f"  numpy / pendulab cold (both with early exit):    {numpy_s / cold:6.1f}x")
    print(f"  numpy / pendulab, both without early exit:       {numpy_plain_s / plain:6.1f}x")
    print(f"  early exit saves, pendulab (warm):               {plain / warm:6.1f}x")
    print(f"  early exit saves, numpy:                         {numpy_plain_s / numpy_s:6.1f}x")
    agree = np.mean(np.stack(np_labels) == result.labels[:, :m], axis=1)
    print(f"labels: numpy vs pendulab agree on {', '.join(f'{100 * a:.3f} %' for a in agree)}")
    for e in result.estimates:
        print(f"  {e.label}: {e.successes:,}/{e.n:,} = {100 * e.fraction:.2f} % "
              f"[{100 * e.ci_low:.2f}, {100 * e.ci_high:.2f}]")
    worst = max(cold, cli_s or 0.0)
    ok = worst < args.target
    print(f"target < {args.target:g} s (cold run and CLI, compile included): "
          f"{'PASS' if ok else 'FAIL'} ({worst:.2f} s)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
