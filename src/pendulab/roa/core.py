"""Region of attraction (paper, section 4.3): Monte Carlo estimates with intervals.

The question: from which initial states ``z0 = (x, x_dot, alpha, alpha_dot)`` in the box

    D = [-0.2, 0.2] m x [-10, 10] m/s x [-0.2, 0.2] rad x [-10, 10] rad/s

does a controlled system succeed? A run (40 s, semi-implicit Euler, ``h`` = 0.01 s,
control period ``h``, +/-10 V) succeeds when ``|x| <= 0.2`` m at every plant step,
``t = 0`` included, and ``|alpha| < 0.05`` rad at every step of the final second
(:class:`pendulab.batch.ROACriteria`). A *system* is any (controller, model) pair; the
paper's are (a) the LTI-trained controller on the LTI model, (b) the LTI-trained
controller on the lab model and (c) the lab-trained controller on the lab model.

Estimators
----------
* ``uniform``: i.i.d. uniform samples in D. The fraction ``k / n`` of successes is an
  unbiased estimate of the *volume fraction* ``|ROA ∩ D| / |D|``; the interval is exact
  (Clopper-Pearson, the default) or Wilson's score interval. This is the headline number.
* ``sobol``: scrambled Sobol' points (scipy.stats.qmc, Owen scrambling). Each point is
  uniform on D, so ``k / n`` is unbiased as well, usually with smaller error; the
  binomial interval then treats the points as independent (an approximation: for a
  rigorous QMC interval repeat with several seeds, i.e. independent scramblings, and use
  their spread).
* ``adaptive``: the paper's scheme, made reproducible (:class:`AdaptiveSettings`):
  ``initial`` uniform samples in D, then rounds of ``per_round`` samples, each drawn
  uniformly in a neighbourhood (a box of half-width ``radius_k`` times D's half-widths,
  cut to D) of a validated initial condition chosen at random, with ``radius_k =
  radius0 * growth**(k - 1)`` growing round by round to chase the outer boundary of the
  region. The fraction of successes among these samples is *not* a volume fraction:
  the samples concentrate around earlier successes, so it is biased upwards and depends
  on the schedule. It is reported (beside the paper's 33 % / 20 % / 57 % of 80,979) with
  ``biased: true`` and no interval.

Paired comparison: all systems of a study run from the same samples, so two systems
form a paired 2x2 table, and the difference of their fractions gets Newcombe's
square-and-add interval for paired proportions (:func:`newcombe_paired`).

Chunks, resume, speed
---------------------
The ``n`` samples are cut into chunks of ``chunk_size``. A chunk is a pure function of
``(config, seed, chunk_index)`` (:func:`run_chunk`): its samples come from a random
stream keyed by (seed, chunk index) (a scrambled Sobol' sequence fast-forwarded to the
chunk's start), so chunks can run in any order, on any machine. With an output folder,
every finished chunk is written atomically to ``chunks/``; a rerun of the same study
(same configuration fingerprint) loads them and computes only the missing ones, so an
interrupted run resumes and ends with exactly the uninterrupted result. (Adaptive rounds
are the chunks of the adaptive method; round ``k`` also depends on the labels of the
rounds before it, so those are resumed in order.)

Each chunk is simulated by :func:`pendulab.batch.rollout` (compiled, vectorized, memory
O(kernel chunk)) in *segments* of ``segment`` seconds: after each segment the
trajectories whose cart has left ``|x| <= x_limit`` (or whose state is no longer
finite, which fails the cart test at the next step) are dropped, so they stop costing
work. In D most initial velocities carry the cart past 0.2 m within a fraction of a
second, so after the first second only a few per cent remain. The labels are exactly
those of :func:`pendulab.batch.roa_labels` (tested). Simulation is in float32 by
default: the tests show float32 and float64 labels agree on >= 99.9 % of samples of D.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from pendulab._internal.io import atomic_write_bytes, atomic_write_text
from pendulab._internal.validate import count as _count
from pendulab._internal.validate import positive as _positive_number
from pendulab._internal.validate import seed as _seed
from pendulab.batch import ROACriteria, roa_labels, rollout
from pendulab.controllers import Policy
from pendulab.errors import PendulabError
from pendulab.integrators import get_integrator
from pendulab.models import STATE_NAMES, STATE_UNITS, get_model
from pendulab.params import Params
from pendulab.simulation import (
    DEFAULT_H,
    DEFAULT_VOLTAGE_LIMIT,
    parse_box,
    positive_seconds,
    whole_steps,
)

__all__ = [
    "FORMAT",
    "METHODS",
    "PAPER_ADAPTIVE",
    "PAPER_BOX",
    "AdaptiveSettings",
    "PairedDifference",
    "ROAConfig",
    "ROAResult",
    "StudyProgress",
    "System",
    "SystemEstimate",
    "adaptive_round_samples",
    "chunk_samples",
    "evaluate_samples",
    "fingerprint",
    "paired_difference",
    "plain_labels",
    "run_chunk",
    "run_study",
    "write_outputs",
]

FORMAT = "pendulab.roa/1"
METHODS = ("uniform", "sobol", "adaptive")
from pendulab.stats import INTERVALS, interval, newcombe_paired  # noqa: E402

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
# Random streams: SeedSequence(seed, spawn_key=(stream, index)) keeps the samplers apart.
_UNIFORM_STREAM, _SOBOL_STREAM, _ADAPTIVE_STREAM, _PLOT_STREAM = 0, 1, 2, 3


# -- configuration ----------------------------------------------------------------------------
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
            raise PendulabError(f"system label must be a non-empty string, got "
                                f"{self.label!r}")
        object.__setattr__(self, "model", get_model(self.model).name)
        if not (isinstance(self.controller, Policy) or callable(self.controller)):
            raise PendulabError(f"system {self.label!r}: controller must be a Policy or a "
                                f"callable z -> V, got {type(self.controller).__name__}")
        if self.params is not None:
            if not isinstance(self.params, Params):
                raise PendulabError(f"system {self.label!r}: params must be a pendulab "
                                    f"Params or None, got {type(self.params).__name__}")
            if self.params.batch_shape != ():
                raise PendulabError(f"system {self.label!r}: params must be one parameter "
                                    f"set (scalars), got batch shape "
                                    f"{self.params.batch_shape}")


@dataclass(frozen=True)
class AdaptiveSettings:
    """The paper's adaptive sampling, made reproducible (see the module docstring).

    Round 0: ``initial`` uniform samples in the box (the paper's first 5000). Round
    ``k >= 1``: ``per_round`` samples; each picks a centre uniformly among the initial
    conditions validated so far (successful for *any* system: the systems share the
    samples, as the paper's common denominator 80,979 shows) and is uniform on the box
    of half-widths ``r_k * (high - low) / 2`` around it, cut to the sampling box, with
    ``r_k = min(1, radius0 * growth**(k - 1))``. A round with no validated centre yet
    samples the whole box.
    """

    initial: int = 5000
    per_round: int = 5000
    radius0: float = 0.05
    growth: float = 1.25

    def __post_init__(self) -> None:
        for name in ("initial", "per_round"):
            _count(f"adaptive {name}", getattr(self, name))
        _positive_number("adaptive radius0", self.radius0, "fraction of the box")
        g = self.growth
        if isinstance(g, bool) or not isinstance(g, int | float) or not (
                math.isfinite(g) and g >= 1):
            raise PendulabError(f"adaptive growth must be a finite number >= 1, got {g!r}")

    def radius(self, round_index: int) -> float:
        """Neighbourhood half-width of round ``k >= 1``, as a fraction of the box's."""
        return min(1.0, self.radius0 * self.growth ** (round_index - 1))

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

    Sampling: ``samples`` initial conditions by ``method`` (uniform | sobol | adaptive)
    in ``box`` ((low, high) 4-vectors in state order, SI units). Simulation: ``duration``
    seconds of ``integrator`` with plant step ``h``, control period ``substeps * h``,
    voltage clipped to ``voltage_limit``, in ``dtype``. Success: ``|x| <= x_limit`` at
    every step and ``|alpha| < alpha_limit`` throughout the final ``final_window``
    seconds. Work: chunks of ``chunk_size`` samples (the resume and distribution unit),
    segments of ``segment`` seconds for the early exit (None: one segment, no early
    exit), ``kernel_chunk`` trajectories per device per kernel call, ``devices`` as in
    :func:`pendulab.batch.rollout`. Report: ``interval`` (clopper-pearson | wilson) at
    ``confidence``. Neither the work nor the report settings change any label.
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
    dtype: str = "float32"
    chunk_size: int = 32_768
    segment: float | None = 1.0
    kernel_chunk: int = 1024
    devices: Any = None
    interval: str = "clopper-pearson"
    confidence: float = 0.95
    adaptive: AdaptiveSettings = field(default_factory=AdaptiveSettings)

    def __post_init__(self) -> None:
        systems = tuple(self.systems) if isinstance(self.systems, Sequence) else None
        if not systems:
            raise PendulabError("systems: give at least one (controller, model) system")
        if not all(isinstance(s, System) for s in systems):
            raise PendulabError("systems: every entry must be a pendulab.roa.core.System")
        labels = [s.label for s in systems]
        dup = next((lab for lab in labels if labels.count(lab) > 1), None)
        if dup is not None:
            raise PendulabError(f"systems: label {dup!r} is given twice; labels must be "
                                "unique")
        object.__setattr__(self, "systems", systems)
        _count("samples", self.samples)
        if self.method not in METHODS:
            raise PendulabError(f"method must be one of {', '.join(METHODS)}, got "
                                f"{self.method!r}")
        low, high = parse_box(self.box)
        object.__setattr__(self, "box", (tuple(map(float, low)), tuple(map(float, high))))
        h = positive_seconds("h", self.h)
        duration = positive_seconds("duration", self.duration)
        window = positive_seconds("final_window", self.final_window)
        if window > duration + 1e-12:
            raise PendulabError(f"duration ({duration:g} s) is shorter than the final window "
                                f"({window:g} s); allowed duration >= final_window")
        _count("substeps", self.substeps)
        n_plant = whole_steps("duration", duration, h)
        whole_steps("final_window", window, h)
        if n_plant % self.substeps:
            raise PendulabError(f"duration ({duration:g} s) must be a multiple of the control "
                                f"period ({self.substeps * h:g} s)")
        get_integrator(self.integrator)
        _positive_number("voltage_limit", self.voltage_limit, "V")
        _positive_number("x_limit", self.x_limit, "m")
        _positive_number("alpha_limit", self.alpha_limit, "rad")
        if self.dtype not in ("float32", "float64"):
            raise PendulabError(f"dtype must be float32 or float64, got {self.dtype!r}")
        _count("chunk_size", self.chunk_size)
        if self.method == "sobol" and self.chunk_size & (self.chunk_size - 1):
            raise PendulabError(f"chunk_size must be a power of 2 with method sobol (the "
                                f"balance of Sobol' points), got {self.chunk_size}")
        if self.segment is not None:
            positive_seconds("segment", self.segment)
        _count("kernel_chunk", self.kernel_chunk)
        if self.interval not in INTERVALS:
            raise PendulabError(f"interval must be one of {', '.join(INTERVALS)}, got "
                                f"{self.interval!r}")
        c = self.confidence
        if isinstance(c, bool) or not isinstance(c, int | float) or not 0 < c < 1:
            raise PendulabError(f"confidence must be a number in (0, 1), got {c!r}")
        if not isinstance(self.adaptive, AdaptiveSettings):
            raise PendulabError("adaptive must be an AdaptiveSettings")

    # -- derived ------------------------------------------------------------------------
    @property
    def low(self) -> np.ndarray:
        return np.asarray(self.box[0])

    @property
    def high(self) -> np.ndarray:
        return np.asarray(self.box[1])

    @property
    def n_plant_steps(self) -> int:
        return round(self.duration / self.h)

    @property
    def window_steps(self) -> int:
        return round(self.final_window / self.h)

    @property
    def criteria(self) -> dict[str, float]:
        return {"x_limit": float(self.x_limit), "alpha_limit": float(self.alpha_limit),
                "final_window": float(self.final_window)}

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
        seg = min(periods, max(window, round(self.segment / (self.h * self.substeps)), 1))
        k = periods // seg
        return [seg] * (k - 1) + [periods - (k - 1) * seg]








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
        "format": FORMAT, "seed": _seed(seed), "samples": c.samples, "method": c.method,
        "box": c.box, "duration": c.duration, "h": c.h, "substeps": c.substeps,
        "integrator": c.integrator, "voltage_limit": c.voltage_limit,
        "criteria": c.criteria, "dtype": c.dtype,
        "chunk_size": c.chunk_size if c.method != "adaptive" else None,
        "adaptive": vars(c.adaptive) if c.method == "adaptive" else None,
        "systems": [{"label": s.label, "model": s.model,
                     "controller": _controller_identity(s.controller),
                     "params": (Params() if s.params is None else s.params).as_array().tolist()}
                    for s in c.systems],
    }
    text = json.dumps(key, sort_keys=True, default=float)
    return hashlib.sha256(text.encode()).hexdigest()


# -- samplers ---------------------------------------------------------------------------------
def _rng(seed: int, stream: int, index: int = 0) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(_seed(seed), spawn_key=(stream, index)))


def _chunk_start(config: ROAConfig, chunk_index: int) -> tuple[int, int]:
    sizes = config.chunk_sizes()
    if isinstance(chunk_index, bool) or not isinstance(chunk_index, int | np.integer) or not (
            0 <= chunk_index < len(sizes)):
        raise PendulabError(f"chunk_index must be an integer in [0, {len(sizes) - 1}], got "
                            f"{chunk_index!r}")
    return int(sum(sizes[:chunk_index])), sizes[chunk_index]


def chunk_samples(config: ROAConfig, seed: int, chunk_index: int) -> np.ndarray:
    """The initial conditions (m, 4) of one chunk (uniform or sobol), float64.

    uniform: ``low + (high - low) * U``, U from PCG64 seeded by (seed, chunk index).
    sobol: points ``start .. start + m - 1`` of one scrambled Sobol' sequence per seed.
    """
    if config.method == "adaptive":
        raise PendulabError("chunk_samples: adaptive rounds depend on earlier rounds; use "
                            "adaptive_round_samples")
    start, m = _chunk_start(config, chunk_index)
    low, high = config.low, config.high
    if config.method == "uniform":
        u = _rng(seed, _UNIFORM_STREAM, int(chunk_index)).random((m, 4))
    else:
        from scipy.stats import qmc

        sobol = qmc.Sobol(d=4, scramble=True, seed=_rng(seed, _SOBOL_STREAM))
        if start:
            sobol.fast_forward(start)
        with warnings.catch_warnings():  # a partial last chunk: balance noted in the docs
            warnings.filterwarnings("ignore", message=".*balance properties.*")
            u = sobol.random(m)
    return low + (high - low) * u


def adaptive_round_samples(config: ROAConfig, seed: int, round_index: int,
                           validated: np.ndarray) -> np.ndarray:
    """The initial conditions of adaptive round ``round_index`` (see
    :class:`AdaptiveSettings`), given the validated initial conditions (k, 4) of the
    rounds before it. A pure function of its arguments."""
    sizes = config.adaptive.round_sizes(config.samples)
    if not 0 <= round_index < len(sizes):
        raise PendulabError(f"round_index must be in [0, {len(sizes) - 1}], got "
                            f"{round_index!r}")
    m = sizes[round_index]
    low, high = config.low, config.high
    rng = _rng(seed, _ADAPTIVE_STREAM, round_index)
    validated = np.asarray(validated, dtype=float).reshape(-1, 4)
    if round_index == 0 or len(validated) == 0:
        return low + (high - low) * rng.random((m, 4))
    centres = validated[rng.integers(len(validated), size=m)]
    half = config.adaptive.radius(round_index) * (high - low) / 2
    lo, hi = np.maximum(low, centres - half), np.minimum(high, centres + half)
    return lo + (hi - lo) * rng.random((m, 4))


# -- labels -----------------------------------------------------------------------------------
def _labels_one(config: ROAConfig, system: System, z0: np.ndarray) -> np.ndarray:
    """Success labels of one system from z0 (m, 4), with the early exit."""
    dtype = jnp.float32 if config.dtype == "float32" else jnp.float64
    common = dict(h=config.h, substeps=config.substeps, integrator=config.integrator,
                  voltage_limit=config.voltage_limit, dtype=dtype,
                  chunk_size=config.kernel_chunk, devices=config.devices)
    ok = np.zeros(len(z0), dtype=bool)
    alive = np.arange(len(z0))
    z = np.asarray(z0, dtype=float)
    segments = config.segments()
    for i, periods in enumerate(segments):
        if alive.size == 0:
            break
        # Every segment uses the same reducer shape (cart over the segment, angle over its
        # last window steps), so all but a longer last segment share one compiled kernel.
        crit = ROACriteria(periods * config.substeps, config.window_steps,
                           x_limit=float(config.x_limit),
                           alpha_limit=float(config.alpha_limit))
        res = rollout(system.model, system.controller, z, periods, system.params,
                      reducer=crit, **common)
        if i == len(segments) - 1:
            ok[alive] = res.reduced["success"]
            break
        # A non-finite state fails the cart test within two steps (semi-implicit Euler
        # carries it into x), so it is dropped with the trajectories already out.
        keep = res.reduced["cart_ok"] & np.all(np.isfinite(res.z), axis=1)
        alive, z = alive[keep], res.z[keep]
    return ok


def evaluate_samples(config: ROAConfig, z0: Any) -> np.ndarray:
    """Success labels (n_systems, m) of every system of ``config`` from z0 (m, 4).

    Identical to :func:`pendulab.batch.roa_labels` with the same settings (the early
    exit only skips work whose outcome is already decided).
    """
    z0 = np.asarray(z0, dtype=float)
    if z0.ndim != 2 or z0.shape[1] != 4 or not np.all(np.isfinite(z0)):
        raise PendulabError(f"z0 must be finite initial states of shape (m, 4), got shape "
                            f"{z0.shape}")
    if len(z0) == 0:
        return np.zeros((len(config.systems), 0), dtype=bool)
    return np.stack([_labels_one(config, s, z0) for s in config.systems])


def plain_labels(config: ROAConfig, z0: Any) -> np.ndarray:
    """The same labels without the early exit, straight from
    :func:`pendulab.batch.roa_labels` (the reference the tests compare with)."""
    dtype = jnp.float32 if config.dtype == "float32" else jnp.float64
    return np.stack([roa_labels(s.model, s.controller, z0, s.params, duration=config.duration,
                                h=config.h, substeps=config.substeps,
                                final_window=config.final_window, x_limit=config.x_limit,
                                alpha_limit=config.alpha_limit, dtype=dtype,
                                integrator=config.integrator,
                                voltage_limit=config.voltage_limit,
                                chunk_size=config.kernel_chunk, devices=config.devices)
                     for s in config.systems])


def run_chunk(config: ROAConfig, seed: int, chunk_index: int) -> np.ndarray:
    """Labels (n_systems, m) of one chunk: a pure function of its three arguments.

    The unit of work of a study (uniform and sobol): same arguments, same labels, on any
    machine and in any order. Its samples are :func:`chunk_samples`.
    """
    return evaluate_samples(config, chunk_samples(config, seed, chunk_index))


# -- intervals --------------------------------------------------------------------------------
# -- results ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class SystemEstimate:
    """One system's result. ``biased``: the adaptive method's fraction of its own
    samples, not a volume fraction (then ``ci_low``/``ci_high`` are None)."""

    label: str
    model: str
    controller: str
    n: int
    successes: int
    fraction: float
    ci_low: float | None
    ci_high: float | None
    interval: str | None
    biased: bool


@dataclass(frozen=True)
class PairedDifference:
    """``fraction(first) - fraction(second)`` on the same samples, Newcombe's paired
    interval (None for the adaptive method), and which is larger with confidence
    (``larger``: a label, or None when the interval contains 0)."""

    first: str
    second: str
    n: int
    both: int
    first_only: int
    second_only: int
    neither: int
    difference: float
    ci_low: float | None
    ci_high: float | None
    larger: str | None


def paired_difference(first: np.ndarray, second: np.ndarray, *, names: tuple[str, str] = (
        "first", "second"), confidence: float = 0.95, with_interval: bool = True,
                      ) -> PairedDifference:
    """The paired comparison of two label vectors over the same samples."""
    x, y = np.asarray(first, bool), np.asarray(second, bool)
    if x.shape != y.shape or x.ndim != 1 or x.size == 0:
        raise PendulabError(f"paired_difference: labels must be two non-empty vectors of the "
                            f"same length, got shapes {x.shape} and {y.shape}")
    a, b = int(np.sum(x & y)), int(np.sum(x & ~y))
    c, d = int(np.sum(~x & y)), int(np.sum(~x & ~y))
    diff, lo, hi = newcombe_paired(a, b, c, d, confidence)
    if not with_interval:
        return PairedDifference(names[0], names[1], x.size, a, b, c, d, diff, None, None, None)
    larger = names[0] if lo > 0 else names[1] if hi < 0 else None
    return PairedDifference(names[0], names[1], x.size, a, b, c, d, diff, lo, hi, larger)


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


def _estimates(config: ROAConfig, labels: np.ndarray) -> list[SystemEstimate]:
    out = []
    biased = config.method == "adaptive"
    n = labels.shape[1]
    for s, lab in zip(config.systems, labels, strict=True):
        k = int(lab.sum())
        lo, hi = (None, None) if biased or n == 0 else interval(k, n, config.interval,
                                                                config.confidence)
        out.append(SystemEstimate(s.label, s.model, s.source, n, k, k / n if n else math.nan,
                                  lo, hi, None if biased else config.interval, biased))
    return out


def _paired(config: ROAConfig, labels: np.ndarray) -> list[PairedDifference]:
    if labels.shape[1] == 0:
        return []
    out = []
    for i in range(len(config.systems)):
        for j in range(i + 1, len(config.systems)):
            out.append(paired_difference(
                labels[i], labels[j], names=(config.systems[i].label, config.systems[j].label),
                confidence=config.confidence, with_interval=config.method != "adaptive"))
    return out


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
        "interval_note": {
            "uniform": "exact for i.i.d. uniform samples" if c.interval == "clopper-pearson"
                       else "score interval for i.i.d. uniform samples",
            "sobol": "binomial interval that treats the scrambled Sobol' points as "
                     "independent (approximate; repeat with other seeds for a QMC error)",
            "adaptive": "none: the adaptive fractions are not volume fractions"}[c.method],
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
        data["paper"] = {**PAPER_ADAPTIVE, "systems": [
            {**s, "fraction": s["successes"] / PAPER_ADAPTIVE["n"]}
            for s in PAPER_ADAPTIVE["systems"]],
            "note": "the paper's adaptive-sampling fractions (section 4.3), also biased"}
    return data


# -- the study --------------------------------------------------------------------------------
_CHUNK_DIR = "chunks"


def _chunk_path(out: Path, k: int) -> Path:
    return out / _CHUNK_DIR / f"chunk-{k:06d}.npz"


def _npz_bytes(**arrays: Any) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _load_chunk(path: Path, fp: str, k: int, size: int, n_sys: int
                ) -> tuple[np.ndarray, np.ndarray] | None:
    """A finished chunk, or None when the file is missing or belongs to something else."""
    try:
        with np.load(path) as f:
            if str(f["fingerprint"]) != fp or int(f["chunk_index"]) != k:
                return None
            z0, labels = np.asarray(f["z0"]), np.asarray(f["labels"])
    except (OSError, KeyError, ValueError):  # absent, truncated or foreign: recompute
        return None
    if z0.shape != (size, 4) or labels.shape != (n_sys, size) or labels.dtype != bool:
        return None
    return z0, labels


def _prepare_out(out: Path, config: ROAConfig, seed: int, fp: str) -> None:
    if out.exists() and not out.is_dir():
        raise PendulabError(f"out: {out} exists and is not a folder")
    run_file = out / "run.json"
    if run_file.exists():
        try:
            old = json.loads(run_file.read_text()).get("fingerprint")
        except (OSError, json.JSONDecodeError, AttributeError):
            old = None
        if old != fp:
            raise PendulabError(f"out: {out} holds a different study (another configuration "
                                "or seed); use a new folder or delete it")
        return
    run = {"format": FORMAT, "fingerprint": fp, "seed": seed, "method": config.method,
           "samples": config.samples, "systems": [s.label for s in config.systems]}
    atomic_write_text(run_file, json.dumps(run, indent=1) + "\n")


def run_study(config: ROAConfig, seed: int = 0, out_dir: str | Path | None = None, *,
              callback: Callable[[StudyProgress], None] | None = None,
              max_chunks: int | None = None, plot: bool = True) -> ROAResult:
    """Run (or resume) a study; with ``out_dir``, write chunks and, when complete,
    ``summary.json``, ``samples.npz`` and (``plot``) ``roa.png``.

    ``max_chunks``: compute at most this many chunks in this call, then return an
    incomplete result (the way tests and schedulers stop a run early). ``callback`` gets a
    :class:`StudyProgress` after every chunk.
    """
    seed = _seed(seed)
    if max_chunks is not None and (isinstance(max_chunks, bool) or not isinstance(
            max_chunks, int) or max_chunks < 0):
        raise PendulabError(f"max_chunks must be an integer >= 0 or None, got {max_chunks!r}")
    fp = fingerprint(config, seed)
    out = None if out_dir is None else Path(out_dir)
    if out is not None:
        _prepare_out(out, config, seed, fp)
    sizes = config.chunk_sizes()
    n_sys = len(config.systems)
    z_parts: list[np.ndarray] = []
    lab_parts: list[np.ndarray] = []
    loaded = computed = 0
    t0 = time.perf_counter()
    new = 0
    for k, size in enumerate(sizes):
        got = None if out is None else _load_chunk(_chunk_path(out, k), fp, k, size, n_sys)
        if got is not None:
            loaded += 1
        else:
            if max_chunks is not None and computed >= max_chunks:
                break
            if config.method == "adaptive":
                prior = (np.concatenate(z_parts) if z_parts else np.zeros((0, 4)))
                ok_any = (np.concatenate(lab_parts, axis=1).any(axis=0) if lab_parts
                          else np.zeros(0, bool))
                z0 = adaptive_round_samples(config, seed, k, prior[ok_any])
            else:
                z0 = chunk_samples(config, seed, k)
            got = (z0, evaluate_samples(config, z0))
            computed += 1
            new += size
            if out is not None:
                atomic_write_bytes(_chunk_path(out, k), _npz_bytes(
                    z0=got[0], labels=got[1], fingerprint=np.array(fp),
                    chunk_index=np.array(k)))
        z_parts.append(got[0])
        lab_parts.append(got[1])
        if callback is not None:
            done = sum(len(z) for z in z_parts)
            callback(StudyProgress(
                chunks_done=len(z_parts), chunks_total=len(sizes), samples_done=done,
                samples_total=config.samples, new_samples=new,
                elapsed_s=time.perf_counter() - t0,
                successes=tuple(int(lab.sum()) for lab in np.concatenate(lab_parts, axis=1)),
                labels=tuple(s.label for s in config.systems)))
    z0 = np.concatenate(z_parts) if z_parts else np.zeros((0, 4))
    labels = np.concatenate(lab_parts, axis=1) if lab_parts else np.zeros((n_sys, 0), bool)
    chunk_index = np.repeat(np.arange(len(z_parts)), [len(z) for z in z_parts])
    complete = len(z_parts) == len(sizes)
    result = ROAResult(config=config, seed=seed, z0=z0, labels=labels,
                       chunk_index=chunk_index, estimates=_estimates(config, labels),
                       paired=_paired(config, labels), complete=complete,
                       chunks_done=len(z_parts), chunks_total=len(sizes),
                       chunks_loaded=loaded, fingerprint=fp, out_dir=out)
    if out is not None and complete:
        result.written = write_outputs(result, out, plot=plot)
    return result


def write_outputs(result: ROAResult, out: str | Path, *, plot: bool = True) -> list[Path]:
    """``summary.json``, ``samples.npz`` (z0, labels, systems, chunk) and ``roa.png``."""
    out = Path(out)
    c = result.config
    summary = out / "summary.json"
    atomic_write_text(summary, json.dumps(result.summary(), indent=1) + "\n")
    samples = out / "samples.npz"
    atomic_write_bytes(samples, _npz_bytes(
        z0=result.z0, labels=result.labels, systems=np.array([s.label for s in c.systems]),
        chunk=result.chunk_index, state_order=np.array(STATE_NAMES),
        method=np.array(c.method), seed=np.array(result.seed)))
    written = [summary, samples]
    if plot:
        from pendulab.roa.plot import plot_pairplot

        png = out / "roa.png"
        plot_pairplot(result, png)
        written.append(png)
    return written
