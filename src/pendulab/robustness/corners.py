"""The joint worst case's corner search: the worst corner of a box of ``n`` binary
coordinates (each uncertain parameter at its low or high end), by every corner or by a
local search where there are too many (:func:`worst_corner`).
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np

__all__ = ["ENUMERATE_CORNERS", "SEARCH_STARTS", "worst_corner"]

#: Up to this many corners (ten uncertain parameters) every one is screened; beyond, a
#: local search bounds the time.
ENUMERATE_CORNERS = 1024
#: The local search's starts: the all-low and all-high corners and seeded random ones.
SEARCH_STARTS = 4


def worst_corner(evaluate, n: int, seed: int = 0) -> tuple[tuple[int, ...], int]:
    """The worst corner of ``n`` binary coordinates (``1``: a parameter's high end) by
    ``evaluate(corners) -> keys`` (a key per corner, smaller is worse), and how many
    corners were evaluated.

    Every corner where ``2^n <= ENUMERATE_CORNERS``; beyond, a steepest-descent local
    search: from :data:`SEARCH_STARTS` corners (all low, all high, the rest seeded random)
    each moves to its worst single-bit neighbour while that is worse, every iteration's
    new neighbours in one ``evaluate`` call. It finds the box's worst corner where each
    parameter moves success one way whatever the others do (the monotonicity the corner
    screen assumes anyway); otherwise it is the worst corner it met, said as such.

    >>> bad = lambda cs: [(-sum(c),) for c in cs]            # more ones: worse
    >>> worst_corner(bad, 3)
    ((1, 1, 1), 8)
    >>> corner, seen = worst_corner(bad, 14)
    >>> corner == (1,) * 14 and seen < 2**14 // 10
    True
    """
    if 2**n <= ENUMERATE_CORNERS:
        corners = list(itertools.product((0, 1), repeat=n))
        keys = evaluate(corners)
        best = min(range(len(corners)), key=lambda i: keys[i])
        return corners[best], len(corners)
    rng = np.random.default_rng(seed)
    current = [(0,) * n, (1,) * n] + [tuple(int(b) for b in rng.integers(0, 2, n))
                                      for _ in range(SEARCH_STARTS - 2)]
    seen: dict[tuple[int, ...], Any] = {}

    def score(cs: list[tuple[int, ...]]) -> None:
        new = [c for c in dict.fromkeys(cs) if c not in seen]
        if new:
            seen.update(zip(new, evaluate(new), strict=True))

    score(current)
    moving = list(range(len(current)))
    while moving:
        flips = {i: [(*current[i][:j], 1 - current[i][j], *current[i][j + 1:])
                     for j in range(n)] for i in moving}
        score([c for cs in flips.values() for c in cs])
        still = []
        for i in moving:
            nxt = min(flips[i], key=lambda c: seen[c])
            if seen[nxt] < seen[current[i]]:
                current[i] = nxt
                still.append(i)
        moving = still
    return min(seen, key=lambda c: seen[c]), len(seen)
