"""Virtual-lab outputs: per-run CSVs, the summary table, the appendix-style figures, sweeps.

:func:`write_report` writes, for results of :func:`pendulab.virtual_lab.lab.run_protocol`::

    OUT/config.toml                 the configuration that ran (reload it with --preset)
    OUT/summary.csv, summary.md     one row per controller and run; per-controller totals
    OUT/<controller>/run-<i>.csv    pendulab.log/1: measured, V, estimates, V_cmd, true state
    OUT/truth.toml                  a hidden rig's true parameters, only with reveal
    OUT/<controller>/runs.png       x and alpha against time, one row per run
    OUT/<controller>/overlay.png    all runs overlaid (the paper's appendix figures)

:func:`write_experiment` writes, for an identification experiment
(:func:`pendulab.virtual_lab.excite.run_experiment`)::

    OUT/<signal>-<mounting>-<i>.csv           one pendulab.log/1 log per run
    OUT/<signal>-<mounting>-truth.toml        the runs' true parameters ([params];
                                              ...-truth-<i>.toml per run where they
                                              differ; a hidden rig's only with reveal)
    OUT/<signal>-<mounting>-config.toml       the configuration that ran

(each named by its experiment: a chirp and a free swing share a folder).

A hidden rig (``unknown:SEED``, :mod:`pendulab.virtual_lab.unknown`) keeps its secret in
every file unless ``reveal``: ``config.toml`` names it and what the user changed, the run
logs have no true-state columns, and no truth file is written. With ``reveal`` the
``config.toml`` is the rig in full (every effect) and ``truth.toml`` its parameters.

:func:`write_sweep` writes, for a :class:`~pendulab.virtual_lab.sweeps.SweepResult`,
``sweep-<knob>.csv`` and ``sweep-<knob>.png`` (survival rate against the swept value, one
line per controller, 95 % Clopper-Pearson bars). Every file is written atomically
(:mod:`pendulab._internal.io`). NaN in a table means "does not apply" (for instance the
recovery time of a tap the pendulum did not recover from) and is spelled out in the
markdown.
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from pendulab._internal.io import atomic_write_text
from pendulab.errors import PendulabError
from pendulab.runlog import EXTRA_COLUMNS, format_log
from pendulab.virtual_lab.config import LabConfig, Tap
from pendulab.virtual_lab.figures import plot_overlay, plot_runs
from pendulab.virtual_lab.lab import LabRun
from pendulab.virtual_lab.metrics import FALLEN, REASONS, UPRIGHT
from pendulab.virtual_lab.sweeps import SweepResult, knob_label

__all__ = [
    "RUN_COLUMNS", "plot_overlay", "plot_runs", "plot_sweep", "run_csv", "slug", "summary_columns",
    "summary_csv", "summary_markdown", "sweep_csv", "write_experiment", "write_report",
    "write_sweep", "write_truth",
]

#: Columns of a run CSV (a ``pendulab.log/1`` file), in order (SI units; angles in rad;
#: volts): measured positions, applied voltage, estimated velocities, the controller's
#: output before the delay, the true state, and (in runs with taps only) the mark of each
#: tap's sample.
RUN_COLUMNS: tuple[str, ...] = ("t", "x", "alpha", "V", "x_dot", "alpha_dot",
                                *(c for c in EXTRA_COLUMNS if c in ("V_cmd", "mark") or
                                  c.startswith("true_")))


def slug(name: str) -> str:
    """A file-name-safe version of a controller name."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._") or "controller"


def run_csv(res: LabRun, i: int, reveal: bool = False) -> str:
    """Run ``i`` as a ``pendulab.log/1`` file (:meth:`LabRun.log
    <pendulab.virtual_lab.lab.LabRun.log>`, :func:`pendulab.runlog.format_log`), rows up
    to and including the sample where it stopped: :func:`pendulab.runlog.read_log` reads
    it back exactly."""
    return format_log(res.log(i, reveal))


def summary_columns(n_taps: int, hanging: bool = False) -> list[str]:
    """The header of ``summary.csv`` for ``n_taps`` taps (and, from hanging, the
    swing-up's time to upright, falls and recoveries)."""
    cols = ["controller", "run", "survived", "fail_time", "reason", "rms_x", "max_abs_x",
            "max_abs_alpha", "rms_voltage", "voltage_tv_per_s", "saturated_fraction"]
    for j in range(1, n_taps + 1):
        cols += [f"tap{j}_kick", f"tap{j}_peak", f"tap{j}_recovery", f"tap{j}_swing_back"]
    return cols + (["t_upright", "falls", "recoveries"] if hanging else [])


def summary_csv(results: Mapping[str, LabRun]) -> str:
    """One row per controller and run; tap columns: alpha_dot jump (rad/s), peak signed
    deflection (rad) and recovery time (s) of each tap."""
    pr = next(iter(results.values())).config.protocol
    hanging = pr.start == "hanging"
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(summary_columns(len(pr.taps), hanging))
    for name, res in results.items():
        for m in res.metrics:
            row = [name, m.run, int(m.survived), f"{m.fail_time:.6g}", m.reason,
                   *(f"{v:.6g}" for v in (m.rms_x, m.max_abs_x, m.max_abs_alpha,
                                          m.rms_voltage, m.voltage_tv_per_s,
                                          m.saturated_fraction))]
            for kick, peak, rec, back in zip(res.kicks, m.tap_peaks, m.tap_recoveries,
                                             m.tap_swing_backs, strict=True):
                row += [f"{kick:.6g}", f"{peak:.6g}", f"{rec:.6g}", f"{back:.6g}"]
            if hanging:
                row += [f"{m.t_upright:.6g}", m.falls, m.recoveries]
            w.writerow(row)
    return buf.getvalue()


def _fmt(v: float, spec: str = ".3g", missing: str = "n/a") -> str:
    return missing if not math.isfinite(v) else format(v, spec)


def _median(values: Sequence[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.median(finite)) if finite else math.nan


def _mean_recovery(times: list[float]) -> str:
    if not times:
        return "no taps"
    ok = [r for r in times if math.isfinite(r)]
    got = f"{np.mean(ok):.2f}" if ok else "n/a"
    return f"{got} ({len(ok)}/{len(times)} recovered)"


def _header(cfg: LabConfig) -> list[str]:
    """The title and the one-paragraph description of the configuration that ran."""
    pr = cfg.protocol
    taps = ", ".join(t.label() for t in pr.taps) or "none"
    return [
        f"# Virtual lab: preset {cfg.name}", "",
        f"{cfg.description}. {pr.runs} runs of {pr.duration:g} s per controller "
        f"(seed {pr.seed}, start {pr.start}); controller at {cfg.loop.rate:g} Hz, delay "
        f"{cfg.loop.delay} sample(s), velocities: {cfg.sensors.velocity}; watchdog "
        f"{'on' if cfg.safety.watchdog else 'off'} (|x| > {cfg.safety.x_limit:g} m, "
        f"|alpha| > {math.degrees(cfg.safety.alpha_limit):g} deg); taps: {taps} "
        f"({pr.tap_calibration} calibration).", ""]


def _failure(m) -> str:
    """``0.53 s, watchdog x``, or the reason alone for a run that ran to the end."""
    return f"{m.fail_time:.2f} s, {m.reason}" if math.isfinite(m.fail_time) else m.reason


def _swing_lines(results: Mapping[str, LabRun]) -> list[str]:
    """From hanging: per controller, how many runs ended balanced, the time to upright,
    the cart's travel, the falls and the recoveries."""
    lines = ["", "## From hanging", "",
             "| controller | balanced at the end | up (within "
             f"{math.degrees(UPRIGHT):g} deg) | time to upright, median / max [s] | "
             "largest abs x [m] | falls | recovered |",
             "|---|---|---|---|---|---|---|"]
    for name, res in results.items():
        ms = res.metrics
        up = [m.t_upright for m in ms if math.isfinite(m.t_upright)]
        lines.append(
            f"| {name} | {res.survived}/{len(ms)} | {len(up)}/{len(ms)} | "
            f"{_fmt(_median(up), '.2f')} / {_fmt(max(up, default=math.nan), '.2f')} | "
            f"{_fmt(max((m.max_abs_x for m in ms), default=math.nan), '.3f')} | "
            f"{sum(m.falls for m in ms)} | {sum(m.recoveries for m in ms)} |")
    lines += ["", f"Started hanging, the angle watchdog off (the track's stays on); a run "
              f"survives when it runs to the end balanced (within the watchdog's "
              f"{math.degrees(results[next(iter(results))].config.safety.alpha_limit):g} "
              f"deg over the last second); a fall is a pass beyond "
              f"{math.degrees(FALLEN):g} deg after being up, recovered when it is up again."]
    return lines


def _totals(results: Mapping[str, LabRun], taps: Sequence[Tap]) -> list[str]:
    """One row per controller: survived, failures, medians, mean recovery per direction."""
    lines = ["| controller | survived | failures (time, reason) | median RMS x [m] | "
             "median V TV [V/s] | mean recovery, ccw (+) taps [s] | "
             "mean recovery, cw (-) taps [s] |",
             "|---|---|---|---|---|---|---|"]
    for name, res in results.items():
        ms = res.metrics
        fails = "; ".join(f"run {m.run}: {_failure(m)}" for m in ms
                          if not m.survived) or "none"
        rec = {+1: [], -1: []}
        for m in ms:
            for tap, r in zip(taps, m.tap_recoveries, strict=True):
                rec[1 if tap.angle > 0 else -1].append(r)
        lines.append(f"| {name} | {res.survived}/{len(ms)} | {fails} | "
                     f"{_fmt(_median([m.rms_x for m in ms]), '.4f')} | "
                     f"{_fmt(_median([m.voltage_tv_per_s for m in ms]), '.1f')} | "
                     f"{_mean_recovery(rec[1])} | {_mean_recovery(rec[-1])} |")
    return lines


def _filter_lines(results: Mapping[str, LabRun]) -> list[str]:
    """A sentence per controller behind a safety filter: where and by how much it
    changed the controller's voltage (engaged samples, all runs)."""
    lines = []
    for name, res in results.items():
        if res.V_policy is None:
            continue
        hits = [res.intervened(i) for i in range(len(res.status))]
        n, k = sum(len(h) for h in hits), sum(int(h.sum()) for h in hits)
        dv = [np.abs(res.V_cmd[i, res.active[i]] - res.V_policy[i, res.active[i]]).max(
            initial=0.0) for i in range(len(res.status))]
        lines.append(f"- {name}: the safety filter changed the controller's voltage at "
                     f"{k} of {n} engaged samples ({_fmt(100 * k / n if n else math.nan, '.2f')}"
                     f" %), by at most {max(dv, default=0.0):.2f} V.")
    return ["", *lines] if lines else []


def _run_rows(results: Mapping[str, LabRun], taps: Sequence[Tap]) -> list[str]:
    """One row per controller and run."""
    lines = ["## Runs", "",
             "| controller | run | outcome | RMS x [m] | max abs x [m] | max abs alpha [deg] "
             "| RMS V [V] | V TV [V/s] | saturated | taps: peak / swing back [deg], "
             "recovery [s] |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, res in results.items():
        for m in res.metrics:
            outcome = "survived" if m.survived else (
                f"{m.reason} at {m.fail_time:.2f} s" if math.isfinite(m.fail_time)
                else m.reason)
            tap_txt = ", ".join(
                f"{t.label()}: {_fmt(math.degrees(p), '+.1f')} / "
                f"{_fmt(-math.degrees(b), '+.1f')}, "
                f"{_fmt(r, '.2f', 'not recovered' if math.isfinite(p) else 'after failure')}"
                for t, p, r, b in zip(taps, m.tap_peaks, m.tap_recoveries, m.tap_swing_backs,
                                      strict=True)
            ) or "-"
            lines.append(f"| {name} | {m.run} | {outcome} | {_fmt(m.rms_x, '.4f')} | "
                         f"{_fmt(m.max_abs_x, '.3f')} | "
                         f"{_fmt(math.degrees(m.max_abs_alpha), '.2f')} | "
                         f"{_fmt(m.rms_voltage, '.2f')} | {_fmt(m.voltage_tv_per_s, '.1f')} | "
                         f"{_fmt(100 * m.saturated_fraction, '.1f')} % | {tap_txt} |")
    return lines


def summary_markdown(results: Mapping[str, LabRun], figures: Sequence[str] = ()) -> str:
    """Per-controller totals, then every run, then the figures."""
    cfg = next(iter(results.values())).config
    pr = cfg.protocol
    lines = [*_header(cfg), *_totals(results, pr.taps), *_filter_lines(results),
             *(_swing_lines(results) if pr.start == "hanging" else ()), "",
             *_run_rows(results, pr.taps)]
    lines += [
        "", "Metrics over the samples before the run stopped, on the true state: RMS x = "
        "sqrt(mean x^2); V TV = total variation of the applied voltage per second "
        "(chattering); saturated = share of samples at the voltage limit. A tap's peak is "
        "its signed deflection (positive: in the tap's direction), its swing back the "
        "largest deflection to the other side after the peak (negative: against the "
        "tap); recovery = time from the "
        f"tap until |alpha| <= {math.degrees(pr.recovery_band):.2f} deg holds for "
        f"{pr.recovery_hold:g} s (n/a: not within the window before the next tap, or the "
        "run had stopped). Failure reasons: "
        + ", ".join(v for v in REASONS.values() if v) + ".",
    ]
    if figures:
        lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in figures]
    return "\n".join(lines) + "\n"


def _out_dir(out_dir: str | Path) -> Path:
    """The output folder (it need not exist yet; a file of that name is an error)."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise PendulabError(f"--out {out}: exists and is not a folder")
    return out


def write_report(results: Mapping[str, LabRun], out_dir: str | Path, *,
                 plots: bool = True, reveal: bool = False) -> list[Path]:
    """Write every output listed in the module docstring; return the paths written
    (``reveal``: a hidden rig's truth too)."""
    if not results:
        raise PendulabError("virtual lab report: no results")
    out = _out_dir(out_dir)
    written: list[Path] = []
    figures: list[str] = []
    used: set[str] = set()
    for name, res in results.items():
        s, k = slug(name), 2
        while s in used:
            s, k = f"{slug(name)}_{k}", k + 1
        used.add(s)
        for i in range(len(res.metrics)):
            p = out / s / f"run-{i + 1}.csv"
            atomic_write_text(p, run_csv(res, i, reveal))
            written.append(p)
        if plots:
            for fig_name, fn in (("runs.png", plot_runs), ("overlay.png", plot_overlay)):
                p = out / s / fig_name
                fn(res, p)
                written.append(p)
                figures.append(f"{s}/{fig_name}")
    first = next(iter(results.values()))
    first.config.to_toml(out / "config.toml", reveal)
    atomic_write_text(out / "summary.csv", summary_csv(results))
    atomic_write_text(out / "summary.md", summary_markdown(results, figures))
    truth = write_truth(first, out) if first.config.hidden and reveal else []
    return [out / "config.toml", out / "summary.csv", out / "summary.md", *written, *truth]


def write_truth(res: LabRun, out: Path, prefix: str = "") -> list[Path]:
    """``<prefix>truth.toml``: the true parameters where every run has the same (else
    ``<prefix>truth-<i>.toml`` per run; :func:`pendulab.params.read_toml_params` reads
    either)."""
    from pendulab.params import NAMES, Params

    runs = len(res.metrics)
    table = np.broadcast_to(res.true_params.as_array(), (runs, len(NAMES)))
    shared = bool(np.all(table == table[0]))
    written = []
    for i in range(1 if shared else runs):
        p = out / (f"{prefix}truth.toml" if shared else f"{prefix}truth-{i + 1}.toml")
        Params(**{n: float(v) for n, v in zip(NAMES, table[i], strict=True)}).to_toml(p)
        written.append(p)
    return written


def write_experiment(res: LabRun, out_dir: str | Path, stem: str, *,
                     reveal: bool = False) -> list[Path]:
    """An experiment's files (module docstring): ``<stem>-<i>.csv`` per run (``i`` from
    1), the truth ``<stem>-truth.toml`` (:func:`write_truth`; a hidden rig's only with
    ``reveal``) and ``<stem>-config.toml``, each named by its experiment so that several
    experiments share a folder. Returns the paths, the logs first."""
    out = _out_dir(out_dir)
    name = slug(stem)
    written = []
    for i in range(len(res.metrics)):
        p = out / f"{name}-{i + 1}.csv"
        atomic_write_text(p, run_csv(res, i, reveal))
        written.append(p)
    if reveal or not res.config.hidden:
        written += write_truth(res, out, f"{name}-")
    res.config.to_toml(out / f"{name}-config.toml", reveal)
    return [*written, out / f"{name}-config.toml"]


# -- sweeps ------------------------------------------------------------------------------
def sweep_csv(res: SweepResult) -> str:
    """One row per controller and value: survived, rate and its 95 % interval."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["controller", res.knob, "runs", "survived", "survival_rate", "ci_low",
                "ci_high"])
    for name in res.survived:
        ci = res.interval(name)
        for j, v in enumerate(res.values):
            w.writerow([name, f"{v:g}", res.runs, res.survived[name][j],
                        f"{res.rate(name)[j]:.6g}", f"{ci[j, 0]:.6g}", f"{ci[j, 1]:.6g}"])
    return buf.getvalue()


def plot_sweep(res: SweepResult, path: str | Path) -> None:
    """Survival rate against the swept value, one line per controller (distinct markers
    and dashes, so coinciding lines stay visible), 95 % intervals as shaded bands."""
    from pendulab._internal.figures import pyplot, save_figure

    plt = pyplot()
    what, unit = knob_label(res.knob)
    fig, ax = plt.subplots(figsize=(7.5, 4.2), layout="constrained")
    xs = np.asarray(res.values)
    markers, dashes = ("o", "s", "^", "D", "v", "P"), ("-", "--", "-.", ":")
    for j, name in enumerate(res.survived):
        rate, ci = 100 * res.rate(name), 100 * res.interval(name)
        line, = ax.plot(xs, rate, marker=markers[j % 6], ms=9 - 1.5 * (j % 4), lw=1.5,
                        ls=dashes[j % 4], label=name, mfc="none" if j % 2 else None)
        ax.fill_between(xs, ci[:, 0], ci[:, 1], color=line.get_color(), alpha=0.08, lw=0)
    if xs.min() > 0 and xs.max() / xs.min() >= 20:
        ax.set_xscale("log")
    ax.set_xticks(xs, [f"{v:g}" for v in xs])
    ax.minorticks_off()
    ax.set_ylim(-5, 105)
    ax.set_xlabel(f"{what} [{unit}]")
    ax.set_ylabel(f"runs survived [%] (of {res.runs})")
    ax.grid(True, lw=0.4, alpha=0.6)
    ax.legend(fontsize=8, framealpha=0.85)
    ax.set_title(f"Survival against {what} ({res.config.name} otherwise, "
                 f"{res.config.protocol.duration:g} s runs)\nshaded: 95 % Clopper-Pearson "
                 "interval", fontsize=9)
    save_figure(fig, path)
    plt.close(fig)


def write_sweep(res: SweepResult, out_dir: str | Path, *, plots: bool = True) -> list[Path]:
    """``sweep-<knob>.csv`` and ``sweep-<knob>.png`` in ``out_dir``."""
    out = _out_dir(out_dir)
    p_csv = out / f"sweep-{slug(res.knob)}.csv"
    atomic_write_text(p_csv, sweep_csv(res))
    written = [p_csv]
    if plots:
        p_png = out / f"sweep-{slug(res.knob)}.png"
        plot_sweep(res, p_png)
        written.append(p_png)
    return written
