"""The study's settings (:class:`StudyConfig`) and its presets ``quick``, ``full``,
``smoke``; ``--set KEY=VALUE`` parsing."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from pendulab.errors import PendulabError
from pendulab.train.config import parse_seeds
from pendulab.virtual_lab.config import load_config, parse_taps

__all__ = ["FORMAT", "PRESETS", "StudyConfig", "parse_setting"]

FORMAT = "pendulab.reproduce/1"


@dataclass(frozen=True)
class StudyConfig:
    """The sizes of every stage. :data:`PRESETS` holds ``quick`` (README's default),
    ``full`` (the paper's sizes) and ``smoke`` (CI's end-to-end check)."""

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

    def replace(self, **changes: Any) -> StudyConfig:
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise PendulabError(f"unknown study setting(s) {', '.join(sorted(unknown))}; "
                                f"allowed {', '.join(f.name for f in dataclasses.fields(self))}")
        return dataclasses.replace(self, **changes)

    def validate(self) -> StudyConfig:
        if not self.seeds or len(set(self.seeds)) != len(self.seeds) or any(
                isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in self.seeds):
            raise PendulabError(f"seeds must be distinct integers >= 0, got {self.seeds!r}")
        for name, lo in (("max_episodes", 100), ("eval_episodes", 1), ("dgsm_samples", 2),
                         ("roa_samples", 1), ("lab_runs", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise PendulabError(f"{name} must be an integer >= {lo}, got {v!r}")
        for name in ("sobol_samples", "roa_adaptive_samples"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise PendulabError(f"{name} must be an integer >= 0 (0 = skip), got {v!r}")
        if self.sobol_samples & (self.sobol_samples - 1):
            raise PendulabError(f"sobol_samples must be 0 or a power of 2, got "
                                f"{self.sobol_samples}")
        for name in ("eval_duration", "sens_horizon", "timing_horizon", "dgsm_horizon",
                     "roa_duration"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not (
                    math.isfinite(v) and v > 0):
                raise PendulabError(f"{name} must be a number of seconds > 0, got {v!r}")
        load_config(self.lab_preset)          # unknown preset or bad file: fail now,
        parse_taps(self.lab_taps, "lab_taps")  # not after the training stage
        if self.roa_duration < 1.0:
            raise PendulabError(f"roa_duration ({self.roa_duration:g} s) is shorter than the "
                                "final 1 s window of the success test; allowed >= 1")
        return self

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["seeds"] = list(self.seeds)
        return d


def parse_setting(item: str) -> tuple[str, Any]:
    """``KEY=VALUE`` for one :class:`StudyConfig` field, VALUE read as the field's type
    (``seeds`` as ``0-3`` or ``0,2``; booleans as true/false)."""
    key, sep, text = item.partition("=")
    key, text = key.strip().replace("-", "_"), text.strip()
    fields = {f.name: f for f in dataclasses.fields(StudyConfig)}
    if not sep or key not in fields:
        raise PendulabError(f"--set {item!r}: expected KEY=VALUE with KEY one of "
                            f"{', '.join(fields)}")
    default = getattr(StudyConfig(), key)
    try:
        if key == "seeds":
            return key, parse_seeds(text)
        if isinstance(default, bool):
            if text.lower() not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError
            return key, text.lower() in ("true", "1", "yes")
        if isinstance(default, int):
            return key, int(text)
        if isinstance(default, float):
            return key, float(text)
        return key, text
    except ValueError:
        raise PendulabError(f"--set {item!r}: {key} needs a {type(default).__name__}"
                            ) from None


PRESETS: dict[str, StudyConfig] = {
    "quick": StudyConfig(),
    "full": StudyConfig(seeds=tuple(range(8)), eval_episodes=200, dgsm_samples=1024,
                        sobol_samples=256, roa_samples=80_979, roa_adaptive_samples=80_979),
    "smoke": StudyConfig(seeds=(0, 1), eval_episodes=40, dgsm_samples=64, sobol_samples=16,
                         timing_horizon=10.0, roa_samples=2048, roa_adaptive_samples=2048,
                         lab_runs=3, gif=True),
}
