"""``pendulab reproduce``: the paper's whole study as stages in one run directory.

Stages, in order (each reads the outputs of the stages before it):

=============  ==========================================================================
``train``      REINFORCE on the LTI and the lab model, one controller per seed
``evaluate``   every trained controller on both models (cross-evaluation)
``sensitivity`` local sensitivity: complex step vs forward/reverse AD, the K_t figure
``dgsm``       DGSM bounds and rankings: uncontrolled, LTI-trained, lab-trained (lab model)
``roa``        region of attraction of the paper's three systems and an LQR reference
``lab``        the virtual lab protocol (5 runs per controller, taps) on the rig preset
``robustness`` margins on the rig's loop; the mismatch atlas of the first seed pair
``report``     report.html / report.md beside the paper's numbers (:mod:`pendulab.study.report`)
=============  ==========================================================================

Each stage writes into ``RUN/<stage>/`` and records ``stage.json`` (its key, status and
wall time) and ``result.json`` (every number the report uses). A stage's key is a hash of
the part of the configuration it depends on and of the keys of the stages it reads, so a
rerun reuses a finished stage whose inputs did not change and redoes it (and every stage
after it) when they did. An interrupted stage resumes: training from its checkpoints, the
region of attraction from its finished chunks; the other stages are short and rerun.

The plant: every stage that builds a model runs on the study's nominal plant,
``StudyConfig.params`` on the paper's table (``pendulab reproduce --params FILE``),
``transfer`` included (it passes the plant to :func:`pendulab.compare.compare`); the
report names the plant (:mod:`pendulab.study.report.plant`).

Statistics over seeds: the paper trained one controller per model. Here every seed gives
one LTI-trained and one lab-trained controller; the systems that need both pair them by
seed. Every claim is reported over the seeds as the median and the 2.5-97.5 % range.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from pendulab._internal.io import atomic_write_text
from pendulab._internal.lock import RunLock
from pendulab._internal.stagefiles import result_digest, result_intact
from pendulab._internal.validate import check_choice
from pendulab.errors import PendulabError
from pendulab.study.background import Background, enabled
from pendulab.study.config import FORMAT, PRESETS, StudyConfig
from pendulab.study.stage import (
    Stage,
    StageContext,
    check_finite,
    damaged_files,
    file_digests,
    json_default,
    read_json,
    stage_keys,
)
from pendulab.study.stages import (
    dgsm,
    evaluate,
    lab,
    report,
    roa,
    robustness,
    sensitivity,
    swingup,
    train,
    transfer,
)

__all__ = ["STAGES", "run_study"]

#: The stages in the order they run (each reads the results of the ones before it).
STAGES: tuple[Stage, ...] = (train.STAGE, evaluate.STAGE, sensitivity.STAGE, dgsm.STAGE,
                             roa.STAGE, lab.STAGE, robustness.STAGE, transfer.STAGE,
                             swingup.STAGE, report.STAGE)


def run_study(run_dir: str | Path, config: StudyConfig | None = None, *,
              only: Sequence[str] | None = None, redo: Sequence[str] = (),
              progress: bool = False,
              log: Callable[[str], None] = print,
              executor: Any = None) -> dict[str, dict[str, Any]]:
    """Run (or resume) every stage into ``run_dir``; return each stage's result.

    ``only``: stop after the last of these stages (the ones before run as needed).
    ``redo``: stages to redo from scratch (their folders removed first), the way out when
    a finished stage's files were damaged: a reuse checks every file a stage wrote
    against the sha256 it recorded, and refuses, naming the file and the ``--redo``.
    ``executor``: a :class:`~pendulab._internal.executor.UnitExecutor` on which the
    stages run their independent units (training seeds, ROA chunks, DGSM blocks, the
    lab's and the atlas's runs, the comparison's judgements); the results, and so the
    stage keys, are those of the one-process run.
    """
    cfg = (config or PRESETS["quick"]).validate()
    names = [s.name for s in STAGES]
    for n in (*(only or ()), *redo):
        check_choice("run_study", "only" if n in (only or ()) else "redo", n, names)
    run = Path(run_dir)
    if run.exists() and not run.is_dir():
        raise PendulabError(f"run directory {run} exists and is not a folder")
    with RunLock(run, "study"):          # two studies in one folder would mix stages
        return _run_locked(run, cfg, only, tuple(redo), progress, log, executor)


def _reused(stage: Stage, d: Path, key: str) -> dict[str, Any] | None:
    """The result of a finished stage with this key, its files checked; else None."""
    meta = read_json(d / "stage.json") or {}
    done = read_json(d / "result.json")
    if not (meta.get("key") == key and meta.get("status") == "done" and done is not None):
        if meta.get("key") not in (None, key) and d.exists():
            shutil.rmtree(d)  # inputs changed: nothing in it is valid any more
        return None
    bad = damaged_files(d, meta.get("files", {}))
    if not result_intact(done, meta.get("result")):
        bad = ["result.json", *bad]
    if bad:
        more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
        raise PendulabError(
            f"reproduce: {stage.name}/{bad[0]}{more} is missing or changed since the "
            f"{stage.name} stage wrote it (truncated, corrupted or edited): rerun with "
            f"--redo {stage.name} to redo that stage")
    return done


def _start(stage: Stage, d: Path, key: str) -> None:
    """A fresh or resumed stage's folder, marked running under its key."""
    d.mkdir(parents=True, exist_ok=True)
    atomic_write_text(d / "stage.json", json.dumps(
        {"key": key, "status": "running", "started": time.time()}) + "\n")


def _record(stage: Stage, d: Path, key: str, result: dict[str, Any], wall: float
            ) -> dict[str, Any]:
    """The finished stage's result, checked, with its wall time, and its stage.json."""
    result = json.loads(json.dumps(result, default=json_default))
    check_finite(result, stage.name)
    result["wall_s"] = wall
    atomic_write_text(d / "result.json", json.dumps(result, indent=1) + "\n")
    atomic_write_text(d / "stage.json", json.dumps(
        {"key": key, "status": "done", "wall_s": wall, "files": file_digests(d),
         "result": result_digest(result)}, indent=1) + "\n")
    return result


def _run_locked(run: Path, cfg: StudyConfig, only: Sequence[str] | None,
                redo: tuple[str, ...], progress: bool,
                log: Callable[[str], None], executor: Any = None
                ) -> dict[str, dict[str, Any]]:
    atomic_write_text(run / "study.json", json.dumps(
        {"format": FORMAT, "config": cfg.as_dict()}, indent=1) + "\n")
    names = [s.name for s in STAGES]
    last = max(names.index(n) for n in only) if only else len(STAGES) - 1
    keys = stage_keys(cfg, STAGES[:last + 1])
    for stage in STAGES[:last + 1]:
        if stage.name in redo and (run / stage.name).exists():
            shutil.rmtree(run / stage.name)
            log(f"{stage.name}: removed its folder to redo it (--redo {stage.name})")
    # a later stage that reads no other starts now, beside the others (background.py)
    aside: dict[str, Background] = {}
    if enabled(executor):
        for stage in STAGES[1:last + 1]:
            d = run / stage.name
            if not stage.needs and _reused(stage, d, keys[stage.name]) is None:
                _start(stage, d, keys[stage.name])
                aside[stage.name] = Background(stage, d, run, cfg)
    try:
        return _stages(run, cfg, last, keys, progress, log, executor, aside)
    finally:
        for bg in aside.values():
            bg.stop()


def _stages(run: Path, cfg: StudyConfig, last: int, keys: dict[str, str], progress: bool,
            log: Callable[[str], None], executor: Any, aside: dict[str, Background]
            ) -> dict[str, dict[str, Any]]:
    """Every stage up to ``last`` in order: reused, collected from the background, or
    run here."""
    results: dict[str, dict[str, Any]] = {}
    for i, stage in enumerate(STAGES[:last + 1]):
        key = keys[stage.name]
        d = run / stage.name
        head = f"[{i + 1}/{last + 1}] {stage.title}"
        if stage.name in aside:
            log(f"{head} ... (ran beside the stages before it)")
            result, wall, lines = aside.pop(stage.name).join()
            for line in lines:
                log(line)
        else:
            done = _reused(stage, d, key)
            if done is not None:
                results[stage.name] = done
                log(f"{head}: reused (finished earlier, {done.get('wall_s', 0.0):.1f} s)")
                continue
            _start(stage, d, key)
            log(f"{head} ...")
            t0 = time.perf_counter()
            ctx = StageContext(dir=d, run_dir=run, config=cfg, results=results,
                               progress=progress, log=log, executor=executor)
            result = stage.run(ctx)
            wall = time.perf_counter() - t0
        results[stage.name] = _record(stage, d, key, result, wall)
        log(f"{head}: done in {wall:.1f} s")
    return results
