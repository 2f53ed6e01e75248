"""Write docs/api/*.md: one page per part of pendulab, a ``::: module`` entry (rendered
by mkdocstrings from the numpydoc docstrings) for every public module in it.

    python tools/gen_api.py          # rewrite the pages
    python tools/gen_api.py --check  # exit 1 if a page is missing or out of date

tests/test_site.py runs the check, so a new module cannot miss the reference.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "src" / "pendulab"
OUT = ROOT / "docs" / "api"

#: Pages: (file, title, what it covers, top-level modules or packages of pendulab).
GROUPS: tuple[tuple[str, str, str, tuple[str, ...]], ...] = (
    ("core.md", "Core", "Parameters, models, integrators, simulation, controllers, the "
     "LQR, the rig's sensing, statistics, errors, run logs, the live view and plotting: the "
     "bottom layer every study calls.",
     ("params", "models", "integrators", "simulation", "controllers", "lqr", "sensing",
      "stats", "errors", "runlog", "telemetry", "batch", "plotting")),
    ("constraints.md", "Constraints", "The track-aware MPC, the predictive safety filter and "
     "the nonlinear MPC (docs/mpc.md).", ("mpc", "safety", "nmpc")),
    ("envs.md", "Environments", "The Gymnasium environments.", ("envs",)),
    ("train.md", "Training", "REINFORCE (Algorithm 1), the recipes that transfer, and the "
     "PPO baseline.", ("train", "baselines")),
    ("evaluate.md", "Cross-evaluation", "Every controller on every model.", ("evaluate",)),
    ("sensitivity.md", "Sensitivity", "Local trajectories, DGSM, Sobol.", ("sensitivity",)),
    ("roa.md", "Region of attraction", "Monte Carlo estimates with intervals.", ("roa",)),
    ("virtual_lab.md", "Virtual lab", "The true plant with the rig's imperfections, the "
     "protocol, hidden rigs.", ("virtual_lab",)),
    ("robustness.md", "Robustness", "Margins, the mismatch atlas, the tap bound.",
     ("robustness",)),
    ("compare.md", "Comparison", "Recipes judged on the rig's protocol.", ("compare",)),
    ("sysid.md", "Identification", "Fitting the model to recorded runs.", ("sysid",)),
    ("rig.md", "Rig", "The rig loop, its boards and real time.", ("rig",)),
    ("commission.md", "Commissioning", "From a rig nobody has seen to a deployed "
     "controller.", ("commission",)),
    ("swingup.md", "Swing-up", "From hanging to balancing.", ("swingup",)),
    ("export.md", "Export", "C, MATLAB, ONNX, NumPy and PyTorch.", ("export",)),
    ("study.md", "The study", "`pendulab reproduce`: stages, pipeline, report.", ("study",)),
    ("cli.md", "Command line", "The `pendulab` commands (each also documented by "
     "`pendulab COMMAND --help`).", ("cli",)),
)


def modules(top: str) -> list[str]:
    """``pendulab.top`` and, for a package, every public module below it, sorted with
    each package before its modules."""
    path = PKG / top
    if path.with_suffix(".py").is_file():
        return [f"pendulab.{top}"]
    out = []
    for f in sorted(path.rglob("*.py")):
        rel = f.relative_to(PKG).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if any(p.startswith("_") for p in parts):
            continue
        out.append(".".join(["pendulab", *parts]))
    return sorted(out, key=lambda m: m.split("."))


def page(title: str, text: str, tops: tuple[str, ...]) -> str:
    lines = [f"# {title}", "", text, "",
             "<!-- written by tools/gen_api.py; edit the docstrings, not this page -->", ""]
    for top in tops:
        for m in modules(top):
            lines += [f"::: {m}", ""]
    return "\n".join(lines)


def pages() -> dict[str, str]:
    return {name: page(title, text, tops) for name, title, text, tops in GROUPS}


def uncovered() -> list[str]:
    """Top-level public modules and packages of pendulab that no page covers."""
    covered = {t for *_, tops in GROUPS for t in tops}
    tops = {p.stem if p.is_file() else p.name for p in PKG.iterdir()
            if (p.suffix == ".py" or (p / "__init__.py").is_file())
            and not p.name.startswith("_")}
    return sorted(tops - covered)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true")
    args = ap.parse_args(argv)
    missing = uncovered()
    if missing:
        print(f"tools/gen_api.py: no API page covers {', '.join(missing)}: add them to GROUPS")
        return 1
    want = pages()
    if args.check:
        stale = [n for n, t in want.items() if not (OUT / n).is_file()
                 or (OUT / n).read_text(encoding="utf-8") != t]
        extra = sorted(p.name for p in OUT.glob("*.md") if p.name not in want)
        if stale or extra:
            print(f"docs/api out of date ({', '.join(stale + extra)}): run "
                  "python tools/gen_api.py")
            return 1
        return 0
    OUT.mkdir(parents=True, exist_ok=True)
    for n, t in want.items():
        (OUT / n).write_text(t, encoding="utf-8")
    for p in OUT.glob("*.md"):
        if p.name not in want:
            p.unlink()
    return 0


if __name__ == "__main__":
    sys.exit(main())
