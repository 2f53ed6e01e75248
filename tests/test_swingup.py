"""The swing-up bound (issue 29): the least time found from hanging at rest to upright at
rest inside the track, replayed by a second integrator. Skipped without CasADi."""

from __future__ import annotations

import math

import numpy as np
import pytest

import pendulab  # noqa: F401  (float64)
from pendulab.errors import PendulabError
from pendulab.swingup import SwingupSettings, min_time_swingup, replay


def test_bad_settings_are_one_line_errors():
    with pytest.raises(PendulabError, match="swing-up bound: x_limit"):
        SwingupSettings(x_limit=-0.1)
    with pytest.raises(PendulabError, match="swing-up bound: samples"):
        SwingupSettings(samples=3)


def test_without_casadi_it_says_how_to_install_it(monkeypatch):
    import importlib

    import pendulab._internal.optional as optional

    real = importlib.import_module
    monkeypatch.setattr(optional.importlib, "import_module", lambda name, *a, **k: (
        (_ for _ in ()).throw(ImportError(name)) if name == "casadi" else real(name, *a, **k)))
    with pytest.raises(PendulabError, match=r"swing-up bound needs CasADi"):
        min_time_swingup()


@pytest.mark.slow
def test_the_fastest_swing_up_found_stays_inside_and_replays_to_upright():
    pytest.importorskip("casadi")
    s = SwingupSettings()
    b = min_time_swingup(s, guesses=(5.0,))
    # bang-bang at the voltage limit, the cart at its limit: the problem's active set
    assert 1.0 < b.T < 4.0 and b.agreeing == 1
    assert b.max_travel <= s.x_limit + 1e-6 and np.max(np.abs(b.V)) <= s.voltage_limit + 1e-6
    assert b.saturated > 0.5
    np.testing.assert_allclose(b.z[0], [0, 0, math.pi, 0], atol=1e-9)
    np.testing.assert_allclose(b.z[-1], 0.0, atol=1e-6)
    # a second integrator (pendulab's RK4 at a quarter of the step) reaches upright too
    r = replay(b)
    assert np.max(np.abs(r - b.z)) < 1e-5
    assert abs(r[-1, 2]) < 1e-5
