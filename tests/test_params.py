"""The parameter table: defaults, validation, TOML round trip, batching."""

from __future__ import annotations

import copy
import pickle

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pendulab as pl
from pendulab.params import NAMES, Params, stack

PAPER_TABLE = {"m_c": 0.94, "m_p": 0.23, "l_p": 0.3302, "g": 9.8, "r_mp": 6.35e-3,
               "R_m": 2.6, "B_p": 0.0024, "B_c": 5.4, "K_g": 3.71, "K_m": 7.67e-3,
               "K_t": 7.67e-3, "J_m": 3.90e-7}


def test_defaults_are_the_papers_table():
    p = Params()
    assert p.as_dict() == PAPER_TABLE
    assert NAMES == tuple(PAPER_TABLE)
    assert p.J_p == pytest.approx(3.344e-2, rel=1e-3)  # derived, equals the table's J_p


@pytest.mark.parametrize("name", NAMES)
def test_non_finite_values_are_rejected_naming_the_field(name):
    for bad in (float("nan"), float("inf")):
        with pytest.raises(pl.PendulabError, match=rf"Params: {name} = (nan|inf) is out of "
                                                   r"range: allowed"):
            Params(**{name: bad})


@pytest.mark.parametrize("name", NAMES)
def test_range_policy(name):
    """Zero where it is a meaningful simplification, else > 0; and within a factor 1000
    of the paper's value (an absurd value is refused here, not met downstream)."""
    zero_ok = name in {"g", "B_p", "B_c", "J_m", "K_m"}
    paper = PAPER_TABLE[name]
    low = "0" if zero_ok else f"{paper / 1000:g}"
    allowed = rf"allowed \[{low}, {paper * 1000:g}\]"
    with pytest.raises(pl.PendulabError, match=rf"{name} = -1 .*{allowed}"):
        Params(**{name: -1.0})
    if zero_ok:
        assert getattr(Params(**{name: 0.0}), name) == 0.0
    else:
        with pytest.raises(pl.PendulabError, match=allowed):
            Params(**{name: 0.0})
    for bad in (paper * 1001, 1e300):
        with pytest.raises(pl.PendulabError, match=rf"Params: {name} = .* is out of range: "
                                                   rf"{allowed}"):
            Params(**{name: bad})
    for ok in (paper * 1000, paper / 1000):
        assert getattr(Params(**{name: ok}), name) == ok


def test_unknown_names_and_non_numbers():
    with pytest.raises(pl.PendulabError, match=r"Params: unknown key mc: allowed m_c, m_p"):
        Params(mc=1.0)
    with pytest.raises(pl.PendulabError, match=r"Params: m_c = 'heavy' is out of range: "
                                               r"allowed \[0.00094, 940\] kg$"):
        Params(m_c="heavy")
    with pytest.raises(pl.PendulabError, match="Params: m_c = True is out of range"):
        Params(m_c=True)


def test_immutable_and_replace_validates():
    p = Params()
    with pytest.raises(AttributeError):
        p.m_c = 2.0  # type: ignore[misc]
    q = p.replace(m_c=1.5)
    assert q.m_c == 1.5 and p.m_c == 0.94
    with pytest.raises(pl.PendulabError):
        p.replace(l_p=-0.1)


def test_copy_and_pickle_roundtrip():
    p = Params(B_c=4.3, m_c=0.57)
    assert copy.deepcopy(p) == p
    assert pickle.loads(pickle.dumps(p)) == p


def test_toml_roundtrip(tmp_path):
    p = Params(B_c=4.3, m_c=0.57)
    path = tmp_path / "rig.toml"
    p.to_toml(path)
    assert Params.from_toml(path) == p
    text = path.read_text()
    assert "[params]" in text and "N s/m" in text


def test_toml_errors_name_the_file_and_field(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[params]\nm_c = -2\n")
    with pytest.raises(pl.PendulabError, match=r"parameter file .*bad.toml: m_c = -2 is out "
                                               r"of range: allowed \[0.00094, 940\] kg"):
        Params.from_toml(bad)
    bad.write_text("[params]\nmass = 2\n")
    with pytest.raises(pl.PendulabError, match=r"bad.toml: unknown key mass: allowed m_c"):
        Params.from_toml(bad)
    bad.write_text("m_c = = 2\n")
    with pytest.raises(pl.PendulabError, match="invalid TOML"):
        Params.from_toml(bad)
    with pytest.raises(pl.PendulabError, match="not found"):
        Params.from_toml(tmp_path / "missing.toml")


def test_batched_parameter_sets_vmap_and_broadcast():
    sets = [Params(m_c=m) for m in (0.8, 0.94, 1.1)]
    batch = stack(sets)
    assert batch.batch_shape == (3,)
    z = jnp.array([0.0, 0.1, 0.2, -0.1])
    by_vmap = jax.vmap(lambda p: pl.lab(z, 1.0, p))(batch)
    by_broadcast = pl.lab(z, 1.0, batch)
    one_by_one = np.stack([pl.lab(z, 1.0, p) for p in sets])
    np.testing.assert_allclose(by_vmap, one_by_one, rtol=1e-14)
    np.testing.assert_allclose(by_broadcast, one_by_one, rtol=1e-14)
    np.testing.assert_allclose(Params.from_array(batch.as_array()).as_array(), batch.as_array())
    with pytest.raises(pl.PendulabError, match=r"Params.from_array: shape = \(11,\) is out of "
                                               r"range: allowed \(\.\.\., 12\)"):
        Params.from_array(np.ones(11))


def test_validation_skips_inside_jit():
    @jax.jit
    def f(m):
        return Params(m_c=m).m_c * 2

    assert float(f(1.0)) == 2.0
