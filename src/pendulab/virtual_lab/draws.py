"""The random inputs of each run: initial state, true parameters, sensor-noise key.

Run ``i`` of a protocol with seed ``s`` draws all three from ``fold_in(PRNGKey(s), i)``
(split in three): the same for every controller (a paired comparison) and independent of
how many runs there are.
"""

from __future__ import annotations

import jax
import numpy as np

from pendulab.errors import PendulabError
from pendulab.params import PARAMETERS, Params, stack
from pendulab.virtual_lab.config import LabConfig

__all__ = ["initial_states", "run_keys", "true_params"]


def run_keys(seed: int, runs: int) -> list[jax.Array]:
    """Per run, the keys ``(initial state, true parameters, noise)``."""
    base = jax.random.PRNGKey(seed)
    return [jax.random.split(jax.random.fold_in(base, i), 3) for i in range(runs)]


def initial_states(cfg: LabConfig, seed: int | None = None) -> np.ndarray:
    """Initial states at engagement, one per run of ``cfg``.

    ``near-upright``: uniform in the box of half-widths ``initial_box``, ``z0 = b * u``,
    ``u ~ U(-1, 1)^4``. ``hand-raise``: the cart at rest at ``x ~ U(-b_x, b_x)``, the
    pendulum let go at ``|alpha| = engage_angle`` on a random side, still moving toward
    upright at ``raise_speed (1 + u / 2)``, ``u ~ U(-1, 1)`` (the end of a slow raise by
    hand). ``hanging`` (a swing-up, docs/swingup.md): the box around hanging at rest,
    ``z0 = (0, 0, pi, 0) + b * u`` (the cart at rest: ``b_x_dot`` unused).

    Parameters
    ----------
    cfg
        The configuration (its ``[protocol]`` start, box, runs and seed).
    seed
        Overrides ``cfg.protocol.seed``.

    Returns
    -------
    numpy.ndarray
        ``(runs, 4)``: ``(x, x_dot, alpha, alpha_dot)`` per run.
    """
    pr = cfg.protocol
    seed = pr.seed if seed is None else seed
    box = np.asarray(pr.initial_box)
    out = []
    for k_init, _, _ in run_keys(seed, pr.runs):
        u = np.asarray(jax.random.uniform(k_init, (6,), minval=-1.0, maxval=1.0))
        if pr.start == "near-upright":
            out.append(box * u[:4])
        elif pr.start == "hanging":
            out.append([box[0] * u[0], 0.0, np.pi + box[2] * u[2], box[3] * u[3]])
        else:
            side = 1.0 if u[4] >= 0 else -1.0
            speed = pr.raise_speed * (1.0 + 0.5 * u[5])
            out.append([box[0] * u[0], 0.0, side * pr.engage_angle, -side * speed])
    return np.asarray(out, dtype=float)


def true_params(cfg: LabConfig, nominal: Params | None = None,
                seed: int | None = None) -> Params:
    """The runs' true parameters, ``p = p_nominal (1 + offset + spread u)``, ``u ~ U(-1, 1)``
    per run and parameter (``[plant] param_offset, param_spread``).

    Parameters
    ----------
    cfg
        The configuration.
    nominal
        One parameter set (default: the paper's table).
    seed
        Overrides ``cfg.protocol.seed``.

    Returns
    -------
    Params
        Batched ``(runs,)``; a parameter with neither offset nor spread is the nominal one
        exactly.
    """
    pl, pr = cfg.plant, cfg.protocol
    nominal = Params() if nominal is None else nominal
    if nominal.batch_shape != ():
        raise PendulabError("virtual lab: the nominal parameters must be one set, got batch "
                            f"shape {nominal.batch_shape}")
    seed = pr.seed if seed is None else seed
    sets = []
    for _, k_par, _ in run_keys(seed, pr.runs):
        u = np.asarray(jax.random.uniform(k_par, (len(PARAMETERS),), minval=-1.0, maxval=1.0))
        values = {}
        for i, spec in enumerate(PARAMETERS):
            factor = 1.0 + pl.param_offset.get(spec.name, 0.0)
            factor += pl.param_spread.get(spec.name, 0.0) * u[i]
            nom = float(getattr(nominal, spec.name))
            values[spec.name] = nom if factor == 1.0 else nom * factor
        sets.append(Params(**values))
    return stack(sets)
