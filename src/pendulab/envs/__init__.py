"""Gymnasium environments of the IP02 inverted pendulum on a cart.

Three registered IDs of the balance task, one per plant model, and the swing-up
(``pendulab/LabCartPoleSwingUp-v0``, :mod:`pendulab.envs.swingup`: from hanging, the
track the only bound, observation ``(x, x_dot, sin alpha, cos alpha, alpha_dot)``):

============================== ============ ===========================================
ID                             model        use
============================== ============ ===========================================
``pendulab/LabCartPole-v0``    ``lab``      the detailed model; what the rig behaves like
``pendulab/SimplifiedCartPole-v0`` ``simplified`` no damping, no motor inertia, point mass
``pendulab/LTICartPole-v0``    ``lti``      the paper's linear model
============================== ============ ===========================================

``gymnasium.make(id, **options)`` gives the single env
(:class:`~pendulab.envs.cartpole.PendulabCartPoleEnv`, Python floats, no JAX dispatch per
step) wrapped in ``TimeLimit(max_episode_steps=2000)``; ``gymnasium.make_vec(id,
num_envs=N, vectorization_mode="vector_entry_point", **options)`` gives the batched JAX
env (:class:`~pendulab.envs.vector.PendulabCartPoleVectorEnv`).
:class:`~pendulab.envs.functional.CartPoleFunctional` is the task as pure JAX functions.
The options, their defaults and allowed values are in
:data:`pendulab.envs.config.OPTIONS`.

This module stays light on purpose: ``import pendulab`` registers the IDs, and only
``gymnasium.envs.registration`` is imported for that; the environment modules load on
first use (``gymnasium.make`` imports them from the entry-point strings; attribute
access here imports them lazily).
"""

from __future__ import annotations

from typing import Any

#: Registered ID -> model name.
ENV_IDS: dict[str, str] = {
    "pendulab/LabCartPole-v0": "lab",
    "pendulab/SimplifiedCartPole-v0": "simplified",
    "pendulab/LTICartPole-v0": "lti",
}

#: The swing-up (issue 29): from hanging, the track the only bound, on the lab model.
SWINGUP_ID = "pendulab/LabCartPoleSwingUp-v0"
#: 10 s at the swing-up's 10 ms control period.
SWINGUP_EPISODE_STEPS = 1000

ENTRY_POINT = "pendulab.envs.cartpole:PendulabCartPoleEnv"
VECTOR_ENTRY_POINT = "pendulab.envs.vector:PendulabCartPoleVectorEnv"
#: 20 s at the paper's h = 0.01 s (keep equal to config.DEFAULT_MAX_EPISODE_STEPS).
MAX_EPISODE_STEPS = 2000

_LAZY = {
    "PendulabCartPoleEnv": "pendulab.envs.cartpole",
    "CartPoleFunctional": "pendulab.envs.functional",
    "SwingUpFunctional": "pendulab.envs.swingup",
    "PendulabSwingUpEnv": "pendulab.envs.swingup",
    "EnvParams": "pendulab.envs.functional",
    "PendulabCartPoleVectorEnv": "pendulab.envs.vector",
    "CartPoleRenderer": "pendulab.envs.render",
    "EnvConfig": "pendulab.envs.config",
    "OPTIONS": "pendulab.envs.config",
    "make_config": "pendulab.envs.config",
}

__all__ = ["ENV_IDS", "MAX_EPISODE_STEPS", "SWINGUP_EPISODE_STEPS", "SWINGUP_ID",
           "register_envs", *_LAZY]


def register_envs() -> None:
    """Register the four IDs with Gymnasium. Idempotent: IDs already present are kept
    (re-registering would make Gymnasium warn about overriding)."""
    from gymnasium.envs.registration import register, registry

    for env_id, model in ENV_IDS.items():
        if env_id in registry:
            continue
        register(id=env_id, entry_point=ENTRY_POINT, vector_entry_point=VECTOR_ENTRY_POINT,
                 max_episode_steps=MAX_EPISODE_STEPS, kwargs={"model": model})
    if SWINGUP_ID not in registry:
        register(id=SWINGUP_ID, entry_point="pendulab.envs.swingup:PendulabSwingUpEnv",
                 max_episode_steps=SWINGUP_EPISODE_STEPS, kwargs={"model": "lab"})


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'pendulab.envs' has no attribute {name!r}")
