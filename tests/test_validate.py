"""The one home of argument checks (pendulab._internal.validate): every check returns the
clean value or raises one PendulabError line in the one style
``<where>: <field> = <value> is out of range: allowed <range>``."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from pendulab._internal import validate as V
from pendulab.errors import PendulabError

STYLE = re.compile(r"^\S.*: \S+ = .+ is out of range: allowed .+$")


def _message(fn, *args, **kwargs) -> str:
    with pytest.raises(PendulabError) as info:
        fn(*args, **kwargs)
    text = str(info.value)
    assert "\n" not in text
    return text


@pytest.mark.parametrize(("call", "expected"), [
    (lambda: V.check_positive("simulate", "duration", -1.0, "s"),
     "simulate: duration = -1 is out of range: allowed (0, inf) s"),
    (lambda: V.check_positive("simulate", "duration", math.nan, "s"),
     "simulate: duration = nan is out of range: allowed (0, inf) s"),
    (lambda: V.check_positive("simulate", "duration", True),
     "simulate: duration = True is out of range: allowed (0, inf)"),
    (lambda: V.check_nonnegative("Params", "B_c", -0.5, "N s/m"),
     "Params: B_c = -0.5 is out of range: allowed [0, inf) N s/m"),
    (lambda: V.check_number("lab", "fraction", 1.5, low=0, high=1, high_open=True),
     "lab: fraction = 1.5 is out of range: allowed [0, 1)"),
    (lambda: V.check_integer("train", "episodes", 0, low=1),
     "train: episodes = 0 is out of range: allowed an integer >= 1"),
    (lambda: V.check_integer("train", "episodes", 2.0, low=1),
     "train: episodes = 2.0 is out of range: allowed an integer >= 1"),
    (lambda: V.check_integer("roa", "chunk", 9, low=0, high=4),
     "roa: chunk = 9 is out of range: allowed an integer in [0, 4]"),
    (lambda: V.check_seed("evaluate", -1),
     "evaluate: seed = -1 is out of range: allowed an integer >= 0"),
    (lambda: V.check_bool("study", "gif", 1),
     "study: gif = 1 is out of range: allowed true or false"),
    (lambda: V.check_choice("simulate", "integrator", "euler", ("rk4", "semi-implicit-euler")),
     "simulate: integrator = 'euler' is out of range: allowed one of rk4, semi-implicit-euler"),
    (lambda: V.parse_floats("0,0,a", "--x0", (4,)),
     "--x0 = '0,0,a' is out of range: allowed 4 comma-separated finite numbers"),
    (lambda: V.parse_floats("1,inf", "--box", (2, 8), where="roa"),
     "roa: --box = '1,inf' is out of range: allowed 2 or 8 comma-separated finite numbers"),
    (lambda: V.parse_ints("3-1", "--seeds", low=0),
     "--seeds = '3-1' is out of range: allowed comma-separated integers or ranges A-B, "
     "each >= 0, none repeated"),
])
def test_messages_have_the_one_style(call, expected):
    text = _message(call)
    assert text == expected
    assert STYLE.match(text) or text.startswith("--")


def test_checks_return_clean_values():
    assert V.check_positive("f", "x", 2) == 2.0 and isinstance(V.check_positive("f", "x", 2),
                                                               float)
    assert V.check_integer("f", "n", np.int64(3), low=1) == 3
    assert V.check_number("f", "x", np.float32(0.5), low=0, high=1) == 0.5
    assert V.check_choice("f", "m", "rk4", ["rk4"]) == "rk4"
    assert V.check_bool("f", "b", np.bool_(True)) is True
    assert V.parse_floats(" 0, 0.1 ,", "x0") == [0.0, 0.1]
    assert V.parse_ints("0-3,8", "seeds") == [0, 1, 2, 3, 8]
    assert V.parse_ints("-2", "offsets") == [-2]


def test_open_and_closed_bounds():
    assert V.check_number("f", "x", 0.0, low=0.0) == 0.0
    with pytest.raises(PendulabError, match=r"allowed \(0, 1\]"):
        V.check_number("f", "x", 0.0, low=0.0, low_open=True, high=1.0)
    assert V.check_number("f", "x", 1.0, low=0.0, low_open=True, high=1.0) == 1.0


def test_unknown_keys_name_every_allowed_key():
    assert _message(V.check_keys, "rig.toml [loop]", {"rate": 1, "delya": 2},
                    ("rate", "delay")) == "rig.toml [loop]: unknown key delya: allowed rate, delay"
    V.check_keys("f", {"rate": 1}, ("rate",))


@pytest.mark.parametrize("text", ["", "1,1", "a-b", "0-2,2"])
def test_bad_integer_lists(text):
    with pytest.raises(PendulabError, match=r"--seeds = .* is out of range"):
        V.parse_ints(text, "--seeds", low=0)


def test_an_integer_beyond_the_float_range_is_one_line():
    # float(10**400) raises OverflowError, which is not a ValueError
    with pytest.raises(PendulabError, match=r"^w: f = inf is out of range: allowed"):
        V.check_number("w", "f", 10**400)
