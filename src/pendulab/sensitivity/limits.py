"""The size limits of the sensitivity analyses, and what a run will cost before it starts.

Every size-like input has a hard upper bound (a value above it is one line, however much
memory the machine has), and the memory a run needs is estimated and checked with
:func:`pendulab._internal.budget.check_memory` before anything is allocated:

- ``horizon`` <= :data:`MAX_HORIZON` (one hour of the rig) and ``horizon / h`` <=
  :data:`MAX_STEPS` plant steps, whatever ``h``;
- DGSM ``samples`` <= :data:`MAX_SAMPLES` (2^22 points: 1.6 GB of derivatives), SALib's
  base sample <= :data:`MAX_SOBOL_BASE` (14.7 million runs), bootstrap resamples <=
  :data:`MAX_BOOTSTRAP`;
- the reverse-mode block <= :data:`MAX_REVERSE_BLOCK` output rows, timing repeats <=
  :data:`MAX_REPEATS`.

The estimates are deliberately simple (bytes per step or per sample times the count); they
need to be right within a factor of a few. The seconds are a cost model, ``steps x runs x``
a per-step cost measured on 2 shared CPU cores with the paper's 4-36-10-1 network
(compilation excluded); a bigger network or a faster machine changes them proportionally.

>>> from pendulab._internal.budget import human_bytes
>>> human_bytes(local_bytes("reverse", 4000, (36, 10, 1)))     # jax.jacrev over 40 s
'4.1 GB'
>>> human_bytes(local_bytes("reverse", 4000, (36, 10, 1), reverse_block=64))
'34 MB'
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from pendulab._internal.budget import check_memory
from pendulab._internal.validate import check_integer, check_number
from pendulab.params import NAMES
from pendulab.simulation import check_timing

__all__ = ["BOOTSTRAP_SECONDS_PER_POINT", "GRAD_SECONDS_PER_STEP", "LIGHT_REVERSE_BLOCK",
           "LONG_RUN_SECONDS", "MAX_BOOTSTRAP", "MAX_HORIZON", "MAX_REPEATS",
           "MAX_REVERSE_BLOCK", "MAX_SAMPLES", "MAX_SOBOL_BASE", "MAX_STEPS",
           "PLAIN_SECONDS_PER_STEP", "REVERSE_SECONDS_PER_ROW_STEP", "SECONDS_PER_STEP",
           "check_horizon", "check_local_memory", "global_bytes", "global_seconds",
           "local_bytes", "local_seconds", "policy_widths"]

#: Longest horizon of one run [s].
MAX_HORIZON = 3600.0
#: Most plant steps (``horizon / h``) of one run.
MAX_STEPS = 1_000_000
#: Most scrambled-Sobol points of one DGSM.
MAX_SAMPLES = 2**22
#: Largest SALib base sample (``14 x`` this many runs).
MAX_SOBOL_BASE = 2**20
#: Most bootstrap resamples of the DGSM bound.
MAX_BOOTSTRAP = 100_000
#: Most output rows pulled back per reverse-mode pass.
MAX_REVERSE_BLOCK = 2**16
#: Most timed repeats of :func:`~pendulab.sensitivity.local.compare_methods`.
MAX_REPEATS = 1000
#: The memory-light reverse mode's block: 256 output rows per backward pass keep the
#: 40 s timing run near 0.5 GB (``jax.jacrev``: 4.3 GB), with the same numbers.
LIGHT_REVERSE_BLOCK = 256
#: Runs estimated to take longer than this [s] announce their estimate first (the CLI).
LONG_RUN_SECONDS = 30.0

#: Seconds per plant step of one local run (12 tangents or 12 complex perturbations).
SECONDS_PER_STEP: dict[str, float] = {"forward": 1.2e-5, "complex-step": 1.2e-5,
                                      "complex-step-naive": 1.2e-5}
#: Reverse mode: seconds per plant step per output row pulled back (4 rows a step).
REVERSE_SECONDS_PER_ROW_STEP = 2e-7
#: Global analysis: seconds per plant step of one sample, with its 12 tangents (DGSM) ...
GRAD_SECONDS_PER_STEP = 2e-6
#: ... and without (SALib's runs).
PLAIN_SECONDS_PER_STEP = 2e-7
#: Seconds per sample point per bootstrap resample of the DGSM bound.
BOOTSTRAP_SECONDS_PER_POINT = 3e-7

_F64 = 8
_N_STATE = 4
_N_PARAMS = len(NAMES)


def check_horizon(where: str, horizon: Any, h: Any, control_period: Any = None, *,
                  name: str = "horizon") -> tuple[int, int]:
    """``horizon`` in ``(0, MAX_HORIZON]`` s, a whole number of control periods, and at
    most :data:`MAX_STEPS` plant steps; returns (control steps, plant substeps) as
    :func:`pendulab.simulation.check_timing` does."""
    check_number(where, name, horizon, low=0.0, low_open=True, high=MAX_HORIZON, unit="s")
    n, substeps = check_timing(horizon, h, control_period, name=name, where=where)
    check_integer(where, f"{name} / h (plant steps)", n * substeps, low=1, high=MAX_STEPS)
    return n, substeps


def policy_widths(controller: Any) -> list[int]:
    """The layer widths of a :class:`~pendulab.controllers.Policy` (its weights are
    ``(out, in)``)."""
    return [int(np.shape(W)[0]) for W in controller.weights]


def check_local_memory(where: str, method: str, steps: int, widths: Sequence[int],
                       reverse_block: int | None, horizon: float, *,
                       flags: tuple[str, str] = ("horizon", "reverse_block")) -> None:
    """Refuse (one line) a local run whose :func:`local_bytes` estimate exceeds the free
    memory; ``flags`` are the names of the horizon and the reverse block where the
    caller is (``--horizon``, ``--reverse-block`` on the command line)."""
    block = reverse_block if method == "reverse" else None
    remedy = f"lower {flags[0]}"
    if method == "reverse":
        remedy += (f" or {flags[1]}" if block is not None else
                   f" or set {flags[1]} (e.g. {LIGHT_REVERSE_BLOCK}: the same numbers in "
                   f"far less memory)")
    check_memory(where, flags[0], horizon, local_bytes(method, steps, widths, block), remedy)


def _tape_bytes(steps: int, widths: Sequence[int]) -> float:
    # what one reverse pass stores per plant step: the state and the model's
    # intermediates (a few dozen numbers) and the network's activations
    return steps * _F64 * (64 + 4 * sum(widths))


def local_bytes(method: str, steps: int, widths: Sequence[int] = (),
                reverse_block: int | None = None) -> float:
    """Estimated peak bytes of one local run of ``steps`` plant steps through a network
    of layer ``widths``.

    The result ``S`` has ``rows = 4 (steps + 1)`` rows of 12. Forward mode carries 12
    tangents (about 3 copies of ``S``), the complex step 12 complex trajectories.
    Reverse mode stores the tape (per step: the state, the model's intermediates, the
    network's activations) and pulls back one basis vector per output row: ``jax.jacrev``
    all ``rows`` at once, a ``rows x rows`` identity and its cotangents (about
    ``2 rows^2 x 8`` bytes, quadratic in the horizon); with ``reverse_block = B``, ``B``
    rows at a time (about ``3 B rows x 8`` bytes).
    """
    rows = _N_STATE * (steps + 1)
    result = rows * _N_PARAMS * _F64
    if method == "reverse":
        cotangents = 2.0 * rows * rows if reverse_block is None else 3.0 * reverse_block * rows
        return cotangents * _F64 + _tape_bytes(steps, widths) + result
    if method == "forward":
        return 3.0 * rows * (_N_PARAMS + 1) * _F64
    return 3.0 * rows * _N_PARAMS * 2 * _F64                  # complex128


def local_seconds(method: str, steps: int) -> float:
    """Estimated seconds of one local run: ``steps x`` :data:`SECONDS_PER_STEP`; reverse
    mode pulls back ``4 (steps + 1)`` rows through all ``steps``, so it is quadratic:
    ``4 (steps + 1) steps x`` :data:`REVERSE_SECONDS_PER_ROW_STEP`."""
    if method == "reverse":
        return _N_STATE * (steps + 1) * steps * REVERSE_SECONDS_PER_ROW_STEP
    return steps * SECONDS_PER_STEP[method]


def global_bytes(samples: int, sobol_base: int = 0, n_bootstrap: int = 1000,
                 systems: int = 1) -> float:
    """Estimated peak bytes of the global analysis of ``systems`` closed loops.

    Each system keeps its DGSM sample: the points (12), values (4) and derivatives
    (4 x 12), 64 numbers a point, and its bootstrap replicates (48 numbers each); one
    bootstrap resample copies a sample at a time, SALib's ``14 sobol_base`` runs hold
    their points and values about three times over.
    """
    kept = samples * 64 * _F64 + n_bootstrap * 4 * _N_PARAMS * _F64
    transient = max(samples * 52 * _F64, 3.0 * 14 * sobol_base * 16 * _F64)
    return systems * kept + transient


def global_seconds(samples: int, sobol_base: int, n_bootstrap: int, steps: int,
                   systems: int = 1) -> float:
    """Estimated seconds of the global analysis: per system, ``samples`` runs with
    their tangents and ``14 sobol_base`` plain runs of ``steps`` plant steps, and the
    bootstrap (``n_bootstrap x samples`` points)."""
    runs = (samples * GRAD_SECONDS_PER_STEP
            + 14 * sobol_base * PLAIN_SECONDS_PER_STEP) * steps
    return systems * (runs + n_bootstrap * samples * BOOTSTRAP_SECONDS_PER_POINT)
