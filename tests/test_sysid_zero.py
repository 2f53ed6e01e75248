"""The pendulum encoder's zero error from a hanging free swing (pendulab.sysid.zero),
checked against the virtual lab's known ``alpha_offset``."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from pendulab.errors import PendulabError
from pendulab.sysid.zero import WARN_COUNTS, pendulum_zero, zero_record
from pendulab.virtual_lab.config import load_config
from pendulab.virtual_lab.excite import run_experiment

COUNT = 2 * math.pi / 4096


def free_swing(offset_counts: float, **effects):
    cfg = load_config("quanser-ip02").replace(
        "zero test", effects={"alpha_offset": offset_counts * COUNT, **effects})
    _, (log,) = run_experiment("free-swing", cfg, seed=3, runs=1)
    return log


@pytest.mark.parametrize("offset", [-1.9, 0.0, 0.7])
def test_the_swings_centre_is_the_encoders_zero_error(offset):
    log = free_swing(offset)
    z = pendulum_zero(log)
    assert z.windows >= 4 and z.se < 0.02 * COUNT
    assert abs(z.value - offset * COUNT) < 0.05 * COUNT
    # the naive mean is off by the unfinished swings: the fit is needed
    assert abs(float(np.mean(log.alpha - math.pi)) - offset * COUNT) > abs(z.value -
                                                                           offset * COUNT)


def test_friction_and_play_do_not_move_the_centre():
    z = pendulum_zero(free_swing(1.3, pivot_friction=8e-4, backlash=1e-4, cable_bias=0.15))
    assert abs(z.value - 1.3 * COUNT) < 0.05 * COUNT


def test_the_record_warns_above_a_count_only():
    big, small = zero_record(free_swing(1.6)), zero_record(free_swing(0.4))
    assert big["measured"] and abs(big["counts"] - 1.6) < 0.05
    assert abs(big["counts"]) > WARN_COUNTS and "1.6" in big["warning"]
    assert "let the pendulum hang still" in big["warning"]
    assert small["measured"] and small["warning"] is None


def test_what_is_not_a_free_swing_is_one_line():
    log = free_swing(0.0)
    upright = dataclasses.replace(log, meta={**log.meta, "mounting": "upright"})
    with pytest.raises(PendulabError, match="mounting = 'upright'; allowed hanging"):
        pendulum_zero(upright)
    short = dataclasses.replace(log, t=log.t[:1000], x=log.x[:1000], alpha=log.alpha[:1000],
                                V=log.V[:1000], x_dot=None, alpha_dot=None)
    with pytest.raises(PendulabError, match="allowed at least 6 s of swing"):
        pendulum_zero(short)
    still = dataclasses.replace(log, alpha=np.full_like(log.alpha, math.pi))
    with pytest.raises(PendulabError, match="release it from an angle"):
        pendulum_zero(still)
    bad = dataclasses.replace(log, alpha=np.where(log.t > 5, np.nan, log.alpha))
    with pytest.raises(PendulabError, match="non-finite"):
        pendulum_zero(bad)
    rec = zero_record(still)
    assert rec == {"measured": False, "why": rec["why"], "warning": None}
    assert "\n" not in rec["why"]
