"""Validated configuration shared by the single, functional and vector environments.

All three environments take the same keyword options (through ``gymnasium.make``,
``gymnasium.make_vec`` or their constructors) and turn them into one frozen
:class:`EnvConfig` here, so that the rules (and the one-line :class:`PendulabError`
messages naming the option and its allowed range) live in one place. The options are
listed in :data:`OPTIONS`; unknown names are errors too, because a typo such as
``x_treshold=0.3`` would otherwise silently train on the default.
"""

from __future__ import annotations

import math
import numbers
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from pendulab.errors import PendulabError
from pendulab.integrators import INTEGRATORS
from pendulab.models import Model, get_model
from pendulab.params import NAMES, Params

#: Episode length of the registered environments: 20 s at the paper's h = 0.01 s.
DEFAULT_MAX_EPISODE_STEPS = 2000

#: name -> (default, allowed values); the allowed text is what error messages print.
OPTIONS: dict[str, tuple[Any, str]] = {
    "model": ("lab", "a registered model name (pendulab.MODELS) or a pendulab.Model"),
    "params": (None, "None, a pendulab.Params, a dict of overrides or a TOML file path"),
    "x_threshold": (0.2, "a finite number in (0, inf) m"),
    "alpha_threshold": (0.2, "a finite number in (0, inf) rad"),
    "h": (0.01, "a finite number in (0, inf) s"),
    "integrator": ("semi-implicit-euler", "one of " + ", ".join(INTEGRATORS)),
    "substeps": (1, "an integer >= 1"),
    "init_low": (-0.08, "a finite number or 4-vector (x, x_dot, alpha, alpha_dot), <= init_high"),
    "init_high": (0.08, "a finite number or 4-vector (x, x_dot, alpha, alpha_dot), >= init_low"),
    "voltage_limit": (10.0, "a finite number in (0, inf) V"),
    "render_width": (600, "an integer in [32, 4096] pixels"),
    "render_height": (400, "an integer in [32, 4096] pixels"),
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


def _positive(name: str, value: Any) -> float:
    allowed = OPTIONS[name][1]
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise PendulabError(f"{name}: expected {allowed}, got {value!r}")
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise PendulabError(f"{name} = {value!r} is out of range: expected {allowed}")
    return value


def _integer(name: str, value: Any, lo: int, hi: int | None = None) -> int:
    allowed = OPTIONS[name][1] if name in OPTIONS else (
        f"an integer >= {lo}" if hi is None else f"an integer in [{lo}, {hi}]")
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise PendulabError(f"{name}: expected {allowed}, got {value!r}")
    value = int(value)
    if value < lo or (hi is not None and value > hi):
        raise PendulabError(f"{name} = {value} is out of range: expected {allowed}")
    return value


def state_vector(name: str, value: Any, allowed: str) -> tuple[float, float, float, float]:
    """A scalar (broadcast) or 4-vector of finite reals, as a tuple of Python floats."""
    if isinstance(value, bool | str):
        raise PendulabError(f"{name}: expected {allowed}, got {value!r}")
    try:
        arr = np.asarray(value)
    except Exception:
        raise PendulabError(f"{name}: expected {allowed}, got {value!r}") from None
    if arr.dtype.kind not in "iuf" or arr.shape not in ((), (4,)):
        raise PendulabError(f"{name}: expected {allowed}, got {value!r}")
    arr = np.broadcast_to(arr.astype(np.float64), (4,))
    if not np.all(np.isfinite(arr)):
        raise PendulabError(f"{name}: must be finite, expected {allowed}; got {value!r}")
    return tuple(float(v) for v in arr)  # type: ignore[return-value]


def init_box(low: Any, high: Any, names: tuple[str, str] = ("init_low", "init_high"),
             ) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Validate the initial-state box ``[low, high]`` (componentwise, low <= high)."""
    lo = state_vector(names[0], low, OPTIONS["init_low"][1])
    hi = state_vector(names[1], high, OPTIONS["init_high"][1])
    for i, (a, b) in enumerate(zip(lo, hi, strict=True)):
        if a > b:
            raise PendulabError(f"{names[0]}[{i}] = {a:g} > {names[1]}[{i}] = {b:g}: the "
                                f"initial-state box needs {names[0]} <= {names[1]} "
                                f"componentwise")
    return lo, hi


def _params(value: Any, batch: int | None) -> Params:
    """Resolve the ``params`` option; ``batch`` = allowed batch size (None: single set)."""
    if value is None:
        return Params()
    if isinstance(value, Params):
        p = value
    elif isinstance(value, Mapping):
        p = Params.from_mapping(value, source="params")
    elif isinstance(value, str | os.PathLike):
        p = Params.from_toml(value)
    else:
        raise PendulabError(f"params: expected {OPTIONS['params'][1]}, got "
                            f"{type(value).__name__}")
    leaves = []
    for name in NAMES:
        leaf = getattr(p, name)
        if np.iscomplexobj(leaf):
            raise PendulabError(f"params: parameter {name} must be real, got {leaf!r}")
        leaves.append(leaf)
    shape = p.batch_shape
    if shape == ():
        # Python floats keep the single env's math path free of NumPy/JAX scalars;
        # re-validating also catches sets built by tree_unflatten (unchecked).
        return Params(**{n: float(v) for n, v in zip(NAMES, leaves, strict=True)})
    if batch is None:
        raise PendulabError(f"params: the single environment takes one parameter set, got "
                            f"batch shape {shape}; use the vector environment for batches")
    if shape != (batch,):
        raise PendulabError(f"params: batch shape must be () or (num_envs,) = ({batch},), "
                            f"got {shape}")
    return Params(**{n: np.broadcast_to(np.asarray(v, dtype=np.float64), shape)
                     for n, v in zip(NAMES, leaves, strict=True)})


def make_config(*, batch: int | None = None, **options: Any) -> EnvConfig:
    """Validate environment options into an :class:`EnvConfig`.

    ``batch`` is the number of environments of a vector env (a batched ``params`` must
    then have batch shape ``(batch,)``); ``None`` for the single env.
    """
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        hint = ""
        if unknown[0] == "max_episode_steps":
            hint = " (gymnasium.make applies it with its TimeLimit wrapper)"
        raise PendulabError(f"unknown environment option {unknown[0]!r}{hint}: allowed "
                            f"options are {', '.join(OPTIONS)}")
    o = {name: options.get(name, default) for name, (default, _) in OPTIONS.items()}
    if not isinstance(o["model"], str | Model):
        raise PendulabError(f"model: expected {OPTIONS['model'][1]}, got {o['model']!r}")
    model = get_model(o["model"])
    integrator = o["integrator"]
    if not isinstance(integrator, str) or integrator not in INTEGRATORS:
        raise PendulabError(f"integrator: expected {OPTIONS['integrator'][1]}, "
                            f"got {integrator!r}")
    low, high = init_box(o["init_low"], o["init_high"])
    return EnvConfig(
        model=model,
        params=_params(o["params"], batch),
        integrator=integrator,
        h=_positive("h", o["h"]),
        substeps=_integer("substeps", o["substeps"], 1),
        x_threshold=_positive("x_threshold", o["x_threshold"]),
        alpha_threshold=_positive("alpha_threshold", o["alpha_threshold"]),
        voltage_limit=_positive("voltage_limit", o["voltage_limit"]),
        init_low=low,  # type: ignore[arg-type]
        init_high=high,  # type: ignore[arg-type]
        render_width=_integer("render_width", o["render_width"], 32, 4096),
        render_height=_integer("render_height", o["render_height"], 32, 4096),
    )


def check_render_mode(render_mode: Any) -> str | None:
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise PendulabError(f"render_mode: expected None or one of {', '.join(RENDER_MODES)}, "
                            f"got {render_mode!r}")
    return render_mode


def check_max_episode_steps(value: Any) -> int | None:
    """For the vector env, which truncates itself: an integer >= 1, or None (no limit)."""
    if value is None:
        return None
    return _integer("max_episode_steps", value, 1)


def check_reset_options(options: Mapping[str, Any] | None, allowed: tuple[str, ...]) -> dict:
    if options is None:
        return {}
    if not isinstance(options, Mapping):
        raise PendulabError(f"reset options: expected a dict with keys among "
                            f"{', '.join(allowed)}, got {type(options).__name__}")
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise PendulabError(f"reset options: unknown key {unknown[0]!r}: allowed keys are "
                            f"{', '.join(allowed)}")
    return dict(options)
