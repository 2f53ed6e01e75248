r"""The trained swing-up: a run folder of the compiled PPO's seeds, each judged on the
protocol from hanging (``pendulab train-swingup``).

:func:`train_run` trains the seeds one after the other (:func:`pendulab.train.ppo.
train_swingup`), each to its policy file, and judges each on the protocol of
:mod:`pendulab.swingup.protocol` on the nominal plant with exact state (``judge_runs``
starts hanging, 45 s at 500 Hz). The folder holds

* ``config.toml``: the hyper-parameters (:class:`~pendulab.train.ppo.PPOHyper`) and seeds;
* ``metrics-seed<N>.csv``: per iteration the steps so far, finished episodes, their mean
  return and length, the fraction of steps within 10 deg of upright, the wall time;
* ``checkpoint-seed<N>.npz``: the state every ``checkpoint_every`` calls while the seed
  trains (removed once its policy is written);
* ``policy-seed<N>.json``: the deterministic actor (``pendulab.policy/1``, ``sincos``);
* ``seed<N>.json``: the seed's wall time, steps and judgement; ``summary.json`` all of them.

Every file is written atomically; a rerun of the same command on the folder resumes: a
finished seed is kept, a seed that was training continues from its checkpoint and ends
where the uninterrupted run would have (bit for bit), and a folder of another
configuration is refused.
"""

from __future__ import annotations

import json
import time
import zipfile
import zlib
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from pendulab._internal.io import atomic_write_bytes, atomic_write_text, npz_bytes, read_npz
from pendulab._internal.lock import RunLock
from pendulab._internal.progress import ProgressRows
from pendulab._internal.version import VERSION
from pendulab.controllers import Policy
from pendulab.errors import PendulabError, warn
from pendulab.swingup.protocol import hanging_starts, judge, run_exact, summary
from pendulab.train.ppo import (
    PPOHyper,
    ppo_policy,
    state_arrays,
    state_from_arrays,
    train_swingup,
)

__all__ = ["CONFIG", "METRICS_HEADER", "config_text", "judge_policy", "train_run"]

CONFIG = "config.toml"
METRICS_HEADER = ("iteration", "steps", "episodes", "return", "length", "upright",
                  "wall_s")
_WHERE = "train-swingup"


def config_text(hp: PPOHyper, seeds: Sequence[int], judge_runs: int) -> str:
    """``config.toml``: what a run depends on (a resume must match it)."""
    import tomli_w

    body = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(hp).items()}
    return tomli_w.dumps({"pendulab": {"version": VERSION},
                          "run": {"seeds": list(seeds), "judge_runs": judge_runs},
                          "ppo": body})


def judge_policy(policy: Any, runs: int, seed: int = 1) -> dict[str, Any]:
    """The protocol's summary of ``runs`` starts hanging (generator ``seed``) on the
    nominal lab model, exact state, 500 Hz, 45 s."""
    t, z = run_exact(policy, hanging_starts(runs, np.random.default_rng(seed)))
    return summary(judge(t, z))


def _claim(out: Path, text: str) -> None:
    """Write the configuration, or check that the folder's is this one."""
    path = out / CONFIG
    if path.exists():
        try:
            held = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as err:
            raise PendulabError(f"{_WHERE}: {path} cannot be read ({err}); remove the "
                                "folder or use another --out") from None
        if held.split("\n", 2)[2:] != text.split("\n", 2)[2:]:  # the version may differ
            raise PendulabError(f"{_WHERE}: {out} holds a run of another configuration "
                                f"({CONFIG} differs): use another --out, or the same options")
        return
    atomic_write_text(path, text)


def _metrics_text(rows: list[list[float]]) -> str:
    lines = [",".join(METRICS_HEADER)]
    lines += [",".join(repr(float(v)) if not float(v).is_integer() else str(int(v))
                       for v in row) for row in rows]
    return "\n".join(lines) + "\n"


def _resume_state(hp: PPOHyper, path: Path):
    if not path.exists():
        return None
    try:
        return state_from_arrays(hp, read_npz(path), f"{_WHERE}: {path}")
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as err:
        warn(f"{_WHERE}: {path} is damaged ({type(err).__name__}); the seed starts again")
    except PendulabError as err:
        warn(f"{err}; the seed starts again")
    return None


def _train_seed(hp: PPOHyper, seed: int, out: Path, bars: ProgressRows,
                checkpoint_every: int) -> tuple[Policy, dict[str, Any]]:
    ckpt, metrics = out / f"checkpoint-seed{seed}.npz", out / f"metrics-seed{seed}.csv"
    state = _resume_state(hp, ckpt)
    rows: list[list[float]] = []
    wall0 = 0.0
    if state is not None and metrics.exists():
        lines = metrics.read_text(encoding="utf-8").splitlines()[1:]
        rows = [[float(v) for v in ln.split(",")] for ln in lines][:int(state.iteration)]
        wall0 = rows[-1][-1] if rows else 0.0
    elif state is not None:
        state = None  # a checkpoint without its metrics: start again, consistently
    task = bars.add(f"seed {seed:>3}", hp.iterations, "")
    t0, calls = time.perf_counter(), [0]
    per_iteration = hp.n_envs * hp.n_steps

    def keep(s, new_rows):
        wall = wall0 + time.perf_counter() - t0
        start = int(s.iteration) - len(new_rows)
        for i, m in enumerate(new_rows):
            it = start + i + 1
            rows.append([it, it * per_iteration, m["episodes"], m["return"], m["length"],
                         m["upright"], wall])
        calls[0] += 1
        if calls[0] % checkpoint_every == 0:
            atomic_write_text(metrics, _metrics_text(rows))
            atomic_write_bytes(ckpt, npz_bytes(**state_arrays(s)))

    def show(done, total, m):
        bars.update(task, done, f"return {m['return']:7.1f} upright {m['upright']:.2f}")

    s, _ = train_swingup(hp, seed, show, state=state, checkpoint=keep)
    wall = wall0 + time.perf_counter() - t0
    atomic_write_text(metrics, _metrics_text(rows))
    policy = ppo_policy(hp, s, {"seed": seed, "trained_by": "pendulab.train.ppo",
                                "pendulab_version": VERSION})
    policy.save(out / f"policy-seed{seed}.json")
    ckpt.unlink(missing_ok=True)
    last = rows[-1] if rows else [0] * len(METRICS_HEADER)
    return policy, {"seed": seed, "wall_time_s": wall, "steps": int(last[1]),
                    "final_return": last[3], "final_upright": last[5]}


def train_run(hp: PPOHyper, seeds: Sequence[int], out: str | Path, *, judge_runs: int = 50,
              progress: bool = False, checkpoint_every: int = 10) -> dict[str, Any]:
    """Train and judge every seed into ``out`` (module docstring); returns the summary.

    Parameters
    ----------
    hp : PPOHyper
        The hyper-parameters, validated here.
    seeds : sequence of int
        One policy each, trained one after the other.
    out : path
        The run folder (created; a rerun resumes it).
    judge_runs : int
        Starts hanging per seed in the judgement (0: not judged).
    progress : bool
        A progress row per seed on stderr.
    checkpoint_every : int
        Compiled calls (of ``hp.iterations_per_call`` iterations) between checkpoints.
    """
    hp = hp.validated()
    out = Path(out)
    with RunLock(out, "swing-up training run"):
        _claim(out, config_text(hp, seeds, judge_runs))
        results = []
        with ProgressRows(progress, label_width=8, bar_width=24) as bars:
            for seed in seeds:
                done = out / f"seed{seed}.json"
                if done.exists() and (out / f"policy-seed{seed}.json").exists():
                    try:
                        kept = json.loads(done.read_text(encoding="utf-8"))
                        Policy.load(out / f"policy-seed{seed}.json")
                        results.append(kept)
                        continue
                    except (OSError, ValueError, PendulabError):
                        warn(f"{_WHERE}: seed {seed}'s files are damaged; it trains again")
                policy, res = _train_seed(hp, seed, out, bars, checkpoint_every)
                if judge_runs:
                    res["judged"] = judge_policy(policy, judge_runs)
                atomic_write_text(done, json.dumps(res, indent=1) + "\n")
                results.append(res)
        body = {"seeds": results, "judge_runs": judge_runs, "total_steps": hp.total_steps}
        atomic_write_text(out / "summary.json", json.dumps(body, indent=1) + "\n")
    return body
