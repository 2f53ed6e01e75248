"""The identification's outputs (docs/sysid.md)::

    OUT/params.toml        the fitted plant: a [params] table for --params of every command
    OUT/fit.json           estimates, intervals, correlations, identifiability, residuals,
                           the solver's record, validation errors (format pendulab.fit/1)
    OUT/fit.md             the same for people
    OUT/fit-<i>.png        measured and predicted x and alpha of log i, segment by segment
    OUT/residuals.png      the residuals of every log (mm and degrees)
    OUT/correlation.png    the fitted parameters' correlation matrix

``params.toml`` is written only for a converged fit. Every file is written atomically.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from pendulab._internal.figures import pyplot, save_figure
from pendulab._internal.io import atomic_write_text
from pendulab.errors import PendulabError
from pendulab.params import NAMES, SPECS
from pendulab.sysid.problem import EXTRAS, predict
from pendulab.sysid.run import FitResult

__all__ = ["FIT_FORMAT", "fit_document", "fit_markdown", "params_toml", "plot_correlation",
           "plot_logs", "plot_residuals", "write_fit"]

FIT_FORMAT = "pendulab.fit/1"


def _finite(value: Any, where: str) -> Any:
    """``value`` with every float checked finite (no NaN or inf enters fit.json)."""
    if isinstance(value, dict):
        return {k: _finite(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v, where) for v in value]
    if isinstance(value, float | np.floating):
        if not math.isfinite(value):
            raise PendulabError(f"identify: {where} is {value}: the fit is not usable "
                                "(a parameter without information: fix it with --fix)")
        return float(value)
    return value


def _unit(name: str) -> str:
    return EXTRAS[name].unit if name in EXTRAS else SPECS[name].unit


def _fitted_rows(res: FitResult) -> dict[str, dict[str, Any]]:
    rows = {}
    boot = res.bootstrap_sigma
    robust = res.interval_robust
    for i, (name, text, exact) in enumerate(res.combinations()):
        lo, hi = res.interval[i]
        wlo, whi = res.interval_widened[i]
        rows[name] = {
            "value": float(res.value[i]), "nominal": res.start(name),
            "unit": _unit(name), "relative_sigma": float(res.sigma[i]),
            "ci95": [float(lo), float(hi)], "ci95_widened": [float(wlo), float(whi)],
            "robust_relative_sigma": float(res.sigma_robust[i]),
            "ci95_robust": [float(v) for v in robust[i]],
            "estimates": text, "exact_combination": exact,
            "bootstrap_relative_sigma": None if boot is None else float(boot[i]),
        }
    return rows


def _named_matrix(names: tuple[str, ...], m: np.ndarray) -> dict[str, Any]:
    return {"names": list(names), "matrix": [[float(v) for v in row] for row in m]}


def fit_document(res: FitResult) -> dict[str, Any]:
    """The content of ``fit.json``."""
    an = res.analysis
    doc = {
        "format": FIT_FORMAT, "model": res.model, "converged": res.converged,
        "message": res.message, "iterations": res.iterations,
        "evaluations": res.evaluations, "cost": res.cost, "residual_variance": res.s2,
        "logs": list(res.problem.sources), "segments": res.problem.n_segments,
        "segment_samples": int(res.problem.V.shape[1]),
        "fitted": _fitted_rows(res),
        "fixed": {n: float(getattr(res.estimate, n)) for n in NAMES if n not in res.names},
        "effects": {n: {"value": float(v), "unit": EXTRAS[n].unit,
                        "description": EXTRAS[n].description, "fitted": n in res.names}
                    for n, v in res.extras.items()},
        "correlation": _named_matrix(res.names, res.correlation),
        # the scenarios of commissioning draw the fitted parameters jointly from it
        "correlation_robust": _named_matrix(res.names, res.correlation_robust),
        "identifiability": {
            "candidates": list(an.names), "singular_values": list(an.singular_values),
            "rank": an.rank, "null_space": [list(v) for v in an.null_space],
            "ties": [{"a": a, "b": b, "kappa": k, "combination": _tie_text(a, b, k)}
                     for a, b, k in an.ties],
            "relative_sigma_alone": dict(zip(an.names, an.alone, strict=True)),
            "not_separable": res.selection.absorbed, "unseen": list(res.selection.unseen),
        },
        "residuals": [vars(s) for s in res.residuals],
        "bootstrap_runs": res.bootstrap_runs,
        "validation": list(res.validation),
        "adequacy": None if res.adequacy is None else {
            "adequate": res.adequacy.adequate, "lag1": res.adequacy.lag1,
            "lag1_where": res.adequacy.lag1_where, "nrmse_fit": res.adequacy.nrmse_fit,
            "nrmse_validation": res.adequacy.nrmse_validation,
            "inflation": res.adequacy.inflation, "warnings": list(res.adequacy.warnings)},
        "flags": list(res.flags),
    }
    return _finite(doc, "fit")


def _tie_text(a: str, b: str, kappa: float) -> str:
    """``p_b p_a^kappa``: what the data see of a tied pair."""
    r = round(kappa)
    if abs(kappa - r) < 1e-3 and r in (-1, 1):
        return f"{b} / {a}" if r == -1 else f"{b} {a}"
    return f"{b} {a}^{kappa:.3g}"


def params_toml(res: FitResult) -> str:
    """``params.toml``: every parameter (the fitted ones at their estimates), with the
    intervals and the combinations as comments."""
    lines = ["# pendulab parameters fitted by `pendulab identify` (docs/sysid.md)",
             f"# model {res.model}; logs: {', '.join(res.problem.sources)}",
             "# fitted (95 % interval; what the data identify):"]
    for i, (name, text, _) in enumerate(res.combinations()):
        lo, hi = res.interval[i]
        note = "" if text == name else f"; identifies {text}"
        lines.append(f"#   {name} = {res.value[i]:.6g} [{lo:.6g}, {hi:.6g}] "
                     f"{_unit(name)}{note}")
    for n, v in res.extras.items():
        lines.append(f"# effect beyond the table (fit.json \"effects\"; not a parameter): "
                     f"{n} = {v:.6g} {EXTRAS[n].unit}, {EXTRAS[n].description}")
    lines += ["", "[params]"]
    lines += [f"{n} = {float(getattr(res.estimate, n))!r}" for n in NAMES]
    return "\n".join(lines) + "\n"


def fit_markdown(res: FitResult) -> str:
    """``fit.md``: the estimates, what is identifiable, the residuals and validation."""
    doc = fit_document(res)
    an = res.analysis
    out = [f"# Identification ({res.model} model)", "",
           f"{'Converged' if res.converged else 'NOT converged'}: {res.message} "
           f"({res.iterations} iterations). Logs: {', '.join(res.problem.sources)}; "
           f"{res.problem.n_segments} segments of {res.problem.V.shape[1]} samples.", "",
           "| parameter | estimate | 95 % interval | widened (adequacy) | nominal | "
           "rel. sigma | bootstrap | identifies |", "|---|---|---|---|---|---|---|---|"]
    for name, row in doc["fitted"].items():
        boot = row["bootstrap_relative_sigma"]
        w = row["ci95_widened"]
        out.append(f"| {name} | {row['value']:.6g} {row['unit']} | [{row['ci95'][0]:.6g}, "
                   f"{row['ci95'][1]:.6g}] | [{w[0]:.6g}, {w[1]:.6g}] | {row['nominal']:.6g} |"
                   f" {row['relative_sigma']:.2e} | {'-' if boot is None else f'{boot:.2e}'} |"
                   f" {row['estimates']} |")
    ad = res.adequacy
    if ad is not None:
        out += ["", "## Does the model explain the data?", "",
                f"Largest lag-1 autocorrelation of the residuals {ad.lag1:.3f} "
                f"({ad.lag1_where}); largest fit NRMSE {ad.nrmse_fit:.3g}; "
                + ("no validation log" if ad.nrmse_validation is None
                   else f"largest validation NRMSE {ad.nrmse_validation:.3g}")
                + f". Intervals widened {ad.inflation:.3g}x (docs/sysid.md)."]
        out += [""] + [f"- **Warning**: {w}." for w in ad.warnings] if ad.warnings else [
            "", "No warning: the residuals look like the sensors' noise."]
    if res.flags:
        out += ["", "## What in the logs the model cannot explain", "",
                *(f"- **Flagged**: {f}." for f in res.flags)]
    fixed = [f"{n} = {v:.6g} {EXTRAS[n].unit} ({EXTRAS[n].description})"
             for n, v in res.extras.items() if n not in res.names]
    if fixed:
        out += ["", "Effects beyond the table held at their values: " + "; ".join(fixed) + "."]
    out += ["", "## Identifiability", "",
            f"Candidates {', '.join(an.names)}: rank {an.rank} of {len(an.names)}. "
            "Singular values of the scaled sensitivity (relative): "
            + ", ".join(f"{v:.2e}" for v in an.singular_values) + "."]
    if an.ties:
        out += ["", "Tied pairs (the data see only the combination):", ""]
        out += [f"- {t['a']} and {t['b']}: {t['combination']}"
                for t in doc["identifiability"]["ties"]]
    if res.selection.absorbed:
        out += ["", "Left at their values (not separable from the fitted ones): "
                + ", ".join(res.selection.absorbed) + "."]
    out += ["", "## Residuals", "", "| log | channel | RMS | NRMSE | lag-1 autocorrelation |",
            "|---|---|---|---|---|"]
    out += [f"| {s.log} | {s.channel} | {s.rms:.3g} | {s.nrmse:.3g} | {s.lag1:+.2f} |"
            for s in res.residuals]
    if res.validation:
        out += ["", "## Validation (logs not fitted)", "",
                "| log | NRMSE x fitted | nominal | NRMSE alpha fitted | nominal |",
                "|---|---|---|---|---|"]
        out += [f"| {v['log']} | {v['nrmse_x_fitted']:.3g} | {v['nrmse_x_nominal']:.3g} | "
                f"{v['nrmse_alpha_fitted']:.3g} | {v['nrmse_alpha_nominal']:.3g} |"
                for v in res.validation]
    return "\n".join(out) + "\n"


def _series(res: FitResult) -> list[dict[str, np.ndarray]]:
    """Per log: sample index, measured and predicted positions, segment starts."""
    prob = res.problem
    pred = predict(prob, res.phi, res.z0)
    start = predict(prob, np.zeros_like(res.phi), res.z0)
    out = []
    for i in range(len(prob.sources)):
        seg = np.flatnonzero(prob.log == i)
        k = np.concatenate([prob.start[s] + np.flatnonzero(prob.mask[s]) for s in seg])
        meas = np.concatenate([prob.y[s][prob.mask[s] > 0] for s in seg])
        fit = np.concatenate([pred[s][prob.mask[s] > 0] for s in seg])
        nom = np.concatenate([start[s][prob.mask[s] > 0] for s in seg])
        out.append({"k": k, "meas": meas, "fit": fit, "nominal": nom,
                    "starts": prob.start[seg]})
    return out


def plot_logs(res: FitResult, out: Path) -> list[Path]:
    """``fit-<i>.png``: x and alpha of each log, measured (grey), predicted by the fitted
    model (blue) and by the starting parameters from the same initial states (dashed)."""
    plt = pyplot()
    T = res.problem.static.h * res.problem.static.substeps
    written = []
    for i, s in enumerate(_series(res)):
        fig, axes = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
        for c, (ax, label, scale) in enumerate(zip(axes, ("x [mm]", "alpha [deg]"),
                                                   (1e3, 180 / math.pi), strict=True)):
            ax.plot(s["k"] * T, s["meas"][:, c] * scale, color="0.55", lw=1.6,
                    label="measured")
            ax.plot(s["k"] * T, s["nominal"][:, c] * scale, color="tab:orange", lw=0.7,
                    ls="--", label="starting parameters")
            ax.plot(s["k"] * T, s["fit"][:, c] * scale, color="tab:blue", lw=0.8,
                    label="fitted model")
            for k0 in s["starts"][1:]:
                ax.axvline(k0 * T, color="0.85", lw=0.6, zorder=0)
            ax.set_ylabel(label)
        axes[0].legend(loc="upper right", fontsize=8)
        axes[0].set_title(f"{res.problem.sources[i]}: measured and fitted "
                          "(each segment from its own initial state)", fontsize=9)
        axes[1].set_xlabel("t [s]")
        path = out / f"fit-{i}.png"
        save_figure(fig, path)
        plt.close(fig)
        written.append(path)
    return written


def plot_residuals(res: FitResult, out: Path) -> Path:
    """``residuals.png``: prediction minus measurement, a row per log, x and alpha side by
    side; the raw residual in grey and its RMS over 0.1 s windows in colour (noise is a
    flat band, a model error a bump)."""
    plt = pyplot()
    T = res.problem.static.h * res.problem.static.substeps
    series = _series(res)
    fig, axes = plt.subplots(len(series), 2, figsize=(10, 1.0 + 1.6 * len(series)),
                             sharex=True, squeeze=False)
    window = max(1, round(0.1 / T))
    for i, s in enumerate(series):
        for c, (label, scale) in enumerate((("x [mm]", 1e3), ("alpha [deg]", 180 / math.pi))):
            ax, e = axes[i, c], (s["fit"][:, c] - s["meas"][:, c]) * scale
            rms = np.sqrt(np.convolve(e**2, np.ones(window) / window, mode="same"))
            ax.plot(s["k"] * T, e, color="0.75", lw=0.3)
            ax.plot(s["k"] * T, rms, color="tab:blue", lw=0.9)
            ax.set_ylabel(label, fontsize=8)
            ax.set_title(f"{Path(res.problem.sources[i]).name}: RMS {np.std(e):.3g}",
                         fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle("residuals (prediction - measurement); blue: RMS over 0.1 s", fontsize=9)
    path = out / "residuals.png"
    save_figure(fig, path)
    plt.close(fig)
    return path


def plot_correlation(res: FitResult, out: Path) -> Path:
    """``correlation.png``: the fitted parameters' correlation, each cell labelled."""
    plt = pyplot()
    corr, names = res.correlation, res.names
    n = len(names)
    fig, ax = plt.subplots(figsize=(1.0 + 0.8 * n, 0.8 + 0.7 * n))
    im = ax.imshow(corr, vmin=-1, vmax=1, cmap="RdBu_r")
    for i in range(n):
        for j in range(n):
            ax.text(j, i, f"{corr[i, j]:+.2f}", ha="center", va="center", fontsize=8,
                    color="white" if abs(corr[i, j]) > 0.6 else "black")
    ax.set_xticks(range(n), names)
    ax.set_yticks(range(n), names)
    ax.set_title("correlation of the fitted parameters", fontsize=9)
    fig.colorbar(im, ax=ax, shrink=0.8)
    path = out / "correlation.png"
    save_figure(fig, path)
    plt.close(fig)
    return path


def write_fit(res: FitResult, out: str | Path, *, plots: bool = True) -> list[Path]:
    """Write every output into ``out`` (created); ``params.toml`` only if converged."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise PendulabError(f"identify: --out {out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    written = []
    doc = fit_document(res)
    for name, text in (("fit.json", json.dumps(doc, indent=1, allow_nan=False) + "\n"),
                       ("fit.md", fit_markdown(res))):
        atomic_write_text(out / name, text)
        written.append(out / name)
    if res.converged:
        atomic_write_text(out / "params.toml", params_toml(res))
        written.append(out / "params.toml")
    else:  # a folder reused after a good fit must not keep that fit's plant
        (out / "params.toml").unlink(missing_ok=True)
    if plots:
        written += plot_logs(res, out)
        written += [plot_residuals(res, out), plot_correlation(res, out)]
    return written
