"""The energy swing-up on issue 29's protocol, in simulation (docs/swingup.md).

From hanging at rest with small perturbations (x, x_dot ~ N(0, 5 mm), alpha - pi ~ N(0,
0.02 rad), alpha_dot ~ N(0, 0.05 rad/s)), the nominal lab model in
:func:`pendulab.simulation.simulate` (RK4, 500 Hz, exact state), 45 s: a run succeeds when
the pendulum is within 10 deg of upright within 15 s, stays within 20 deg from then on (at
least 30 s), and the cart stays within 0.35 m throughout. Cases: 200 starts on the nominal
plant (seed 2); 40 random corners of the plausible box (robustness/uncertainty.toml, seed
3) x 5 starts, the law designed on the nominal plant; pushes from upright at rest (alpha_dot
jumps) that the catch cannot hold. The seeds are fixed here; they were not chosen by
their results.

Run: ``python benchmarks/bench_swingup.py [--gif docs/img/swingup.gif]`` (about a
minute; ``--gif`` also draws hanging -> upright -> a push that knocks it over -> upright).
Exits 1 when the nominal case is below 99 %.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

import pendulab  # noqa: F401  (float64)
from pendulab.params import NAMES, Params
from pendulab.robustness.uncertainty import load_uncertainty
from pendulab.simulation import simulate
from pendulab.swingup import energy_swingup

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import load_note

X_TRACK, UP_DEG, HOLD_DEG, BY_S = 0.35, 10.0, 20.0, 15.0


def _starts(n: int, rng: np.random.Generator) -> np.ndarray:
    return np.stack([rng.normal(0, 0.005, n), rng.normal(0, 0.005, n),
                     math.pi + rng.normal(0, 0.02, n), rng.normal(0, 0.05, n)], -1)


def _run(c, z0, params=None, seconds=45.0):
    tr = simulate("lab", c, z0, seconds, params, control_period=0.002, h=0.002,
                  integrator="rk4", check_finite=False)
    z, t = np.asarray(tr.z), np.asarray(tr.t)
    return t, z, np.mod(z[..., 2] + np.pi, 2 * np.pi) - np.pi


def judge(t, z, alpha) -> dict[str, np.ndarray]:
    up = np.abs(alpha) < math.radians(UP_DEG)
    got = up.any(axis=-1)
    first = np.argmax(up, axis=-1)
    t_up = np.where(got, t[first], np.inf)
    held = np.array([g and bool((np.abs(a[k:]) < math.radians(HOLD_DEG)).all())
                     and t[-1] - t[k] >= 30.0 for g, a, k in zip(got, alpha, first, strict=True)])
    x_max = np.max(np.abs(z[..., 0]), axis=-1)
    return {"ok": got & (t_up <= BY_S) & held & (x_max <= X_TRACK), "t_up": t_up,
            "x_max": x_max}


def corners(n_corners: int, per: int, rng: np.random.Generator) -> Params:
    box = load_uncertainty().box()
    names = [n for n in box if len(set(box[n])) == 2]
    bits = rng.integers(0, 2, (n_corners, len(names)))
    p0 = Params()
    leaves = {n: np.full(n_corners * per, float(getattr(p0, n))) for n in NAMES}
    for j, n in enumerate(names):
        lo, hi = box[n]
        leaves[n] = np.repeat(float(getattr(p0, n)) * (1 + np.where(bits[:, j], hi, lo)), per)
    return Params.tree_unflatten(None, [leaves[n] for n in NAMES])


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
    z[:, 2] = np.mod(z[:, 2] + np.pi, 2 * np.pi) - np.pi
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


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--gif", help="also draw the swing-up, a knock-over and the re-swing")
    args = ap.parse_args()
    print(load_note(), flush=True)
    c = energy_swingup()
    t0 = time.perf_counter()
    nom = judge(*_run(c, _starts(200, np.random.default_rng(2))))
    rng = np.random.default_rng(3)
    P = corners(40, 5, rng)
    cor = judge(*_run(c, _starts(200, rng), P))
    bad_corners = len(set((np.nonzero(~cor["ok"])[0] // 5).tolist()))
    print("| case | succeeded | time to upright (median / max) | largest |x| |")
    print("|---|---:|---:|---:|")
    for name, r in (("200 starts, nominal", nom), ("40 corners x 5 starts", cor)):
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
