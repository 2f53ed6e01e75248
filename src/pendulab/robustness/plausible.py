r"""Balancing on every plausible plant: a controller's worst balance fraction over corners
of the plausible-uncertainty box.

A corner sets every parameter with a plausible range (:mod:`pendulab.robustness.uncertainty`)
to one end of it at once, :math:`p_n = \bar p_n (1 + \delta_n)`,
:math:`\delta_n \in \{\delta_n^-, \delta_n^+\}`; with 12 parameters there are 4096 corners,
so ``corners`` of them are drawn at random (seeded) and the nominal plant is added. On
each, :func:`pendulab.train.balance_fraction` (float64 :func:`pendulab.simulation.simulate`)
gives the fraction of the paper's starts, :math:`s_0 \sim U(-0.08, 0.08)^4`, from which
the controller keeps :math:`|x| \le 0.2` m and :math:`|\alpha| \le 0.2` rad for 20 s.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from pendulab._internal.validate import check_integer, check_positive, check_seed
from pendulab.params import Params
from pendulab.robustness.uncertainty import Uncertainty, default_uncertainty
from pendulab.train.policy import balance_fraction

__all__ = ["PlausibleBalance", "plausible_balance", "plausible_corners"]


@dataclass(frozen=True)
class PlausibleBalance:
    """``worst``: the smallest balance fraction over the corners (the nominal plant
    included), ``mean`` its mean, ``worst_corner`` the relative changes of that corner,
    ``corners`` how many plants were tried."""

    worst: float
    mean: float
    worst_corner: dict[str, float]
    corners: int


def plausible_corners(n: int, seed: int = 0, uncertainty: Uncertainty | None = None
                      ) -> list[dict[str, float]]:
    """``n`` random corners of the plausible box (relative changes per parameter)."""
    box = (uncertainty or default_uncertainty()).box()
    rng = np.random.default_rng(seed)
    return [{name: (lo if rng.random() < 0.5 else hi) for name, (lo, hi) in box.items()}
            for _ in range(n)]


def plausible_balance(controller: Any, *, corners: int = 32, starts: int = 50,
                      duration: float = 20.0, seed: int = 0, model: str = "lab",
                      uncertainty: Uncertainty | None = None) -> PlausibleBalance:
    """The controller's balance fraction on the nominal plant and ``corners`` random
    corners of the plausible box (module docstring).

    Parameters
    ----------
    controller
        Any controller :func:`pendulab.simulation.simulate` takes (a Policy).
    corners, starts : int
        Corners drawn, and starts per plant.
    duration : float
        Seconds to balance.
    seed : int
        Seed of the corners (the starts are :func:`balance_fraction`'s own).
    model : str
        The plant model.
    uncertainty : Uncertainty, optional
        The plausible box (default: the shipped table).

    Returns
    -------
    PlausibleBalance
    """
    corners = check_integer("plausible_balance", "corners", corners, low=0, high=4096)
    starts = check_integer("plausible_balance", "starts", starts, low=1, high=100_000)
    duration = check_positive("plausible_balance", "duration", duration, unit="s")
    seed = check_seed("plausible_balance", seed)
    nominal = Params().as_dict()
    plants = [{}, *plausible_corners(corners, seed, uncertainty)]
    fractions = []
    for delta in plants:
        p = Params(**{**nominal, **{k: nominal[k] * (1 + d) for k, d in delta.items()}})
        fractions.append(balance_fraction(controller, model, starts, duration=duration,
                                          params=p))
    i = int(np.argmin(fractions))
    return PlausibleBalance(float(fractions[i]), float(np.mean(fractions)), dict(plants[i]),
                            len(plants))
