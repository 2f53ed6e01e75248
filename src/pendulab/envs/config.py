"""Validated configuration shared by the single, functional and vector environments.

All three environments take the same keyword options (through ``gymnasium.make``,
``gymnasium.make_vec`` or their constructors) and turn them into one frozen
:class:`EnvConfig` here, so that the rules (and the one-line :class:`PendulabError`
messages naming the option and its allowed range) live in one place. The options are
listed in :data:`OPTIONS`; unknown names are errors too, because a typo such as
``x_treshold=0.3`` would otherwise silently train on the default.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from pendulab._internal.validate import (
    check_choice,
    check_integer,
    check_keys,
    check_positive,
    out_of_range,
)
from pendulab.errors import PendulabError
from pendulab.integrators import INTEGRATORS
from pendulab.models import MODELS, Model, get_model
from pendulab.params import NAMES, Params

__all__ = [
    "DEFAULT_MAX_EPISODE_STEPS", "OPTIONS", "RENDER_MODES", "WHERE", "EnvConfig",
    "check_max_episode_steps", "check_render_mode", "check_reset_options", "init_box",
    "make_config", "state_vector",
]

#: Episode length of the registered environments: 20 s at the paper's h = 0.01 s.
DEFAULT_MAX_EPISODE_STEPS = 2000

#: What errors about an environment option name as the place it was given.
WHERE = "environment"

#: name -> (default, allowed values); the allowed text is what error messages print.
OPTIONS: dict[str, tuple[Any, str]] = {
    "model": ("lab", "a registered model name (pendulab.MODELS) or a pendulab.Model"),
    "params": (None, "None, a pendulab.Params, a dict of overrides or a TOML file path"),
    "x_threshold": (0.2, "(0, inf) m"),
    "alpha_threshold": (0.2, "(0, inf) rad"),
    "h": (0.01, "(0, inf) s"),
    "integrator": ("semi-implicit-euler", "one of " + ", ".join(INTEGRATORS)),
    "substeps": (1, "an integer >= 1"),
    "init_low": (-0.08, "a finite number or 4-vector (x, x_dot, alpha, alpha_dot), <= init_high"),
    "init_high": (0.08, "a finite number or 4-vector (x, x_dot, alpha, alpha_dot), >= init_low"),
    "voltage_limit": (10.0, "(0, inf) V"),
    "render_width": (600, "an integer in [32, 4096] (pixels)"),
    "render_height": (400, "an integer in [32, 4096] (pixels)"),
}

RENDER_MODES = ("rgb_array",)


@dataclass(frozen=True)
class EnvConfig:
    """Everything an environment needs, validated.

    ``params`` holds Python floats for a single parameter set (the fast scalar path of
    the single env relies on that) or float64 arrays of shape ``(num_envs,)`` for a
    batch (vector env only). ``init_low``/``init_high`` are 4-tuples of floats.
    """

    model: Model
    params: Params
    integrator: str
    h: float
    substeps: int
    x_threshold: float
    alpha_threshold: float
    voltage_limit: float
    init_low: tuple[float, float, float, float]
    init_high: tuple[float, float, float, float]
    render_width: int
    render_height: int

    @property
    def dt(self) -> float:
        """Control period (s): the action is held for ``substeps`` plant steps of ``h``."""
        return self.substeps * self.h


def state_vector(where: str, name: str, value: Any, allowed: str
                 ) -> tuple[float, float, float, float]:
    """A scalar (broadcast) or 4-vector of finite reals, as a tuple of Python floats."""
    try:
        arr = None if isinstance(value, bool | str) else np.asarray(value)
    except Exception:
        arr = None
    if arr is None or arr.dtype.kind not in "iuf" or arr.shape not in ((), (4,)) or not \
            np.all(np.isfinite(arr)):
        raise out_of_range(where, name, value, allowed)
    arr = np.broadcast_to(arr.astype(np.float64), (4,))
    return tuple(float(v) for v in arr)  # type: ignore[return-value]


def init_box(low: Any, high: Any, names: tuple[str, str] = ("init_low", "init_high"),
             where: str = WHERE) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Validate the initial-state box ``[low, high]`` (componentwise, low <= high)."""
    lo = state_vector(where, names[0], low, OPTIONS["init_low"][1])
    hi = state_vector(where, names[1], high, OPTIONS["init_high"][1])
    for i, (a, b) in enumerate(zip(lo, hi, strict=True)):
        if a > b:
            raise out_of_range(where, f"{names[0]}[{i}]", a, f"<= {names[1]}[{i}] = {b:g} "
                               "(the initial-state box needs low <= high componentwise)")
    return lo, hi


def _param_set(value: Any) -> Params:
    """The ``params`` option as a :class:`Params` (None: the paper's table)."""
    if value is None:
        return Params()
    if isinstance(value, Params):
        return value
    if isinstance(value, Mapping):
        return Params.from_mapping(value, source="params")
    if isinstance(value, str | os.PathLike):
        return Params.from_toml(value)
    raise out_of_range(WHERE, "params", type(value).__name__, OPTIONS["params"][1])


def _params(value: Any, batch: int | None) -> Params:
    """Resolve the ``params`` option; ``batch`` = allowed batch size (None: single set)."""
    p = _param_set(value)
    leaves = []
    for name in NAMES:
        leaf = getattr(p, name)
        if np.iscomplexobj(leaf):
            raise out_of_range(WHERE, f"params.{name}", leaf, "a real number")
        leaves.append(leaf)
    shape = p.batch_shape
    if shape == ():
        # Python floats keep the single env's math path free of NumPy/JAX scalars;
        # re-validating also catches sets built by tree_unflatten (unchecked).
        return Params(**{n: float(v) for n, v in zip(NAMES, leaves, strict=True)})
    if batch is None:
        raise PendulabError(f"{WHERE}: params: the single environment takes one parameter "
                            f"set, got batch shape {shape}; use the vector environment for "
                            "batches")
    if shape != (batch,):
        raise PendulabError(f"{WHERE}: params: batch shape must be () or (num_envs,) = "
                            f"({batch},), got {shape}")
    return Params(**{n: np.broadcast_to(np.asarray(v, dtype=np.float64), shape)
                     for n, v in zip(NAMES, leaves, strict=True)})


def _check_option_names(options: Mapping[str, Any]) -> None:
    """Every option is known (a typo such as ``x_treshold`` must not train on a default)."""
    try:
        check_keys(WHERE, options, OPTIONS)
    except PendulabError as err:
        if "max_episode_steps" not in options:
            raise
        raise PendulabError(f"{err} (gymnasium.make applies max_episode_steps with its "
                            "TimeLimit wrapper)") from None


def _model(value: Any) -> Model:
    if isinstance(value, str):
        check_choice(WHERE, "model", value, MODELS)
    elif not isinstance(value, Model):
        raise out_of_range(WHERE, "model", value, OPTIONS["model"][1])
    return get_model(value)


def make_config(*, batch: int | None = None, **options: Any) -> EnvConfig:
    """Validate environment options into an :class:`EnvConfig`.

    Parameters
    ----------
    batch
        The number of environments of a vector env (a batched ``params`` must then have
        batch shape ``(batch,)``); ``None`` for the single env.
    **options
        The options of :data:`OPTIONS`; left out: their defaults.

    Returns
    -------
    EnvConfig
    """
    _check_option_names(options)
    o = {name: options.get(name, default) for name, (default, _) in OPTIONS.items()}
    low, high = init_box(o["init_low"], o["init_high"])
    return EnvConfig(
        model=_model(o["model"]),
        params=_params(o["params"], batch),
        integrator=check_choice(WHERE, "integrator", o["integrator"], INTEGRATORS),
        h=check_positive(WHERE, "h", o["h"], "s"),
        substeps=check_integer(WHERE, "substeps", o["substeps"], low=1),
        x_threshold=check_positive(WHERE, "x_threshold", o["x_threshold"], "m"),
        alpha_threshold=check_positive(WHERE, "alpha_threshold", o["alpha_threshold"], "rad"),
        voltage_limit=check_positive(WHERE, "voltage_limit", o["voltage_limit"], "V"),
        init_low=low,  # type: ignore[arg-type]
        init_high=high,  # type: ignore[arg-type]
        render_width=check_integer(WHERE, "render_width", o["render_width"], low=32,
                                   high=4096),
        render_height=check_integer(WHERE, "render_height", o["render_height"], low=32,
                                    high=4096),
    )


def check_render_mode(render_mode: Any) -> str | None:
    """``None`` or one of :data:`RENDER_MODES`."""
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise out_of_range(WHERE, "render_mode", render_mode,
                           f"None or one of {', '.join(RENDER_MODES)}")
    return render_mode


def check_max_episode_steps(value: Any) -> int | None:
    """For the vector env, which truncates itself: an integer >= 1, or None (no limit)."""
    if value is None:
        return None
    return check_integer(WHERE, "max_episode_steps", value, low=1)


def check_reset_options(options: Mapping[str, Any] | None, allowed: tuple[str, ...]) -> dict:
    """``reset(options=...)``: None or a dict with keys among ``allowed``."""
    if options is None:
        return {}
    if not isinstance(options, Mapping):
        raise out_of_range("reset", "options", type(options).__name__,
                           f"None or a dict with keys among {', '.join(allowed)}")
    check_keys("reset options", options, allowed)
    return dict(options)
