"""REINFORCE training speed: pendulab.train against eager PyTorch, and time to threshold.

1. **Time per training episode, like for like** (rollout + gradient + optimiser step,
   fixed-length 2000-step episodes). The peer is a faithful eager PyTorch REINFORCE,
   the paper's stack: the same 4-36-10-2 Gaussian network (softplus std + floor), NAdam,
   ``loss = -sum_t log pi(a_t|s_t) G_t``, stepping pendulab's native Gymnasium env
   ``gymnasium.make("pendulab/LabCartPole-v0")`` one action at a time, one thread
   (``torch.set_num_threads(1)``; more threads only slow down such small operations).
   Both start from the same *balancing* network (the LQR gain embedded in a 4-36-10 ReLU
   net, ``pendulab.controllers.linear_as_mlp``, with a small std), train with a tiny
   learning rate, so that episodes run the full 2000 steps: the figures are per
   2000-step episode, and the mean episode length is printed to show it. pendulab is
   measured on one seed (one device) and on 8 seeds in parallel (all devices; per
   seed-episode). Before timing, the peer's gradient is checked against pendulab's on
   the same episode (same algorithm, not just the same speed).
2. **Time to threshold** with the ``paper`` preset (mean return of the last 100 episodes
   >= 1950), per model: (a) one run of 8 seeds in parallel on all devices, reported as
   its wall time / 8 per controller, and (b) single-seed runs (one device), each
   including its compilation, as a user of ``pendulab train --seeds N`` sees it.

Targets (project issue 3): per-episode time >= 30x faster than the peer; median wall time
to the threshold < 30 s per controller for both models, by both definitions. Timings
alternate between cases and report medians (the machine is shared; see ``_common``).

Run: ``python benchmarks/bench_train.py`` (about 2.5 minutes on 2 cores; ``--quick``:
about 1 minute, lab only, fewer runs). Exits with status 1 on a FAIL.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import pendulab
from pendulab.batch import configure_cpu_devices

configure_cpu_devices()  # before any JAX computation

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
import pendulab.train as T  # noqa: E402
from _common import load_note  # noqa: E402
from pendulab.controllers import linear_as_mlp  # noqa: E402
from pendulab.lqr import design  # noqa: E402
from pendulab.params import Params  # noqa: E402
from pendulab.train import chunks as C  # noqa: E402
from pendulab.train import reinforce as R  # noqa: E402

ENV_ID = "pendulab/LabCartPole-v0"
STD = 0.02          # exploration std of the timing network (0.2 V)
TIMING_LR = 1e-7    # small: the policy stays balancing while it is being timed


# -- the shared starting network --------------------------------------------------------------
def balancing_network() -> list[tuple[np.ndarray, np.ndarray]]:
    """(W, b) of a 4-36-10-2 Gaussian net whose mean is the LQR controller / 10."""
    K = np.asarray(design("lab").metadata["K"])
    pol = linear_as_mlp(K, (36, 10), seed=0)
    layers = [(np.asarray(W, np.float32), np.asarray(b, np.float32))
              for W, b in zip(pol.weights, pol.biases, strict=True)]
    W3, b3 = layers[-1]
    raw = np.log(np.expm1(STD))  # softplus(raw) = STD
    layers[-1] = (np.concatenate([W3, np.zeros_like(W3)]), np.array([b3[0], raw], np.float32))
    return layers


# -- the peer ------------------------------------------------------------------------------------
class TorchReinforce:
    """Eager PyTorch REINFORCE, as in Gymnasium's tutorial the paper adapted."""

    def __init__(self, layers, lr: float, gamma: float = 0.99, floor: float = 1e-6):
        import gymnasium as gym
        import torch

        torch.set_num_threads(1)
        self.torch, self.gamma, self.floor = torch, gamma, floor
        mods = []
        for i, (W, _) in enumerate(layers):
            mods.append(torch.nn.Linear(W.shape[1], W.shape[0]))
            if i < len(layers) - 1:
                mods.append(torch.nn.ReLU())
        self.net = torch.nn.Sequential(*mods)
        with torch.no_grad():
            for lin, (W, b) in zip(self.net[::2], layers, strict=True):
                lin.weight.copy_(torch.as_tensor(W))
                lin.bias.copy_(torch.as_tensor(b))
        self.opt = torch.optim.NAdam(self.net.parameters(), lr=lr)
        self.env = gym.make(ENV_ID)
        self.env.reset(seed=0)

    def dist(self, obs):
        torch = self.torch
        out = self.net(torch.as_tensor(obs, dtype=torch.float32))
        std = torch.nn.functional.softplus(out[..., 1]) + self.floor
        return torch.distributions.Normal(out[..., 0], std)

    def loss(self, states, actions, rewards):
        torch = self.torch
        G, acc = [], 0.0
        for r in reversed(rewards):
            acc = r + self.gamma * acc
            G.append(acc)
        G = torch.as_tensor(G[::-1], dtype=torch.float32)
        logp = self.dist(np.asarray(states)).log_prob(torch.as_tensor(actions))
        return -(logp * G).sum()

    def episode(self) -> int:
        """One training episode: rollout (log-probs kept for backward), update."""
        torch = self.torch
        obs, _ = self.env.reset()
        logps, rewards, done = [], [], False
        while not done:
            d = self.dist(obs)
            a = d.sample()
            logps.append(d.log_prob(a))
            volts = np.array([10.0 * float(a.clamp(-1.0, 1.0))], dtype=np.float32)
            obs, r, term, trunc, _ = self.env.step(volts)
            rewards.append(r)
            done = term or trunc
        G, acc = [], 0.0
        for r in reversed(rewards):
            acc = r + self.gamma * acc
            G.append(acc)
        loss = -(torch.stack(logps) * torch.as_tensor(G[::-1], dtype=torch.float32)).sum()
        self.opt.zero_grad()
        loss.backward()
        self.opt.step()
        return len(rewards)


# -- pendulab's kernel from a given network ----------------------------------------------------
class Kernel:
    """pendulab.train.chunks' compiled chunk (the very function train() calls), started from a
    given network, for timing: each call runs ``updates`` episodes per seed."""

    def __init__(self, layers, n_seeds: int, n_dev: int, updates: int = 10):
        cfg = T.preset("paper").replace(seeds=tuple(range(n_seeds)), lr=TIMING_LR,
                                        updates_per_call=updates, threshold=1e9).resolved()
        self.cfg, self.n_dev = cfg, n_dev
        self.spec, self.hp = C.kernel_spec(cfg), C.hyper(cfg)
        self.physics = R.physics_leaves(Params(), np.float32)
        state = R.init_state(self.spec, np.asarray(cfg.seeds))
        params = tuple((np.repeat(W[None], n_seeds, 0), np.repeat(b[None], n_seeds, 0))
                       for W, b in layers)
        state = state._replace(params=params)
        pad = n_dev * self.spec.lanes * -(-n_seeds // (n_dev * self.spec.lanes))
        self.state, self.seeds = C.pad_seeds(state, np.asarray(cfg.seeds), pad, cfg.max_episodes)
        self.n = n_seeds
        self.steps = 0

    def run(self) -> None:
        self.state, m = C.call_chunk(self.spec, self.hp, self.physics, self.seeds, self.state,
                                self.n_dev)
        self.steps = int(np.asarray(m["length"])[:, :self.n].sum())
        self.episodes = int(np.asarray(m["trained"])[:, :self.n].sum())


def check_peer_gradient(layers) -> float:
    """Max relative difference between the peer's and pendulab's gradient on one episode."""
    cfg = T.preset("paper").replace(seeds=(0,)).resolved()
    spec, hp = C.kernel_spec(cfg), C.hyper(cfg)
    physics = R.physics_leaves(Params(), np.float32)
    state = R.init_state(spec, np.array([0]))
    params = tuple((jnp.asarray(W[None]), jnp.asarray(b[None])) for W, b in layers)
    z0, noise = R.episode_noise(spec, hp, jnp.array([0]), state.episode)
    s, a, ret, *_ = R.rollout(spec, hp, params, physics, z0, noise, jnp.ones(1, bool))
    g = R.reinforce_gradient(spec, hp, params, s, a, ret, jnp.ones(1, bool))
    n = int(ret[0, 0]) + (0 if int(ret[0, 0]) == cfg.horizon else 1)
    peer = TorchReinforce(layers, lr=1e-3)
    rewards = [1.0] * int(ret[0, 0]) + [0.0] * (n - int(ret[0, 0]))
    loss = peer.loss(np.array(s)[:n, 0, 0], np.array(a)[:n, 0, 0], rewards)
    loss.backward()
    worst = 0.0
    for lin, (gW, gb) in zip(peer.net[::2], g, strict=True):
        for tg, jg in ((lin.weight.grad, gW[0]), (lin.bias.grad, gb[0])):
            tg, jg = tg.numpy(), np.asarray(jg)
            worst = max(worst, float(np.max(np.abs(tg - jg)) / (np.max(np.abs(jg)) + 1e-30)))
    return worst


# -- the measurements -----------------------------------------------------------------------------
def per_episode(args) -> dict[str, float]:
    layers = balancing_network()
    err = check_peer_gradient(layers)
    print(f"  peer gradient check (one 2000-step episode, same states and actions): max "
          f"relative difference {err:.1e}")
    n_dev = len(jax.devices())
    peer = TorchReinforce(layers, lr=TIMING_LR)
    one = Kernel(layers, 1, 1)
    many = Kernel(layers, 8, n_dev)
    one.run()
    many.run()  # compile
    times: dict[str, list[float]] = {"peer": [], "one": [], "many": []}
    lengths: dict[str, list[float]] = {"peer": [], "one": [], "many": []}
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        steps = [peer.episode() for _ in range(args.peer_episodes)]
        times["peer"].append((time.perf_counter() - t0) / sum(steps) * 2000)
        lengths["peer"].append(np.mean(steps))
        for name, k in (("one", one), ("many", many)):
            t0 = time.perf_counter()
            k.run()
            times[name].append((time.perf_counter() - t0) / k.steps * 2000)
            lengths[name].append(k.steps / k.episodes)
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"  time per 2000-step training episode (per-step cost x 2000; median of "
          f"{args.repeats} interleaved repeats; mean episode lengths "
          f"{np.mean(lengths['peer']):.0f} / {np.mean(lengths['one']):.0f} / "
          f"{np.mean(lengths['many']):.0f} steps):")
    print(f"    eager PyTorch + Gymnasium env (1 thread)   {med['peer'] * 1e3:9.1f} ms")
    print(f"    pendulab, 1 seed, 1 device                 {med['one'] * 1e3:9.2f} ms   "
          f"{med['peer'] / med['one']:7.0f}x")
    print(f"    pendulab, 8 seeds, {n_dev} devices, per seed     {med['many'] * 1e3:9.2f} ms   "
          f"{med['peer'] / med['many']:7.0f}x")
    return {"ratio_one": med["peer"] / med["one"], "ratio_many": med["peer"] / med["many"]}


def to_threshold(model: str, args) -> dict[str, float]:
    paper = T.preset("paper").replace(model=model)
    n = args.seeds
    with tempfile.TemporaryDirectory() as d:
        C.clear_executables()  # every run below compiles, as a fresh process would
        t0 = time.perf_counter()
        par = T.train(paper.replace(seeds=tuple(range(n))), Path(d) / "par")
        wall_par = time.perf_counter() - t0
        singles = []
        for s in range(args.single):
            C.clear_executables()
            t0 = time.perf_counter()
            r = T.train(paper.replace(seeds=(s,)), Path(d) / f"one{s}", devices=1)
            singles.append((time.perf_counter() - t0, r.seeds[0]))
    conv = [s for s in par.seeds if s.converged]
    eps = sorted(s.converged_at for s in conv)
    fin = sorted(s.wall_time_s for s in conv)
    print(f"  {model}: {n} seeds in parallel on {len(jax.devices())} devices: {len(conv)}/{n} "
          f"converged, episodes to threshold median {statistics.median(eps):.0f} "
          f"(range {eps[0]}..{eps[-1]}); wall {wall_par:.1f} s incl. compile and export "
          f"-> {wall_par / n:.1f} s per controller; median seed done at "
          f"{statistics.median(fin):.1f} s" if conv else f"  {model}: none converged")
    for wall, s in singles:
        state = f"converged after {s.converged_at} episodes" if s.converged else \
            f"NOT converged ({s.episodes} episodes)"
        print(f"    single seed {s.seed} (1 device): {wall:5.1f} s incl. compile, {state}, "
              f"balances {s.balance_fraction if s.balance_fraction is not None else 'n/a'}")
    single_med = statistics.median(w for w, _ in singles) if singles else float("nan")
    return {"parallel_per_controller": wall_par / n, "single_median": single_med,
            "converged": len(conv), "n": n,
            "single_converged": sum(s.converged for _, s in singles)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", default="lab,lti", help="models for time to threshold")
    parser.add_argument("--seeds", type=int, default=8, help="seeds of the parallel run")
    parser.add_argument("--single", type=int, default=3, help="single-seed runs per model")
    parser.add_argument("--peer-episodes", type=int, default=2,
                        help="peer episodes per repeat (about 1 s each)")
    parser.add_argument("--repeats", type=int, default=3, help="timing repeats (odd)")
    parser.add_argument("--quick", action="store_true",
                        help="lab only, 1 single-seed run, 1 repeat")
    parser.add_argument("--target-ratio", type=float, default=30.0)
    parser.add_argument("--target-seconds", type=float, default=30.0)
    args = parser.parse_args(argv)
    if args.quick:
        args.models, args.single, args.repeats, args.peer_episodes = "lab", 1, 1, 1
    print(f"pendulab {pendulab.__version__} REINFORCE benchmark; {load_note()}")
    print("1. time per training episode")
    ep = per_episode(args)
    verdicts = [("per-episode speed-up (1 seed) >= "
                 f"{args.target_ratio:g}x", ep["ratio_one"] >= args.target_ratio)]
    print("2. time to threshold (paper preset: mean of the last 100 returns >= 1950)")
    for model in args.models.split(","):
        r = to_threshold(model, args)
        verdicts.append((f"{model}: parallel wall time per controller < "
                         f"{args.target_seconds:g} s ({r['parallel_per_controller']:.1f} s, "
                         f"{r['converged']}/{r['n']} converged)",
                         r["parallel_per_controller"] < args.target_seconds
                         and r["converged"] * 2 > r["n"]))
        verdicts.append((f"{model}: median single-seed wall time < {args.target_seconds:g} s "
                         f"({r['single_median']:.1f} s)",
                         r["single_median"] < args.target_seconds
                         and r["single_converged"] * 2 > args.single))
    for text, ok in verdicts:
        print(f"  {'PASS' if ok else 'FAIL'}  {text}")
    return 0 if all(ok for _, ok in verdicts) else 1


if __name__ == "__main__":
    sys.exit(main())
