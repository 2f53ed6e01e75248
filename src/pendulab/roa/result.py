"""What a study returns: :class:`ROAResult` (samples, labels, estimates, and the
``summary.json`` content, format ``pendulab.roa/1``, see docs/roa.md) and what its
progress callback sees (:class:`StudyProgress`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pendulab.models import STATE_NAMES, STATE_UNITS
from pendulab.roa.config import FORMAT, PAPER_ADAPTIVE, ROAConfig
from pendulab.roa.estimates import PairedDifference, SystemEstimate

__all__ = ["ROAResult", "StudyProgress"]


@dataclass(frozen=True)
class StudyProgress:
    """What the progress callback sees after each chunk."""

    chunks_done: int
    chunks_total: int
    samples_done: int
    samples_total: int
    new_samples: int  # computed in this call (not loaded from chunk files)
    elapsed_s: float
    successes: tuple[int, ...]
    labels: tuple[str, ...]


@dataclass
class ROAResult:
    """A study's samples, labels and estimates.

    ``z0`` (n, 4) and ``labels`` (n_systems, n) cover the chunks done (all of them when
    ``complete``); ``chunks_loaded`` came from chunk files of an earlier run.
    """

    config: ROAConfig
    seed: int
    z0: np.ndarray
    labels: np.ndarray
    chunk_index: np.ndarray
    estimates: list[SystemEstimate]
    paired: list[PairedDifference]
    complete: bool
    chunks_done: int
    chunks_total: int
    chunks_loaded: int
    fingerprint: str
    out_dir: Path | None = None
    written: list[Path] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """The ``summary.json`` content (see docs/roa.md)."""
        return _summary(self)


_INTERVAL_NOTES = {
    "sobol": "binomial interval that treats the scrambled Sobol' points as independent "
             "(approximate; repeat with other seeds for a QMC error)",
    "adaptive": "none: the adaptive fractions are not volume fractions"}


def _interval_note(c: ROAConfig) -> str:
    if c.method == "uniform":
        return ("exact for i.i.d. uniform samples" if c.interval == "clopper-pearson"
                else "score interval for i.i.d. uniform samples")
    return _INTERVAL_NOTES[c.method]


def _paper() -> dict[str, Any]:
    """The paper's adaptive-sampling numbers, beside an adaptive study's."""
    return {**PAPER_ADAPTIVE, "systems": [
        {**s, "fraction": s["successes"] / PAPER_ADAPTIVE["n"]}
        for s in PAPER_ADAPTIVE["systems"]],
        "note": "the paper's adaptive-sampling fractions (section 4.3), also biased"}


def _summary(r: ROAResult) -> dict[str, Any]:
    c = r.config
    box = {"low": list(c.box[0]), "high": list(c.box[1]), "units": list(STATE_UNITS),
           "state_order": list(STATE_NAMES)}
    common = {"method": c.method, "box": box, "duration": float(c.duration),
              "criteria": c.criteria}
    estimand = ("fraction of the adaptive samples that succeed: biased, not a volume fraction"
                if c.method == "adaptive" else
                "volume fraction of the box whose initial conditions succeed (unbiased)")
    data: dict[str, Any] = {
        "format": FORMAT,
        **common,
        "estimand": estimand,
        "seed": r.seed,
        "n": int(r.labels.shape[1]),
        "h": float(c.h),
        "control_period": float(c.h * c.substeps),
        "integrator": c.integrator,
        "voltage_limit": float(c.voltage_limit),
        "dtype": c.dtype,
        "interval": None if c.method == "adaptive" else c.interval,
        "interval_note": _interval_note(c),
        "confidence": float(c.confidence),
        "chunks": r.chunks_total,
        "chunk_size": None if c.method == "adaptive" else c.chunk_size,
        "fingerprint": r.fingerprint,
        "systems": [{"label": e.label, "model": e.model, "controller": e.controller,
                     "n": e.n, "successes": e.successes, "fraction": e.fraction,
                     "ci_low": e.ci_low, "ci_high": e.ci_high, "interval": e.interval,
                     "biased": e.biased, **common} for e in r.estimates],
        "paired": [vars(p) for p in r.paired],
    }
    if c.method == "adaptive":
        data["adaptive"] = vars(c.adaptive)
        data["paper"] = _paper()
    return data
