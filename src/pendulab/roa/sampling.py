"""Where the initial conditions of a study come from: seeded random streams and the three
samplers.

* ``uniform``: i.i.d. uniform samples in the box ``D = [low, high]``,
  ``z0 = low + (high - low) * U`` with ``U ~ U[0, 1)^4``.
* ``sobol``: scrambled Sobol' points (scipy.stats.qmc, Owen scrambling), one sequence
  per seed; chunk ``k`` holds the points ``start_k .. start_k + m_k - 1``.
* ``adaptive``: the paper's neighbourhood scheme (:class:`~pendulab.roa.config.
  AdaptiveSettings`); round ``k`` depends on the successes of the rounds before it.

Every sampler draws from its own stream, ``SeedSequence(seed, spawn_key=(stream,
index))`` (:func:`seeded_rng`), so a chunk's samples are a pure function of (config,
seed, chunk index), and the figure's thinning (``PLOT_STREAM``) never shifts a sample.

>>> seeded_rng(0, UNIFORM_STREAM, 3).random() == seeded_rng(0, UNIFORM_STREAM, 3).random()
True
"""

from __future__ import annotations

import warnings

import numpy as np

from pendulab._internal.validate import check_integer, check_seed
from pendulab.errors import PendulabError
from pendulab.roa.config import ROAConfig

__all__ = ["ADAPTIVE_STREAM", "PLOT_STREAM", "SOBOL_STREAM", "UNIFORM_STREAM",
           "adaptive_round_samples", "chunk_samples", "chunk_start", "seeded_rng"]

#: The random streams: SeedSequence(seed, spawn_key=(stream, index)) keeps them apart.
UNIFORM_STREAM, SOBOL_STREAM, ADAPTIVE_STREAM, PLOT_STREAM = 0, 1, 2, 3


def seeded_rng(seed: int, stream: int, index: int = 0) -> np.random.Generator:
    """The generator of stream ``stream``, item ``index`` (a chunk, a round) of ``seed``:
    PCG64 seeded by ``SeedSequence(seed, spawn_key=(stream, index))``."""
    return np.random.default_rng(np.random.SeedSequence(check_seed("seeded_rng", seed),
                                                        spawn_key=(stream, index)))


def chunk_start(config: ROAConfig, chunk_index: int) -> tuple[int, int]:
    """``(first sample, number of samples)`` of chunk ``chunk_index``."""
    sizes = config.chunk_sizes()
    check_integer("chunk_samples", "chunk_index", chunk_index, low=0, high=len(sizes) - 1)
    return int(sum(sizes[:chunk_index])), sizes[chunk_index]


def chunk_samples(config: ROAConfig, seed: int, chunk_index: int) -> np.ndarray:
    """The initial conditions (m, 4) of one chunk (uniform or sobol), float64.

    uniform: ``low + (high - low) * U``, U from PCG64 seeded by (seed, chunk index).
    sobol: points ``start .. start + m - 1`` of one scrambled Sobol' sequence per seed.
    """
    if config.method == "adaptive":
        raise PendulabError("chunk_samples: adaptive rounds depend on earlier rounds; use "
                            "adaptive_round_samples")
    start, m = chunk_start(config, chunk_index)
    low, high = config.low, config.high
    if config.method == "uniform":
        u = seeded_rng(seed, UNIFORM_STREAM, int(chunk_index)).random((m, 4))
    else:
        from scipy.stats import qmc

        sobol = qmc.Sobol(d=4, scramble=True, seed=seeded_rng(seed, SOBOL_STREAM))
        if start:
            sobol.fast_forward(start)
        with warnings.catch_warnings():  # a partial last chunk: balance noted in the docs
            warnings.filterwarnings("ignore", message=".*balance properties.*")
            u = sobol.random(m)
    return low + (high - low) * u


def adaptive_round_samples(config: ROAConfig, seed: int, round_index: int,
                           validated: np.ndarray) -> np.ndarray:
    """The initial conditions of adaptive round ``k = round_index``, a pure function of
    its arguments.

    Parameters
    ----------
    config, seed
        The study and its seed.
    round_index : int
        ``k``: 0 samples the box uniformly; ``k >= 1`` draws each sample uniformly from
        ``[max(low, c - r_k d), min(high, c + r_k d)]`` around a centre ``c`` chosen
        uniformly among ``validated``, with ``d = (high - low) / 2`` and ``r_k`` of
        :meth:`~pendulab.roa.config.AdaptiveSettings.radius`.
    validated : array (j, 4)
        The initial conditions of the rounds before ``k`` that succeeded for any system
        (none: the whole box).
    """
    sizes = config.adaptive.round_sizes(config.samples)
    check_integer("adaptive_round_samples", "round_index", round_index, low=0,
                  high=len(sizes) - 1)
    m = sizes[round_index]
    low, high = config.low, config.high
    rng = seeded_rng(seed, ADAPTIVE_STREAM, round_index)
    validated = np.asarray(validated, dtype=float).reshape(-1, 4)
    if round_index == 0 or len(validated) == 0:
        return low + (high - low) * rng.random((m, 4))
    centres = validated[rng.integers(len(validated), size=m)]
    half = config.adaptive.radius(round_index) * (high - low) / 2
    lo, hi = np.maximum(low, centres - half), np.minimum(high, centres + half)
    return lo + (hi - lo) * rng.random((m, 4))
