"""Rankings of the parameters by their DGSM bound, with ties, like the paper's Table
``tab:sensitivity_rankings``.

Parameters are ordered by the bound averaged over the four states (or of one state);
two parameters tie when their bootstrap intervals overlap, or when they enter the model
only as a product or ratio (:func:`~pendulab.sensitivity.estimator.structural_ties`).
Ties print as the positions they share, ``"3/4"``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from pendulab._internal.validate import check_choice
from pendulab.params import NAMES
from pendulab.sensitivity.closed_loop import GlobalSensitivity

__all__ = ["Ranking", "rank", "rank_labels", "ranking_table"]


@dataclass(frozen=True)
class Ranking:
    """Parameters in decreasing order of ``measure`` with their rank labels (``"3/4"``
    for a tie over positions 3 and 4) and the interval each was compared with."""

    by: str
    order: tuple[str, ...]
    labels: dict[str, str]
    measure: dict[str, float]
    ci: dict[str, tuple[float, float]]


def rank_labels(order: Sequence[int], tied: Callable[[int, int], bool]) -> dict[int, str]:
    """Position labels of the sorted ``order``: neighbours for which ``tied(a, b)``
    share their positions (``"3/4"``); ties chain along the order.

    >>> rank_labels([2, 0, 1], lambda a, b: {a, b} == {0, 1})
    {2: '1', 0: '2/3', 1: '2/3'}
    """
    labels: dict[int, str] = {}
    pos = 0
    while pos < len(order):
        end = pos + 1
        while end < len(order) and tied(order[end - 1], order[end]):
            end += 1
        label = "/".join(str(r + 1) for r in range(pos, end))
        for k in order[pos:end]:
            labels[k] = label
        pos = end
    return labels


def rank(result: GlobalSensitivity, by: str = "mean") -> Ranking:
    """Rank the parameters by the bound of state ``by`` or its ``mean`` over the four
    states. Sorted neighbours tie when their bootstrap intervals overlap or they belong
    to one structural-ties group; ties chain along the sorted order."""
    m = result.measures
    check_choice("rank", "by", by, ("mean", *m.outputs))
    if by == "mean":
        value, reps = m.bound.mean(axis=0), m.replicates.mean(axis=1)
    else:
        j = m.outputs.index(by)
        value, reps = m.bound[j], m.replicates[:, j]
    tail = (1 - m.confidence) / 2
    lo, hi = np.quantile(reps, [tail, 1 - tail], axis=0)
    names = list(m.inputs)
    order = sorted(range(len(names)), key=lambda k: -value[k])
    group_of = {n: i for i, g in enumerate(result.ties) for n in g}

    def tied(a: int, b: int) -> bool:
        same = names[a] in group_of and group_of.get(names[a]) == group_of.get(names[b])
        return same or (lo[a] <= hi[b] and lo[b] <= hi[a])

    labels = rank_labels(order, tied)
    return Ranking(by=by, order=tuple(names[k] for k in order),
                   labels={names[k]: labels[k] for k in order},
                   measure={names[k]: float(value[k]) for k in range(len(names))},
                   ci={names[k]: (float(lo[k]), float(hi[k])) for k in range(len(names))})


def ranking_table(rankings: Mapping[str, Ranking]) -> str:
    """Markdown table like the paper's Table ``tab:sensitivity_rankings``: one row per
    parameter (paper order), one column of rank labels per system."""
    cols = list(rankings)
    rows = ["| parameter | " + " | ".join(cols) + " |",
            "|---|" + "---:|" * len(cols)]
    for name in NAMES:
        rows.append(f"| {name} | " + " | ".join(rankings[c].labels[name] for c in cols)
                    + " |")
    return "\n".join(rows) + "\n"
