"""The models against independent derivations.

The lab and simplified models are compared with a symbolic Euler–Lagrange derivation
(sympy) from the paper's Lagrangian (eq. ``eq:langrangian_total``) and generalized forces
(eq. ``eq:Lagrangian``); the LTI model with the paper's printed matrices, typed in here
independently, and with the Jacobian of the simplified model.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pendulab as pl
from pendulab.models import lagrangian_energy
from pendulab.params import NAMES

sp = pytest.importorskip("sympy")


@functools.cache
def euler_lagrange(kind: str):
    """Accelerations (x'', alpha'') from the Lagrangian, as a NumPy function of
    (x_dot, alpha, alpha_dot, V, *params in table order)."""
    t = sp.symbols("t")
    P = sp.symbols(" ".join(NAMES), positive=True)
    m_c, m_p, l_p, g, r_mp, R_m, B_p, B_c, K_g, K_m, K_t, J_m = P
    V = sp.symbols("V", real=True)
    x, a = sp.Function("x")(t), sp.Function("alpha")(t)
    xd, ad = x.diff(t), a.diff(t)
    if kind == "lab":  # eq. langrangian_total, verbatim
        L = sp.Rational(1, 2) * (
            m_c * xd**2 + J_m * (K_g / r_mp * xd) ** 2
            + m_p * (xd**2 - 2 * l_p * sp.cos(a) * ad * xd + l_p**2 * ad**2)
            + sp.Rational(1, 3) * m_p * l_p**2 * ad**2
        ) - m_p * g * l_p * sp.cos(a)
        Q_x_damp, Q_a = -B_c * xd, -B_p * ad
    else:  # simplified: point mass, no J_m, no damping
        L = sp.Rational(1, 2) * (
            (m_c + m_p) * xd**2 - 2 * m_p * l_p * sp.cos(a) * ad * xd + m_p * l_p**2 * ad**2
        ) - m_p * g * l_p * sp.cos(a)
        Q_x_damp, Q_a = 0, 0
    F_c = K_g * K_t / (R_m * r_mp) * (V - K_g * K_m * xd / r_mp)
    eqs = [
        sp.diff(L.diff(xd), t) - L.diff(x) - (F_c + Q_x_damp),
        sp.diff(L.diff(ad), t) - L.diff(a) - Q_a,
    ]
    xdd_s, add_s, xd_s, a_s, ad_s = sp.symbols("xdd add xd a ad", real=True)
    subs = {x.diff(t, 2): xdd_s, a.diff(t, 2): add_s}
    eqs = [e.subs(subs).subs({xd: xd_s, ad: ad_s}).subs({a: a_s}) for e in eqs]
    # Linear in the accelerations: M q'' = b, solved by Cramer's rule (sp.solve is slow).
    M, b = sp.linear_eq_to_matrix(eqs, [xdd_s, add_s])
    det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
    xdd = (b[0] * M[1, 1] - M[0, 1] * b[1]) / det
    add = (M[0, 0] * b[1] - M[1, 0] * b[0]) / det
    return sp.lambdify((xd_s, a_s, ad_s, V, *P), [xdd, add], "numpy")


def random_cases(rng: np.random.Generator, n: int):
    z = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-5, 5, n),
                         rng.uniform(-np.pi, np.pi, n), rng.uniform(-20, 20, n)])
    V = rng.uniform(-10, 10, n)
    nominal = pl.Params().as_array()
    P = nominal * rng.uniform(0.5, 2.0, (n, len(NAMES)))
    return z, V, P


def max_rel_err(ours, ref):
    ours, ref = np.asarray(ours), np.asarray(ref)
    return float(np.max(np.abs(ours - ref) / np.maximum(np.abs(ref), 1e-12 * np.max(np.abs(ref)))))


@pytest.mark.parametrize("kind", ["lab", "simplified"])
def test_model_equals_symbolic_euler_lagrange(kind):
    rng = np.random.default_rng(0)
    z, V, P = random_cases(rng, 500)
    ref = np.array(euler_lagrange(kind)(z[:, 1], z[:, 2], z[:, 3], V, *P.T))
    dz = pl.get_model(kind)(z, V, pl.Params.from_array(P))
    assert max_rel_err(dz[:, 1], ref[0]) < 1e-10
    assert max_rel_err(dz[:, 3], ref[1]) < 1e-10
    np.testing.assert_array_equal(dz[:, 0], z[:, 1])
    np.testing.assert_array_equal(dz[:, 2], z[:, 3])


def test_printed_lab_model_is_not_the_lagrangian_one():
    """The errata are real: the printed equations differ, by the two documented terms."""
    rng = np.random.default_rng(1)
    z, V, P = random_cases(rng, 200)
    ref = np.array(euler_lagrange("lab")(z[:, 1], z[:, 2], z[:, 3], V, *P.T))
    printed = pl.lab_as_printed(z, V, pl.Params.from_array(P))
    assert max_rel_err(printed[:, 1], ref[0]) > 1e-2
    # At nominal parameters, alpha = 0: the printed D is ~15 % too large ...
    p = pl.Params()
    D_true = (4 * p.m_c + p.m_p) * p.r_mp**2 + 4 * p.J_m * p.K_g**2
    D_printed = 4 * (p.m_c + p.m_p) * p.r_mp**2 + 4 * p.J_m * p.K_g**2
    assert 0.14 < D_printed / D_true - 1 < 0.16
    # ... and the direct voltage effect on alpha'' is r_mp times (~1/157) too small.
    B_lab = pl.linearize("lab")[1]
    B_printed = pl.linearize("lab-as-printed")[1]
    ratio = float(B_printed[3, 0] / B_lab[3, 0]) * D_printed / D_true
    assert ratio == pytest.approx(p.r_mp, rel=1e-12)


def printed_lti(p: pl.Params):
    """eq. LTI_with_Control, typed from the paper."""
    k = p.K_g**2 * p.K_t * p.K_m / (p.R_m * p.r_mp**2 * p.m_c)
    A = np.array([[0, 1, 0, 0],
                  [0, -k, p.m_p * p.g / p.m_c, 0],
                  [0, 0, 0, 1],
                  [0, -k / p.l_p, (p.m_c + p.m_p) * p.g / (p.m_c * p.l_p), 0]])
    B = np.array([[0], [p.K_g * p.K_t / (p.R_m * p.r_mp * p.m_c)], [0],
                  [p.K_g * p.K_t / (p.R_m * p.r_mp * p.m_c * p.l_p)]])
    return A, B


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lti_is_jacobian_of_simplified_and_the_printed_matrices(seed):
    rng = np.random.default_rng(seed)
    p = pl.Params() if seed == 0 else pl.Params.from_array(
        pl.Params().as_array() * rng.uniform(0.5, 2.0, 12))
    A_ref, B_ref = printed_lti(p)
    for model in ("simplified", "lti"):
        A, B = pl.linearize(model, 0.0, 0.0, p)
        np.testing.assert_allclose(A, A_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(B, B_ref, rtol=1e-12, atol=1e-12)
    A, B = pl.lti_matrices(p)
    np.testing.assert_allclose(A, A_ref, rtol=1e-13)
    np.testing.assert_allclose(B, B_ref, rtol=1e-13)


def test_lab_linearization_differs_from_lti():
    """The lab model's own LTI has damping terms the paper's LTI lacks."""
    A_lab, _ = pl.linearize("lab")
    A_lti, _ = pl.linearize("lti")
    assert A_lab[3, 3] < 0 and A_lti[3, 3] == 0
    assert abs(A_lab[1, 1] / A_lti[1, 1] - 1) > 0.05


def test_power_balance_of_lab_model():
    """dE/dt = (F_c - B_c x_dot) x_dot - B_p alpha_dot^2 along the lab model, any V."""
    rng = np.random.default_rng(3)
    z, V, P = random_cases(rng, 100)
    for zi, vi, pi in zip(z, V, P, strict=True):
        p = pl.Params.from_array(pi)
        dE = jnp.dot(jax.grad(lambda s, p=p: lagrangian_energy("lab", s, p))(jnp.asarray(zi)),
                     pl.lab(zi, vi, p))
        F_c = pl.models.motor_force(zi[1], vi, p)
        expected = (F_c - p.B_c * zi[1]) * zi[1] - p.B_p * zi[3] ** 2
        assert float(dE) == pytest.approx(float(expected), rel=1e-9, abs=1e-9)


def test_lab_model_loses_energy_without_voltage():
    z0 = np.array([0.0, 0.5, 0.6, -2.0])
    tr = pl.simulate("lab", pl.zero(), z0, 5.0, h=1e-3, integrator="rk4")
    E = np.asarray(lagrangian_energy("lab", tr.z))
    assert np.all(np.diff(E) <= 1e-9)
    assert E[-1] < E[0] - 0.1


def test_undamped_simplified_model_conserves_energy():
    """K_m = 0 removes the back-EMF, so at V = 0 the simplified model is conservative."""
    p = pl.Params(K_m=0.0)
    z0 = np.array([0.0, 0.3, 0.5, 1.0])
    rk = pl.simulate("simplified", pl.zero(), z0, 5.0, p, h=1e-3, integrator="rk4")
    E = np.asarray(lagrangian_energy("simplified", rk.z, p))
    assert np.max(np.abs(E - E[0])) / abs(E[0]) < 1e-9
    # Over a fixed horizon the energy error shrinks at each integrator's order.
    errors = {}
    for integrator in ("semi-implicit-euler", "rk4"):
        for h in (2e-3, 1e-3):
            tr = pl.simulate("simplified", pl.zero(), z0, 2.0, p, h=h, integrator=integrator)
            E = np.asarray(lagrangian_energy("simplified", tr.z, p))
            errors[integrator, h] = np.max(np.abs(E - E[0]))
    assert np.log2(errors["semi-implicit-euler", 2e-3] / errors["semi-implicit-euler", 1e-3]
                   ) == pytest.approx(1.0, abs=0.25)
    assert np.log2(errors["rk4", 2e-3] / errors["rk4", 1e-3]) == pytest.approx(4.0, abs=0.4)


@pytest.mark.slow
@pytest.mark.parametrize("model", ["lab", "simplified", "lti"])
def test_upright_is_unstable_with_the_predicted_eigenvalue(model):
    A, _ = pl.linearize(model)
    eig = np.linalg.eigvals(np.asarray(A))
    lam = float(np.max(eig.real))
    assert lam > 3.0  # one unstable real pole near sqrt(g/l) scale
    # A tiny push grows at the rate the linearization predicts.
    z0 = np.array([0.0, 0.0, 1e-7, 0.0])
    ts = np.linspace(0.0, 2.0, 3)
    zs = np.asarray(pl.solve_reference(model, z0, ts))
    rate = np.log(abs(zs[2, 2]) / abs(zs[1, 2])) / (ts[2] - ts[1])
    assert rate == pytest.approx(lam, rel=2e-2)


def test_models_are_holomorphic_and_batched():
    z = jnp.array([[0.01, 0.1, 0.2, -0.3], [0.0, 0.0, -0.1, 0.2]])
    p = pl.Params()
    for name in pl.MODELS:
        f = pl.get_model(name)
        dz = f(z, jnp.array([1.0, -2.0]), p)
        assert dz.shape == (2, 4)
        # complex step equals forward-mode AD for d f / d K_t
        h = 1e-30
        cs = jnp.imag(f(z, 1.5, p.unchecked_replace(K_t=p.K_t + 1j * h))) / h
        fwd = jax.jvp(lambda kt, f=f: f(z, 1.5, p.unchecked_replace(K_t=kt)),
                      (p.K_t,), (1.0,))[1]
        np.testing.assert_allclose(cs, fwd, rtol=1e-12, atol=1e-12)
        jac = jax.jacrev(lambda s, f=f: f(s, 0.0, p))(z[0])
        assert jac.shape == (4, 4)


def test_scalar_path_equals_jax_path():
    z = (0.05, -0.2, 0.15, 0.7)
    for name in pl.MODELS:
        f = pl.get_model(name)
        np.testing.assert_allclose(f.scalar_fields(z, 3.0, pl.Params()),
                                   f(np.array(z), 3.0), rtol=1e-14, atol=1e-15)


def test_registry_accepts_user_models_and_rejects_unknown_names():
    def accel(x, x_dot, alpha, alpha_dot, V, p, xp):
        return V / p.m_c + 0.0 * x, 0.0 * alpha

    m = pl.register_model(pl.Model("test-free-cart", accel, "a free cart"), overwrite=True)
    assert pl.get_model("test-free-cart") is m
    np.testing.assert_allclose(m(np.zeros(4), 0.94), [0.0, 1.0, 0.0, 0.0])
    with pytest.raises(pl.PendulabError, match="model = 'nope' is out of range: allowed one of"):
        pl.get_model("nope")
    with pytest.raises(pl.PendulabError, match="already registered"):
        pl.register_model(pl.Model("lab", accel, ""))
