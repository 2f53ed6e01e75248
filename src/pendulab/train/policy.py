r"""A trained seed as a controller: its deterministic mean network, exported and checked.

:func:`export_policy` turns the Gaussian policy's parameters into the controller of eq.
``control_implemented`` (format ``pendulab.policy/1``); :func:`balance_fraction` checks
it with :func:`pendulab.simulation.simulate` in float64, independently of the training
kernel.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pendulab._internal.validate import check_integer
from pendulab.controllers import Policy
from pendulab.params import Params
from pendulab.simulation import simulate
from pendulab.train.config import TrainConfig
from pendulab.train.transfer import odd_layers

__all__ = ["balance_fraction", "export_policy"]


def export_policy(cfg: TrainConfig, params: Any, meta: dict[str, Any]) -> Policy:
    r"""The deterministic controller of one seed as a :class:`~pendulab.controllers.Policy`.

    .. math:: V(s) = c\,\operatorname{clip}(\mu_\theta(s), -1, 1)

    with :math:`\mu_\theta` the mean output of the network and :math:`c` =
    ``cfg.action_scale`` (10 V); the standard-deviation row of the last layer is dropped.
    An odd-symmetric policy (``cfg.symmetry = "odd"``) is written as the plain ReLU network
    of its mean :math:`(f_0(s) - f_0(-s)) / 2` (:func:`pendulab.train.transfer.odd_layers`,
    twice as wide), so every reader and export format runs it exactly;
    ``metadata["symmetry"]`` says so.

    Parameters
    ----------
    cfg : TrainConfig
        The run's configuration (``action_scale``).
    params : sequence of (W, b)
        One seed's layers, ``W`` of shape (out, in).
    meta : dict
        Stored as the policy file's ``metadata``.
    """
    layers = [(np.asarray(W, np.float64), np.asarray(b, np.float64)) for W, b in params]
    layers[-1] = (layers[-1][0][:1], layers[-1][1][:1])  # the mean row only
    if cfg.symmetry == "odd":
        layers = odd_layers(layers)
        meta = {**meta, "symmetry": "odd"}
    acts = ["relu"] * (len(layers) - 1) + ["none"]
    return Policy([W for W, _ in layers], [b for _, b in layers], acts,
                  output_scale=cfg.action_scale, voltage_limit=cfg.action_scale,
                  metadata=meta)


def balance_fraction(policy: Any, model: str = "lab", n: int = 200, *, seed: int = 12345,
                     duration: float = 20.0, params: Params | None = None, low: float = -0.08,
                     high: float = 0.08, x_limit: float = 0.2,
                     alpha_limit: float = 0.2) -> float:
    """Fraction of ``n`` random starts in ``[low, high]^4`` from which ``policy`` keeps
    ``|x| <= x_limit`` and ``|alpha| <= alpha_limit`` for ``duration`` seconds.

    Independent of the training code: :func:`pendulab.simulation.simulate` in float64.

    Parameters
    ----------
    policy : controller
        Any controller :func:`~pendulab.simulation.simulate` accepts.
    model : str
        The plant model.
    n, seed : int
        Number of starts, and the seed of their ``numpy`` generator.
    duration : float
        Seconds to balance.
    params : Params, optional
        The plant's parameters (default: the paper's table).
    low, high, x_limit, alpha_limit : float
        The start box and the bounds on ``x`` [m] and ``alpha`` [rad].

    Returns
    -------
    float
        In ``[0, 1]``.
    """
    n = check_integer("balance_fraction", "n", n, low=1)
    z0 = np.random.default_rng(seed).uniform(low, high, (n, 4))
    traj = simulate(model, policy, z0, duration, params, check_finite=False)
    z = traj.z
    ok = (np.abs(z[..., 0]) <= x_limit) & (np.abs(z[..., 2]) <= alpha_limit)
    return float(np.mean(ok.all(axis=-1)))
