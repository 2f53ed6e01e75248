"""The report of ``pendulab reproduce``: every claim of the paper beside this run's numbers.

:func:`write_report` reads only the stage results of the run directory (``RUN/<stage>/
result.json``) and the figures the stages drew. It writes

* ``report.md``: the markdown report, figures linked;
* ``report.html``: the same, self-contained (figures embedded as data URIs);
* ``report.json``: the claims, each with the paper's statement, the measured values and
  where in the stage results each value came from (``source``: ``stage:key.key...``),
  which is how the test checks that every number in the report came from this run.

Verdicts: ``reproduced`` (the measurement supports the paper's statement), ``not
reproduced`` (it contradicts it) and ``differs`` (same direction, different size, or a
statement that depends on the paper's particular controllers), always with the reason.
"""

from __future__ import annotations

import base64
import html
import json
import platform
import re
import subprocess
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from pendulab._internal.io import atomic_write_bytes, atomic_write_text
from pendulab._internal.version import VERSION

REPRODUCED, NOT_REPRODUCED, DIFFERS = "reproduced", "not reproduced", "differs"
SECTIONS = ("Environment", "Claims", "Training", "Cross-evaluation", "Local sensitivity",
            "Global sensitivity (DGSM)", "Region of attraction", "Virtual lab",
            "Model errata", "Stages")
PACKAGES = ("jax", "jaxlib", "numpy", "scipy", "optax", "diffrax", "gymnasium", "SALib",
            "matplotlib", "seaborn", "typer", "rich")


# -- values with their source --------------------------------------------------------------
def lookup(results: Mapping[str, Any], source: str) -> Any:
    """The value at ``"stage:key.key..."`` in the stage results (list indices allowed)."""
    stage, _, path = source.partition(":")
    value: Any = results[stage]
    for part in path.split(".") if path else []:
        value = value[int(part)] if isinstance(value, list) else value[part]
    return value


@dataclass
class Claim:
    """One statement of the paper and what this run measured."""

    id: str
    title: str
    paper: str
    measured: str
    verdict: str
    reason: str
    values: dict[str, dict[str, Any]] = field(default_factory=dict)

    def add(self, results: Mapping[str, Any], name: str, source: str) -> Any:
        v = lookup(results, source)
        self.values[name] = {"value": v, "source": source}
        return v


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f} %"


def _num(x: float | None, spec: str = ".3g") -> str:
    return "n/a" if x is None else format(x, spec)


def _dist(d: Mapping[str, Any], fmt=_pct) -> str:
    """``median [low, high] over n seeds``."""
    if not d or d.get("median") is None:
        return "n/a"
    if d["n"] == 1:
        return f"{fmt(d['median'])} (1 seed)"
    return (f"{fmt(d['median'])} [{fmt(d['low'])}, {fmt(d['high'])}] over {d['n']} "
            "seeds")


# -- the claims ----------------------------------------------------------------------------
def claims(results: Mapping[str, Any]) -> list[Claim]:
    out = []
    ev = "evaluate:summary"
    c = Claim("training", "Both controllers stabilise their training model",
              "REINFORCE converges on both the LTI and the lab model; each controller "
              "balances the model it was trained on.", "", "", "")
    lti = c.add(results, "lti_on_lti", f"{ev}.lti@lti.success_rate")
    lab = c.add(results, "lab_on_lab", f"{ev}.lab@lab.success_rate")
    conv_lti = c.add(results, "converged_lti", "train:models.lti.converged")
    conv_lab = c.add(results, "converged_lab", "train:models.lab.converged")
    c.measured = (f"converged seeds: LTI {_dist(conv_lti)}, lab {_dist(conv_lab)}; "
                  f"balanced for the whole episode from the training box: LTI-trained on "
                  f"LTI {_dist(lti)}, lab-trained on lab {_dist(lab)}.")
    ok = (lti.get("median") or 0) >= 0.95 and (lab.get("median") or 0) >= 0.95
    c.verdict = REPRODUCED if ok else NOT_REPRODUCED
    c.reason = ("both medians >= 95 % success on their own model" if ok else
                "a median success rate on the training model is below 95 %")
    out.append(c)

    c = Claim("lti_on_lab", "The LTI-trained controller fails on the lab model",
              "Simulated on the lab model, the LTI-trained controller drives the cart "
              "past 0.2 m (section 3.2 figures), while it balances the LTI model.", "", "",
              "")
    excursions = c.add(results, "max_x_from_figure_x0",
                       "evaluate:lti_on_lab_max_x_from_figure_x0")
    printed = c.add(results, "max_x_on_printed_model",
                    "evaluate:lti_on_printed_lab_max_x_from_figure_x0")
    on_lab = c.add(results, "lti_on_lab_success", f"{ev}.lti@lab.success_rate")
    past = sum(v > 0.2 for v in excursions.values())
    past_printed = sum(v > 0.2 for v in printed.values())
    c.measured = (f"from the figure's start (alpha = 0.05 rad) the cart passes 0.2 m in "
                  f"{past} of {len(excursions)} seeds on the (corrected) lab model (max "
                  f"abs x {', '.join(f'{v:.3g}' for v in excursions.values())} m), and in "
                  f"{past_printed} of {len(printed)} on the lab model as printed in the "
                  f"paper; success from the training box on the lab model {_dist(on_lab)}.")
    if past > len(excursions) / 2:
        c.verdict, c.reason = REPRODUCED, "most LTI-trained seeds leave the 0.2 m band"
    elif past:
        c.verdict, c.reason = DIFFERS, "only some LTI-trained seeds leave the 0.2 m band"
    else:
        c.verdict, c.reason = NOT_REPRODUCED, (
            "on the Lagrangian-consistent lab model the LTI-trained controllers transfer"
            + (" (they fail only on the printed model, whose errors also topple a "
               "controller trained on the corrected one: see Model errata)"
               if past_printed else ""))
    out.append(c)

    c = Claim("lab_protocol", "Lab experiments: LTI fails 3 of 5, lab-trained 5 of 5",
              "On the rig, the LTI-trained controller fails in 3 of 5 balancing runs and "
              "chatters in the other 2; the lab-trained one balances in all 5 and rejects "
              "taps of up to about 14 deg.", "", "", "")
    runs = c.add(results, "runs", "lab:runs")
    lab = "lab:summary"
    b_lti = c.add(results, "lti_balance", f"{lab}.balance.LTI-trained.survived")
    b_lab = c.add(results, "lab_balance", f"{lab}.balance.lab-trained.survived")
    t_lti = c.add(results, "lti_taps", f"{lab}.taps.LTI-trained.survived")
    t_lab = c.add(results, "lab_taps", f"{lab}.taps.lab-trained.survived")
    tv_lti = c.add(results, "lti_chatter", f"{lab}.balance.LTI-trained.chatter_tv_per_s")
    tv_lab = c.add(results, "lab_chatter", f"{lab}.balance.lab-trained.chatter_tv_per_s")
    taps = c.add(results, "taps", "lab:taps")
    volts = lambda v: f"{v:.0f} V/s"  # noqa: E731
    c.measured = (f"virtual lab ({results['lab']['preset']} preset), runs survived out of "
                  f"{runs}: balancing, LTI-trained {_dist(b_lti, _num)}, lab-trained "
                  f"{_dist(b_lab, _num)}; with taps {taps}, LTI-trained "
                  f"{_dist(t_lti, _num)}, lab-trained {_dist(t_lab, _num)}. Voltage total "
                  f"variation while balancing (chattering): LTI-trained "
                  f"{_dist(tv_lti, volts)}, lab-trained {_dist(tv_lab, volts)}.")
    med = {k: d.get("median") for k, d in (("bl", b_lti), ("bb", b_lab), ("tl", t_lti),
                                          ("tb", t_lab))}
    if None in med.values():
        c.verdict, c.reason = NOT_REPRODUCED, "no virtual lab runs"
    elif med["bb"] >= runs and med["tb"] >= runs and med["bl"] < runs:
        c.verdict, c.reason = REPRODUCED, ("the LTI-trained controller fails balancing runs, "
                                          "the lab-trained one survives them and the taps")
    elif med["bb"] >= runs and med["bl"] >= runs:
        c.verdict, c.reason = NOT_REPRODUCED, (
            "both controllers balance every run in the virtual lab"
            + ("; both are stopped by the watchdog after the taps"
               if med["tb"] < runs and med["tl"] < runs else "")
            + ": the virtual lab's imperfections do not break the LTI-trained controller")
    else:
        c.verdict, c.reason = DIFFERS, "see the per-seed table in the Virtual lab section"
    out.append(c)

    c = Claim("uncontrolled_sensitivity", "Uncontrolled sensitivity is led by l_p and g",
              "Without control the trajectories are most sensitive to the pendulum length "
              "and gravity (section 4.2).", "", "", "")
    top2 = c.add(results, "dgsm_top2", "dgsm:uncontrolled_top2")
    local = c.add(results, "local_order", "sensitivity:uncontrolled.order_by_peak")
    c.measured = (f"DGSM ranking (uncontrolled, lab model): top two {', '.join(top2)}; "
                  f"local sensitivity peaks: {', '.join(local[:3])}, ...")
    ok = set(top2) == {"l_p", "g"}
    c.verdict = REPRODUCED if ok else NOT_REPRODUCED
    c.reason = "l_p and g rank first and second" if ok else "another parameter is in the top two"
    out.append(c)

    c = Claim("complex_step", "Complex step agrees with AD and is faster than JAX",
              "The complex-step and JAX sensitivities agree (relative error < 1e-5) for "
              "smooth systems; the complex step is up to 5x faster than JAX; it fails for "
              "ReLU controllers (the K_t figure).", "", "", "")
    e_unc = c.add(results, "uncontrolled_cs_vs_forward",
                  "sensitivity:uncontrolled.errors.complex-step vs forward")
    e_ctl = c.add(results, "controlled_cs_vs_forward",
                  "sensitivity:controlled_linear.errors.complex-step vs forward")
    e_naive = c.add(results, "controlled_naive_vs_forward",
                    "sensitivity:controlled_linear.errors.complex-step-naive vs forward")
    t = c.add(results, "timing", "sensitivity:timing.seconds")
    horizon = c.add(results, "timing_horizon", "sensitivity:timing.horizon")
    speed = t["reverse"] / t["complex-step"]
    c.measured = (f"relative MSE complex step vs forward AD: uncontrolled {e_unc:.2g}, "
                  f"ReLU-controlled linear system {e_ctl:.2g}; the naive complex step "
                  f"{_num(e_naive, '.2g')}. Over {horizon:g} s: complex step "
                  f"{1e3 * t['complex-step']:.1f} ms, reverse-mode JAX "
                  f"{1e3 * t['reverse']:.0f} ms ({speed:.0f}x), forward-mode JAX "
                  f"{1e3 * t['forward']:.1f} ms.")
    ok = e_unc < 1e-5 and e_ctl < 1e-5 and speed >= 5 and (e_naive is None or e_naive > 1e-5)
    c.verdict = REPRODUCED if ok else DIFFERS
    c.reason = ("agreement < 1e-5, the complex step beats reverse mode by more than 5x, and "
                "the naive complex step fails with ReLU as in the paper; with ReLU and "
                "clip branching on the real part the complex step stays exact, and "
                "forward-mode AD is faster still" if ok else
                "see the numbers: one of agreement, speed or the naive failure differs")
    out.append(c)

    c = Claim("dgsm_ranking", "DGSM rankings of the closed loops (Table sensitivity_rankings)",
              "The rankings differ between the LTI- and lab-trained controllers; B_c ranks "
              "5th with the LTI-trained controller and 9th with the lab-trained one; K_m "
              "ranks 2nd and 5th.", "", "", "")
    rho_lti = c.add(results, "spearman_lti", "dgsm:summary.LTI-trained.spearman_vs_paper")
    rho_lab = c.add(results, "spearman_lab", "dgsm:summary.lab-trained.spearman_vs_paper")
    bc_lti = c.add(results, "B_c_lti", "dgsm:summary.LTI-trained.rank_over_seeds.B_c")
    bc_lab = c.add(results, "B_c_lab", "dgsm:summary.lab-trained.rank_over_seeds.B_c")
    km_lti = c.add(results, "K_m_lti", "dgsm:summary.LTI-trained.rank_over_seeds.K_m")
    km_lab = c.add(results, "K_m_lab", "dgsm:summary.lab-trained.rank_over_seeds.K_m")
    rank = lambda v: f"{v:.1f}"  # noqa: E731
    c.measured = (f"Spearman correlation with the paper's ranks: LTI-trained "
                  f"{_dist(rho_lti, lambda v: f'{v:.2f}')}, lab-trained "
                  f"{_dist(rho_lab, lambda v: f'{v:.2f}')}; rank of B_c: LTI-trained "
                  f"{_dist(bc_lti, rank)}, lab-trained {_dist(bc_lab, rank)}; rank of K_m: "
                  f"LTI-trained {_dist(km_lti, rank)}, lab-trained {_dist(km_lab, rank)}.")
    bc_dir = (bc_lti.get("median") or 0) < (bc_lab.get("median") or 0)
    good = (rho_lti.get("median") or 0) > 0.5 and (rho_lab.get("median") or 0) > 0.5
    c.verdict = REPRODUCED if (good and bc_dir) else DIFFERS
    c.reason = ("the rankings correlate with the paper's and B_c matters more for the "
                "LTI-trained controller" if c.verdict == REPRODUCED else
                "the ranking depends on the particular trained controller (the paper's "
                "are not available); see the per-seed table" +
                ("; B_c does matter more for the LTI-trained controller" if bc_dir else ""))
    out.append(c)

    c = Claim("roa", "Region of attraction: 33 % / 20 % / 57 % for (a) / (b) / (c)",
              "With adaptive sampling (80,979 samples) the stable fractions are 33 % "
              "(LTI-trained on LTI), 20 % (LTI-trained on lab) and 57 % (lab-trained on "
              "lab): c > a > b.", "", "", "")
    names = ("LTI-trained on LTI", "LTI-trained on lab", "lab-trained on lab")
    uni = {n: c.add(results, f"uniform {n}", f"roa:summary.uniform.{n}") for n in names}
    ada = ({n: c.add(results, f"adaptive {n}", f"roa:summary.adaptive.{n}") for n in names}
           if "adaptive" in results["roa"]["summary"] else None)
    order = c.add(results, "paper_order_fraction", "roa:paper_order_fraction")
    text = "; ".join(f"({k}) {_dist(uni[n])}" for k, n in zip("abc", names, strict=True))
    c.measured = f"uniform Monte Carlo (unbiased volume fraction of the box): {text}."
    if ada:
        c.measured += (" Adaptive sampling (biased, like the paper's): " +
                       "; ".join(f"({k}) {_dist(ada[n])}"
                                 for k, n in zip("abc", names, strict=True)) + ".")
    c.measured += f" Order c > a > b in {100 * order:.0f} % of the seeds."
    c.verdict = REPRODUCED if order > 0.5 else DIFFERS
    c.reason = ("the paper's order holds for most seeds (the absolute fractions depend on "
                "the sampling scheme and on the controllers)" if order > 0.5 else
                "the order of the fractions differs from the paper's for most seeds")
    out.append(c)
    return out


# -- the errata figure ---------------------------------------------------------------------
def errata_comparison(run_dir: Path, out_png: Path, results: Mapping[str, Any]
                      ) -> dict[str, Any]:
    """The printed and the corrected lab model side by side: uncontrolled from 0.1 rad,
    and under the first lab-trained controller from the figure's start."""
    from pendulab._internal.figures import pyplot, save_figure
    from pendulab.controllers import Policy, zero
    from pendulab.simulation import simulate

    pols = results["train"]["models"]["lab"]["policies"]
    lab_pol = Policy.load(run_dir / next(iter(pols.values()))) if pols else None
    cases = [("uncontrolled, alpha0 = 0.1 rad", zero(), (0.0, 0.0, 0.1, 0.0), 1.5)]
    if lab_pol is not None:
        cases.append(("lab-trained controller, alpha0 = 0.05 rad", lab_pol,
                      (0.0, 0.0, 0.05, 0.0), 10.0))
    plt = pyplot()
    fig, axes = plt.subplots(2, len(cases), figsize=(6 * len(cases), 6), squeeze=False,
                             sharex="col")
    diffs = {}
    for j, (title, ctrl, z0, T) in enumerate(cases):
        trajs = {m: simulate(m, ctrl, z0, T, check_finite=False)
                 for m in ("lab", "lab-as-printed")}
        for m, tr in trajs.items():
            style = "-" if m == "lab" else "--"
            label = "corrected (Lagrangian)" if m == "lab" else "as printed"
            axes[0, j].plot(tr.t, tr.z[:, 0], style, label=label)
            axes[1, j].plot(tr.t, tr.z[:, 2], style, label=label)
        a, b = (np.asarray(trajs[m].z) for m in ("lab", "lab-as-printed"))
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


# -- the animation -------------------------------------------------------------------------
def lab_animation(res: Any, run: int, path: str | Path, *, fps: int = 25,
                  seconds: float | None = 20.0, width: int = 480, height: int = 320) -> None:
    """A GIF of one virtual-lab run (true state) drawn by the env's renderer, captioned
    with the controller, the time and, once the watchdog stopped the run, why."""
    import io

    from PIL import Image, ImageDraw

    from pendulab.envs.render import CartPoleRenderer

    t, z = np.asarray(res.t), np.asarray(res.z[run])
    n = res.rows(run)
    end = n if seconds is None else min(n, int(np.searchsorted(t, seconds)) + 1)
    step = max(1, round(1.0 / (fps * (t[1] - t[0]))))
    sa = res.config.safety
    r = CartPoleRenderer(width=width, height=height, x_threshold=sa.x_limit,
                         alpha_threshold=sa.alpha_limit)
    m = res.metrics[run]
    frames = []
    for k in [*range(0, end, step), end - 1]:
        img = Image.fromarray(r.render(z[k]))
        draw = ImageDraw.Draw(img)
        draw.text((10, 8), f"{res.name}   run {run + 1}   t = {t[k]:5.2f} s", fill=(30, 30, 30))
        if not m.survived and k == end - 1 and end == n:
            draw.text((10, 24), f"stopped: {m.reason} at {m.fail_time:.2f} s",
                      fill=(200, 40, 40))
        frames.append(img)
    frames += [frames[-1]] * fps  # hold the last frame for a second
    # one palette for the whole animation, from a strip of sample frames (the red of a
    # fallen rod included), so colours do not flicker between frames
    picks = [frames[i] for i in np.linspace(0, len(frames) - 1, 8).astype(int)]
    strip = Image.new("RGB", (width, height * len(picks)))
    for i, f in enumerate(picks):
        strip.paste(f, (0, height * i))
    palette = strip.quantize(colors=96, method=Image.Quantize.MEDIANCUT)
    pal = [f.quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
    buf = io.BytesIO()
    pal[0].save(buf, format="GIF", save_all=True, append_images=pal[1:],
                duration=round(1000 / fps), loop=0, optimize=True)
    atomic_write_bytes(path, buf.getvalue())


# -- environment ---------------------------------------------------------------------------
def environment() -> dict[str, Any]:

    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).resolve().parent, timeout=10,
                                check=False).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        commit = None
    versions = {}
    for p in PACKAGES:
        try:
            versions[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            versions[p] = None
    import os

    return {"pendulab": VERSION, "git_commit": commit, "python": platform.python_version(),
            "packages": versions, "machine": platform.machine(),
            "system": f"{platform.system()} {platform.release()}",
            "cpus": os.cpu_count(), "created": time.strftime("%Y-%m-%d %H:%M:%S %Z")}


# -- rendering -----------------------------------------------------------------------------
def _fig(path: str, caption: str) -> str:
    return f"![{caption}]({path})\n\n*{caption}*\n"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    def cell(c: Any) -> str:  # a pipe inside a cell (|x|) would end it
        return str(c).replace("|", "\\|")

    out = ["| " + " | ".join(cell(c) for c in header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(cell(c) for c in r) + " |" for r in rows]
    return "\n".join(out) + "\n"


def markdown(results: Mapping[str, Any], cl: list[Claim], env: Mapping[str, Any],
             errata: Mapping[str, Any]) -> str:
    """The report as markdown (figures as paths relative to the run directory)."""
    from pendulab.params import NAMES

    cfg = json.dumps(results.get("study_config", {}))
    md = ["# pendulab: the study of Xu & Tran, reproduced\n",
          "Each claim of the paper, the paper's number or statement, this run's "
          "measurement and a verdict. Every number below was measured in this run "
          "(`report.json` says where each one came from); numbers labelled *paper* are "
          "the paper's.\n"]
    md.append("## Environment\n")
    rows = [["pendulab", env["pendulab"]], ["git commit", env["git_commit"] or "n/a"],
            ["python", env["python"]], ["machine", f"{env['machine']}, {env['cpus']} CPUs, "
                                                   f"{env['system']}"],
            ["created", env["created"]], ["study settings", f"`{cfg}`"]]
    rows += [[p, v or "not installed"] for p, v in env["packages"].items()]
    md.append(_table(["", ""], rows))
    md.append("## Claims\n")
    md.append(_table(["claim", "paper", "this run", "verdict"],
                     [[c.title, c.paper, c.measured, f"**{c.verdict}**: {c.reason}"]
                      for c in cl]))

    tr = results["train"]["models"]
    md.append("## Training\n")
    md.append(_table(["model", "seeds converged", "episodes to converge", "learning rate",
                      "wall time"],
                     [[m, _dist(tr[m]["converged"]), _dist(tr[m]["episodes_to_converge"],
                                                            lambda v: f"{v:.0f}"),
                       f"{tr[m]['learning_rate']:g}", f"{tr[m]['wall_time_s']:.1f} s"]
                      for m in ("lti", "lab")]))
    for m in ("lti", "lab"):
        md.append(_fig(tr[m]["curves"], f"Learning curves, {m} model (the paper's "
                                        "training figure), one line per seed"))

    ev = results["evaluate"]
    md.append("## Cross-evaluation\n")
    n_starts = next(iter(ev["rows"].values()))["n"]
    md.append(f"Every trained controller on both models from {n_starts} seeded starts in "
              "the training box (the same starts for every pair).\n")
    md.append(_table(["controller on model", "success", "max |x| [m]", "V TV [V/s]"],
                     [[k, _dist(v["success_rate"]), _dist(v["max_abs_x"], _num),
                       _dist(v["voltage_tv_per_s"], lambda x: f"{x:.3g}")]
                      for k, v in ev["summary"].items()]))
    for f in ev["figures"]:
        what = Path(f).stem.removeprefix("trajectories_")
        what = ("every controller on every model" if what == "grid" else
                f"controller {what} on both models")
        md.append(_fig(f, f"Seed {ev['figure_seed']}, {what}: trajectories from x0 = "
                          f"{tuple(ev['figure_x0'])} (the paper's 'Control learned with "
                          "different systems')"))

    se = results["sensitivity"]
    md.append("## Local sensitivity\n")
    rows = []
    for case in ("uncontrolled", "controlled_linear"):
        for pair, e in se[case]["errors"].items():
            if pair.endswith("vs forward"):
                rows.append([case.replace("_", " "), pair, _num(e, ".2e")])
    md.append(_table(["system", "methods", "relative MSE"], rows))
    t = se["timing"]["seconds"]
    md.append(_table(["method", f"seconds for {se['timing']['horizon']:g} s, 12 parameters"],
                     [[m, f"{s:.4g}"] for m, s in t.items()]))
    md.append(_fig(se["uncontrolled"]["figures"][0], "Uncontrolled lab model: sensitivity to "
                   "K_t, methods overlaid"))
    md.append(_fig(se["controlled_linear"]["figures"][0], "Controlled linear system (LTI-"
                   "trained controller on the LTI model): sensitivity to K_t; the naive "
                   "complex step leaves the exact curves (the paper's Figure "
                   "sensitivity_controlled_lin_lin_Kt)"))
    md.append(_fig(se["controlled_linear"]["figures"][1], "All 12 parameters, controlled "
                   "linear system"))

    dg = results["dgsm"]
    md.append("## Global sensitivity (DGSM)\n")
    md.append(f"Sobol–Kucherenko bounds from {dg['samples']} scrambled Sobol points of the "
              f"+/-10 % box, SALib total indices from {dg['sobol_samples']} base samples. "
              "Rank over seeds: median [range] of the rank position (ties count as the "
              "mean of their positions).\n")
    rows = []
    for n in NAMES:
        row = [n]
        for system in ("uncontrolled", "LTI-trained", "lab-trained"):
            d = dg["summary"][system]["rank_over_seeds"][n]
            row.append(_dist(d, lambda v: f"{v:.1f}").replace(" over ", " / "))
            if system in dg["paper"]:
                row.append(dg["paper"][system][n])
        rows.append(row)
    md.append(_table(["parameter", "uncontrolled", "LTI-trained", "LTI-trained (paper)",
                      "lab-trained", "lab-trained (paper)"], rows))
    md.append(_fig(dg["first"]["figure"], f"Seed {dg['first']['seed']}: DGSM bounds per "
                   "state and parameter (the paper's Figure sensitivity-l2-cost)"))

    ro = results["roa"]
    md.append("## Region of attraction\n")
    rows = []
    for method, systems in ro["summary"].items():
        for label, d in systems.items():
            paper = {"LTI-trained on LTI": "33 %", "LTI-trained on lab": "20 %",
                     "lab-trained on lab": "57 %"}.get(label, "—")
            rows.append([method + (" (biased)" if method == "adaptive" else " (unbiased)"),
                         label, _dist(d), paper if method == "adaptive" else "—"])
    md.append(_table(["method", "system", "stable fraction", "paper (adaptive)"], rows))
    first = str(ro["seeds"][0])
    for method in ro["per_seed"][first]:
        fig = ro["per_seed"][first][method].get("figure")
        if fig:
            md.append(_fig(fig, f"Seed {first}, {method} sampling: stable initial conditions"
                                " (the paper's Figure ROA_more_samples)"))
    paired = ro["per_seed"][first]["uniform"]["paired"]
    md.append(_table(["first", "second", "difference", "95 % interval", "larger"],
                     [[p["first"], p["second"], _pct(p["difference"]),
                       f"[{_pct(p['ci_low'])}, {_pct(p['ci_high'])}]", p["larger"] or "tie"]
                      for p in paired]))

    lb = results["lab"]
    md.append("## Virtual lab\n")
    md.append(f"The {lb['preset']} preset (the rig's encoders, velocity filter, 500 Hz loop "
              f"with delay, watchdog; docs/virtual-lab.md), {lb['runs']} runs per controller "
              f"and seed: balancing runs, then runs with taps {lb['taps']}.\n")
    rows = []
    for s, entry in lb["per_seed"].items():
        for proto, byname in entry.items():
            for name, e in byname.items():
                fails = [f"{r} at {t:.1f} s" for r, t in zip(e["reasons"], e["fail_times"],
                                                               strict=True) if t is not None]
                stops = "; ".join(f"{k} x {f}" if k > 1 else f
                                  for f, k in Counter(fails).items())
                rows.append([s, proto, name, f"{e['survived']}/{e['runs']}",
                             stops or "none",
                             ", ".join(_num(v, ".0f") for v in e["voltage_tv_per_s"])])
    md.append(_table(["seed", "protocol", "controller", "survived", "stops",
                      "V TV per run [V/s]"], rows))
    for f in lb.get("figures", []):
        md.append(_fig(f, f"Virtual lab, {Path(f).parent.parent.name.split('-')[-1]} "
                          f"protocol, {Path(f).parent.name}: cart position and pendulum "
                          "angle of every run (the paper's appendix)"))
    for name, g in lb.get("gifs", {}).items():
        md.append(_fig(g, f"Animation: {name}, first run with taps"))

    md.append("## Model errata\n")
    md.append("The paper's printed lab equations have two errors (`ERRATA.md`); pendulab "
              "uses the Lagrangian-consistent model. Simulated side by side:\n")
    md.append(_table(["case", "max |dx| [m]", "max |dalpha| [rad]"],
                     [[k, _num(v["max_abs_dx"]), _num(v["max_abs_dalpha"])]
                      for k, v in errata["cases"].items()]))
    md.append(_fig(errata["figure"], "Printed vs corrected lab model"))

    md.append("## Stages\n")
    md.append(_table(["stage", "wall time"],
                     [[k, f"{v.get('wall_s', 0):.1f} s"] for k, v in results.items()
                      if isinstance(v, Mapping) and "wall_s" in v]))
    return "\n".join(md)


def to_html(md: str, run_dir: Path) -> str:
    """A small markdown-to-HTML rendering (headings, tables, figures, paragraphs) with
    every figure embedded, so the file stands alone."""
    body, lines, i = [], md.splitlines(), 0

    def inline(s: str) -> str:
        s = html.escape(s)
        s = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", s)
        s = re.sub(r"`(.+?)`", r"<code>\1</code>", s)
        return re.sub(r"\*(.+?)\*", r"<i>\1</i>", s)

    while i < len(lines):
        line = lines[i]
        if line.startswith("#"):
            level = len(line) - len(line.lstrip("#"))
            body.append(f"<h{level}>{inline(line[level:].strip())}</h{level}>")
        elif line.startswith("!["):
            m = re.match(r"!\[(.*)\]\((.*)\)", line)
            if m:
                p = run_dir / m.group(2)
                mime = "image/gif" if p.suffix == ".gif" else "image/png"
                data = base64.b64encode(p.read_bytes()).decode()
                body.append(f'<figure><img alt="{html.escape(m.group(1))}" '
                            f'src="data:{mime};base64,{data}"></figure>')
        elif line.startswith("|"):
            rows = []
            while i < len(lines) and lines[i].startswith("|"):
                cells = re.split(r"(?<!\\)\|", lines[i].strip()[1:-1])
                rows.append([c.strip().replace("\\|", "|") for c in cells])
                i += 1
            head, rest = rows[0], rows[2:]
            t = ["<table><tr>" + "".join(f"<th>{inline(c)}</th>" for c in head) + "</tr>"]
            t += ["<tr>" + "".join(f"<td>{inline(c)}</td>" for c in r) + "</tr>" for r in rest]
            body.append("".join(t) + "</table>")
            continue
        elif line.strip():
            body.append(f"<p>{inline(line)}</p>")
        i += 1
    style = ("body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;"
             "padding:0 1em;color:#222}table{border-collapse:collapse;margin:1em 0}"
             "td,th{border:1px solid #ccc;padding:4px 8px;vertical-align:top;font-size:14px}"
             "th{background:#f2f4f7}img{max-width:100%}figure{margin:1em 0}"
             "code{background:#f4f4f4;padding:0 3px}")
    return ("<!doctype html><html><head><meta charset='utf-8'><title>pendulab report"
            f"</title><style>{style}</style></head><body>" + "\n".join(body) +
            "</body></html>\n")


def write_report(ctx: Any) -> dict[str, Any]:
    """The report stage: claims, errata figure, environment; report.md/.html/.json."""
    run = ctx.run_dir
    results = dict(ctx.results)
    results["study_config"] = ctx.config.as_dict()
    env = environment()
    png = ctx.dir / "errata.png"
    errata = {"cases": errata_comparison(run, png, results), "figure": ctx.rel(png)}
    cl = claims(results)
    md = markdown(results, cl, env, errata)
    atomic_write_text(run / "report.md", md)
    atomic_write_text(run / "report.html", to_html(md, run))
    claims_json = [vars(c) for c in cl]
    atomic_write_text(run / "report.json", json.dumps(
        {"claims": claims_json, "environment": env, "errata": errata,
         "sections": list(SECTIONS)}, indent=1, default=str) + "\n")
    return {"claims": {c.id: c.verdict for c in cl}, "environment": env,
            "errata": errata, "files": ["report.md", "report.html", "report.json"]}
