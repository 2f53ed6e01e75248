"""The study's settings (:class:`StudyConfig`) and its presets ``quick``, ``full``,
``smoke``; ``--set KEY=VALUE`` parsing.

The plant: ``params`` holds the physical parameters in which the study's nominal plant
differs from the paper's table (``pendulab reproduce --params FILE``, e.g. the fit of
``pendulab identify``; ``--set params.B_c=4.2``). Empty (every preset) is the paper's
table; the stages' inputs, hence their keys, then do not mention the plant at all, and a
value equal to the paper's changes no key.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from pendulab._internal.validate import (
    check_bool,
    check_choice,
    check_integer,
    check_keys,
    check_number,
    check_positive,
    check_seed,
    out_of_range,
)
from pendulab.compare.config import recipe_names
from pendulab.params import NAMES, Params
from pendulab.train.config import parse_seeds
from pendulab.virtual_lab.config import load_config, parse_taps

__all__ = ["FORMAT", "PRESETS", "StudyConfig", "parse_setting"]

FORMAT = "pendulab.reproduce/1"


@dataclass(frozen=True)
class StudyConfig:
    """The sizes of every stage and the plant. :data:`PRESETS` holds ``quick`` (README's
    default), ``full`` (the paper's sizes) and ``smoke`` (CI's end-to-end check), all on
    the paper's table; ``params`` (name -> value, the parameters of
    :mod:`pendulab.params` that differ from the paper's table) sets another nominal
    plant, ``params_source`` says where it came from (the report names it)."""

    seeds: tuple[int, ...] = (0, 1, 2, 3)
    max_episodes: int = 20_000          # training gives up (not converged) after this
    eval_episodes: int = 100            # cross-evaluation starts per pair
    eval_duration: float = 20.0
    sens_horizon: float = 1.0           # the paper's local sensitivity horizon
    timing_horizon: float = 40.0        # the horizon of the timing comparison
    dgsm_samples: int = 256
    sobol_samples: int = 64             # SALib base sample (0 = skip the validation)
    dgsm_horizon: float = 1.0
    roa_samples: int = 8192             # uniform Monte Carlo: the unbiased estimate
    roa_adaptive_samples: int = 8192    # the paper's adaptive scheme (0 = skip)
    roa_duration: float = 40.0
    lab_runs: int = 5
    lab_preset: str = "quanser-ip02"
    lab_taps: str = "10:+14deg,20:-14deg"
    gif: bool = True
    atlas_runs: int = 32                # mismatch atlas: starts per bisection point
    atlas_iterations: int = 6           # bisection steps per parameter direction
    transfer_recipes: str = "paper,robust,lqr"   # recipes compared (pendulab compare)
    transfer_quick: bool = True         # the comparison's quick settings
    transfer_seeds: int = 2             # the first N of `seeds` it trains (0: all)
    swingup_runs: int = 200             # swing-up from hanging, exact state, nominal
    swingup_corners: int = 40           # ... on corners of the plausible box (x 5 starts)
    swingup_lab_runs: int = 20          # ... through the virtual lab's loop
    swingup_train_seeds: int = 0        # trained swing-up (compiled PPO): seeds 0..N-1
                                        # (0 in quick: 2 min a seed would break its 5 min)
    swingup_train_steps: int = 12_000_000  # ... environment steps per seed
    params: dict[str, float] = field(default_factory=dict)  # the plant: paper's table + these
    params_source: str = ""             # the parameter file of `params` ("" : none)

    def replace(self, **changes: Any) -> StudyConfig:
        """A copy with some settings changed (names checked; values by :meth:`validate`)."""
        check_keys("StudyConfig", changes, [f.name for f in dataclasses.fields(self)])
        return dataclasses.replace(self, **changes)

    def validate(self) -> StudyConfig:
        """Check every setting (one line naming the first bad one); return ``self``."""
        where = "StudyConfig"
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise out_of_range(where, "seeds", self.seeds, "distinct integers >= 0")
        for s in self.seeds:
            check_seed(where, s, "seeds")
        for name, lo in (("max_episodes", 100), ("eval_episodes", 1), ("dgsm_samples", 2),
                         ("roa_samples", 1), ("lab_runs", 1), ("sobol_samples", 0),
                         ("roa_adaptive_samples", 0), ("swingup_runs", 1),
                         ("swingup_corners", 1), ("swingup_lab_runs", 1),
                         ("swingup_train_seeds", 0), ("swingup_train_steps", 1)):
            check_integer(where, name, getattr(self, name), low=lo)
        check_integer(where, "atlas_runs", self.atlas_runs, low=1, high=4096)
        check_integer(where, "atlas_iterations", self.atlas_iterations, low=1, high=30)
        if self.sobol_samples & (self.sobol_samples - 1):
            raise out_of_range(where, "sobol_samples", self.sobol_samples,
                               "0 (skip) or a power of 2")
        for name in ("eval_duration", "sens_horizon", "timing_horizon", "dgsm_horizon"):
            check_positive(where, name, getattr(self, name), "s")
        # the success test looks at the final second of each run
        check_number(where, "roa_duration", self.roa_duration, low=1.0, unit="s")
        check_bool(where, "gif", self.gif)
        check_bool(where, "transfer_quick", self.transfer_quick)
        check_integer(where, "transfer_seeds", self.transfer_seeds, low=0, high=4096)
        recipes = [r.strip() for r in str(self.transfer_recipes).split(",") if r.strip()]
        if not recipes:
            raise out_of_range(where, "transfer_recipes", self.transfer_recipes,
                               "comma-separated recipes of pendulab compare")
        for r in recipes:
            check_choice(where, "transfer_recipes", r, recipe_names())
        # an unknown preset or bad taps fail now, not after the training stage
        load_config(self.lab_preset, field="lab_preset", where=where)
        parse_taps(self.lab_taps, "lab_taps")
        self._validate_plant()
        return self

    def _validate_plant(self) -> None:
        where = "StudyConfig params"
        if not isinstance(self.params, Mapping):
            raise out_of_range("StudyConfig", "params", self.params,
                               "a table of parameter values (name -> number)")
        check_keys(where, self.params, NAMES)   # a nested [params] table is a typo here
        Params.from_mapping(self.params, source=where)
        if not isinstance(self.params_source, str):
            raise out_of_range("StudyConfig", "params_source", self.params_source,
                               "a file name or an empty string")

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["seeds"] = list(self.seeds)
        d["params"] = {k: float(v) for k, v in self.params.items()}
        return d


def parse_setting(item: str) -> tuple[str, Any]:
    """``KEY=VALUE`` for one :class:`StudyConfig` field, VALUE read as the field's type
    (``seeds`` as ``0-3`` or ``0,2``; booleans as true/false); ``params.NAME=VALUE``
    for one parameter of the plant (returned as ``("params", {NAME: VALUE})``, to merge).

    >>> parse_setting("roa_samples=4096")
    ('roa_samples', 4096)
    >>> parse_setting("params.B_c=4.2")
    ('params', {'B_c': 4.2})
    """
    key, sep, text = item.partition("=")
    key, text = key.strip().replace("-", "_"), text.strip()
    if sep and key.startswith("params."):
        name = check_choice("--set", "params.NAME", key.removeprefix("params."), NAMES)
        try:
            return "params", {name: float(text)}
        except ValueError:
            raise out_of_range("--set", key, text, "a float") from None
    # the plant as a whole comes from --params FILE, one parameter from params.NAME
    fields = [f.name for f in dataclasses.fields(StudyConfig)
              if f.name not in ("params", "params_source")]
    if not sep or key not in fields:
        raise out_of_range("--set", "KEY", key if sep else item,
                           "KEY=VALUE with KEY one of " + ", ".join(fields)
                           + " or params.NAME (one parameter of the plant, e.g. params.B_c)")
    default = getattr(StudyConfig(), key)
    if key == "seeds":
        return key, tuple(parse_seeds(text))
    try:
        if isinstance(default, bool):
            if text.lower() not in _BOOLEANS:
                raise ValueError
            return key, text.lower() in ("true", "1", "yes")
        return key, type(default)(text)
    except ValueError:
        allowed = "true or false" if isinstance(default, bool) else f"a {type(default).__name__}"
        raise out_of_range("--set", key, text, allowed) from None


_BOOLEANS = ("true", "false", "1", "0", "yes", "no")


PRESETS: dict[str, StudyConfig] = {
    "quick": StudyConfig(),
    "full": StudyConfig(seeds=tuple(range(8)), eval_episodes=200, dgsm_samples=1024,
                        sobol_samples=256, roa_samples=80_979, roa_adaptive_samples=80_979,
                        atlas_runs=64, atlas_iterations=8,
                        transfer_recipes="paper,robust,symmetric,ppo,lqr,lqr-taps,mpc,"
                                         "paper+filter",
                        transfer_quick=False, transfer_seeds=0, swingup_train_seeds=8),
    "smoke": StudyConfig(seeds=(0, 1), eval_episodes=40, dgsm_samples=64, sobol_samples=16,
                         timing_horizon=10.0, roa_samples=2048, roa_adaptive_samples=2048,
                         lab_runs=3, gif=True, atlas_runs=16, atlas_iterations=4,
                         swingup_runs=20, swingup_corners=4, swingup_lab_runs=3,
                         swingup_train_seeds=1, swingup_train_steps=32_768),
}
