"""What a region-of-attraction study is: its systems (:class:`System`), its settings
(:class:`ROAConfig`, :class:`AdaptiveSettings`; the defaults are the paper's, section
4.3) and the :func:`fingerprint` of everything that decides its labels.

>>> from pendulab.controllers import zero
>>> cfg = ROAConfig((System("uncontrolled", "lab", zero()),), samples=1000, chunk_size=256)
>>> cfg.chunk_sizes()
[256, 256, 256, 232]
>>> cfg.n_plant_steps, cfg.window_steps, len(cfg.segments())
(4000, 100, 40)
>>> ROAConfig(cfg.systems, samples=0)
Traceback (most recent call last):
...
pendulab.errors.PendulabError: ROAConfig: samples = 0 is out of range: allowed an integer in \
[1, 1000000000]
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pendulab._internal.validate import (
    check_choice,
    check_integer,
    check_number,
    check_positive,
    check_seed,
    out_of_range,
)
from pendulab.controllers import Policy
from pendulab.errors import PendulabError, PendulabWarning
from pendulab.errors import warn as _warn
from pendulab.integrators import get_integrator
from pendulab.models import get_model
from pendulab.params import Params
from pendulab.simulation import (
    DEFAULT_H,
    DEFAULT_VOLTAGE_LIMIT,
    parse_box,
    positive_seconds,
    steps_in,
    whole_steps,
)
from pendulab.stats import INTERVALS

__all__ = ["FORMAT", "MAX_CHUNKS", "MAX_CHUNK_SIZE", "MAX_PLANT_STEPS", "MAX_SAMPLES",
           "METHODS", "PAPER_ADAPTIVE", "PAPER_BOX", "AdaptiveSettings", "ROAConfig",
           "ROAWarning", "System", "fingerprint", "warn"]

#: The format tag of ``run.json``, ``summary.json`` and the fingerprint.
FORMAT = "pendulab.roa/1"
#: The estimators (see :mod:`pendulab.roa.sampling` and :mod:`pendulab.roa.estimates`).
METHODS = ("uniform", "sobol", "adaptive")
#: Hard upper bounds of a study's sizes (documented in docs/roa.md). Within them the memory
#: and disk a run needs are still checked against the machine before it starts
#: (:mod:`pendulab.roa.resources`). Samples: 12,000 times the paper's 80,979.
MAX_SAMPLES = 1_000_000_000
#: Samples of one chunk (and ``kernel_chunk``): a chunk is held in memory while it runs.
MAX_CHUNK_SIZE = 4_194_304
#: Chunks (or adaptive rounds) of one study: each is a file and a line of bookkeeping.
MAX_CHUNKS = 100_000
#: Plant steps of one run (``duration / h``): 250 times the paper's 4,000; the kernel's
#: step counter is an int32, and the time of a study grows with it.
MAX_PLANT_STEPS = 1_000_000

#: The paper's sampling box D, as (low, high) in state order.
PAPER_BOX: tuple[tuple[float, ...], tuple[float, ...]] = (
    (-0.2, -10.0, -0.2, -10.0), (0.2, 10.0, 0.2, 10.0))
#: The paper's adaptive-sampling result (section 4.3): stable samples of 80,979.
PAPER_ADAPTIVE: dict[str, Any] = {
    "n": 80_979,
    "systems": [
        {"system": "a", "description": "LTI-trained controller on the LTI model",
         "successes": 26_583},
        {"system": "b", "description": "LTI-trained controller on the lab model",
         "successes": 16_318},
        {"system": "c", "description": "lab-trained controller on the lab model",
         "successes": 46_178},
    ],
}


class ROAWarning(PendulabWarning):
    """Something a study repaired or a result to read with care (a damaged chunk file
    recomputed, float32 overflow recomputed in float64, an adaptive study without
    adaptive rounds). The command line prints it as one line."""


def warn(message: str) -> None:
    """Issue :class:`ROAWarning` ``message`` (one line)."""
    _warn(message, ROAWarning, stacklevel=4)


@dataclass(frozen=True)
class System:
    """One controlled system: a controller on a model (with its physical parameters).

    ``controller``: a :class:`~pendulab.controllers.Policy` (or a hashable callable
    ``z -> V``); ``source``: where it came from (a file, ``lqr``), for the report.
    """

    label: str
    model: str
    controller: Any
    params: Params | None = None
    source: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.label, str) or not self.label.strip():
            raise out_of_range("System", "label", self.label, "a non-empty string")
        where = f"System {self.label!r}"
        object.__setattr__(self, "model", get_model(self.model).name)
        if not (isinstance(self.controller, Policy) or callable(self.controller)):
            raise out_of_range(where, "controller", type(self.controller),
                               "a Policy or a callable z -> V")
        if self.params is not None:
            if not isinstance(self.params, Params):
                raise out_of_range(where, "params", type(self.params),
                                   "a pendulab Params or None")
            if self.params.batch_shape != ():
                raise out_of_range(where, "params batch shape", self.params.batch_shape,
                                   "() (one parameter set, scalars)")


@dataclass(frozen=True)
class AdaptiveSettings:
    """The paper's adaptive sampling, made reproducible.

    Round 0: ``initial`` uniform samples in the box (the paper's first 5000). Round
    ``k >= 1``: ``per_round`` samples; each picks a centre uniformly among the initial
    conditions validated so far (successful for *any* system: the systems share the
    samples, as the paper's common denominator 80,979 shows) and is uniform on the box
    of half-widths ``r_k * (high - low) / 2`` around it, cut to the sampling box, with

    .. math:: r_k = \\min(1, r_0 g^{k - 1}),

    ``r_0`` = ``radius0``, ``g`` = ``growth``. A round with no validated centre yet
    samples the whole box (:func:`pendulab.roa.sampling.adaptive_round_samples`).
    """

    initial: int = 5000
    per_round: int = 5000
    radius0: float = 0.05
    growth: float = 1.25

    def __post_init__(self) -> None:
        for name in ("initial", "per_round"):
            check_integer("AdaptiveSettings", name, getattr(self, name), low=1,
                          high=MAX_SAMPLES)
        check_positive("AdaptiveSettings", "radius0", self.radius0, "(fraction of the box)")
        check_number("AdaptiveSettings", "growth", self.growth, low=1.0)

    def radius(self, round_index: int) -> float:
        """Neighbourhood half-width ``r_k`` of round ``k >= 1``, as a fraction of the box's."""
        return min(1.0, self.radius0 * self.growth ** (round_index - 1))

    def rounds(self, n: int) -> int:
        """The number of rounds of ``n`` samples (without listing them)."""
        return 1 + max(0, -(-(n - self.initial) // self.per_round))

    def round_sizes(self, n: int) -> list[int]:
        """Samples per round until ``n`` in all."""
        sizes = [min(self.initial, n)]
        done = sizes[0]
        while done < n:
            sizes.append(min(self.per_round, n - done))
            done += sizes[-1]
        return sizes


@dataclass(frozen=True)
class ROAConfig:
    """A region-of-attraction study; the defaults are the paper's (section 4.3).

    Parameters
    ----------
    systems : tuple of System
        The (controller, model) pairs; all run from the same samples.
    samples, method, box
        ``samples`` initial conditions by ``method`` (uniform | sobol | adaptive) in
        ``box`` ((low, high) 4-vectors in state order, SI units).
    duration, h, substeps, integrator, voltage_limit, dtype
        ``duration`` seconds of ``integrator`` with plant step ``h``, control period
        ``substeps * h``, voltage clipped to ``voltage_limit``, in ``dtype``.
    final_window, x_limit, alpha_limit, wrap_angle
        Success (:class:`~pendulab.roa.criteria.ROACriteria`): ``|x| <= x_limit`` at
        every step and ``|alpha| < alpha_limit`` throughout the final ``final_window``
        seconds (``alpha`` wrapped with ``wrap_angle``: a swing-up, upright a turn away).
    chunk_size, segment, kernel_chunk, devices
        Work: chunks of ``chunk_size`` samples (the resume and distribution unit),
        segments of ``segment`` seconds for the early exit (None: one segment, no early
        exit), ``kernel_chunk`` trajectories per device per kernel call, ``devices`` as
        in :func:`pendulab.batch.rollout`.
    interval, confidence
        Report: ``interval`` (clopper-pearson | wilson) at ``confidence``.
    adaptive : AdaptiveSettings
        The rounds of the adaptive method.

    Notes
    -----
    Neither the work nor the report settings change any label. Values are kept as given
    (not converted), so the :func:`fingerprint` of a configuration stays what it was.
    """

    systems: tuple[System, ...]
    samples: int = 80_979
    method: str = "uniform"
    box: Any = PAPER_BOX
    duration: float = 40.0
    h: float = DEFAULT_H
    substeps: int = 1
    integrator: str = "semi-implicit-euler"
    voltage_limit: float = DEFAULT_VOLTAGE_LIMIT
    final_window: float = 1.0
    x_limit: float = 0.2
    alpha_limit: float = 0.05
    wrap_angle: bool = False
    dtype: str = "float32"
    chunk_size: int = 32_768
    segment: float | None = 1.0
    kernel_chunk: int = 1024
    devices: Any = None
    interval: str = "clopper-pearson"
    confidence: float = 0.95
    adaptive: AdaptiveSettings = field(default_factory=AdaptiveSettings)

    def __post_init__(self) -> None:
        object.__setattr__(self, "systems", _checked_systems(self.systems))
        check_integer("ROAConfig", "samples", self.samples, low=1, high=MAX_SAMPLES)
        check_choice("ROAConfig", "method", self.method, METHODS)
        low, high = parse_box(self.box)
        object.__setattr__(self, "box", (tuple(map(float, low)), tuple(map(float, high))))
        self._check_simulation()
        self._check_work_and_report()

    def _check_simulation(self) -> None:
        where = "ROAConfig"
        h = positive_seconds(where, "h", self.h)
        duration = positive_seconds(where, "duration", self.duration)
        window = positive_seconds(where, "final_window", self.final_window)
        if window > duration + 1e-12:
            raise out_of_range(where, "duration", self.duration,
                               f"[{window:g}, inf) s (at least the final window)")
        check_integer(where, "substeps", self.substeps, low=1)
        n_plant = whole_steps(where, "duration", duration, h)
        if n_plant > MAX_PLANT_STEPS:
            raise out_of_range(where, "duration", self.duration,
                               f"[{window:g}, {MAX_PLANT_STEPS * h:g}] s (at most "
                               f"{MAX_PLANT_STEPS:,} plant steps of h = {h:g} s)")
        whole_steps(where, "final_window", window, h)
        if n_plant % self.substeps:
            raise out_of_range(where, "duration", self.duration,
                               f"a multiple of the control period ({self.substeps * h:g} s)")
        get_integrator(self.integrator)
        check_positive(where, "voltage_limit", self.voltage_limit, "V")
        check_positive(where, "x_limit", self.x_limit, "m")
        check_positive(where, "alpha_limit", self.alpha_limit, "rad")
        if not isinstance(self.wrap_angle, bool):
            raise out_of_range(where, "wrap_angle", self.wrap_angle, "true or false")
        check_choice(where, "dtype", self.dtype, ("float32", "float64"))

    def _check_work_and_report(self) -> None:
        where = "ROAConfig"
        check_integer(where, "chunk_size", self.chunk_size, low=1, high=MAX_CHUNK_SIZE)
        self._check_chunk_count()
        if self.method == "sobol" and self.chunk_size & (self.chunk_size - 1):
            raise out_of_range(where, "chunk_size", self.chunk_size,
                               "a power of 2 with method sobol (the balance of Sobol' points)")
        if self.segment is not None:
            positive_seconds(where, "segment", self.segment)
        check_integer(where, "kernel_chunk", self.kernel_chunk, low=1, high=MAX_CHUNK_SIZE)
        check_choice(where, "interval", self.interval, INTERVALS)
        check_number(where, "confidence", self.confidence, low=0.0, high=1.0, low_open=True,
                     high_open=True)
        if not isinstance(self.adaptive, AdaptiveSettings):
            raise out_of_range(where, "adaptive", type(self.adaptive),
                               "an AdaptiveSettings")

    def _check_chunk_count(self) -> None:
        # counted, not listed: a list of 1e9 chunk sizes would itself exhaust memory
        if self.method == "adaptive":
            a = self.adaptive
            if isinstance(a, AdaptiveSettings) and a.rounds(self.samples) > MAX_CHUNKS:
                low = -(-(self.samples - a.initial) // (MAX_CHUNKS - 1))
                raise out_of_range("AdaptiveSettings", "per_round", a.per_round,
                                   f"an integer in [{low}, {MAX_SAMPLES}] (at most "
                                   f"{MAX_CHUNKS:,} rounds of {self.samples:,} samples)")
        elif -(-self.samples // self.chunk_size) > MAX_CHUNKS:
            low = -(-self.samples // MAX_CHUNKS)
            raise out_of_range("ROAConfig", "chunk_size", self.chunk_size,
                               f"an integer in [{low}, {MAX_CHUNK_SIZE}] (at most "
                               f"{MAX_CHUNKS:,} chunks of {self.samples:,} samples)")

    # -- derived ------------------------------------------------------------------------
    @property
    def low(self) -> np.ndarray:
        """The box's low corner (4,)."""
        return np.asarray(self.box[0])

    @property
    def high(self) -> np.ndarray:
        """The box's high corner (4,)."""
        return np.asarray(self.box[1])

    # The same two step counts as pendulab.evaluate.core.EvalSettings, on purpose: each
    # study names its own windows (the studies may not import each other); both count
    # through simulation.steps_in, the one home of the arithmetic.
    @property
    def n_plant_steps(self) -> int:
        """Plant steps of one run, ``duration / h``."""
        return steps_in(self.duration, self.h)

    @property
    def window_steps(self) -> int:
        """Plant steps of the final window, ``final_window / h``."""
        return steps_in(self.final_window, self.h)

    @property
    def criteria(self) -> dict[str, float]:
        """The success criteria, as written to ``summary.json``."""
        return {"x_limit": float(self.x_limit), "alpha_limit": float(self.alpha_limit),
                "final_window": float(self.final_window),
                **({"wrap_angle": True} if self.wrap_angle else {})}

    def chunk_sizes(self) -> list[int]:
        """Samples per chunk (adaptive: per round)."""
        if self.method == "adaptive":
            return self.adaptive.round_sizes(self.samples)
        full, rest = divmod(self.samples, self.chunk_size)
        return [self.chunk_size] * full + ([rest] if rest else [])

    def segments(self) -> list[int]:
        """Control periods per early-exit segment; the last holds the final window."""
        periods = self.n_plant_steps // self.substeps
        if self.segment is None:
            return [periods]
        window = -(-self.window_steps // self.substeps)  # ceil
        seg = min(periods, max(window, steps_in(self.segment, self.h * self.substeps), 1))
        k = periods // seg
        return [seg] * (k - 1) + [periods - (k - 1) * seg]


def _checked_systems(given: Any) -> tuple[System, ...]:
    systems = tuple(given) if isinstance(given, Sequence) else None
    if not systems:
        raise out_of_range("ROAConfig", "systems", given,
                           "at least one (controller, model) System")
    if not all(isinstance(s, System) for s in systems):
        bad = next(s for s in systems if not isinstance(s, System))
        raise out_of_range("ROAConfig", "systems entry", type(bad),
                           "a pendulab.roa.System")
    labels = [s.label for s in systems]
    dup = next((lab for lab in labels if labels.count(lab) > 1), None)
    if dup is not None:
        raise PendulabError(f"ROAConfig: systems: label {dup!r} is given twice; labels must "
                            "be unique")
    return systems


def _controller_identity(ctrl: Any) -> Any:
    if isinstance(ctrl, Policy):
        d = ctrl.to_dict()
        d.pop("metadata", None)  # labels only; the numbers decide the labels
        return d
    return f"callable:{getattr(ctrl, '__module__', '')}.{getattr(ctrl, '__qualname__', '')}"


def fingerprint(config: ROAConfig, seed: int) -> str:
    """SHA-256 of everything that decides the labels (not the work or report settings).

    Two studies with the same fingerprint give the same samples and labels, so chunk
    files of one can stand in for chunks of the other (resume).
    """
    c = config
    key = {
        "format": FORMAT, "seed": check_seed("fingerprint", seed), "samples": c.samples,
        "method": c.method, "box": c.box, "duration": c.duration, "h": c.h,
        "substeps": c.substeps, "integrator": c.integrator,
        "voltage_limit": c.voltage_limit, "criteria": c.criteria, "dtype": c.dtype,
        "chunk_size": c.chunk_size if c.method != "adaptive" else None,
        "adaptive": vars(c.adaptive) if c.method == "adaptive" else None,
        "systems": [{"label": s.label, "model": s.model,
                     "controller": _controller_identity(s.controller),
                     "params": (Params() if s.params is None else s.params).as_array().tolist()}
                    for s in c.systems],
    }
    text = json.dumps(key, sort_keys=True, default=float)
    return hashlib.sha256(text.encode()).hexdigest()
