"""The errata figure: the paper's lab model as printed beside the corrected
(Lagrangian-consistent) one, on the study's plant, and how far their trajectories part
(``ERRATA.md``)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from pendulab._internal.figures import pyplot, save_figure
from pendulab.controllers import Policy, zero
from pendulab.simulation import simulate
from pendulab.study.report.plant import plant_params

__all__ = ["errata_cases", "errata_comparison"]

#: The two lab models compared, with their line style and legend label.
_MODELS = {"lab": ("-", "corrected (Lagrangian)"), "lab-as-printed": ("--", "as printed")}


def errata_cases(run_dir: Path, results: Mapping[str, Any]) -> list[tuple[Any, ...]]:
    """``(title, controller, z0, seconds)``: uncontrolled from 0.1 rad, and the first
    lab-trained controller of the run (if any) from the figure's start."""
    pols = results["train"]["models"]["lab"]["policies"]
    lab_pol = Policy.load(run_dir / next(iter(pols.values()))) if pols else None
    cases: list[tuple[Any, ...]] = [("uncontrolled, alpha0 = 0.1 rad", zero(),
                                     (0.0, 0.0, 0.1, 0.0), 1.5)]
    if lab_pol is not None:
        cases.append(("lab-trained controller, alpha0 = 0.05 rad", lab_pol,
                      (0.0, 0.0, 0.05, 0.0), 10.0))
    return cases


def errata_comparison(run_dir: Path, out_png: Path, results: Mapping[str, Any]
                      ) -> dict[str, Any]:
    """The printed and the corrected lab model side by side: uncontrolled from 0.1 rad,
    and under the first lab-trained controller from the figure's start.

    Returns
    -------
    dict
        Case title -> ``max_abs_dx`` [m] and ``max_abs_dalpha`` [rad], the largest
        differences between the two models' trajectories; the figure goes to ``out_png``.
    """
    cases = errata_cases(run_dir, results)
    p = plant_params(results)
    plt = pyplot()
    fig, axes = plt.subplots(2, len(cases), figsize=(6 * len(cases), 6), squeeze=False,
                             sharex="col")
    diffs = {}
    for j, (title, ctrl, z0, T) in enumerate(cases):
        trajs = {m: simulate(m, ctrl, z0, T, p, check_finite=False) for m in _MODELS}
        for m, tr in trajs.items():
            style, label = _MODELS[m]
            axes[0, j].plot(tr.t, tr.z[:, 0], style, label=label)
            axes[1, j].plot(tr.t, tr.z[:, 2], style, label=label)
        a, b = (np.asarray(trajs[m].z) for m in _MODELS)
        diff = np.abs(a - b)
        diffs[title] = {"max_abs_dx": float(np.nanmax(diff[:, 0])),
                        "max_abs_dalpha": float(np.nanmax(diff[:, 2]))}
        axes[0, j].set_title(title)
        axes[0, j].set_ylabel("x [m]")
        axes[1, j].set_ylabel("alpha [rad]")
        axes[1, j].set_xlabel("t [s]")
        for ax in axes[:, j]:
            ax.grid(alpha=0.3)
        axes[0, j].legend()
    fig.suptitle("The lab model as printed vs. corrected (ERRATA.md)")
    fig.tight_layout()
    save_figure(fig, out_png)
    plt.close(fig)
    return diffs
