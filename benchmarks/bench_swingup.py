"""The energy swing-up on issue 29's protocol, in simulation (docs/swingup.md).

From hanging at rest with small perturbations (x, x_dot ~ N(0, 5 mm), alpha - pi ~ N(0,
0.02 rad), alpha_dot ~ N(0, 0.05 rad/s)), the nominal lab model in
:func:`pendulab.simulation.simulate` (RK4, 500 Hz, exact state), 45 s: a run succeeds when
the pendulum is within 10 deg of upright within 15 s, stays within 20 deg from then on (at
least 30 s), and the cart stays within 0.35 m throughout. Cases: 200 starts on the nominal
plant (seed 2); 40 random corners of the plausible box (robustness/uncertainty.toml, seed
3) x 5 starts, the law designed on the nominal plant; pushes from upright at rest (alpha_dot
jumps) that the catch cannot hold. Then the same protocol through the virtual lab's loop
(``--lab``; preset ``quanser-ip02``, ``[protocol] start = "hanging"``: quantized encoders,
the 10 Hz velocity filter, one sample of delay, the x watchdog at 0.3 m; the law built as
``pendulab lab --policy swingup`` builds it, its energy read the filter's lag late):
200 runs (lab seed 4) on the nominal plant; the 40 corners above x 5 runs (lab seed 5);
40 development hidden rigs ``unknown:3000`` to ``unknown:3039`` x 5 runs (never the
commissioning benchmark's seeds; friction, stiction, amplifier error, backlash, cable,
jitter as docs/virtual-lab.md draws them; the law designed on the paper's table). A lab
run succeeds on the same test and when the lab did not stop it (watchdog, track end).
The seeds are fixed here; they were not chosen by their results.

Run: ``python benchmarks/bench_swingup.py [--lab] [--gif docs/img/swingup.gif]`` (about a
minute; ``--lab`` some minutes more; ``--gif`` also draws hanging -> upright -> a push that
knocks it over -> upright).
Exits 1 when the nominal case is below 99 %.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

import pendulab  # noqa: F401  (float64)
from pendulab.models import wrap_angle
from pendulab.params import NAMES, Params
from pendulab.robustness.uncertainty import load_uncertainty
from pendulab.swingup import energy_swingup
from pendulab.swingup.protocol import exact_cases, judge, run_exact

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import load_note

X_TRACK = 0.35


def _run(c, z0, params=None, seconds=45.0):
    t, z = run_exact(c, z0, params, seconds)
    return t, z, wrap_angle(z[..., 2])


def draw_gif(c, path: str) -> None:
    from PIL import Image, ImageDraw

    from pendulab.envs.render import CartPoleRenderer
    from pendulab.study.report.animation import gif_bytes

    t1, z1, _ = _run(c, np.array([0.0, 0.0, math.pi, 0.01]), seconds=8.0)
    kick = z1[-1].copy()
    kick[3] += 4.0                                    # a push that throws it over the top
    t2, z2, _ = _run(c, kick, seconds=10.0)
    t = np.concatenate([t1, t1[-1] + t2[1:]])
    z = np.concatenate([z1, z2[1:]])
    # the green band: the swing-up's track limit; the green wedge: the catch angle
    r = CartPoleRenderer(width=480, height=320, x_threshold=X_TRACK,
                         alpha_threshold=c.metadata["alpha_c"])
    z = z.copy()
    z[:, 2] = wrap_angle(z[:, 2])
    frames = []
    for k in range(0, len(t), 20):                    # 25 frames per second
        img = Image.fromarray(r.render(z[k]))
        d = ImageDraw.Draw(img)
        label = "pushed at 8 s" if 8.0 <= t[k] < 9.0 else ""
        d.text((10, 8), f"energy swing-up   t = {t[k]:5.2f} s   {label}", fill=(30, 30, 30))
        frames.append(img)
    with open(path, "wb") as fh:
        fh.write(gif_bytes(frames, 25))
    print(f"wrote {path} ({len(frames)} frames)")


def _lab_judge(res) -> dict[str, np.ndarray]:
    return judge(res.t, res.z, res.status)


def lab_cases(P: Params) -> list[tuple[str, dict[str, np.ndarray]]]:
    """The protocol through the virtual lab's loop (module docstring)."""
    from pendulab.cli.common import LoopLimits, resolve_controller
    from pendulab.virtual_lab.config import load_config
    from pendulab.virtual_lab.lab import run_lab

    def law(cfg):
        return resolve_controller("swingup", "lab", None, LoopLimits.of_lab(cfg))

    proto = {"start": "hanging", "duration": 45.0, "taps": ()}
    cfg = load_config("quanser-ip02").replace("bench", protocol={**proto, "runs": 200,
                                                                  "seed": 4})
    out = [("lab, 200 runs, nominal", _lab_judge(run_lab(law(cfg), cfg)))]
    cfg = cfg.replace("bench", protocol={"runs": 5, "seed": 5})
    parts = [_lab_judge(run_lab(law(cfg), cfg, Params.tree_unflatten(
        None, [np.asarray(getattr(P, n))[5 * i] for n in NAMES]))) for i in range(40)]
    out.append(("lab, 40 corners x 5 runs", {k: np.concatenate([d[k] for d in parts])
                                             for k in parts[0]}))
    parts = []
    for seed in range(3000, 3040):
        rig = load_config(f"unknown:{seed}").replace("bench", protocol={**proto, "runs": 5,
                                                                         "seed": 5})
        parts.append(_lab_judge(run_lab(law(rig), rig)))
    out.append(("lab, 40 development hidden rigs x 5 runs",
                {k: np.concatenate([d[k] for d in parts]) for k in parts[0]}))
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--gif", help="also draw the swing-up, a knock-over and the re-swing")
    ap.add_argument("--lab", action="store_true", help="also through the virtual lab's loop")
    args = ap.parse_args()
    print(load_note(), flush=True)
    c = energy_swingup()
    t0 = time.perf_counter()
    j = exact_cases(c, load_uncertainty().box())
    nom, cor, P = j["nominal"], j["corners"], j["corner_params"]
    bad_corners = len(set((np.nonzero(~cor["ok"])[0] // 5).tolist()))
    cases = [("200 starts, nominal", nom), ("40 corners x 5 starts", cor)]
    if args.lab:
        cases += lab_cases(P)
    print("| case | succeeded | time to upright (median / max) | largest |x| |")
    print("|---|---:|---:|---:|")
    for name, r in cases:
        fin = np.isfinite(r["t_up"])
        print(f"| {name} | {int(r['ok'].sum())}/{len(r['ok'])} | "
              f"{np.median(r['t_up'][fin]):.2f} / {np.max(r['t_up'][fin]):.2f} s | "
              f"{np.max(r['x_max']):.3f} m |")
    print(f"corners with a failure: {bad_corners} of 40")
    for dv in (2.2, 2.6, 3.0, 4.0, 5.0, 6.0):
        _, z, a = _run(c, np.array([0.0, 0.0, 0.0, dv]), seconds=25.0)
        print(f"push {dv:.1f} rad/s from upright: over the top "
              f"{bool((np.abs(a) > math.radians(90)).any())}, largest |x| "
              f"{np.max(np.abs(z[:, 0])):.3f} m, final |alpha| {math.degrees(abs(a[-1])):.2f} deg")
    print(f"wall {time.perf_counter() - t0:.1f} s")
    if args.gif:
        draw_gif(c, args.gif)
    return 0 if nom["ok"].mean() >= 0.99 else 1


if __name__ == "__main__":
    sys.exit(main())
