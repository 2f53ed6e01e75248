"""Tests of the Gymnasium environments (pendulab.envs)."""

from __future__ import annotations

import math
import subprocess
import sys
import warnings

import gymnasium as gym
import jax
import numpy as np
import pytest
from gymnasium.envs.functional_jax_env import FunctionalJaxEnv
from gymnasium.utils.env_checker import check_env

import pendulab
from pendulab import Params, PendulabError
from pendulab.controllers import constant
from pendulab.envs import ENV_IDS, register_envs
from pendulab.envs.cartpole import PendulabCartPoleEnv
from pendulab.envs.functional import CartPoleFunctional, EnvParams
from pendulab.envs.render import ROD
from pendulab.envs.vector import PendulabCartPoleVectorEnv
from pendulab.params import stack
from pendulab.simulation import control_step

IDS = list(ENV_IDS)
LAB = "pendulab/LabCartPole-v0"

# Recommendations check_env prints for every env with a volt-scaled action space or an
# unbounded observation space (MuJoCo's envs get them too); anything else fails a test.
EXPECTED_WARNINGS = ("symmetric and normalized space", "minimum value is -infinity",
                     "maximum value is infinity")


def volts(v: float) -> np.ndarray:
    return np.array([v], dtype=np.float32)


def reset_at(env: gym.Env, z0) -> np.ndarray:
    obs, _ = env.reset(options={"state": z0})
    return obs


def unexpected(caught) -> list[str]:
    return [str(w.message) for w in caught
            if not any(text in str(w.message) for text in EXPECTED_WARNINGS)]


# -- registration -----------------------------------------------------------------------
def test_ids_registered_with_time_limit_and_vector_entry_point():
    for env_id, model in ENV_IDS.items():
        spec = gym.spec(env_id)
        assert spec.max_episode_steps == 2000
        assert spec.kwargs == {"model": model}
        assert spec.vector_entry_point == "pendulab.envs.vector:PendulabCartPoleVectorEnv"
    assert set(IDS) == {"pendulab/LabCartPole-v0", "pendulab/SimplifiedCartPole-v0",
                        "pendulab/LTICartPole-v0"}


def test_register_envs_is_idempotent():
    before = {env_id: gym.spec(env_id) for env_id in IDS}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        register_envs()
        register_envs()
    assert not caught
    assert all(gym.spec(env_id) is spec for env_id, spec in before.items())


def test_import_does_not_load_environment_modules():
    code = ("import sys, pendulab; "
            "print(sorted(m for m in sys.modules if m.startswith('pendulab.envs.')), "
            "'matplotlib' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[] False"


def test_make_uses_the_registered_model():
    for env_id, model in ENV_IDS.items():
        env = gym.make(env_id)
        assert env.unwrapped.config.model is pendulab.get_model(model)
        assert isinstance(env.unwrapped, PendulabCartPoleEnv)


# -- API checkers -----------------------------------------------------------------------
@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_check_env(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert unexpected(caught) == []


@pytest.mark.parametrize("env_id", IDS)
def test_stable_baselines3_check_env(env_id):
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    sb3_checker.check_env(gym.make(env_id).unwrapped, warn=True)


def test_spaces():
    env = gym.make(LAB)
    assert env.observation_space == gym.spaces.Box(-np.inf, np.inf, (4,), np.float64)
    assert env.action_space == gym.spaces.Box(-10.0, 10.0, (1,), np.float32)
    obs, info = env.reset(seed=1)
    assert obs.dtype == np.float64 and obs.shape == (4,) and info == {}
    env = gym.make(LAB, voltage_limit=6.0)
    assert env.action_space == gym.spaces.Box(-6.0, 6.0, (1,), np.float32)


# -- reward, termination, truncation ----------------------------------------------------
@pytest.mark.parametrize("env_id", IDS)
def test_reward_and_termination_at_the_bounds(env_id):
    # With g = 0, V = 0 and zero velocities every model is at rest, so the next state is
    # exactly the initial one and the bounds can be probed to the last bit.
    # The functional and vector envs must draw the same line.
    env = gym.make(env_id, params={"g": 0.0})
    fenv = CartPoleFunctional(model=ENV_IDS[env_id], params={"g": 0.0})
    just_out = math.nextafter(0.2, 1.0)
    cases = [((0.2, 0, 0.2, 0), 1.0), ((-0.2, 0, -0.2, 0), 1.0), ((0.2, 0, -0.2, 0), 1.0),
             ((just_out, 0, 0, 0), 0.0), ((-just_out, 0, 0, 0), 0.0),
             ((0, 0, just_out, 0), 0.0), ((0, 0, -just_out, 0), 0.0)]
    for z0, reward in cases:
        reset_at(env, z0)
        obs, r, terminated, truncated, _ = env.step(volts(0.0))
        assert tuple(obs) == tuple(float(v) for v in z0)
        assert (r, terminated, truncated) == (reward, reward == 0.0, False), z0
        state = jax.numpy.asarray(z0, dtype=float)
        nxt = fenv.transition(state, jax.numpy.zeros(1))
        np.testing.assert_array_equal(nxt, state)
        assert float(fenv.reward(state, jax.numpy.zeros(1), nxt)) == reward
        assert bool(fenv.terminal(nxt)) == (reward == 0.0)
    venv = gym.make_vec(env_id, num_envs=len(cases), vectorization_mode="vector_entry_point",
                        params={"g": 0.0})
    venv.reset(options={"state": [z0 for z0, _ in cases]})
    _, r, terminated, _, _ = venv.step(np.zeros(len(cases)))
    assert r.tolist() == [reward for _, reward in cases]
    assert terminated.tolist() == [reward == 0.0 for _, reward in cases]


def test_reward_and_termination_use_the_next_state():
    env = gym.make(LAB)
    reset_at(env, (0.201, -2.0, 0.0, 0.0))  # outside, moving back inside
    obs, r, terminated, _, _ = env.step(volts(0.0))
    assert abs(obs[0]) < 0.2 and r == 1.0 and not terminated
    reset_at(env, (0.199, 2.0, 0.0, 0.0))  # inside, leaving
    obs, r, terminated, _, _ = env.step(volts(0.0))
    assert obs[0] > 0.2 and r == 0.0 and terminated


def test_thresholds_are_configurable():
    env = gym.make(LAB, x_threshold=0.5, alpha_threshold=0.3, params={"g": 0.0})
    for z0, reward in [((0.45, 0, 0.25, 0), 1.0), ((0.55, 0, 0, 0), 0.0),
                       ((0, 0, 0.35, 0), 0.0)]:
        reset_at(env, z0)
        assert env.step(volts(0.0))[1] == reward


def test_voltage_is_clipped_to_the_limit():
    env = gym.make(LAB, voltage_limit=5.0)
    z0 = (0.01, 0.0, 0.02, 0.0)
    results = []
    for v in (5.0, 50.0, np.inf):
        reset_at(env, z0)
        obs, *_, info = env.step(volts(v))
        results.append(obs)
        assert info["voltage"] == 5.0
    np.testing.assert_array_equal(results[0], results[1])
    np.testing.assert_array_equal(results[0], results[2])
    reset_at(env, z0)
    assert env.step(volts(-7.0))[4]["voltage"] == -5.0
    with pytest.raises(PendulabError, match="action"):
        env.step(volts(np.nan))


def test_equilibrium_runs_to_the_registered_time_limit():
    env = gym.make(LAB)
    reset_at(env, (0.0, 0.0, 0.0, 0.0))  # upright equilibrium: V = 0 keeps it exactly
    total, steps = 0.0, 0
    while True:
        _, r, terminated, truncated, _ = env.step(volts(0.0))
        total, steps = total + r, steps + 1
        if terminated or truncated:
            break
    assert (steps, total, terminated, truncated) == (2000, 2000.0, False, True)


def test_max_episode_steps_truncates():
    env = gym.make(LAB, max_episode_steps=5)
    reset_at(env, (0.0, 0.0, 0.0, 0.0))
    flags = [env.step(volts(0.0))[2:4] for _ in range(5)]
    assert flags == [(False, False)] * 4 + [(False, True)]


@pytest.mark.filterwarnings("ignore:.*already returned terminated = True")  # on purpose
def test_divergence_gives_nan_and_termination_not_an_exception():
    # A huge step makes the explicit integrator blow up: inf, then math.sin(inf) raises
    # inside the core; the env reports a NaN state, terminated, as the JAX env does.
    env = gym.make(LAB, h=100.0, x_threshold=1e300, alpha_threshold=1e300)
    env.reset(seed=0)
    for _ in range(20):
        obs, r, terminated, _, _ = env.step(volts(10.0))
        if np.isnan(obs).all():
            break
    assert np.isnan(obs).all() and r == 0.0 and terminated


def test_env_pickles():
    import pickle

    env = gym.make(LAB, x_threshold=0.3, params={"m_c": 1.1}).unwrapped
    copy = pickle.loads(pickle.dumps(env))
    assert copy.config == env.config


def test_spec_with_a_params_object_can_be_remade():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make(LAB, params=Params(m_c=1.2))
        gym.make(env.spec)


# -- seeding ------------------------------------------------------------------------------
def rollout(env: gym.Env, seed: int | None, n: int = 60) -> np.ndarray:
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(5)
    out = [obs]
    for _ in range(n):
        obs, _, terminated, truncated, _ = env.step(volts(rng.uniform(-10, 10)))
        out.append(obs)
        if terminated or truncated:
            break
    return np.array(out)


def test_same_seed_same_episode():
    a, b = gym.make(LAB), gym.make(LAB)
    np.testing.assert_array_equal(rollout(a, 42), rollout(b, 42))
    assert not np.array_equal(rollout(a, 42)[0], rollout(a, 43)[0])
    # Unseeded resets continue the seeded generator: reproducible sequences.
    a.reset(seed=7)
    b.reset(seed=7)
    np.testing.assert_array_equal(a.reset()[0], b.reset()[0])


def test_initial_state_box():
    env = gym.make(LAB)
    starts = np.array([env.reset(seed=s)[0] for s in range(300)])
    assert np.all(np.abs(starts) < 0.08)
    assert np.all(starts.max(axis=0) > 0.07) and np.all(starts.min(axis=0) < -0.07)
    env = gym.make(LAB, init_low=[0.1, 0, -0.01, 0], init_high=[0.1, 0, 0.01, 0])
    obs, _ = env.reset(seed=0)
    assert obs[0] == 0.1 and obs[1] == 0.0 and abs(obs[2]) <= 0.01 and obs[3] == 0.0
    obs, _ = env.reset(options={"init_low": 0.5, "init_high": 0.5})
    np.testing.assert_array_equal(obs, [0.5] * 4)


# -- configuration ------------------------------------------------------------------------
def test_params_as_object_dict_or_toml(tmp_path):
    path = tmp_path / "rig.toml"
    Params(m_c=1.2).to_toml(path)
    envs = [gym.make(LAB, params=p) for p in (Params(m_c=1.2), {"m_c": 1.2}, str(path), path)]
    trajs = [rollout(e, 3) for e in envs]
    for t in trajs[1:]:
        np.testing.assert_array_equal(trajs[0], t)
    assert not np.array_equal(trajs[0], rollout(gym.make(LAB), 3))
    assert all(type(e.unwrapped.config.params.m_c) is float for e in envs)


def test_substeps_h_and_integrator():
    env = gym.make(LAB, h=0.002, substeps=5, integrator="rk4")
    assert env.unwrapped.dt == pytest.approx(0.01)
    assert env.metadata["render_fps"] == pytest.approx(100.0)
    # One action = 5 plant steps of the core's rk4.
    z0 = (0.01, 0.02, 0.03, -0.04)
    reset_at(env, z0)
    obs = env.step(volts(2.0))[0]
    z = z0
    for _ in range(5):
        z = pendulab.rk4(pendulab.lab, z, 2.0, Params(), 0.002, math)
    np.testing.assert_array_equal(obs, z)


BAD_OPTIONS = [
    ({"model": "quantum"}, "model"),
    ({"model": 3}, "model"),
    ({"params": {"m_c": -1.0}}, "m_c"),
    ({"params": {"mass": 1.0}}, "mass"),
    ({"params": 5}, "params"),
    ({"params": "/nonexistent/rig.toml"}, "rig.toml"),
    ({"params": stack([Params(), Params()])}, "params"),
    ({"x_threshold": 0.0}, "x_threshold"),
    ({"x_threshold": float("nan")}, "x_threshold"),
    ({"x_threshold": "wide"}, "x_threshold"),
    ({"alpha_threshold": -0.1}, "alpha_threshold"),
    ({"h": 0}, "h"),
    ({"h": float("inf")}, "h"),
    ({"integrator": "euler"}, "integrator"),
    ({"integrator": ["rk4"]}, "integrator"),
    ({"substeps": 0}, "substeps"),
    ({"substeps": 2.0}, "substeps"),
    ({"substeps": True}, "substeps"),
    ({"init_low": [0, 0, 0]}, "init_low"),
    ({"init_high": float("nan")}, "init_high"),
    ({"init_low": 0.1, "init_high": -0.1}, "init_low"),
    ({"voltage_limit": 0.0}, "voltage_limit"),
    ({"render_width": 10}, "render_width"),
    ({"render_mode": "human3d"}, "render_mode"),
    ({"x_treshold": 0.3}, "x_treshold"),
]


@pytest.mark.parametrize(("options", "field"), BAD_OPTIONS,
                         ids=[f"{k}={v!r}"[:40] for k, v in (next(iter(o.items()))
                                                             for o, _ in BAD_OPTIONS)])
def test_bad_options_raise_one_line_pendulab_error(options, field):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # make() warns about unknown render modes first
        with pytest.raises(PendulabError) as err:
            gym.make(LAB, **options)
    message = str(err.value)
    assert "\n" not in message and field in message


def test_range_messages_name_the_allowed_range():
    with pytest.raises(PendulabError, match=r"^environment: x_threshold = -1 is out of range: "
                       r"allowed \(0, inf\) m$"):
        gym.make(LAB, x_threshold=-1)
    with pytest.raises(PendulabError, match=r"^environment: substeps = 0 is out of range: "
                       r"allowed an integer >= 1$"):
        gym.make(LAB, substeps=0)
    with pytest.raises(PendulabError, match=r"^environment: integrator = 'rk2' is out of "
                       r"range: allowed one of semi-implicit-euler, rk4$"):
        gym.make(LAB, integrator="rk2")
    with pytest.raises(PendulabError, match=r"^environment: render_width = 10 is out of "
                       r"range: allowed an integer in \[32, 4096\]$"):
        gym.make(LAB, render_width=10)
    with pytest.raises(PendulabError, match=r"^environment: init_low\[0\] = 0.1 is out of "
                       r"range: allowed <= init_high\[0\] = -0.1"):
        gym.make(LAB, init_low=0.1, init_high=-0.1)
    with pytest.raises(PendulabError, match=r"^environment: unknown key x_treshold: allowed "
                       r"model, params, x_threshold"):
        gym.make(LAB, x_treshold=0.3)
    with pytest.raises(PendulabError, match=r"unknown key max_episode_steps.*TimeLimit"):
        PendulabCartPoleEnv(max_episode_steps=10)


def test_bad_reset_options_and_actions():
    env = gym.make(LAB)
    for options in ({"start": 0}, {"state": [0, 0, 0]}, {"state": [0, 0, np.nan, 0]},
                    {"state": [0] * 4, "init_low": 0}, {"init_low": 1, "init_high": 0}):
        with pytest.raises(PendulabError):
            env.reset(options=options)
    with pytest.raises(PendulabError, match=r"^reset options: unknown key start: allowed "
                       r"state, init_low, init_high$"):
        env.reset(options={"start": 0})
    with pytest.raises(PendulabError, match=r"^reset options: state = \[0, 0, 0\] is out of "
                       r"range: allowed 4 finite numbers"):
        env.reset(options={"state": [0, 0, 0]})
    # A fresh env: Gymnasium 1.4's PassiveEnvChecker breaks (TypeError in its data-reuse
    # check) when the very first reset raised, as the ones above do on purpose.
    env = gym.make(LAB)
    env.reset(seed=0)
    for action in (np.zeros(2), "ten"):
        with pytest.raises(PendulabError, match="action"):
            env.step(action)
    # Plain floats and lists are accepted.
    env.reset(seed=0)
    a = env.step(1.5)[0]
    env.reset(seed=0)
    np.testing.assert_array_equal(a, env.step([1.5])[0])


def test_vector_options_validated():
    for kwargs, field in [({"num_envs": 0}, "^environment: num_envs = 0 is out of range"),
                          ({"num_envs": 2.0}, "num_envs = 2.0 is out of range"),
                          ({"max_episode_steps": 0}, "max_episode_steps = 0 is out of range"),
                          ({"h": -1.0}, "h = -1 is out of range"),
                          ({"num_envs": 3, "params": stack([Params(), Params()])}, "params")]:
        kwargs = {"num_envs": 2, **kwargs}
        with pytest.raises(PendulabError, match=field) as err:
            gym.make_vec(LAB, vectorization_mode="vector_entry_point", **kwargs)
        assert "\n" not in str(err.value)


# -- native vs functional -----------------------------------------------------------------
@pytest.mark.filterwarnings("ignore:.*already returned terminated = True")  # on purpose
@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize(("integrator", "substeps"),
                         [("semi-implicit-euler", 1), ("rk4", 1), ("semi-implicit-euler", 3)])
def test_native_and_functional_envs_agree(env_id, integrator, substeps):
    options = {"integrator": integrator, "substeps": substeps, "h": 0.01 / substeps}
    env = gym.make(env_id, **options)
    fenv = CartPoleFunctional(model=ENV_IDS[env_id], **options)
    transition, reward, terminal = (jax.jit(f) for f in (fenv.transition, fenv.reward,
                                                          fenv.terminal))
    rng = np.random.default_rng(0)
    z0 = (0.03, -0.05, 0.06, 0.1)
    obs = reset_at(env, z0)
    state = jax.numpy.asarray(z0)
    # Voltages beyond the limit exercise the clipping too; the episode is run past
    # termination (the physics carries on) to compare long trajectories.
    for k, v in enumerate(rng.uniform(-14, 14, 150)):
        obs, r, terminated, _, _ = env.step(volts(v))
        action = jax.numpy.asarray(volts(v))
        new_state = transition(state, action)
        np.testing.assert_allclose(obs, np.asarray(new_state), rtol=1e-10, atol=1e-12,
                                   err_msg=f"step {k}")
        assert r == float(reward(state, action, new_state))
        assert terminated == bool(terminal(new_state))
        state = new_state


@pytest.mark.parametrize(("integrator", "substeps"), [("semi-implicit-euler", 1), ("rk4", 3)])
def test_native_env_step_is_the_control_step_of_simulation(integrator, substeps):
    # The native env integrates Python floats (xp = math, no JAX dispatch per step); it must
    # compute what pendulab.simulation.control_step computes with the voltage held.
    h = 0.01 / substeps
    env = gym.make(LAB, integrator=integrator, substeps=substeps, h=h)
    z0 = (0.03, -0.05, 0.06, 0.1)
    reset_at(env, z0)
    z = tuple(jax.numpy.asarray(v) for v in z0)
    for v in (2.0, -14.0, 7.5):
        obs, _, _, _, info = env.step(volts(v))
        z, V, _ = control_step(pendulab.lab, constant(v), Params(), z, h=h, substeps=substeps,
                               integrator=integrator)
        assert info["voltage"] == float(V) == max(-10.0, min(10.0, v))
        np.testing.assert_allclose(obs, np.asarray(jax.numpy.stack(z)), rtol=1e-12,
                                   atol=1e-15)


def test_functional_env_with_gymnasium_wrappers():
    fenv = CartPoleFunctional(model="lab")
    fenv.transform(jax.jit)
    env = FunctionalJaxEnv(fenv, metadata={"render_modes": [], "jax": True})
    obs, _ = env.reset(seed=0)
    assert obs.shape == (4,) and np.all(np.abs(np.asarray(obs)) <= 0.08)
    obs, r, terminated, _, info = env.step(jax.numpy.asarray([1.0]))
    assert r == 1.0 and not terminated and float(info["voltage"]) == 1.0

    fenv = CartPoleFunctional(model="lab")
    fenv.transform(jax.vmap)
    keys = jax.random.split(jax.random.key(0), 5)
    states = fenv.initial(keys)
    nxt = fenv.transition(states, jax.numpy.zeros((5, 1)), keys)
    assert states.shape == nxt.shape == (5, 4)
    assert fenv.reward(states, jax.numpy.zeros((5, 1)), nxt, keys).shape == (5,)


def test_functional_params_batch_over_rigs():
    fenv = CartPoleFunctional(model="lab")
    base = fenv.default_params
    heavy = fenv.get_default_params(physics=Params(m_p=0.4))
    batch = jax.tree.map(lambda a, b: jax.numpy.stack([a, b]), base, heavy)
    z = jax.numpy.tile(jax.numpy.asarray([0.0, 0.0, 0.1, 0.0]), (2, 1))
    nxt = jax.vmap(fenv.transition, in_axes=(0, None, None, 0))(z, jax.numpy.zeros(1), None,
                                                                batch)
    np.testing.assert_array_equal(nxt[0], fenv.transition(z[0], jax.numpy.zeros(1)))
    assert not np.array_equal(nxt[0], nxt[1])
    assert isinstance(heavy, EnvParams)


# -- vector env ---------------------------------------------------------------------------
def make_vec(n: int, **kwargs) -> PendulabCartPoleVectorEnv:
    env = gym.make_vec(LAB, num_envs=n, vectorization_mode="vector_entry_point", **kwargs)
    assert isinstance(env, PendulabCartPoleVectorEnv)
    return env


def test_vector_env_spaces_and_shapes():
    env = make_vec(8)
    assert env.max_episode_steps == 2000
    assert env.observation_space.shape == (8, 4) and env.action_space.shape == (8, 1)
    assert env.single_action_space == gym.make(LAB).action_space
    obs, info = env.reset(seed=0)
    assert obs.shape == (8, 4) and obs.dtype == np.float64 and np.all(np.abs(obs) <= 0.08)
    obs, reward, terminated, truncated, info = env.step(np.zeros((8, 1), np.float32))
    assert obs.shape == (8, 4) and obs.dtype == np.float64
    assert reward.shape == (8,) and reward.dtype == np.float64
    assert terminated.dtype == truncated.dtype == np.bool_
    assert info["voltage"].shape == (8,) and info["_voltage"].all()
    obs[:] = 0.0  # results are writable NumPy copies
    assert env.step(np.zeros(8))[0].shape == (8, 4)  # (N,) actions work too
    # The default vectorization mode is the vector entry point.
    assert isinstance(gym.make_vec(LAB, num_envs=2), PendulabCartPoleVectorEnv)


def test_vector_env_seeding():
    a, b = make_vec(4), make_vec(4)
    np.testing.assert_array_equal(a.reset(seed=3)[0], b.reset(seed=3)[0])
    acts = np.random.default_rng(0).uniform(-10, 10, (30, 4, 1))
    for act in acts:
        np.testing.assert_array_equal(a.step(act)[0], b.step(act)[0])
    assert not np.array_equal(a.reset(seed=3)[0], a.reset(seed=4)[0])


@pytest.mark.filterwarnings("ignore:.*already returned terminated = True")  # on purpose
def test_vector_env_matches_single_env_and_autoresets():
    starts = np.array([[0.199, 2.0, 0.0, 0.0],     # leaves the bounds on the first step
                       [0.02, -0.1, 0.05, 0.2],
                       [-0.03, 0.1, -0.02, -0.3]])
    venv, single = make_vec(3), gym.make(LAB)
    venv.reset(seed=0, options={"state": starts})
    rng = np.random.default_rng(1)
    acts = rng.uniform(-3, 3, (6, 3, 1))
    singles = []
    for z0 in starts:
        reset_at(single, z0)
        singles.append([single.step(volts(a[0]))[:3] for a in acts[:, len(singles)]])
    for k, act in enumerate(acts):
        obs, reward, terminated, truncated, _ = venv.step(act.astype(np.float32))
        for i in (1, 2):  # the others advance every step, also while env 0 resets
            o, r, t = singles[i][k]
            np.testing.assert_allclose(obs[i], o, rtol=1e-10, atol=1e-12)
            assert (reward[i], terminated[i]) == (r, t)
        if k == 0:
            assert (reward[0], terminated[0], truncated[0]) == (0.0, True, False)
            np.testing.assert_allclose(obs[0], singles[0][0][0], rtol=1e-10)
        if k == 1:  # NEXT_STEP autoreset: a fresh start, no reward, no flags
            assert (reward[0], terminated[0], truncated[0]) == (0.0, False, False)
            assert np.all(np.abs(obs[0]) <= 0.08)
        if k > 1:
            assert reward[0] == 1.0


def test_vector_env_truncates_and_resets():
    env = make_vec(2, max_episode_steps=3)
    env.reset(seed=0, options={"state": np.zeros(4)})
    zero = np.zeros((2, 1))
    flags = [tuple(map(tuple, env.step(zero)[1:4])) for _ in range(5)]
    ones, no, yes = (1.0, 1.0), (False, False), (True, True)
    assert flags[:3] == [(ones, no, no), (ones, no, no), (ones, no, yes)]
    assert flags[3] == ((0.0, 0.0), no, no)  # autoreset step
    assert flags[4] == (ones, no, no)
    env = make_vec(2, max_episode_steps=None)
    env.reset(seed=0, options={"state": np.zeros(4)})
    assert not any(env.step(zero)[3].any() for _ in range(2100))


def test_vector_env_batched_params():
    env = make_vec(2, params=stack([Params(), Params(m_p=0.4)]))
    obs, _ = env.reset(options={"state": [0.0, 0.0, 0.1, 0.0]})
    obs = env.step(np.zeros((2, 1)))[0]
    single = gym.make(LAB, params={"m_p": 0.4})
    reset_at(single, (0.0, 0.0, 0.1, 0.0))
    np.testing.assert_allclose(obs[1], single.step(volts(0.0))[0], rtol=1e-10, atol=1e-12)
    assert not np.array_equal(obs[0], obs[1])


def test_vector_env_bad_actions():
    env = make_vec(3)
    env.reset(seed=0)
    for actions in (np.zeros((2, 1)), np.zeros((3, 2)), np.full(3, np.nan)):
        with pytest.raises(PendulabError, match="actions"):
            env.step(actions)


def test_sync_vectorization_also_works():
    env = gym.make_vec(LAB, num_envs=2, vectorization_mode="sync")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (2, 4)
    assert env.step(np.zeros((2, 1), np.float32))[1].tolist() == [1.0, 1.0]


# -- rendering ----------------------------------------------------------------------------
def rod_columns(img: np.ndarray) -> np.ndarray:
    """Columns of the pixels painted in the rod's colour."""
    mask = np.all(np.abs(img.astype(int) - np.asarray(ROD)) <= 2, axis=-1)
    return np.nonzero(mask)[1]


def test_render_rgb_array():
    env = gym.make(LAB, render_mode="rgb_array")
    reset_at(env, (0.0, 0.0, 0.0, 0.0))
    img = env.render()
    assert img.shape == (400, 600, 3) and img.dtype == np.uint8
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 20  # not a blank frame
    centre = rod_columns(img).mean()
    assert abs(centre - 300) < 3  # upright: the rod is centred on the cart
    # alpha > 0 tilts the pendulum to the left (towards -x), alpha < 0 to the right.
    reset_at(env, (0.0, 0.0, 0.15, 0.0))
    assert rod_columns(env.render()).mean() < centre - 10
    reset_at(env, (0.0, 0.0, -0.15, 0.0))
    assert rod_columns(env.render()).mean() > centre + 10
    # The cart moves with x.
    reset_at(env, (0.1, 0.0, 0.0, 0.0))
    assert rod_columns(env.render()).mean() > centre + 10
    env = gym.make(LAB, render_mode="rgb_array", render_width=320, render_height=240)
    env.reset(seed=0)
    assert env.render().shape == (240, 320, 3)


def test_render_without_mode_and_vector_render():
    env = gym.make(LAB)
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None
    venv = make_vec(3, render_mode="rgb_array")
    venv.reset(seed=0)
    frames = venv.render()
    assert len(frames) == 3 and all(f.shape == (400, 600, 3) for f in frames)
