"""Batched closed-loop rate: pendulab.batch.rollout against NumPy and gymnax, one run.

The workload is the region-of-attraction one: the paper's 4-36-10 ReLU network
(``output_scale`` 10, ``V = clip(10 net(z), +/-10)``) on the lab model, semi-implicit
Euler, ``h`` = 0.01 s, N = 81,000 initial conditions, 1,000 control steps. The network
is the LQR gain embedded in a 4-36-10-1 ReLU net plus small seeded random units, so the
loops stay bounded (random weights make them diverge, which is not the real workload);
the arithmetic is that of any 4-36-10 net. Initial conditions: uniform in (-0.08, 0.08),
the paper's training range.

Cases, all measured in this run, alternating repeat by repeat, medians reported:

* pendulab ``rollout`` in float32 and float64 on all CPU devices (one per core, see
  ``pendulab.batch``), and float32 on one of them (``devices=1``; not a strict one-core
  figure: with two devices in the process XLA ran the chunks queued on one device
  concurrently, 1.6 cores busy, while a process with a single device stays on one core);
* NumPy: the same computation, vectorized over N the plain way (``Policy.__call__`` with
  ``xp=numpy``, the core's ``semi_implicit_euler`` and model with ``xp=numpy``), in both
  precisions, for ``--numpy-steps`` steps (it is slow) and reported as a rate. OpenBLAS
  runs single-threaded (set before NumPy loads): with 2 threads its small matrix
  products were 3x slower here, and the peer should get its best setting;
* gymnax ``CartPole-v1``: ``jax.vmap(env.step)`` over N, scanned over the steps, zero
  actions (the step still splits one key per env for its auto-reset), in a separate
  process without pendulab, so it runs the way its users run it: float32, one device.

Target: >= 3e7 closed-loop steps/s in float32 on the 2-core machine (stretch 5e7).
Run: ``python benchmarks/bench_batch.py`` (about 1-2 minutes; ``--help`` for options).
Exits with status 1 when the float32 rate misses the target.
"""

from __future__ import annotations

import os

# Before NumPy (and its OpenBLAS) is loaded; see the docstring.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import fmt_rate, interleaved, load_note, rate, spread, timed

TARGET = 3e7
STRETCH = 5e7


# -- gymnax, in its own process ---------------------------------------------------------
def gymnax_worker(n: int, steps: int) -> int:
    """Serve timing requests: after 'ready', each stdin line 'run' -> seconds of one run."""
    try:
        import gymnax
        import jax
        import jax.numpy as jnp
    except Exception as err:  # gymnax missing or broken (it needs e.g. `six`)
        print(json.dumps({"skip": f"{type(err).__name__}: {err}"}), flush=True)
        return 0
    env, env_params = gymnax.make("CartPole-v1")
    _, state0 = jax.vmap(env.reset, in_axes=(0, None))(
        jax.random.split(jax.random.PRNGKey(0), n), env_params)
    actions = jnp.zeros(n, dtype=jnp.int32)
    step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    @jax.jit
    def run(state, key):
        def body(carry, _):
            state, key = carry
            key, sub = jax.random.split(key)
            state = step(jax.random.split(sub, n), state, actions, env_params)[1]
            return (state, key), None

        (state, _), _ = jax.lax.scan(body, (state, key), None, length=steps)
        return state

    key = jax.random.PRNGKey(1)
    jax.block_until_ready(run(state0, key))  # compile
    dtype = str(state0.x.dtype)
    print(json.dumps({"ready": True, "dtype": dtype, "devices": len(jax.devices())}),
          flush=True)
    for line in sys.stdin:
        if line.strip() != "run":
            break
        t = timed(lambda: jax.block_until_ready(run(state0, key)))
        print(json.dumps({"seconds": t}), flush=True)
    return 0


class GymnaxPeer:
    def __init__(self, n: int, steps: int) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--gymnax-worker", "--n", str(n), "--steps",
             str(steps)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.info: dict | None = None

    def wait_ready(self) -> dict:
        line = self.proc.stdout.readline()
        self.info = json.loads(line) if line else {"skip": "gymnax worker died"}
        return self.info

    def run_once(self) -> None:
        self.proc.stdin.write("run\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError("the gymnax worker process died (see its stderr above)")
        json.loads(line)

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.write("quit\n")
                self.proc.stdin.close()
            except BrokenPipeError:
                pass
            self.proc.wait(timeout=30)


# -- the network ------------------------------------------------------------------------
def lqr_network(seed: int = 0):
    """A 4-36-10-1 ReLU net equal to LQR state feedback plus small random units
    (:func:`pendulab.controllers.linear_as_mlp`): the arithmetic of any net of the
    paper's shape, but one that stabilises (random weights make every loop diverge)."""
    from pendulab import lqr
    from pendulab.controllers import linear_as_mlp

    return linear_as_mlp(lqr.design("lab").metadata["K"], seed=seed)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=81_000, help="initial conditions")
    parser.add_argument("--steps", type=int, default=1_000, help="control steps")
    parser.add_argument("--repeats", type=int, default=5, help="repeats per case")
    parser.add_argument("--numpy-steps", type=int, default=20,
                        help="steps timed for the (slow) NumPy peer")
    parser.add_argument("--devices", type=int, default=None,
                        help="CPU devices for pendulab (default: one per usable core)")
    parser.add_argument("--no-gymnax", action="store_true", help="skip the gymnax peer")
    parser.add_argument("--target", type=float, default=TARGET,
                        help="required float32 steps/s")
    parser.add_argument("--gymnax-worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.gymnax_worker:
        return gymnax_worker(args.n, args.steps)

    import pendulab
    from pendulab import batch

    n_dev = batch.configure_cpu_devices(args.devices)  # before any JAX operation
    import jax
    import jax.numpy as jnp
    import numpy as np

    from pendulab.controllers import saturate
    from pendulab.integrators import semi_implicit_euler
    from pendulab.models import get_model
    from pendulab.params import Params

    peer = None if args.no_gymnax else GymnaxPeer(args.n, args.steps)  # compiles meanwhile
    N, T = args.n, args.steps
    print(f"machine: {load_note()}; pendulab {pendulab.__version__}, jax {jax.__version__}, "
          f"{n_dev} CPU device(s)")
    print(f"workload: lab model, 4-36-10 ReLU net, N = {N:,}, {T:,} steps, h = 0.01 s")
    policy = lqr_network()
    z0 = np.random.default_rng(0).uniform(-0.08, 0.08, (N, 4))
    model, params = get_model("lab"), Params()

    def pendulab_case(dtype, devices=None):
        return lambda: batch.rollout(model, policy, z0, T, dtype=dtype, devices=devices)

    def numpy_case(dtype):
        pol = jax.tree.map(lambda a: np.asarray(a, dtype), policy)
        z_init = tuple(z0[:, i].astype(dtype) for i in range(4))

        def run(n_steps=args.numpy_steps):
            z = z_init
            for _ in range(n_steps):
                V = saturate(pol(np.stack(z, axis=-1), np), 10.0, np)
                z = semi_implicit_euler(model, z, V, params, 0.01, np)
            assert z[0].dtype == dtype
            return z
        return run

    cases = {"pendulab float32": pendulab_case(jnp.float32),
             "pendulab float64": pendulab_case(jnp.float64)}
    if n_dev > 1:
        cases["pendulab float32, 1 device"] = pendulab_case(jnp.float32, 1)
    cases["numpy float32"] = numpy_case(np.float32)
    cases["numpy float64"] = numpy_case(np.float64)
    work = {name: N * (args.numpy_steps if name.startswith("numpy") else T)
            for name in cases}

    for name, fn in cases.items():  # warm-up: compilation, first-call costs
        print(f"warm-up {name}: {timed(fn):.2f} s")
    if peer is not None:
        info = peer.wait_ready()
        if "skip" in info:
            print(f"gymnax: skipped ({info['skip']})")
            peer.close()
            peer = None
        else:
            cases["gymnax CartPole-v1 vmap"] = peer.run_once
            work["gymnax CartPole-v1 vmap"] = N * T
    try:
        times = interleaved(cases, args.repeats)
    finally:
        if peer is not None:
            peer.close()

    rates = {name: rate(work[name], ts) for name, ts in times.items()}
    print(f"\nsteps/s (median of {args.repeats}; machine now: {load_note()}):")
    for name, r in rates.items():
        extra = ""
        if name.startswith("numpy"):
            extra = f" [{args.numpy_steps} steps timed]"
        if name.startswith("gymnax") and peer is not None:
            extra = f" [{peer.info['dtype']}, {peer.info['devices']} device(s)]"
        print(f"  {name:28s} {fmt_rate(r)}   ({spread(times[name])}){extra}")
    print("ratios:")
    for prec in ("float32", "float64"):
        mine = rates[f"pendulab {prec}"]
        print(f"  pendulab {prec} / numpy {prec}: {mine / rates[f'numpy {prec}']:.1f}x")
        if "gymnax CartPole-v1 vmap" in rates:
            print(f"  pendulab {prec} / gymnax CartPole-v1: "
                  f"{mine / rates['gymnax CartPole-v1 vmap']:.1f}x")
    if "pendulab float32, 1 device" in rates and "gymnax CartPole-v1 vmap" in rates:
        print(f"  pendulab float32 on 1 device / gymnax (1 device): "
              f"{rates['pendulab float32, 1 device'] / rates['gymnax CartPole-v1 vmap']:.1f}x")
    f32 = rates["pendulab float32"]
    ok = f32 >= args.target
    stretch = " (stretch 5e7 met)" if f32 >= STRETCH else ""
    print(f"target {args.target:.1e} steps/s float32: {'PASS' if ok else 'FAIL'} "
          f"({fmt_rate(f32)}){stretch}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
