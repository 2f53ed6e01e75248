"""The outputs of ``pendulab margins``: ``margins.json``, ``margins.csv`` (one row per
controller and loop variant), ``margins.md`` and one Bode/Nyquist PNG per row."""

from __future__ import annotations

import csv
import io
import json
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pendulab._internal.io import atomic_write_text
from pendulab._internal.lock import RunLock
from pendulab.robustness.margins_study import ControllerMargins

__all__ = ["CSV_COLUMNS", "figure_name", "row", "table_lines", "write_margins"]

CSV_COLUMNS = (
    "controller", "variant", "T_s", "loop_delay_samples", "stable", "V0", "relu_kink",
    "k_low", "k_high", "gm_low_db", "gm_high_db", "w_low", "w_high", "pm_deg", "w_gc",
    "delay_margin_s", "delay_margin_samples", "w_dm", "disk_alpha", "disk_gain_low",
    "disk_gain_high", "disk_phase_deg", "w_disk", "checks_passed", "checks_failed",
    "control_gm", "control_pm_deg",
)


def row(r: ControllerMargins) -> dict[str, Any]:
    """The CSV/JSON row of one controller and variant (floats; inf/nan as such)."""
    m = r.margins
    failed = [k for k, ok in m.checks.items() if not ok]
    lo_db, hi_db = m.gm_db
    return {
        "controller": r.name, "variant": m.variant,
        "T_s": m.dt if m.dt is not None else 0.0, "loop_delay_samples": m.delay,
        "stable": m.stable, "V0": r.linearization.V0, "relu_kink": r.linearization.kink,
        "k_low": m.k_low, "k_high": m.k_high, "gm_low_db": lo_db, "gm_high_db": hi_db,
        "w_low": m.w_low, "w_high": m.w_high, "pm_deg": m.pm_deg, "w_gc": m.w_gc,
        "delay_margin_s": m.delay_s, "delay_margin_samples": m.delay_samples, "w_dm": m.w_dm,
        "disk_alpha": m.disk_alpha, "disk_gain_low": m.disk_gain[0],
        "disk_gain_high": m.disk_gain[1], "disk_phase_deg": m.disk_phase_deg,
        "w_disk": m.w_disk, "checks_passed": len(m.checks) - len(failed),
        "checks_failed": " ".join(failed),
        "control_gm": m.control.get("gm", math.nan),
        "control_pm_deg": m.control.get("pm_deg", math.nan),
    }


def figure_name(r: ControllerMargins) -> str:
    """``margins-<controller>-<variant>.png`` with unsafe characters replaced."""
    safe = re.sub(r"[^A-Za-z0-9_.+-]", "_", f"{r.name}-{r.margins.variant}")
    return f"margins-{safe}.png"


def _json_value(v: Any) -> Any:
    """Plain JSON: inf/nan as strings, NumPy scalars as Python numbers."""
    if isinstance(v, dict):
        return {k: _json_value(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_json_value(x) for x in v]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return v


def _fmt(v: Any, digits: int = 4) -> str:
    if isinstance(v, float):
        return "inf" if v == math.inf else ("-" if math.isnan(v) else f"{v:.{digits}g}")
    return str(v)


def table_lines(results: Sequence[ControllerMargins]) -> list[str]:
    """A short fixed-width table: controller, variant, gain range, PM, delay, disk."""
    head = (f"{'controller':16s} {'variant':26s} {'gain range':>18s} {'PM deg':>7s} "
            f"{'delay ms':>9s} {'samples':>8s} {'disk a':>7s}  checks")
    lines = [head]
    for r in results:
        m = r.margins
        rng = f"({_fmt(m.k_low, 3)}, {_fmt(m.k_high, 3)})" if m.stable else "unstable"
        fails = [k for k, ok in m.checks.items() if not ok]
        verdict = f"all {len(m.checks)} ok" if not fails else "FAILED " + " ".join(fails)
        lines.append(f"{r.name:16s} {m.variant:26s} {rng:>18s} {_fmt(m.pm_deg, 3):>7s} "
                     f"{_fmt(1e3 * m.delay_s, 3):>9s} {_fmt(m.delay_samples, 3):>8s} "
                     f"{_fmt(m.disk_alpha, 3):>7s}  {verdict}")
    return lines


def _markdown(results: Sequence[ControllerMargins], meta: dict[str, Any]) -> str:
    cols = ("controller", "variant", "k_low", "k_high", "gm_low_db", "gm_high_db", "pm_deg",
            "w_gc", "delay_margin_s", "delay_margin_samples", "disk_alpha", "disk_gain_low",
            "disk_gain_high", "disk_phase_deg", "checks_failed")
    out = ["# Linear stability margins at upright", "",
           "Loop broken at the plant input (the voltage), L = -K_pol (sI - A)^-1 B; the "
           "closed loop A + k B K_pol is stable exactly for k in (k_low, k_high). Frequencies "
           "in rad/s. Every margin is checked on the closed loop's eigenvalues "
           "(docs/robustness.md).", "",
           *(f"- {k}: {v}" for k, v in meta.items()), "",
           "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in results:
        d = row(r)
        out.append("| " + " | ".join(_fmt(d[c]) if d[c] != "" else "none" for c in cols)
                   + " |")
    kinks = sorted({r.name for r in results if r.linearization.kink})
    if kinks:
        out += ["", f"The origin sits on a ReLU kink for: {', '.join(kinks)} (one-sided "
                "Jacobians; the margins use their mean)."]
    out += ["", *(f"![{r.name} {r.margins.variant}]({figure_name(r)})" for r in results), ""]
    return "\n".join(out)


def write_margins(results: Sequence[ControllerMargins], out: str | Path,
                  meta: dict[str, Any] | None = None, *, plots: bool = True) -> list[Path]:
    """Write margins.json, margins.csv, margins.md and the figures into ``out`` (locked
    while it writes); returns the paths written."""
    from pendulab.robustness.margins_plot import plot_margins

    out, meta = Path(out), dict(meta or {})
    written = []
    with RunLock(out, "margins run"):
        rows = [row(r) for r in results]
        doc = {"meta": meta, "rows": rows,
               "details": [{"controller": r.name, "K_pol": r.linearization.K.tolist(),
                            "K_plus": r.linearization.K_plus.tolist(),
                            "K_minus": r.linearization.K_minus.tolist(),
                            "kink_units": [list(u) for u in r.linearization.kink_units],
                            **r.margins.to_dict()} for r in results]}
        atomic_write_text(out / "margins.json", json.dumps(_json_value(doc), indent=1) + "\n")
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
        atomic_write_text(out / "margins.csv", buf.getvalue())
        atomic_write_text(out / "margins.md", _markdown(results, meta))
        written += [out / "margins.json", out / "margins.csv", out / "margins.md"]
        if plots:
            for r in results:
                if r.margins.stable:
                    plot_margins(r, out / figure_name(r))
                    written.append(out / figure_name(r))
    return written
