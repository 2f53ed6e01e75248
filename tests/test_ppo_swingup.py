"""The trained swing-up (issue 29): the environment, ``sincos`` policies and their exports,
the compiled PPO (GAE, export, resume) and its run folder.

Training to a swing-up takes minutes (``benchmarks/bench_swingup_train.py``); the tests
check the parts on runs of a few iterations.
"""

from __future__ import annotations

import ctypes
import dataclasses
import importlib.util
import json
import math
import shutil
import subprocess

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pendulab  # noqa: F401  (registers the environments)
from pendulab.cli import main
from pendulab.controllers import Policy, feature_map, random_mlp
from pendulab.envs.swingup import SwingUpFunctional, swingup_reward
from pendulab.errors import PendulabError
from pendulab.export import export_policy
from pendulab.models import wrap_angle
from pendulab.robustness.loop import linearize_policy
from pendulab.swingup.trained import train_run
from pendulab.train import ppo

TINY = ppo.PPOHyper(total_steps=3 * 8 * 32, n_envs=8, n_steps=32, epochs=2, minibatches=4,
                    hidden=(16, 16), iterations_per_call=1)


def sincos_policy(seed: int = 0) -> Policy:
    return random_mlp(jax.random.key(seed), (5, 16, 8, 1), features="sincos",
                      metadata={"kind": "test"})


@pytest.fixture(scope="module")
def states():
    rng = np.random.default_rng(0)
    z = rng.uniform([-0.3, -2, -2 * math.pi, -10], [0.3, 2, 2 * math.pi, 10], (64, 4))
    return z


# -- the environment ---------------------------------------------------------------------
def test_the_single_env_is_the_functions_step_for_step():
    env = gym.make("pendulab/LabCartPoleSwingUp-v0")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (5,) and obs[3] < -0.99 and env.spec.max_episode_steps == 1000
    f = SwingUpFunctional()
    z = np.array(env.unwrapped.state)
    for k in range(400):
        a = np.array([8.0 * math.sin(k / 20)], np.float32)
        z1 = f.transition(jnp.asarray(z), jnp.asarray(a, jnp.float64))
        o, r, term, trunc, _ = env.step(a)
        np.testing.assert_allclose(o, np.asarray(f.observation(z1)), rtol=0, atol=1e-12)
        assert r == pytest.approx(float(f.reward(jnp.asarray(z), a, z1)), abs=1e-12)
        assert term == bool(f.terminal(z1)) and not trunc
        z = np.asarray(z1)
        if term:
            break
    assert term and abs(z[0]) > 0.35 and r == 0.0  # the track ends it, the angle did not


def test_the_reward_is_one_only_upright_at_rest_centred():
    z = np.array([[0, 0, 0, 0], [0, 0, math.pi, 0], [0.35, 0, 0, 0], [0, 0, 0, 5.0]], float)
    r = np.asarray(swingup_reward(jnp.asarray(z), jnp.zeros(4), 0.35, 10.0))
    assert r[0] == 1.0 and r[1] == 0.0 and r[2] == pytest.approx(0.5)
    assert r[3] == pytest.approx(0.5 * (1 + math.exp(-1)))
    assert float(swingup_reward(jnp.zeros(4), 10.0, 0.35, 10.0)) == pytest.approx(0.8)


def test_starts_are_the_protocols_hanging_ones_or_anywhere():
    hang = jax.vmap(SwingUpFunctional().initial)(jax.random.split(jax.random.key(1), 4000))
    sd = np.std(np.asarray(hang), axis=0)
    np.testing.assert_allclose(sd, [0.005, 0.005, 0.02, 0.05], rtol=0.06)
    assert abs(float(jnp.mean(hang[:, 2])) - math.pi) < 1e-3
    some = jax.vmap(SwingUpFunctional(p_anywhere=0.5).initial)(
        jax.random.split(jax.random.key(2), 4000))
    from_hanging = np.abs(np.asarray(wrap_angle(some[:, 2] - math.pi)))
    near = np.mean(from_hanging < 0.1)
    # half hanging, plus the anywhere starts that land there: 0.5 + 0.5 * 0.2 / (2 pi)
    assert 0.49 < near < 0.55 and np.max(from_hanging) > 3.0


def test_a_bad_option_is_one_line():
    with pytest.raises(PendulabError, match=r"p_anywhere = 2 is out of range: allowed \[0, 1\]"):
        SwingUpFunctional(p_anywhere=2)
    with pytest.raises(PendulabError, match=r"randomize\.X_c is out of range"):
        gym.make("pendulab/LabCartPoleSwingUp-v0", randomize={"X_c": 0.1})


# -- sincos policies ----------------------------------------------------------------------
def test_a_sincos_policy_reads_the_features_and_round_trips(tmp_path, states):
    pol = sincos_policy()
    phi = np.asarray(feature_map("sincos", jnp.asarray(states)))
    h = phi
    for W, b, act in zip(pol.weights, pol.biases, pol.activations, strict=True):
        h = h @ np.asarray(W).T + np.asarray(b)
        h = np.maximum(h, 0) if act == "relu" else h
    want = np.clip(10 * h[:, 0], -10, 10)
    np.testing.assert_allclose(np.asarray(pol(states)), want, rtol=0, atol=1e-12)
    # a full turn is the same state
    turned = states + np.array([0, 0, 2 * math.pi, 0])
    np.testing.assert_allclose(np.asarray(pol(turned)), np.asarray(pol(states)), atol=1e-9)
    pol.save(tmp_path / "p.json")
    data = json.loads((tmp_path / "p.json").read_text())
    assert data["features"] == "sincos"
    back = Policy.load(tmp_path / "p.json")
    assert back.features == "sincos"
    np.testing.assert_array_equal(np.asarray(back(states)), np.asarray(pol(states)))
    lin = random_mlp(jax.random.key(0))
    lin.save(tmp_path / "s.json")
    assert "features" not in json.loads((tmp_path / "s.json").read_text())


def test_bad_features_are_one_line(tmp_path):
    pol = sincos_policy()
    data = pol.to_dict()
    data["features"] = "polar"
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(PendulabError, match=r"bad.json: features = 'polar' is out of "
                                            r"range: allowed one of state, sincos"):
        Policy.load(tmp_path / "bad.json")
    data["features"] = "state"  # a 5-input first layer read as the 4 states
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(PendulabError, match=r"layers\[0\].weight shape = \(16, 5\) is out of "
                                            r"range: allowed \(out, 4\)"):
        Policy.load(tmp_path / "bad.json")


def _c_compiler():
    return next((c for c in ("cc", "gcc", "clang") if shutil.which(c)), None)


def test_c_export_of_sincos_compiles_and_matches(tmp_path, states):
    cc = _c_compiler()
    if cc is None:
        pytest.skip("no C compiler on PATH")
    pol = sincos_policy()
    export_policy(pol, "c", tmp_path)
    src = (tmp_path / "pendulab_policy.c").read_text()
    assert "#include <math.h>" in src and "phi[3] = cos(z[2]);" in src
    lib = tmp_path / "libp.so"
    flags = ["-std=c99", "-Wall", "-Wextra", "-pedantic", "-Wshadow", "-Wconversion",
             "-Wmissing-prototypes", "-Werror", "-O2", "-fPIC", "-shared"]
    proc = subprocess.run([cc, *flags, "-o", str(lib), str(tmp_path / "pendulab_policy.c"),
                           "-lm"], capture_output=True, text=True, check=False)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    fn = ctypes.CDLL(str(lib)).pendulab_policy
    fn.restype, fn.argtypes = ctypes.c_double, [ctypes.POINTER(ctypes.c_double)]
    got = np.array([fn((ctypes.c_double * 4)(*z)) for z in states])
    np.testing.assert_allclose(got, np.asarray(pol(states)), rtol=0, atol=1e-12)


def test_matlab_and_numpy_exports_of_sincos(tmp_path, states):
    pol = sincos_policy()
    export_policy(pol, "matlab,numpy", tmp_path)
    text = (tmp_path / "pendulab_policy.m").read_text()
    assert "zc = [zc(1); zc(2); sin(zc(3)); cos(zc(3)); zc(4)];" in text
    spec = importlib.util.spec_from_file_location("exported", tmp_path / "pendulab_policy.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    np.testing.assert_allclose(module.load()(states), np.asarray(pol(states)), atol=1e-12)


@pytest.mark.parametrize("fmt", ["onnx", "torch", "c-loop"])
def test_formats_that_read_the_layers_as_a_network_of_z_refuse(tmp_path, fmt, capsys):
    pol = sincos_policy()
    pol.save(tmp_path / "p.json")
    assert main(["export", str(tmp_path / "p.json"), "-f", fmt, "--out",
                 str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"--format {fmt}: features = 'sincos'" in err
    with pytest.raises(PendulabError, match="features = 'sincos'"):
        linearize_policy(pol)


def test_the_batched_kernel_runs_a_sincos_policy_as_simulate_does():
    from pendulab.batch import rollout
    from pendulab.simulation import simulate

    pol = sincos_policy(1)
    z0 = np.array([[0, 0, math.pi - 0.02, 0], [0.01, 0, 0.1, 0.02]])
    got = rollout("lab", pol, z0, 50, h=0.002, substeps=5, integrator="rk4",
                  vector_trig=False).z
    want = simulate("lab", pol, z0, 0.5, h=0.002, control_period=0.01,
                    integrator="rk4").z
    np.testing.assert_allclose(np.asarray(got), np.asarray(want)[:, -1], atol=1e-9)


# -- the compiled PPO ----------------------------------------------------------------------
def test_gae_is_the_backward_sum():
    rng = np.random.default_rng(0)
    T, N = 7, 3
    b = ppo.Batch(obs=None, action=None, logp=None, value=jnp.asarray(rng.normal(size=(T, N))),
                  reward=jnp.asarray(rng.normal(size=(T, N))),
                  done=jnp.asarray((rng.uniform(size=(T, N)) < 0.3).astype(float)))
    last = jnp.asarray(rng.normal(size=N))
    adv, ret = ppo._gae(TINY, b, last)
    g, lam = TINY.gamma, TINY.gae_lambda
    v = np.vstack([np.asarray(b.value), np.asarray(last)[None]])
    want = np.zeros((T, N))
    for n in range(N):
        acc = 0.0
        for t in reversed(range(T)):
            nd = 1 - float(b.done[t, n])
            delta = float(b.reward[t, n]) + g * v[t + 1, n] * nd - v[t, n]
            acc = delta + g * lam * nd * acc
            want[t, n] = acc
    np.testing.assert_allclose(np.asarray(adv), want, atol=1e-12)
    np.testing.assert_allclose(np.asarray(ret), want + np.asarray(b.value), atol=1e-12)


def test_the_exported_policy_is_the_actors_mean(states):
    s = ppo.init_state(TINY, 3)
    (*hidden, (W, b)) = s.actor          # the output's init is 0.01: scaled to O(1)
    s = s._replace(actor=(*hidden, (W * 100.0, b + 0.05)))
    pol = ppo.ppo_policy(TINY, s)
    o = ppo._obs(ppo._env(TINY), jnp.asarray(states))
    mean = ppo._net(s.actor, o)
    np.testing.assert_allclose(np.asarray(pol(states)), 10 * np.clip(np.asarray(mean), -1, 1),
                               atol=1e-12)
    assert pol.features == "sincos" and 0 < np.mean(np.abs(np.asarray(pol(states))) < 10)


def test_a_resumed_run_ends_where_the_straight_one_does():
    straight, hist = ppo.train_swingup(TINY, 5)
    assert len(hist) == TINY.iterations == 3
    kept = []

    def cut(s, rows):
        kept.append(ppo.state_arrays(s))
        if int(s.iteration) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        ppo.train_swingup(TINY, 5, checkpoint=cut)
    back = ppo.state_from_arrays(TINY, kept[-1], "test")
    assert int(back.iteration) == 2
    resumed, rest = ppo.train_swingup(TINY, 5, state=back)
    assert len(rest) == 1
    for a, b in zip(jax.tree.leaves(resumed.actor), jax.tree.leaves(straight.actor),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_bad_hyper_parameters_are_one_line():
    with pytest.raises(PendulabError, match="ppo: minibatches = 7 is out of range"):
        ppo.PPOHyper(minibatches=7).validated()
    with pytest.raises(PendulabError, match=r"ppo: gamma = 1.5 is out of range"):
        ppo.PPOHyper(gamma=1.5).validated()
    with pytest.raises(PendulabError, match="checkpoint of another configuration"):
        ppo.state_from_arrays(TINY, {"leaf_0": np.zeros(1)}, "ckpt")
    with pytest.raises(PendulabError, match=r"ppo: p_corner = 2 is out of range"):
        ppo.PPOHyper(p_corner=2).validated()


RIG_SENSORS = {"x_resolution": 2.27485e-05, "alpha_resolution": 2 * math.pi / 4096,
               "filter_cutoff_hz": 10.0, "filter_damping": 0.9, "delay": 1}


def test_with_the_rigs_sensors_the_plant_steps_as_without_and_the_filter_starts_warm():
    """sensors: the plant part of the state steps exactly as the exact task's (delay 0),
    or with the previous voltage for the first plant step (delay 1); the policy sees the
    encoders' positions and the filter's velocities, which start at the start's."""
    from pendulab.models import get_model
    from pendulab.simulation import integrate_held

    exact = SwingUpFunctional(p_anywhere=1.0)
    z0 = exact.initial(jax.random.key(4))
    for delay in (0, 1):
        env = SwingUpFunctional(p_anywhere=1.0, sensors={**RIG_SENSORS, "delay": delay})
        s0 = env.initial(jax.random.key(4))
        assert s0.shape == (9,)
        np.testing.assert_array_equal(np.asarray(s0[:4]), np.asarray(z0))
        m = np.asarray(env.measured(s0))
        np.testing.assert_allclose(m[[1, 3]], np.asarray(z0)[[1, 3]], rtol=0, atol=1e-9)
        assert abs(m[0] - float(z0[0])) <= RIG_SENSORS["x_resolution"] / 2
        assert abs(m[2] - float(z0[2])) <= RIG_SENSORS["alpha_resolution"] / 2
        s1 = env.transition(s0, jnp.asarray(4.0))
        assert float(s1[8]) == pytest.approx(4.0)              # V held for the next step
        p = exact.default_params
        z = tuple(z0[i] for i in range(4))
        if delay:
            z = integrate_held(get_model("lab"), p.physics, z, 0.0, h=0.002, substeps=1,
                               integrator="rk4", xp=jnp)[0]
        z = integrate_held(get_model("lab"), p.physics, z, jnp.asarray(4.0), h=0.002,
                           substeps=5 - delay, integrator="rk4", xp=jnp)[0]
        np.testing.assert_array_equal(np.asarray(s1[:4]), np.asarray(jnp.stack(z)))
        if not delay:
            np.testing.assert_array_equal(np.asarray(s1[:4]),
                                          np.asarray(exact.transition(z0, jnp.asarray(4.0))))
        assert env.observation(s1).shape == (5,)
    with pytest.raises(PendulabError, match=r"sensors.delay = 5 is out of range"):
        SwingUpFunctional(sensors={**RIG_SENSORS, "delay": 5})
    with pytest.raises(PendulabError, match=r"sensors = .* is out of range: allowed a dict"):
        SwingUpFunctional(sensors={"x_resolution": 1e-5})
    with pytest.raises(PendulabError, match=r"sensors.filter_cutoff_hz = 0"):
        SwingUpFunctional(sensors={**RIG_SENSORS, "filter_cutoff_hz": 0})


@pytest.mark.slow
def test_ppo_trains_with_the_rigs_sensors_in_the_loop():
    hp = dataclasses.replace(TINY, sensors="rig")
    assert ppo.env_sensors("rig") == RIG_SENSORS
    assert ppo.env_sensors("none") is None
    state, metrics = ppo.train_swingup(hp, 0)
    assert state.lanes.z.shape == (TINY.n_envs, 9) and len(metrics) == 3
    policy = ppo.ppo_policy(hp, state)
    assert np.isfinite(float(policy(np.array([0.0, 0.0, math.pi, 0.0]))))
    with pytest.raises(PendulabError, match=r"ppo: sensors = 'lab' is out of range"):
        ppo.PPOHyper(sensors="lab").validated()


@pytest.mark.parametrize("p_corner", [0.0, 1.0])
def test_p_corner_draws_plants_at_the_box_corners(p_corner):
    """p_corner = 1: every lane's plant a corner of the box, each parameter at p (1 +/- w);
    0 (the default): strictly inside."""
    from pendulab.params import NAMES, Params

    hp = dataclasses.replace(TINY, p_corner=p_corner)
    phys = ppo.init_state(hp, 3).lanes.physics
    p0 = Params()
    for name in NAMES:
        w = hp.randomize.get(name, 0.0)
        if not w:
            continue
        u = (np.asarray(getattr(phys, name)) / float(getattr(p0, name)) - 1.0) / w
        if p_corner:
            np.testing.assert_allclose(np.abs(u), 1.0, rtol=1e-12)
        else:
            assert np.all(np.abs(u) < 1.0)


# -- the run folder -------------------------------------------------------------------------
def interrupted_at(iteration: int):
    """``ppo.train_swingup`` as a run that is interrupted (Ctrl-C) right after its
    checkpoint of ``iteration``."""
    real = ppo.train_swingup

    def interrupted(hp, seed, progress=None, *, state=None, checkpoint=None):
        def stop(s, rows):
            checkpoint(s, rows)
            if int(s.iteration) == iteration:
                raise KeyboardInterrupt
        return real(hp, seed, progress, state=state, checkpoint=stop)
    return interrupted


def test_the_run_folder_resumes_an_interrupted_seed_to_the_same_policy(tmp_path,
                                                                        monkeypatch):
    straight = train_run(TINY, [0], tmp_path / "a", judge_runs=2)
    assert straight["seeds"][0]["judged"]["runs"] == 2
    real = ppo.train_swingup
    import pendulab.swingup.trained as trained

    monkeypatch.setattr(trained, "train_swingup", interrupted_at(2))
    with pytest.raises(KeyboardInterrupt):
        train_run(TINY, [0], tmp_path / "b", judge_runs=2, checkpoint_every=1)
    assert (tmp_path / "b" / "checkpoint-seed0.npz").exists()
    monkeypatch.setattr(trained, "train_swingup", real)
    train_run(TINY, [0], tmp_path / "b", judge_runs=2, checkpoint_every=1)
    a, b = (json.loads((tmp_path / d / "policy-seed0.json").read_text()) for d in "ab")
    assert a["layers"] == b["layers"]
    assert not (tmp_path / "b" / "checkpoint-seed0.npz").exists()
    rows = (tmp_path / "b" / "metrics-seed0.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2", "3"]
    with pytest.raises(PendulabError, match="holds a run of another configuration"):
        train_run(TINY.__class__(**{**TINY.__dict__, "gamma": 0.9}), [0], tmp_path / "b")


def test_the_cli_says_a_bad_option_in_one_line(tmp_path, capsys):
    assert main(["train-swingup", "--steps", "0", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith("--steps = 0 is out of range: allowed an integer in [1, 10000000000]")
    assert main(["train-swingup", "--sensors", "lab", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.endswith("--sensors = 'lab' is out of range: allowed one "
                                            "of none, rig")


def test_a_truncated_checkpoint_is_said_and_the_seed_trains_again_to_the_same_policy(
        tmp_path, monkeypatch):
    import pendulab.swingup.trained as trained
    from pendulab.errors import PendulabWarning

    train_run(TINY, [0], tmp_path / "a", judge_runs=0)
    real = ppo.train_swingup
    monkeypatch.setattr(trained, "train_swingup", interrupted_at(2))
    with pytest.raises(KeyboardInterrupt):
        train_run(TINY, [0], tmp_path / "b", judge_runs=0, checkpoint_every=1)
    monkeypatch.setattr(trained, "train_swingup", real)
    ckpt = tmp_path / "b" / "checkpoint-seed0.npz"
    ckpt.write_bytes(ckpt.read_bytes()[:100])                  # truncated
    with pytest.warns(PendulabWarning, match="checkpoint-seed0.npz is damaged"):
        train_run(TINY, [0], tmp_path / "b", judge_runs=0)
    a, b = (json.loads((tmp_path / d / "policy-seed0.json").read_text()) for d in "ab")
    assert a["layers"] == b["layers"]


@pytest.mark.slow
def test_a_full_disk_mid_run_is_said_and_the_rerun_ends_where_a_straight_one_does(
        tmp_path, monkeypatch, capsys):
    import errno

    import pendulab._internal.io as pio

    train_run(TINY, [0], tmp_path / "a", judge_runs=0)
    real, calls = pio.os.fsync, []

    def full_after_three(fd):               # the configuration and two checkpoints land
        calls.append(fd)
        if len(calls) > 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd)

    monkeypatch.setattr(pio.os, "fsync", full_after_three)
    with pytest.raises(OSError) as info:
        train_run(TINY, [0], tmp_path / "b", judge_runs=0, checkpoint_every=1)
    assert info.value.errno == errno.ENOSPC
    assert str(info.value.filename).startswith(str(tmp_path / "b"))
    assert not (tmp_path / "b" / "policy-seed0.json").exists()
    assert not [p for p in (tmp_path / "b").iterdir() if ".tmp" in p.name]   # no debris
    monkeypatch.setattr(pio.os, "fsync", real)       # the disk has room again
    train_run(TINY, [0], tmp_path / "b", judge_runs=0, checkpoint_every=1)
    a, b = (json.loads((tmp_path / d / "policy-seed0.json").read_text()) for d in "ab")
    assert a["layers"] == b["layers"]
    monkeypatch.setattr(pio.os, "fsync", lambda fd: (_ for _ in ()).throw(
        OSError(errno.ENOSPC, "No space left on device")))
    out = tmp_path / "c"
    assert main(["train-swingup", "--steps", "768", "--envs", "8", "--judge-runs", "0",
                 "--no-progress", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.endswith(": No space left on device\n"), err
    assert str(out) in err
