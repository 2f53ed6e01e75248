"""The atlas's joint worst case: every corner of the plausible box against the local search.

Issue 27's target: the atlas of three controllers with ``--params`` in under 2 minutes on
this machine (measured before: 1,008 s under load, the joint worst case's screen of all
4,096 corners 7.5 minutes of it). Three controllers: the LQR designed on the fitted plant,
the paper-weight LQR of the table and the latter as the paper's 4-36-10-1 ReLU network
(``controllers.linear_as_mlp``: a trained network's arithmetic). The fitted plant: the
table with ``B_c`` +20 % and ``K_t`` -5 % (a fit's typical change). Success: the paper's
criterion; 64 runs per point, 8 bisection iterations, the largest tap too.

* **enumerate** - :data:`~pendulab.robustness.corners.ENUMERATE_CORNERS` raised to 4,096:
  every corner screened (the behaviour before);
* **search** - the default: the local search (:func:`~pendulab.robustness.corners.worst_corner`).

Each case is the whole atlas, cold in its own process order (enumerate first, so the
search's run finds nothing compiled that the enumeration did not also compile), and the
joint worst case alone once more in the same process. The two must agree on each
controller's worst corner's successes (or the search's be no better). Run
``python benchmarks/bench_atlas_joint.py`` (about 5 minutes). Exits with status 1 when
the target is missed or the search finds a milder worst case than the enumeration.
"""

from __future__ import annotations

import sys
import time

import pendulab  # noqa: F401  (float64)
from pendulab.batch import configure_cpu_devices

configure_cpu_devices()

from pendulab import controllers, lqr  # noqa: E402
from pendulab.params import Params  # noqa: E402
from pendulab.robustness import atlas as A  # noqa: E402
from pendulab.robustness import corners  # noqa: E402

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _common import load_note  # noqa: E402

TARGET_S = 120.0


def _controllers(fitted: Params) -> dict:
    paper = lqr.design("lab")
    return {"lqr-fitted": lqr.design("lab", fitted), "lqr": paper,
            "lqr-as-mlp": controllers.linear_as_mlp(paper.metadata["K"])}


def main() -> int:
    p = Params().replace(B_c=Params().B_c * 1.2, K_t=Params().K_t * 0.95)
    ctrls = _controllers(p)
    print(load_note(), flush=True)
    out: dict[str, tuple[float, list]] = {}
    for case, limit in (("enumerate", 4096), ("search", corners.ENUMERATE_CORNERS)):
        corners.ENUMERATE_CORNERS = limit
        t0 = time.perf_counter()
        atlas = A.run_atlas(ctrls, "quanser-ip02", p)
        wall = time.perf_counter() - t0
        t1 = time.perf_counter()
        joint = A.run_atlas(ctrls, "quanser-ip02", p, knobs=["B_c+"], tap=False).joint
        joint_s = time.perf_counter() - t1
        out[case] = (wall, atlas.joint)
        print(f"{case:9s}: whole atlas {wall:6.1f} s; joint worst case (with one knob) "
              f"{joint_s:5.1f} s; screened " + ", ".join(
                  f"{j.controller} {j.screened}/{j.corners} -> {j.successes}/{j.runs}"
                  for j in joint), flush=True)
    (t_enum, j_enum), (t_search, j_search) = out["enumerate"], out["search"]
    print(f"ratio enumerate / search (whole atlas): {t_enum / t_search:.2f}x")
    agree = all(s.successes <= e.successes for e, s in zip(j_enum, j_search, strict=True))
    same = sum(e.corner == s.corner for e, s in zip(j_enum, j_search, strict=True))
    print(f"worst corners: the same in {same}/{len(j_enum)}; the search's never milder: "
          f"{'PASS' if agree else 'FAIL'}")
    print(f"target: the three-controller atlas under {TARGET_S:.0f} s: "
          f"{'PASS' if t_search < TARGET_S else 'MISSED'} ({t_search:.1f} s)")
    return 0 if agree and t_search < TARGET_S else 1


if __name__ == "__main__":
    sys.exit(main())
