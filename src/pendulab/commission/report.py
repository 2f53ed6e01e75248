"""``commission.html``: every step of a commissioning with its figures, the fitted plant,
the controller's margins, the prediction and the outcome, side by side.

The page links the PNGs the steps drew (the fit's, the deployment's runs) and the one
this module draws, ``6-report/scenarios.png`` (each certification scenario's largest cart
excursion, by outcome). It is plain HTML with no script or external resource, so it opens
from the folder on any machine.
"""

from __future__ import annotations

import html
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from pendulab._internal.figures import pyplot, save_figure
from pendulab._internal.io import atomic_write_text
from pendulab._internal.version import VERSION
from pendulab.commission.config import CommissionConfig

__all__ = ["REPORT", "plot_scenarios", "write_report"]

#: The report's file name in the commissioning's folder.
REPORT = "commission.html"

_STYLE = """body{font-family:system-ui,sans-serif;max-width:60em;margin:2em auto;padding:0 1em;
color:#222}table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;
padding:.2em .6em;text-align:right}th{background:#f3f3f3}td:first-child{text-align:left}
.verdict{padding:.8em 1em;border-radius:.4em;font-size:1.1em}.ok{background:#e6f4ea}
.no{background:#fdecea}.warn{background:#fff4e5;padding:.4em .8em}img{max-width:100%}"""


def _e(value: Any) -> str:
    return html.escape(str(value))


def _num(value: Any, spec: str = ".4g") -> str:
    return "n/a" if value is None else format(float(value), spec)


def _table(head: list[str], rows: list[list[Any]]) -> str:
    th = "".join(f"<th>{_e(h)}</th>" for h in head)
    body = "".join("<tr>" + "".join(f"<td>{_e(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{th}</tr>{body}</table>"


def _img(out: Path, rel: str, alt: str) -> str:
    return f'<p><img src="{_e(rel)}" alt="{_e(alt)}"></p>' if (out / rel).is_file() else ""


def plot_scenarios(per_scenario: list[Mapping[str, Any]], runs: int, x_limit: float,
                   path: Path) -> Path:
    """Each certification scenario's largest cart excursion, by how many runs survived."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 3.2))
    x = np.array([r["max_abs_x"] for r in per_scenario])
    ok = np.array([r["survived"] == runs for r in per_scenario])
    idx = np.arange(1, len(x) + 1)
    ax.bar(idx[ok], x[ok], color="tab:green", label=f"{runs}/{runs} survived")
    ax.bar(idx[~ok], x[~ok], color="tab:red", label="a run failed")
    ax.axhline(x_limit, color="k", ls="--", lw=0.9, label="cart watchdog")
    ax.set_xlabel("certification scenario")
    ax.set_ylabel("largest |x| of its runs [m]")
    ax.legend(loc="lower right", fontsize=8, framealpha=0.95)
    ax.set_ylim(0, 1.25 * max(x_limit, float(x.max(initial=0.0))))
    save_figure(fig, path)
    plt.close(fig)
    return path


def _verdict(results: Mapping[str, Mapping[str, Any]]) -> str:
    cert, dep = results.get("certify", {}), results.get("deploy", {})
    pred = (f"predicted P(5/5) = {_num(cert.get('p_hat'), '.2f')} "
            f"[{_num(cert.get('ci95', [None, None])[0], '.2f')}, "
            f"{_num(cert.get('ci95', [None, None])[1], '.2f')}]")
    if not dep.get("deployed"):
        return (f'<p class="verdict no"><b>Not deployed.</b> {_e(pred)}. '
                f'{_e(dep.get("why", ""))}</p>')
    right = bool(dep.get("first_time_right"))
    words = "first time right" if right else "not first time right"
    return (f'<p class="verdict {"ok" if right else "no"}"><b>Deployed: survived '
            f'{dep["survived"]}/{dep["runs"]}</b> ({words}); {_e(pred)}.</p>')


def _fit_section(out: Path, results: Mapping[str, Any]) -> str:
    import json

    ident = results["identify"]
    folder = out / ident["folder"]
    path = folder / "fit.json"
    doc = json.loads(path.read_text()) if path.is_file() else {"fitted": {}}
    rows = []
    for name, r in doc["fitted"].items():
        cells = [name, _num(r["value"]), _num(r["nominal"]), r["unit"]]
        for key in ("ci95", "ci95_robust", "ci95_widened"):
            v = r.get(key)
            cells.append("" if v is None else f"[{_num(v[0])}, {_num(v[1])}]")
        rows.append(cells)
    dropped = [f"{d['name']} is not fitted (fixed at its nominal value, drawn from the "
               f"plausible box): {d['why']}" for d in ident.get("dropped", [])]
    zero = ident.get("pendulum_zero") or {}
    said = dropped + ([zero["warning"]] if zero.get("warning") else []) + \
        (doc.get("adequacy") or {}).get("warnings", [])
    warn = "".join(f'<p class="warn">{_e(w)}</p>' for w in said)
    if zero.get("measured"):
        warn += (f"<p>The pendulum encoder's zero error (the free swing's centre): "
                 f"{zero['counts']:+.2f} counts (standard error {zero['se_counts']:.3f}); "
                 "reported, not corrected for.</p>")
    figs = "".join(_img(out, f"{folder.name}/{p.name}", p.stem)
                   for p in sorted(folder.glob("*.png")))
    if not ident.get("converged", True):
        warn = f'<p class="warn">{_e(ident["why"])}</p>' + warn
    return ("<h2>2. Identification</h2>" + _table(
        ["parameter", "fitted", "nominal", "unit", "95 %", "95 % robust (the scenarios')",
         "95 % widened"], rows) + warn + figs)


def _design_section(results: Mapping[str, Any], runs: int) -> str:
    des = results["design"]
    head = "<h2>3. Design</h2>"
    if "skipped" in des and not des.get("candidates"):
        return head + f"<p>Skipped: {_e(des['skipped'])}.</p>"
    rows = []
    for k, c in enumerate(des["candidates"]):
        m = c.get("margins") or {}
        if c.get("feasible"):
            judged = f"{c['passed']}/{c['scenarios']}"
        elif m:
            judged = "too little margin"
        else:
            judged = c.get("how", "not made")
        rows.append([c.get("name", f"LQR Q={c.get('Q')}, R={c.get('R')}"),
                     "yes" if k == des.get("chosen") else "", _num(m.get("disk_alpha"), ".3g"),
                     judged, _num(c.get("median_max_abs_x"), ".3f")])
    note = f"<p>{_e(des['skipped'])}.</p>" if "skipped" in des else ""
    return (head + "<p>Candidates: LQR weights designed on the fitted plant (compensating "
            "the fitted Coulomb friction in the voltage where asked, --compensation; its "
            "margins are the LQR's), the first "
            "one's gains tuned in the rig's loop where asked (--tune), and the "
            "training recipes' controllers trained on it with the fit's uncertainty "
            "randomized; those with a disk margin of at least 0.2 in the rig's loop run "
            f"through the protocol ({runs} runs) on the same design scenarios drawn from the "
            "fit.</p>"
            + _table(["candidate", "chosen", "disk margin", f"scenarios {runs}/{runs}",
                      "median max |x| [m]"], rows) + note)


def _certify_section(out: Path, results: Mapping[str, Any]) -> str:
    c = results["certify"]
    if c.get("p_hat") is None:
        return ("<h2>4. Certification</h2><p>Not certified: "
                + _e("; ".join(c["reasons"])) + ".</p>")
    m = c["margins"]
    delay_ms = None if m["delay_s"] is None else 1e3 * m["delay_s"]
    rows = [["gain margin (low, high)",
             f"{_num(m['k_low'], '.3g')}, {_num(m['k_high'], '.3g')}"],
            ["phase margin [deg]", _num(m["pm_deg"], ".3g")],
            ["delay margin [ms]", _num(delay_ms, ".3g")],
            ["disk margin alpha", _num(m["disk_alpha"], ".3g")]]
    reasons = "".join(f"<li>{_e(r)}</li>" for r in c["reasons"])
    return ("<h2>4. Certification</h2>"
            f"<p>Loop: {_e(m['loop'])} on the fitted plant"
            + (f", velocity filter {m['cutoff_hz']:g} Hz (deployed with it)"
               if m.get("cutoff_hz") is not None else "") + ".</p>"
            + _table(["margin", "value"], rows)
            + _tap_bound(c.get("tap_bound"))
            + f"<p>Protocol on {c['scenarios']} fresh scenarios ({c['runs']} runs): "
            f"{c['passed']} survived 5/5, P(5/5) = {c['p_hat']:.2f} "
            f"[{c['ci95'][0]:.2f}, {c['ci95'][1]:.2f}] (95 % Clopper-Pearson); runs survived "
            f"{c['runs_survived']}/{c['runs']} [{c['run_ci95'][0]:.3f}, {c['run_ci95'][1]:.3f}]. "
            f"Threshold {c['threshold']:.2f}.</p>"
            + (f"<ul>{reasons}</ul>" if reasons else "<p>Deployable.</p>")
            + _img(out, "6-report/scenarios.png", "certification scenarios"))


def _tap_bound(b: Mapping[str, Any] | None) -> str:
    """The tap bound on the fitted plant beside the LQR family's measured reach (absent
    from the results of a version before it: nothing)."""
    if not b:
        return ""
    lo, hi = b["lqr_reach_m"]
    if b["travel_m"] is None:
        return (f"<p>Tap bound on the fitted plant: no voltage sequence recovers the "
                f"protocol's {b['tap_deg']:g} deg tap inside {b['x_limit']:g} m.</p>")
    t = b["travel_m"]
    verdict = ("within the LQR family's reach" if t <= lo else "beyond the LQR family's "
               "reach" if t >= hi else "at the edge of the LQR family's reach")
    return (f"<p>Tap bound on the fitted plant: any controller needs at least {t:.3f} m of "
            f"cart travel to recover the protocol's {b['tap_deg']:g} deg tap (the watchdog "
            f"at {b['x_limit']:g} m): {verdict} (an LQR candidate on a rig's true "
            f"parameters survived every rig measured up to {lo:g} m and none from "
            f"{hi:g} m{_at(b.get('lqr_reach_cutoff_hz'))}; docs/commission.md).</p>")


def _at(cutoff_hz: float | None) -> str:
    """The filter the reach was measured with (none in results before stop 42: the
    10 Hz of then)."""
    return f", with a {10.0 if cutoff_hz is None else cutoff_hz:g} Hz velocity filter"


def _deploy_section(out: Path, results: Mapping[str, Any]) -> str:
    d = results["deploy"]
    if not d.get("deployed"):
        return f"<h2>5. Deployment</h2><p>Not deployed: {_e(d.get('why', ''))}</p>"
    folder = results["deploy"]["folder"]
    fails = ", ".join(d["failures"]) or "none"
    return (f"<h2>5. Deployment</h2><p>Survived {d['survived']}/{d['runs']}; failures: "
            f"{_e(fails)}.</p>" + _img(out, f"{folder}/commissioned/runs.png", "runs"))


def write_report(out: Path, results: Mapping[str, Mapping[str, Any]],
                 config: CommissionConfig, board: str) -> Path:
    """Write ``out/commission.html`` (and its figure) from the steps' results."""
    cert = results["certify"]
    if cert["per_scenario"]:
        plot_scenarios(cert["per_scenario"], config.runs, 0.3,
                       out / "6-report" / "scenarios.png")
    exp = results["experiments"]
    logs = _table(["log", "signal", "role"],
                  [[e["file"], e["signal"], e["role"]] for e in exp["logs"]])
    body = "".join([
        f"<h1>Commissioning of {_e(board)}</h1>",
        f"<p>pendulab {_e(VERSION)}; seed {config.seed}; threshold {config.threshold}.</p>",
        _verdict(results),
        "<h2>1. Experiments</h2><p>Hanging, the cart position-controlled.</p>", logs,
        _fit_section(out, results), _design_section(results, config.runs),
        _certify_section(out, results), _deploy_section(out, results)])
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>pendulab commission"
            f"</title><style>{_STYLE}</style></head><body>{body}</body></html>\n")
    path = out / REPORT
    atomic_write_text(path, page)
    return path
