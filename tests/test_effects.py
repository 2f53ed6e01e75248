"""The virtual lab's unmodelled effects (pendulab.virtual_lab.effects) and the hidden rigs
``unknown:SEED`` (pendulab.virtual_lab.unknown): each effect against an independent
computation, the compiled loop's encoders replayed in NumPy, the virtual board bit for
bit, the distribution within its documented ranges, and the secret kept in every file."""

from __future__ import annotations

import math
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pendulab import lqr
from pendulab.cli import main
from pendulab.errors import PendulabError
from pendulab.models import lab
from pendulab.params import Params, read_toml_params
from pendulab.runlog import read_log
from pendulab.sensing import quantize
from pendulab.virtual_lab import load_config, parse_taps, run_lab
from pendulab.virtual_lab.effects import (
    cart_force,
    held_volts,
    late_draws,
    measure,
    motor_voltage,
    pivot_damping,
    plant_inputs,
    with_rig_effects,
)
from pendulab.virtual_lab.kernel import plant_period
from pendulab.virtual_lab.lab import loop_static
from pendulab.virtual_lab.unknown import (
    EFFECTS,
    PARAMETERS,
    WITHOUT_WEIGHT,
    true_parameters,
    unknown_sections,
)

# not the commissioning benchmark's seeds (docs/commission.md): nothing here looks at those
SEEDS = (3, 11, 12)


def _inputs(**values) -> dict:
    """Plant inputs with every effect off but ``values``."""
    cfg = load_config("quanser-ip02")
    out = plant_inputs(cfg)
    out.update({k: jnp.asarray(float(v)) for k, v in values.items()})
    return out


def _mass_matrix(z, p: Params) -> np.ndarray:
    """The lab Lagrangian's mass matrix (paper eq. langrangian_total), written here from the
    kinetic energy, independently of models.py:
    T = 1/2 (m_c + m_p + J_m K_g^2 / r^2) x_dot^2 - m_p l_p cos(a) a_dot x_dot
        + 1/2 (4/3) m_p l_p^2 a_dot^2."""
    m = p.m_c + p.m_p + p.J_m * p.K_g**2 / p.r_mp**2
    c = -p.m_p * p.l_p * math.cos(z[2])
    return np.array([[m, c], [c, 4.0 / 3.0 * p.m_p * p.l_p**2]])


def _acc(model, z, V, p):
    return np.array([float(a) for a in model.accelerations(*z, V, p)])


STATES = [(0.05, 0.3, 0.1, -0.7), (-0.1, -0.02, -0.05, 0.4), (0.0, 1e-4, 3.0, 2.0)]


@pytest.mark.parametrize("z", STATES)
def test_every_effect_off_is_the_model_itself(z):
    p = Params()
    np.testing.assert_array_equal(_acc(with_rig_effects(lab), z, (2.5, _inputs()), p),
                                  _acc(lab, z, 2.5, p))


@pytest.mark.parametrize("z", STATES)
def test_forces_on_the_cart_and_the_pivot_are_generalized_forces(z):
    """The change of the accelerations is M^-1 (F, tau) with the Lagrangian's M, for the
    Stribeck and cable forces F (a NumPy transcription) and the pivot's Coulomb torque."""
    p = Params()
    e = dict(coulomb=0.8, smoothing=0.01, stiction=1.2, stribeck_velocity=0.02,
             cable_stiffness=0.7, cable_bias=0.1, cable_drag=0.3, pivot_friction=8e-4,
             pivot_smoothing=0.01)
    v = z[1]
    F = (-(0.8 + 0.4 * math.exp(-(v / 0.02) ** 2)) * math.tanh(v / 0.01)
         - 0.7 * z[0] + 0.1 - 0.3 * v)
    tau = -8e-4 * math.tanh(z[3] / 0.01)
    assert float(cart_force(z[0], v, _inputs(**e))) == pytest.approx(F, rel=1e-12)
    got = _acc(with_rig_effects(lab), z, (1.0, _inputs(**e)), p) - _acc(lab, z, 1.0, p)
    want = np.linalg.solve(_mass_matrix(z, p), [F, tau])
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


def test_the_pivot_torque_has_its_limit_at_rest():
    p = Params()
    e = _inputs(pivot_friction=5e-4, pivot_smoothing=0.02)
    assert float(pivot_damping(jnp.asarray(0.0), e)) == 5e-4 / 0.02
    assert float(pivot_damping(jnp.asarray(1e-12), e)) == pytest.approx(5e-4 / 0.02, 1e-15)
    z = (0.0, 0.0, 0.0, 1e-12)  # upright at rest but for a creep: no cancellation
    got = _acc(with_rig_effects(lab), z, (0.0, e), p) - _acc(lab, z, 0.0, p)
    want = np.linalg.solve(_mass_matrix(z, p), [0.0, -5e-4 * 1e-12 / 0.02])
    np.testing.assert_allclose(got, want, rtol=1e-9)


def test_amplifier_and_dead_zone():
    V = np.linspace(-10, 10, 2001)
    e = {"amplifier_gain": 0.9, "amplifier_offset": 0.05, "dead_zone": 0.3}
    u = 0.9 * V + 0.05
    want = np.where(u > 0.3, u - 0.3, np.where(u < -0.3, u + 0.3, 0.0))
    np.testing.assert_allclose(motor_voltage(V, e, xp=np), want, atol=1e-15)
    off = {"amplifier_gain": 1.0, "amplifier_offset": 0.0, "dead_zone": 0.0}
    np.testing.assert_array_equal(motor_voltage(V, off, xp=np), V)


def _play(x: np.ndarray, width: float, start: float) -> np.ndarray:
    """The play (backlash) operator, written as a loop."""
    out, p = [], start
    for xi in x:
        if xi - p > width / 2:
            p = xi - width / 2
        elif p - xi > width / 2:
            p = xi + width / 2
        out.append(p)
    return np.asarray(out)


def test_the_encoder_reads_through_its_play():
    x = 0.01 * np.sin(np.linspace(0, 12, 600))
    s = {"backlash": 2e-3, "x_scale_error": 0.0, "alpha_offset": 0.0}
    got, play = [], 0.0
    for xi in x:
        seen, _, play = measure(xi, 0.0, play, s, xp=np)
        got.append(seen)
    np.testing.assert_allclose(got, _play(x, 2e-3, 0.0), atol=1e-15)
    # at a reversal the reading stands still until the gap is crossed
    k = int(np.argmax(x))
    assert got[k + 5] == got[k]


def test_held_volts_switch_at_the_lateness():
    h = 1e-3
    np.testing.assert_array_equal(held_volts(2.0, -1.0, 0.0, h, 2, xp=np), [2.0, 2.0])
    np.testing.assert_array_equal(held_volts(2.0, -1.0, h, h, 2, xp=np), [-1.0, 2.0])
    np.testing.assert_allclose(held_volts(2.0, -1.0, 1.5 * h, h, 2, xp=np), [-1.0, 0.5])
    draws = np.asarray(late_draws(jax.random.PRNGKey(0), 20000, 1e-4, 2e-3))
    assert abs(draws.mean() - 1e-4) < 4e-6 and draws.max() <= 2e-3
    assert not np.any(np.asarray(late_draws(jax.random.PRNGKey(0), 100, 0.0, 2e-3)))


def test_a_late_update_holds_the_previous_voltage():
    """One plant period with the update one plant step late: the first step at V_prev."""
    cfg = load_config("quanser-ip02").replace(effects={"jitter": 1e-4})
    s = loop_static(cfg)
    assert s.effects and s.substeps == 2
    e = plant_inputs(cfg)
    p, z = Params(), tuple(jnp.asarray(v) for v in (0.01, 0.1, 0.02, -0.3))
    zero = (jnp.asarray(0), jnp.asarray(jnp.nan), 0)
    late = plant_period(z, (jnp.asarray(3.0), jnp.asarray(-2.0), jnp.asarray(1e-3), e),
                        *zero[:2], zero[2], p, {"track": jnp.asarray(0.4)}, s)[0]
    model = with_rig_effects(lab)
    from pendulab.integrators import rk4

    ref = rk4(model, rk4(model, z, (-2.0, e), p, 1e-3), (3.0, e), p, 1e-3)
    np.testing.assert_allclose([float(a) for a in late], [float(a) for a in ref], rtol=1e-12)


def test_the_compiled_loops_encoders_replayed_in_numpy():
    """The lab's measured positions are the true state through the play, the scale error
    and the zero error, on the encoders' grid (the record has the true state)."""
    cfg = load_config("quanser-ip02").replace(
        effects={"backlash": 1e-4, "x_scale_error": 0.012, "alpha_offset": 0.003},
        protocol={"duration": 2.0, "runs": 2})
    res = run_lab(lqr.design("lab"), cfg)
    q = np.array([cfg.sensors.x_resolution, cfg.sensors.alpha_resolution])
    for i in range(2):
        x_seen = _play(res.z[i, :, 0], 1e-4, res.z0[i, 0]) * 1.012
        want = quantize(np.stack([x_seen, res.z[i, :, 2] + 0.003], -1), q, xp=np)
        np.testing.assert_array_equal(res.y[i], want)


@pytest.mark.slow
def test_effects_change_the_run_and_off_leaves_it_alone():
    base = load_config("quanser-ip02").replace(protocol={"duration": 3.0, "runs": 1})
    ctrl = lqr.design("lab")
    ref = run_lab(ctrl, base)
    same = run_lab(ctrl, base.replace(effects={"stribeck_velocity": 0.03}))  # shape only
    np.testing.assert_array_equal(ref.z, same.z)
    for change in ({"dead_zone": 0.2}, {"cable_bias": 0.3}, {"jitter": 2e-4},
                   {"pivot_friction": 5e-4}, {"amplifier_gain": 0.9}):
        other = run_lab(ctrl, base.replace(effects=change))
        assert not np.array_equal(ref.z, other.z), change


@pytest.mark.parametrize(("section", "change", "text"), [
    ("effects", {"stiction": -0.5}, "stiction = -0.5 is out of range: allowed [0, 100] N"),
    ("effects", {"jitter": 0.01}, "jitter = 0.01 is out of range"),
    ("effects", {"amplifier_gain": 0.0}, "amplifier_gain = 0 is out of range"),
    ("effects", {"backlash": math.nan}, "backlash = nan is out of range"),
    ("effects", {"wobble": 1.0}, "wobble"),
])
def test_bad_effects_are_one_line_errors(section, change, text):
    cfg = load_config("quanser-ip02").replace(plant={"coulomb_friction": 1.0})
    with pytest.raises(PendulabError) as err:
        cfg.replace("rig.toml", **{section: change})
    assert text in str(err.value) and "\n" not in str(err.value)


def test_pivot_friction_needs_a_model_with_hinge_damping():
    cfg = load_config("quanser-ip02").replace(plant={"model": "lti"})
    with pytest.raises(PendulabError, match=r"pivot_friction = 0\.001 is out of range"):
        cfg.replace("x", effects={"pivot_friction": 1e-3})


def test_a_stiction_below_the_coulomb_level_is_no_peak():
    e = _inputs(coulomb=1.0, stiction=0.4, stribeck_velocity=0.02)
    for v in (-0.05, 0.001, 0.3):
        assert float(cart_force(0.0, v, e)) == pytest.approx(-math.tanh(v / 0.01), rel=1e-12)


def test_a_too_narrow_friction_band_is_refused():
    cfg = load_config("quanser-ip02").replace(
        plant={"coulomb_friction": 0.5, "friction_smoothing": 1e-4},
        effects={"stiction": 3.0}, protocol={"duration": 1.0, "runs": 1})
    with pytest.raises(PendulabError, match="friction_smoothing"):
        run_lab(lqr.design("lab"), cfg)


# -- hidden rigs ---------------------------------------------------------------------
def test_unknown_rigs_are_drawn_within_the_documented_ranges():
    light = 0
    for seed in range(200):
        sec = unknown_sections(seed)
        assert sec == unknown_sections(seed)  # deterministic
        off = sec["plant"]["param_offset"]
        is_light = off["m_c"] < -0.3
        light += is_light
        for r in PARAMETERS:
            base = WITHOUT_WEIGHT.get(r.key, 1.0) if is_light else 1.0
            u = (1 + off[r.key]) / base - 1
            assert r.low - 1e-12 <= u <= r.high + 1e-12, (seed, r.key)
        values = {**sec["effects"], "coulomb_friction": sec["plant"]["coulomb_friction"]}
        for r in EFFECTS:
            v = values[r.key]
            if r.key == "stiction":
                v /= values["coulomb_friction"]
            elif r.key == "alpha_offset":
                v /= 2 * math.pi / 4096
            assert r.low - 1e-12 <= v <= r.high + 1e-12, (seed, r.key)
    assert 30 <= light <= 70  # a quarter of the carts without their weight
    assert unknown_sections(3) != unknown_sections(11)


@pytest.mark.parametrize("seed", SEEDS)
def test_unknown_rigs_are_valid_configs_with_every_effect(seed):
    cfg = load_config(f"unknown:{seed}")
    assert cfg.hidden and cfg.name == f"unknown:{seed}" and not cfg.plant.param_spread
    assert loop_static(cfg).effects


@pytest.mark.parametrize("seed", SEEDS)
def test_a_hidden_rigs_revealed_parameters_are_those_its_runs_take(seed):
    from pendulab.params import NAMES, Params
    from pendulab.virtual_lab.draws import true_params

    cfg = load_config(f"unknown:{seed}")
    runs, revealed = true_params(cfg), true_parameters(seed)
    for name in NAMES:
        assert np.allclose(np.asarray(getattr(runs, name)), getattr(revealed, name),
                           rtol=1e-12, atol=0), name
    heavier = Params().replace(m_c=2.0 * Params().m_c)
    assert true_parameters(seed, heavier).m_c == pytest.approx(2.0 * revealed.m_c)


@pytest.mark.parametrize("name", ["unknown:", "unknown:-1", "unknown:x", "unknown:1e3",
                                  "unknown:99999999999"])
def test_bad_unknown_names_are_one_line_errors(name, tmp_path, capsys):
    code = main(["lab", "--preset", name, "--policy", "lqr", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "--preset" in err and "unknown:SEED" in err


def test_a_hidden_rigs_config_file_keeps_the_secret_and_reloads_equal(tmp_path):
    cfg = load_config("unknown:3").replace(protocol={"runs": 2})
    cfg.to_toml(tmp_path / "c.toml")
    text = (tmp_path / "c.toml").read_text()
    data = tomllib.loads(text)
    assert data["base"] == "unknown:3" and set(data) == {"name", "description", "base",
                                                         "protocol"}
    assert data["protocol"] == {"runs": 2}
    assert load_config(tmp_path / "c.toml") == cfg
    cfg.to_toml(tmp_path / "r.toml", reveal=True)
    revealed = tomllib.loads((tmp_path / "r.toml").read_text())
    assert revealed["effects"]["backlash"] == cfg.effects.backlash
    assert load_config(tmp_path / "r.toml") == cfg


def test_lab_on_a_hidden_rig_writes_no_truth_unless_revealed(tmp_path, capsys):
    args = ["lab", "--preset", "unknown:11", "--policy", "lqr", "--runs", "1",
            "--duration", "1", "--no-plots"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0, capsys.readouterr().err
    files = sorted(p.name for p in (tmp_path / "a").rglob("*"))
    assert "truth.toml" not in files
    log = read_log(tmp_path / "a" / "lqr" / "run-1.csv")
    assert not any(k.startswith("true_") for k in log.extra)
    assert "effects" not in tomllib.loads((tmp_path / "a" / "config.toml").read_text())
    assert main([*args, "--out", str(tmp_path / "b"), "--reveal"]) == 0
    p, _ = read_toml_params(tmp_path / "b" / "truth.toml")
    cfg = load_config("unknown:11")
    assert p.m_c == pytest.approx(0.94 * (1 + cfg.plant.param_offset["m_c"]), rel=1e-12)
    log = read_log(tmp_path / "b" / "lqr" / "run-1.csv")
    assert "true_x" in log.extra
    # a hidden rig's parameters are its own
    code = main([*args, "--true-offset", "B_c=0.3", "--out", str(tmp_path / "d")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "--true-offset: not with a hidden rig" in err
    # --reveal on a rig that hides nothing is a mistake worth a line
    code = main(["lab", "--preset", "quanser-ip02", "--policy", "lqr", "--reveal",
                 "--out", str(tmp_path / "c")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "--reveal" in err


def test_an_experiment_on_a_hidden_rig_writes_no_truth(tmp_path, capsys):
    code = main(["lab", "--excite", "chirp", "--preset", "unknown:12", "--runs", "1",
                 "--duration", "1", "--out", str(tmp_path)])
    assert code == 0, capsys.readouterr().err
    assert not list(tmp_path.glob("*truth*"))
    assert load_config(tmp_path / "chirp-hanging-config.toml") == load_config("unknown:12").replace(
        protocol={"duration": 1.0, "runs": 1, "taps": []}, safety={"watchdog": False})


@pytest.mark.slow
def test_the_virtual_board_gives_a_hidden_rigs_lab_run_bit_for_bit(tmp_path, capsys):
    code = main(["rig", "--board", "virtual:unknown:3", "--policy", "lqr", "--duration", "4",
                 "--seed", "2", "--taps", "2:+6deg", "--out", str(tmp_path), "--reveal"])
    assert code == 0, capsys.readouterr().err
    rig = read_log(tmp_path / "rig.csv")
    cfg = load_config("unknown:3").replace(protocol={"duration": 4.0, "seed": 2,
                                                     "taps": parse_taps("2:+6deg")})
    lab_run = run_lab(lqr.design("lab"), cfg)
    ref = lab_run.log(0)
    assert len(rig.t) == len(ref.t) == 2000
    for name in ("x", "alpha", "x_dot", "alpha_dot"):
        np.testing.assert_array_equal(getattr(rig, name), getattr(ref, name), err_msg=name)
    np.testing.assert_array_equal(rig.extra["V_cmd"], ref.extra["V_cmd"])
    np.testing.assert_array_equal(rig.V[:-1], ref.V[1:])
    assert load_config(tmp_path / "board.toml").effects == cfg.effects
    p, _ = read_toml_params(tmp_path / "truth.toml")
    assert p == Params(**{k: float(np.asarray(v)[0]) for k, v in
                          lab_run.true_params.as_dict().items()})
