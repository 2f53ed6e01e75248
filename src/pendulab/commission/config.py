"""The settings of one commissioning (``pendulab commission``), checked once.

Every field has the value ``docs/commission.md`` explains; the CLI's options set a few of
them. :meth:`CommissionConfig.inputs` is what each step's key covers, so a changed
setting redoes the steps that use it and nothing before them.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any

from pendulab._internal.validate import (
    check_bool,
    check_choice,
    check_integer,
    check_number,
    check_seed,
    out_of_range,
)
from pendulab.errors import PendulabError
from pendulab.train.config import PRESETS

__all__ = ["DEFAULT_CANDIDATES", "DEFAULT_CUTOFF_HZ", "MAX_CUTOFF_HZ", "PROTOCOL_TAPS", "STEPS",
           "CommissionConfig", "parse_threshold"]

#: The steps, in order (each a folder ``N-name`` of the output).
STEPS: tuple[str, ...] = ("experiments", "identify", "design", "certify", "deploy",
                          "report")

#: The protocol's taps after engagement, as the benchmark's (docs/commission.md).
PROTOCOL_TAPS = "10:+14deg,25:-14deg"

#: The LQR weights the design step chooses among, (q_x, q_x_dot, q_alpha, q_alpha_dot, R):
#: pendulab's default (Quanser's) and cheaper voltage, which catches a tapped pendulum
#: harder, with a little less cart travel on the development rigs (unknown:0-11); heavier
#: weights on the cart's position did not reduce its travel there, and R below 0.005
#: leaves no disk margin in the rig's loop (docs/commission.md). The ``robust`` recipe
#: trained on the fitted plant (``recipes``) passed 0 of 12 design scenarios on the
#: development rigs unknown:3 and unknown:44, where these passed up to 3 and 12 of 12 (its
#: cart travels to the watchdog after a tap), for a minute of training: so not by default.
DEFAULT_CANDIDATES: tuple[tuple[float, float, float, float, float], ...] = (
    (35.0, 0.1, 350.0, 0.1, 0.02),
    (35.0, 0.1, 350.0, 0.1, 0.01),
    (35.0, 0.1, 350.0, 0.1, 0.005),
    (35.0, 5.0, 350.0, 0.1, 0.01),
)

_WHERE = "commission"

#: The velocity filter (Hz) a commissioning designs, certifies and deploys with by
#: default: on 17 development rigs (docs/commission.md) it turned two refusals into
#: deployments that survive and made the certified controller survive the rig on three
#: more, against the rig file's 10 Hz; it also leaves the LQR with cheaper voltage a
#: disk margin of about 1 in the rig's loop, where 10 Hz left R = 0.002 none.
DEFAULT_CUTOFF_HZ = 60.0
#: The fastest velocity filter (Hz) a commissioning designs for: a fifth of the 500 Hz
#: loop, where the filter still averages the encoder's steps over a few samples (the
#: rig file's own check is half its rate, Nyquist).
MAX_CUTOFF_HZ = 100.0


def parse_threshold(value: Any, field: str = "--threshold") -> float:
    """The least predicted probability of 5/5 that deploys, in (0, 1]."""
    return check_number(_WHERE, field, value, low=0.0, high=1.0, low_open=True)


@dataclass(frozen=True)
class CommissionConfig:
    """One commissioning's settings.

    ``chirp_amplitude`` (m) and ``swing_angle`` (rad): the hanging identification
    experiments; ``fit``: the parameters (and extras) identified; ``design_scenarios`` and
    ``scenarios``: plants drawn from the fit for the choice among ``candidates`` (LQR
    weights) and the controllers of ``recipes`` (training presets, trained on the fitted
    plant for at most ``train_episodes`` episodes with the fit's uncertainty randomized) and for
    the certification (each runs the 5-run protocol, so the certification is
    ``5 scenarios`` protocol runs, at least 100); ``safety_filter``: each LQR candidate
    also behind the safety filter designed on the fit (:mod:`pendulab.safety`, docs/mpc.md;
    off by default: on the benchmark it changed no outcome and doubles the design step);
    ``cutoff_hz``: the velocity filter's cut-off (Hz) the controller is designed,
    certified and deployed with (the rig file's ``[filter] cutoff_hz`` and a virtual
    board's are replaced by it: the estimate is the controller's, :mod:`.loop`);
    ``tune``: evaluations of a search of the first LQR candidate's gains in the rig's
    loop (:func:`.loop.tune_gains`) on the first ``tune_scenarios`` design scenarios,
    whose result joins the candidates (0: no tuned candidate);
    ``compensation``: the fraction (0 to 2; 0 off) of the fitted Coulomb friction each LQR
    candidate compensates in its voltage, in full from ``compensation_velocity`` (m/s) of
    the cart (:func:`pendulab.lqr.coulomb_compensated`; off by default: on the 40
    development rigs it raised the kept controller's truth's rate on three edge rigs, each
    refused or deployed as without it, docs/commission.md);
    ``threshold``: the least predicted
    probability of surviving the protocol 5/5 that deploys; ``seed``: every draw's."""

    threshold: float = 0.9
    scenarios: int = 24
    design_scenarios: int = 12
    seed: int = 0
    chirp_amplitude: float = 0.1
    swing_angle: float = math.radians(20.0)
    fit: tuple[str, ...] = ("B_c", "B_p", "K_t", "F_c", "l_p")
    candidates: tuple[tuple[float, float, float, float, float], ...] = DEFAULT_CANDIDATES
    recipes: tuple[str, ...] = ()     # off: see DEFAULT_CANDIDATES
    safety_filter: bool = False     # off: it changed no benchmark outcome (commission.md)
    train_episodes: int = 10_000
    cutoff_hz: float = DEFAULT_CUTOFF_HZ
    tune: int = 0
    tune_scenarios: int = 2
    compensation: float = 0.0       # off: it changed no decision on the development rigs
    compensation_velocity: float = 0.05
    runs: int = 5
    duration: float = 40.0
    taps: str = PROTOCOL_TAPS
    deploy: bool = True
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        parse_threshold(self.threshold, "threshold")
        check_integer(_WHERE, "scenarios", self.scenarios, low=20, high=10_000)
        check_integer(_WHERE, "design_scenarios", self.design_scenarios, low=1, high=10_000)
        check_seed(_WHERE, self.seed)
        check_number(_WHERE, "chirp_amplitude", self.chirp_amplitude, low=0.0, high=0.15,
                     low_open=True)
        check_number(_WHERE, "swing_angle", self.swing_angle, low=0.0, high=math.pi / 2,
                     low_open=True)
        check_integer(_WHERE, "runs", self.runs, low=1, high=100)
        check_number(_WHERE, "duration", self.duration, low=26.0, high=600.0)
        check_bool(_WHERE, "deploy", self.deploy)
        check_bool(_WHERE, "safety_filter", self.safety_filter)
        if not self.fit:
            raise out_of_range(_WHERE, "fit", "()", "one or more parameter names")
        if not self.candidates:
            raise out_of_range(_WHERE, "candidates", "()", "one or more LQR weights")
        for q in self.candidates:
            if len(q) != 5 or not all(isinstance(v, int | float) and math.isfinite(v)
                                      and v >= 0 for v in q) or q[4] <= 0:
                raise out_of_range(_WHERE, "candidates", list(q),
                                   "5 finite LQR weights each, (q_x, q_x_dot, q_alpha, "
                                   "q_alpha_dot) >= 0 and R > 0")
        for r in self.recipes:
            check_choice(_WHERE, "recipes", r, PRESETS)
        check_integer(_WHERE, "train_episodes", self.train_episodes, low=100, high=1_000_000)
        check_number(_WHERE, "cutoff_hz", self.cutoff_hz, low=1.0, high=MAX_CUTOFF_HZ)
        check_integer(_WHERE, "tune", self.tune, low=0, high=10_000)
        if 0 < self.tune < 10:
            raise out_of_range(_WHERE, "tune", self.tune, "0 (off) or 10 to 10000 evaluations")
        check_integer(_WHERE, "tune_scenarios", self.tune_scenarios, low=1,
                      high=self.design_scenarios)
        check_number(_WHERE, "compensation", self.compensation, low=0.0, high=2.0)
        check_number(_WHERE, "compensation_velocity", self.compensation_velocity, low=0.0,
                     high=1.0, low_open=True, unit="m/s")
        if self.scenarios * self.runs < 100:
            raise PendulabError(f"{_WHERE}: scenarios x runs = {self.scenarios * self.runs} "
                                "is out of range: allowed at least 100 protocol runs")
        check_choice(_WHERE, "taps", self.taps, (PROTOCOL_TAPS,))

    def replace(self, **changes: Any) -> CommissionConfig:
        return replace(self, **changes)

    def inputs(self, step: str) -> dict[str, Any]:
        """The settings ``step``'s key covers (steps after it cover theirs and its key)."""
        d = asdict(self)
        keys = {"experiments": ("chirp_amplitude", "swing_angle"),
                "identify": ("fit",),
                "design": ("candidates", "recipes", "train_episodes", "design_scenarios",
                           "seed", "runs", "duration", "taps", "safety_filter", "cutoff_hz",
                           "tune", "tune_scenarios", "compensation",
                           "compensation_velocity"),
                "certify": ("scenarios", "seed", "runs", "duration", "taps", "threshold",
                            "cutoff_hz"),
                "deploy": ("seed", "runs", "duration", "taps", "deploy", "cutoff_hz"),
                "report": ()}[step]
        return {k: d[k] for k in keys}
