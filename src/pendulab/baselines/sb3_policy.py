r"""A Stable-Baselines3 actor as a pendulab controller, exactly: :func:`policy_from_sb3`.

SB3's deterministic action for a state ``z`` (``model.predict(obs, deterministic=True)``
of an ``ActorCriticPolicy`` with a diagonal Gaussian) is

.. math::

    \hat z = (z - m) / \sqrt{v + \epsilon}, \qquad
    a = \operatorname{clip}\big(W_L\,\sigma(\cdots\sigma(W_1 \hat z + b_1)\cdots) + b_L,
        \ell, u\big)

with ``(m, v, eps)`` the observation statistics of a ``VecNormalize`` (if any), ``sigma``
= ReLU and ``[l, u]`` the model's action space. The environment maps ``[l, u]`` linearly
onto ``[-V_lim, V_lim]`` volts (``gymnasium.wrappers.RescaleAction``), so with
``c = (u - l)/2`` and ``o = (u + l)/2``

.. math::

    V = \operatorname{clip}\big((V_{lim}/c)\,(\text{net}(\hat z) - o),
        -V_{lim}, V_{lim}\big),

which is a ``pendulab.policy/1`` controller once the normalisation is folded into the
first layer (``W_1' = W_1 \operatorname{diag}(1/s)``, ``b_1' = b_1 - W_1' m``,
``s = \sqrt{v + \epsilon}``), ``o`` into the last bias and ``V_lim/c`` is the
``output_scale``. VecNormalize's ``clip_obs`` has no counterpart in the format: the
baseline trains with ``clip_obs = inf``; a finite clip is refused unless
``ignore_obs_clip=True`` (then the policy is exact wherever ``|z_hat| <= clip_obs``).

SB3 (and torch) are imported lazily: :func:`require_sb3` says how to install them.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Mapping
from types import ModuleType
from typing import Any

import numpy as np

from pendulab._internal.optional import require_package
from pendulab._internal.validate import check_bool, check_positive, out_of_range
from pendulab.controllers import Policy

__all__ = ["INSTALL_SB3", "fold_normalization", "policy_from_sb3", "require_sb3"]

#: How to install the optional ``sb3`` extra (README: torch first, its CPU build).
INSTALL_SB3 = 'pip install torch==2.13.0 && pip install -e ".[sb3]"'
_WHERE = "policy_from_sb3"


def require_sb3(needed_by: str) -> ModuleType:
    """Import ``stable_baselines3`` (and so torch), or say what needs it and how to
    install it, in one line.

    Parameters
    ----------
    needed_by : str
        What asked, the start of the error (``"train_ppo"``).
    """
    # torch first: SB3 without it fails inside its own import with torch's name
    for module in ("torch", "stable_baselines3"):
        sb3 = require_package(module, needed_by, "Stable-Baselines3 and PyTorch",
                              INSTALL_SB3)
    return sb3


def _layers(policy: Any) -> list[tuple[np.ndarray, np.ndarray, str]]:
    """The actor's affine layers (float64 copies) with their activations."""
    torch = importlib.import_module("torch")
    layers: list[list[Any]] = []
    for module in policy.mlp_extractor.policy_net:
        if isinstance(module, torch.nn.Linear):
            layers.append([module.weight, module.bias, "none"])
        elif isinstance(module, torch.nn.ReLU) and layers and layers[-1][2] == "none":
            layers[-1][2] = "relu"
        else:
            raise out_of_range(_WHERE, "policy_net layer", type(module).__name__,
                               "Linear and ReLU (pendulab.policy/1 layers are ReLU or linear)")
    net = policy.action_net
    if not isinstance(net, torch.nn.Linear) or net.out_features != 1:
        raise out_of_range(_WHERE, "action_net", repr(net), "Linear(n, 1): one voltage")
    layers.append([net.weight, net.bias, "none"])
    return [(W.detach().cpu().double().numpy().copy(), b.detach().cpu().double().numpy().copy(),
             a) for W, b, a in layers]


def _check_actor(policy: Any) -> tuple[float, float, str]:
    """Refuse actors the format cannot hold; return the action space's ``(low, high)`` and
    the policy's features (an observation of 5: the swing-up's ``sincos``)."""
    if not all(hasattr(policy, k) for k in ("mlp_extractor", "action_net", "action_space")):
        raise out_of_range(_WHERE, "model.policy", type(policy).__name__,
                           "an SB3 ActorCriticPolicy (PPO, A2C)")
    name = type(policy.features_extractor).__name__
    if name != "FlattenExtractor":
        raise out_of_range(_WHERE, "features_extractor", name, "FlattenExtractor")
    if getattr(policy, "squash_output", False) or type(policy.action_dist).__name__ != \
            "DiagGaussianDistribution":
        raise out_of_range(_WHERE, "action distribution", type(policy.action_dist).__name__,
                           "DiagGaussianDistribution without squashing (no gSDE)")
    obs, act = policy.observation_space, policy.action_space
    shape = tuple(getattr(obs, "shape", ()))
    if shape not in ((4,), (5,)):
        raise out_of_range(_WHERE, "observation_space.shape", getattr(obs, "shape", None),
                           "(4,): x, x_dot, alpha, alpha_dot, or (5,): x, x_dot, sin alpha, "
                           "cos alpha, alpha_dot (the swing-up)")
    if tuple(getattr(act, "shape", ())) != (1,) or not np.all(np.isfinite(
            [act.low, act.high])):
        raise out_of_range(_WHERE, "action_space", repr(act), "a bounded Box of shape (1,)")
    return float(act.low[0]), float(act.high[0]), "state" if shape == (4,) else "sincos"


def fold_normalization(W: np.ndarray, b: np.ndarray, mean: Any, var: Any, epsilon: float
                       ) -> tuple[np.ndarray, np.ndarray]:
    r"""The first layer on raw states from the layer on normalised ones.

    .. math::

        W (z - m) / s + b = (W \operatorname{diag}(1/s))\, z + (b - W \operatorname{diag}(1/s)\, m),
        \qquad s = \sqrt{v + \epsilon}

    >>> W, b = fold_normalization(np.eye(2), np.zeros(2), [1.0, 2.0], [4.0, 0.0], 1.0)
    >>> W.tolist(), b.tolist()
    ([[0.4472135954999579, 0.0], [0.0, 1.0]], [-0.4472135954999579, -2.0])
    """
    s = np.sqrt(np.asarray(var, np.float64) + float(epsilon))
    W2 = np.asarray(W, np.float64) / s[None, :]
    return W2, np.asarray(b, np.float64) - W2 @ np.asarray(mean, np.float64)


def _obs_stats(vec_normalize: Any, ignore_obs_clip: bool) -> tuple | None:
    """``(mean, var, epsilon, clip)`` of a VecNormalize that normalises states, or None."""
    if vec_normalize is None or not getattr(vec_normalize, "norm_obs", False):
        return None
    rms = vec_normalize.obs_rms
    if not hasattr(rms, "mean") or np.shape(rms.mean) != (4,):
        raise out_of_range(_WHERE, "vec_normalize.obs_rms", type(rms).__name__,
                           "running statistics of the 4 states")
    clip = float(vec_normalize.clip_obs)
    if math.isfinite(clip) and not ignore_obs_clip:
        raise out_of_range(_WHERE, "vec_normalize.clip_obs", clip,
                           "inf (pendulab.policy/1 cannot clip inputs; train with "
                           "VecNormalize(clip_obs=np.inf), or pass ignore_obs_clip=True for "
                           "a policy exact wherever |normalised state| <= clip_obs)")
    return (np.asarray(rms.mean, np.float64), np.asarray(rms.var, np.float64),
            float(vec_normalize.epsilon), clip)


def policy_from_sb3(model: Any, vec_normalize: Any = None, *, voltage_limit: float = 10.0,
                    ignore_obs_clip: bool = False,
                    metadata: Mapping[str, Any] | None = None) -> Policy:
    r"""The deterministic actor of an SB3 PPO (or A2C) model as a :class:`Policy`, exactly.

    ``Policy(z)`` equals ``V_lim`` times SB3's ``model.predict(vec_normalize.normalize_obs(z),
    deterministic=True)`` mapped from the action space onto ``[-V_lim, V_lim]`` (see the
    module docstring for the equations), up to float32 rounding of SB3's forward pass.

    Parameters
    ----------
    model : stable_baselines3.PPO
        A model with an ``MlpPolicy`` of ReLU (or no) hidden layers, a ``Box`` action of
        shape ``(1,)`` and no gSDE.
    vec_normalize : VecNormalize, optional
        The normalisation the model was trained with; its observation statistics are
        folded into the first layer (rewards' statistics do not change the actor).
    voltage_limit : float
        The volts the ends of the model's action space stand for: the environment's
        action space is ``[-voltage_limit, voltage_limit]`` and the model's is mapped
        linearly onto it (``RescaleAction``; a model acting in volts directly has the
        same space, ``output_scale = 1``).
    ignore_obs_clip : bool
        Accept a finite ``clip_obs`` (the policy then differs where a normalised state
        exceeds it).
    metadata : mapping, optional
        Added to the policy's metadata (after what this function records).

    Returns
    -------
    Policy
        ``V = clip(output_scale * net(z), -voltage_limit, voltage_limit)``.
    """
    voltage_limit = check_positive(_WHERE, "voltage_limit", voltage_limit, unit="V")
    check_bool(_WHERE, "ignore_obs_clip", ignore_obs_clip)
    policy = getattr(model, "policy", model)
    low, high, features = _check_actor(policy)
    layers = _layers(policy)
    stats = _obs_stats(vec_normalize, ignore_obs_clip)
    if stats is not None:
        W, b = fold_normalization(layers[0][0], layers[0][1], *stats[:3])
        layers[0] = (W, b, layers[0][2])
    half, mid = (high - low) / 2.0, (high + low) / 2.0
    W, b, act = layers[-1]
    layers[-1] = (W, b - mid, act)   # clip(a, l, u) - o = clip(a - o, -c, c)
    meta: dict[str, Any] = {"converted_by": "pendulab.baselines.sb3_policy.policy_from_sb3",
                            "sb3_action_space": [low, high],
                            "obs_normalization": None if stats is None else {
                                "mean": stats[0].tolist(), "var": stats[1].tolist(),
                                "epsilon": stats[2], "clip_obs": stats[3]
                                if math.isfinite(stats[3]) else None}}
    meta.update(metadata or {})
    return Policy([W for W, _, _ in layers], [b for _, b, _ in layers],
                  [a for _, _, a in layers], output_scale=voltage_limit / half,
                  voltage_limit=voltage_limit, metadata=meta, features=features)
