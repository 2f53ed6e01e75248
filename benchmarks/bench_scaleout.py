"""Scale-out overhead (issue 17): a 16-seed training and a 10^6-sample region of
attraction, in this process against a 2-worker Dask ``LocalCluster``, on one machine.

Cases, each in a fresh folder, the two runs of a workload back to back:

* ``train, in process``: :func:`pendulab.train.train` of 16 seeds of the paper's
  recipe on the lab model, each to the paper's threshold (or ``--episodes`` each, the
  threshold out of reach), on all CPU devices (one per core: 8 seeds each);
* ``train, dask:local:2``: the same on ``--executor dask:local:2`` (two parts of 8
  seeds, one device per worker), the cluster's start included;
* ``roa, in process``: :func:`pendulab.roa.run_study` of the LQR on the lab model,
  10^6 samples of the paper's box, 40 s each, float32, chunks of 32,768, on all devices;
* ``roa, dask:local:2``: the same, each chunk a unit.

Printed per workload: both wall times and two ratios: the Dask run's time over the
in-process one, with the cluster's start, and without it (what a cluster already
running, ``dask:ADDRESS``, costs; the target: at most 1.15), and the check that the
results are the same (training: the final states bit for bit and the metrics rows but
for the times; the ROA summary.json byte for byte). Then the scaling model, from the
units' run times on the workers' own clocks (:attr:`UnitExecutor.timings`):

    T(W) = t_start + t_compile + ceil(U / W) * t_unit

with ``t_start`` the cluster's start, ``t_compile`` a worker's first-unit excess over
the others (its compilation), ``U`` the units and ``t_unit`` the median unit time. It
stops scaling at ``W = U`` (training: one part per seed, ``W = 16``; a part of fewer
than 8 seeds costs about what 8 cost, since a device runs 8 lanes), and where
``t_start + t_compile`` outweighs ``ceil(U / W) t_unit``.

Run: ``python benchmarks/bench_scaleout.py`` (a few minutes on 2 cores; smaller:
``--episodes 2000 --samples 200000``). Exits 1 when a target is missed.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import load_note
from pendulab.batch import configure_cpu_devices

configure_cpu_devices()  # before any JAX computation: the in-process runs use every core

import jax  # noqa: E402
import numpy as np  # noqa: E402

import pendulab.train as T  # noqa: E402
from pendulab import lqr, roa  # noqa: E402
from pendulab._internal.executor import open_executor  # noqa: E402

TARGET = 1.15
WORKERS = 2


def _train_config(episodes: int | None) -> T.TrainConfig:
    """The paper's recipe on the lab model, 16 seeds, each to its threshold (or, with
    ``episodes``, exactly that many episodes: the threshold out of reach)."""
    cfg = T.preset("paper").replace(model="lab", seeds=tuple(range(16)))
    if episodes is None:
        return cfg
    return cfg.replace(max_episodes=episodes, threshold=1e9, window=min(100, episodes),
                       checkpoint_every=max(1, episodes // 2))


def _roa_config(samples: int) -> roa.ROAConfig:
    system = roa.System("lqr on lab", "lab", lqr.design("lab"), source="lqr")
    return roa.ROAConfig((system,), samples=samples, chunk_size=32_768, dtype="float32")


def _policies(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(out.glob("policy-seed*.json"))}


def _same_training(a: Path, b: Path, cfg: T.TrainConfig) -> bool:
    """The two runs' final states (networks, optimiser, counters) equal bit for bit,
    and their metrics rows but for the measured times."""
    sa, _, _ = T.load_checkpoint(a / "checkpoint.npz", cfg.resolved())
    sb, _, _ = T.load_checkpoint(b / "checkpoint.npz", cfg.resolved())
    rows = [[r.split(",")[:4] for r in (d / "metrics.csv").read_text().splitlines()]
            for d in (a, b)]
    return rows[0] == rows[1] and all(
        np.array_equal(x, y) for x, y in zip(jax.tree.leaves(sa), jax.tree.leaves(sb),
                                             strict=True))


def _model(name: str, wall: float, start: float, timings: list[float], workers: int) -> None:
    """Print the scaling model of a workload of equal units from their worker-clock
    times: ``T(W) = t_start + t_submit + t_compile + ceil(U / W) * t_unit``, with
    ``t_submit`` the submitter's share of the measured run (drawing the samples,
    storing the units, the summary)."""
    if not timings:
        print(f"  {name}: no units ran")
        return
    per = sorted(timings)
    t_unit = statistics.median(per)
    # the first unit of each worker compiles: the slowest `workers` units carry it
    compile_s = max(0.0, statistics.mean(per[-workers:]) - t_unit) if len(per) > workers \
        else 0.0
    units = len(per)
    t_submit = max(0.0, wall - start - sum(per) / workers)
    print(f"  {name}: {units} units, t_unit {t_unit:.2f} s (median, worker clock), "
          f"t_compile {compile_s:.2f} s, t_start {start:.2f} s, t_submit {t_submit:.2f} s, "
          f"{1 / t_unit:.3f} units/s per worker")
    for w in (1, 2, 4, 8, 16, 64):
        pred = start + t_submit + compile_s + math.ceil(units / w) * t_unit
        note = f" (measured: {wall:.1f} s)" if w == workers else ""
        stop = "  <- more workers than units: no faster" if w > units else ""
        print(f"      W = {w:3d}: predicted {pred:8.1f} s{note}{stop}")


def _ratios(name: str, local: float, dask: float, start: float) -> float:
    """Print the workload's times; return the ratio the target judges: the Dask run
    without the cluster's start (what a running cluster, ``dask:ADDRESS``, costs)."""
    running = (dask - start) / local
    print(f"{name}: in process {local:7.1f} s ({len(jax.devices())} devices), "
          f"dask:local:{WORKERS} {dask:7.1f} s of which the cluster's start {start:.1f} s")
    print(f"  ratio with the start {dask / local:.3f}; on a running cluster {running:.3f} "
          f"(target <= {TARGET}: {'PASS' if running <= TARGET else 'FAIL'})")
    return running


def _part_seconds(cfg: T.TrainConfig, k: int, episodes: int | None = None) -> float:
    """A fresh worker's time for a part of the first ``k`` seeds (one device,
    compilation included); ``episodes``: exactly that many, the threshold out of reach."""
    from pendulab.train import distributed as D
    from pendulab.train.chunks import clear_executables, initial_state

    part = cfg.replace(seeds=cfg.seeds[:k])
    if episodes is not None:
        part = part.replace(max_episodes=episodes, threshold=1e9, window=episodes)
    part = part.resolved()
    clear_executables()
    t0 = time.perf_counter()
    D.train_part(part, initial_state(part))
    return time.perf_counter() - t0


def _lockstep_steps(lengths: dict[int, np.ndarray], seeds: list[int]) -> int:
    """Plant steps a part of ``seeds`` runs: its seeds train in lock-step, and an
    update's rollout stops when the longest of its episodes ends, so the part costs
    ``sum_j max_s len_s[j]`` over its updates ``j`` (a seed done drops out)."""
    longest = np.zeros(max(len(lengths[s]) for s in seeds), np.int64)
    for seed in seeds:
        longest[:len(lengths[seed])] = np.maximum(longest[:len(lengths[seed])],
                                                  lengths[seed])
    return int(longest.sum())


def _part_model(cfg: T.TrainConfig, local_out: Path, start: float, dask: float,
                timings: list[float]) -> None:
    """Training's scaling model. A part's seeds train in lock-step until the last is
    done, and an update's rollout stops at its longest episode, so a part ``P`` of
    ``k`` seeds costs

        t_part(P) = t_c(k) + v(k) * steps(P),  steps(P) = sum_j max_{s in P} len_s[j]

    with ``len_s[j]`` seed ``s``'s episode lengths (from the in-process run's
    metrics.csv), ``t_c(k)`` the part's fixed cost (its compilation: measured as a
    100-episode part) and ``v(k)`` the cost of a lock-step plant step of ``k`` seeds,
    fitted from one measured part of the first ``k`` seeds. Then

        T(W) = t_start + max over the W parts of t_part + t_merge

    with ``t_merge`` the submitter's share of the measured run (assembly, policies,
    curves). A device runs 8 lanes, so v(k) grows slowly up to 8 seeds and doubles
    beyond; and a part is as slow as its slowest seed."""
    from pendulab.train.distributed import part_slices

    S, seeds = len(cfg.seeds), list(cfg.seeds)
    metrics = T.read_metrics(local_out / "metrics.csv")
    lengths = {s: np.asarray(metrics[s]["length"], np.int64) for s in seeds}
    t_merge = max(0.0, dask - start - max(timings))
    sizes = sorted({math.ceil(S / w) for w in (1, 2, 4, 8, 16)})
    fixed = {k: _part_seconds(cfg, k, 100) for k in sizes}
    per_step = {k: max(1e-12, _part_seconds(cfg, k) - fixed[k])
                / _lockstep_steps(lengths, seeds[:k]) for k in sizes}
    print(f"  train: t_start {start:.2f} s, t_merge {t_merge:.2f} s, measured parts "
          f"{', '.join(f'{t:.1f} s' for t in sorted(timings))}")
    print("      k seeds: " + ", ".join(f"{k}: t_c {fixed[k]:.1f} s, v {per_step[k] * 1e6:.2f} "
                                       "us/step" for k in sizes))
    def parts_at(w: int) -> list[float]:
        k = max(sl.stop - sl.start for sl in part_slices(S, w))
        return [fixed[k] + per_step[k] * _lockstep_steps(lengths, seeds[sl])
                for sl in part_slices(S, w)]

    # the parts above were timed alone; in the measured run W workers share the machine
    # (and its memory bandwidth) with each other and the submitter
    share = sum(timings) / sum(parts_at(WORKERS))
    print(f"      sharing the machine: the measured parts took {share:.2f}x their time "
          "alone (1 on a cluster with a core per worker)")
    base = None
    for w in (1, 2, 4, 8, 16):
        k = max(sl.stop - sl.start for sl in part_slices(S, w))
        alone = start + max(parts_at(w)) + t_merge
        base = base or alone
        note = (f", shared {start + share * max(parts_at(w)) + t_merge:6.1f} s "
                f"(measured: {dask:.1f} s)") if w == WORKERS else ""
        print(f"      W = {w:3d}: parts of {k:2d} seeds, predicted {alone:6.1f} s, "
              f"speed-up over W = 1 {base / alone:4.2f}{note}")


def _train(args: argparse.Namespace, tmp: Path) -> tuple[float, bool]:
    cfg = _train_config(args.episodes)
    t0 = time.perf_counter()
    T.train(cfg, tmp / "train-local")
    local = time.perf_counter() - t0
    t0 = time.perf_counter()
    with open_executor(f"dask:local:{WORKERS}") as ex:
        start = time.perf_counter() - t0
        T.train(cfg, tmp / "train-dask", executor=ex)
        timings = list(ex.timings)
    dask = time.perf_counter() - t0
    same = _same_training(tmp / "train-local", tmp / "train-dask", cfg) and \
        _policies(tmp / "train-local") == _policies(tmp / "train-dask")
    what = "to the threshold" if args.episodes is None else f"x {args.episodes} episodes"
    ratio = _ratios(f"train, 16 seeds {what}", local, dask, start)
    print(f"  same final state, rows and {len(_policies(tmp / 'train-dask'))} policy "
          f"files: {same}")
    _part_model(cfg, tmp / "train-local", start, dask, timings)
    return ratio, same


def _roa(args: argparse.Namespace, tmp: Path) -> tuple[float, bool]:
    cfg = _roa_config(args.samples)
    t0 = time.perf_counter()
    ref = roa.run_study(cfg, seed=0, out_dir=tmp / "roa-local", plot=False)
    local = time.perf_counter() - t0
    t0 = time.perf_counter()
    with open_executor(f"dask:local:{WORKERS}") as ex:
        start = time.perf_counter() - t0
        got = roa.run_study(cfg, seed=0, out_dir=tmp / "roa-dask", plot=False, executor=ex)
        timings = list(ex.timings)
    dask = time.perf_counter() - t0
    same = got.summary() == ref.summary() and \
        (tmp / "roa-local" / "summary.json").read_bytes() == \
        (tmp / "roa-dask" / "summary.json").read_bytes()
    ratio = _ratios(f"roa, {args.samples:,} samples", local, dask, start)
    print(f"  same summary.json: {same}")
    _model("roa", dask, start, timings, WORKERS)
    return ratio, same


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=None,
                        help="episodes per seed (default: each seed to its threshold)")
    parser.add_argument("--samples", type=int, default=1_000_000, help="ROA samples")
    parser.add_argument("--only", choices=("train", "roa"), default=None)
    args = parser.parse_args()
    print(f"bench_scaleout: {load_note()}")
    results = []
    with tempfile.TemporaryDirectory() as d:
        if args.only in (None, "train"):
            results.append(_train(args, Path(d)))
        if args.only in (None, "roa"):
            results.append(_roa(args, Path(d)))
    ok = all(ratio <= TARGET and same for ratio, same in results)
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
