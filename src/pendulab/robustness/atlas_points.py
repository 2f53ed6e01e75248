"""Where an atlas point runs: its configuration, and the plant that evaluates it.

A point is ``(controller index, knob, value)`` (:mod:`pendulab.robustness.knobs`).
:func:`imperfection_config` turns an imperfection's value into the virtual lab's
configuration (and the extra tap it asks for); :class:`PointRunner` evaluates many
points at once, each on its success definition's plant
(:mod:`pendulab.robustness.atlas_runs`): the paper's criterion on the evaluation's
simulation for parameter knobs (``success = "criterion"``), the virtual lab for
everything else. A runner holds the draws every point shares (the starts, the lab's
true parameters and noise keys), which come from ``(runs, seed)`` alone, so two runners
of the same study (in this process, or in two workers) evaluate a point the same way.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import numpy as np

from pendulab.controllers import Policy
from pendulab.errors import PendulabError
from pendulab.evaluate.core import DEFAULT_BOX, eval_settings, initial_states
from pendulab.params import Params
from pendulab.robustness.atlas_runs import (
    criterion_successes,
    lab_base,
    lab_point,
    lab_successes,
    peak_window,
)
from pendulab.robustness.knobs import Knob
from pendulab.virtual_lab.config import CART_COUNT, PENDULUM_COUNT, LabConfig
from pendulab.virtual_lab.draws import initial_states as lab_initial_states

__all__ = ["PointRunner", "imperfection_config"]


def imperfection_config(cfg: LabConfig, knob: Knob, value: float) -> tuple[LabConfig, float]:
    """``cfg`` with one imperfection at ``value``, and the extra tap (deg) it asks for."""
    src = f"atlas {knob.label}={value:g}"
    name = knob.name
    if name == "delay":
        return cfg.replace(src, loop={"delay": int(value)}), 0.0
    if name == "cutoff":
        return cfg.replace(src, sensors={"velocity": "filter", "filter_cutoff_hz": value}), 0.0
    if name in ("encoder", "noise"):
        keys = ("x_resolution", "alpha_resolution") if name == "encoder" else (
            "x_noise", "alpha_noise")
        return cfg.replace(src, sensors={keys[0]: value * CART_COUNT,
                                         keys[1]: value * PENDULUM_COUNT}), 0.0
    if name == "friction":
        return cfg.replace(src, plant={"coulomb_friction": value}), 0.0
    if name == "dac":
        return cfg.replace(src, actuator={"dac_resolution": value}), 0.0
    if name == "rate":  # the run: the whole periods that fit in the duration (and history)
        T = int(value) * cfg.plant.h
        pr = cfg.protocol
        return cfg.replace(src, loop={"rate": 1.0 / T}, protocol={
            "duration": max(1, math.floor(pr.duration / T + 1e-9)) * T,
            "history": math.floor(pr.history / T + 1e-9) * T}), 0.0
    if name == "tap":
        return cfg, value
    raise PendulabError(f"atlas: {knob.label} is not an imperfection")


class PointRunner:
    """Evaluates (controller, knob, value) points, batched by plant."""

    def __init__(self, controllers: list[Policy], cfg: LabConfig, nominal: Params,
                 runs: int, seed: int, success: str) -> None:
        self.controllers, self.nominal, self.success = controllers, nominal, success
        self.settings = eval_settings(episodes=runs, seed=seed, params=nominal)
        self.z0 = initial_states(runs, DEFAULT_BOX, seed)
        s = self.settings
        pcfg = cfg.replace("atlas", protocol={"runs": runs, "seed": seed})
        if success == "criterion":
            ccfg = cfg.replace("atlas", protocol={"runs": runs, "seed": seed, "taps": (),
                                                  "duration": s.duration},
                               safety={"watchdog": True, "x_limit": s.x_bound,
                                       "alpha_limit": s.alpha_bound})
            self.lab = lab_base(ccfg, nominal, self.z0, controllers)
        else:
            self.lab = lab_base(pcfg, nominal, lab_initial_states(pcfg), controllers)
        self.protocol = lab_base(pcfg, nominal, lab_initial_states(pcfg), controllers)
        self.widths: dict = {}

    def __call__(self, points: list[tuple[int, Knob | None, float]],
                 base: Any = None, peaks: dict | None = None) -> np.ndarray:
        """Successes per point; ``knob=None``: the nominal point of the knob's plant.
        ``peaks`` (lab points only): filled with ``(controller, value) -> `` the largest
        true ``alpha`` (rad) of any run in the extra tap's window
        (:func:`~pendulab.robustness.atlas_runs.peak_window`)."""
        base = base or self.lab
        out = np.zeros(len(points), dtype=np.int64)
        crit, lab = [], []
        for j, (ci, knob, value) in enumerate(points):
            if (self.success == "criterion" and base is self.lab and knob is not None
                    and knob.kind == "parameter"):
                crit.append((j, (ci, {knob.name: value})))
            elif knob is None or knob.kind == "parameter":
                deltas = {} if knob is None else {knob.name: value}
                lab.append((j, lab_point(base, ci, deltas=deltas)))
            else:
                cfg, tap = imperfection_config(base.config, knob, value)
                lab.append((j, lab_point(base, ci, cfg, tap_deg=tap)))
        if crit:
            k, _ = criterion_successes(self.controllers, self.nominal, self.z0,
                                       self.settings, [c for _, c in crit],
                                       widths=self.widths)
            out[[j for j, _ in crit]] = k
        if lab and peaks is not None:
            res = lab_successes(base, [p for _, p in lab], self.widths,
                                window=peak_window(base.config))
            out[[j for j, _ in lab]] = res[:, 0].astype(np.int64)
            for (j, _), peak in zip(lab, res[:, 1], strict=True):
                peaks[(points[j][0], points[j][2])] = float(peak)
        elif lab:
            out[[j for j, _ in lab]] = lab_successes(base, [p for _, p in lab],
                                                     self.widths)
        return out

    def reserve(self, knobs: list[Knob]) -> None:
        """Size the batched calls for the first (largest) iteration, so that the nominal
        and later, smaller calls reuse their compilations."""
        n = len(self.controllers)
        n_par = sum(k.kind == "parameter" for k in knobs)
        if self.success == "criterion":
            for ci in range(n):
                self.widths[(ci, len(self.z0))] = max(n_par, 1)
        traced = n_par * (self.success == "protocol") + sum(
            k.kind == "imperfection" and k.name not in ("delay", "rate") for k in knobs)
        s = lab_point(self.lab, 0).static
        n_dev = len(jax.local_devices())
        for ci in range(n):
            self.widths[(s, (ci,))] = n_dev * math.ceil(max(traced, 1) / n_dev)

    def nominal_successes(self) -> list[dict[str, int]]:
        """Per controller, successes with no change: ``parameter`` and ``imperfection``
        plants (the same in protocol mode)."""
        n = len(self.controllers)
        lab = self([(ci, None, 0.0) for ci in range(n)])
        if self.success == "protocol":
            return [{"parameter": int(k), "imperfection": int(k)} for k in lab]
        k, _ = criterion_successes(self.controllers, self.nominal, self.z0, self.settings,
                                   [(ci, {}) for ci in range(n)], widths=self.widths)
        return [{"parameter": int(a), "imperfection": int(b)} for a, b in zip(k, lab,
                                                                              strict=True)]
