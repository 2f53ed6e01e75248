"""The argument checks the local and the global analysis share: one controller, one
initial state, one parameter set (every error a one-line PendulabError)."""

from __future__ import annotations

from typing import Any

import numpy as np

from pendulab.controllers import Policy
from pendulab.errors import PendulabError
from pendulab.params import Params

__all__ = ["check_policy", "nominal_params"]


def check_policy(where: str, controller: Any) -> Policy:
    """One :class:`~pendulab.controllers.Policy` (not a batch of them): the derivatives
    are taken through its network, so a plain callable will not do."""
    if not isinstance(controller, Policy):
        raise PendulabError(f"{where}: controller: expected a pendulab Policy (e.g. "
                            f"controllers.zero(), controllers.linear(K), an MLP), got "
                            f"{type(controller).__name__}")
    if any(np.ndim(W) != 2 for W in controller.weights):
        raise PendulabError(f"{where}: controller: one policy at a time (got a batch of "
                            "policies)")
    return controller


def nominal_params(where: str, params: Params | None) -> Params:
    """``params`` (default: the paper's table) as one parameter set, not a batch."""
    p = Params() if params is None else params
    if not isinstance(p, Params) or p.batch_shape != ():
        raise PendulabError(f"{where}: params: expected one pendulab Params set (no batch), "
                            f"got {type(p).__name__}")
    return p
